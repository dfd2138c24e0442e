"""Memory and work budgets, estimated from the scene before any work starts.

One estimator, :func:`estimate`, serves ``dyntex check`` (which prints it), ``render`` and
``simulate`` (which refuse, exit 2, what exceeds a budget). Each figure names the scene keys it
grows with, so that a refusal says what to change:

- **wind synthesis** (host): the Fourier method tabulates the wind at every integration node of the
  loop, ``N = loop frames x substeps``, in float64 with FFT scratch, and holds ``F / 2`` harmonics;
  a table of more than ``wind.BLOCKED_WIND_NODES`` nodes is synthesised by segments, a window of
  nodes at a time (``dynamics.wind_window_nodes``), and holds a few segments;
- **dynamics plan** (device): the wind table, the coefficients and checkpoints of every oscillator
  (:func:`dynamics.plan_memory_bytes`), and its work, oscillators x integration steps;
- **textures** (host and device): texels of each layer's box of non-transparent texels once read
  (the header's size, an upper bound, before the pixels are read), float4 or half4 on the device;
- **meshes** and **frames** (device): vertices of the ~8 px layer grids, and a batch of frames.

Budgets: the host's is half the physical memory, the device's its global memory where a device is
open; ``--max-memory SIZE`` (``8G``, ``512M``) replaces both.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from .env import parse_size  # noqa: F401  (the sizes of options and DYNTEX_CACHE_MAX)
from .errors import InputError

FRAME_BYTES_PER_PIXEL = 16 + 16 + 4   # float4 accumulation, float4/half4 resolve, uint8 output
# Host bytes per wind node while WindField is built: g and h tables (float64), their irfft spectra
# and scratch, the (N, 4) float32 device table and np.roll copies, and the mean-drag temporaries.
# Measured: 56 bytes per node (ru_maxrss over WindField + device_table at 1.2e7 nodes); the issue's
# 6.3 GB for a 1e6 s loop at 30 fps (1.2e8 nodes) is 52. Rounded up for allocator slack.
WIND_HOST_BYTES_PER_NODE = 64
WIND_HOST_BYTES_PER_HARMONIC = 64     # frequencies, amplitudes, two phase sets, the spectrum shape
# Host bytes per texel while a layer is read: the kept float32 RGBA box; the band being converted
# is bounded by images.READ_BAND_BYTES (times the float64 conversion temporaries).
TEXTURE_HOST_BYTES_PER_TEXEL = 16
READ_BYTES_PER_BAND_TEXEL = 100       # float64 scanlines and the conversion's temporaries
READ_BAND_TEXELS = 1 << 21            # at most a band of images.READ_BAND_BYTES of float32 RGBA


def physical_memory_bytes() -> int:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def human_bytes(n: float) -> str:
    """``n`` bytes in a unit that shows it (decimal, as disk sizes are given): '3.2 GB', '12.0 MB', '640 bytes'."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("KB", 1e3)):
        if n >= size:
            return f"{n / size:,.1f} {unit}"
    return f"{int(n)} bytes"


def gib(n: float) -> str:
    return f"{n / 2**30:,.2f} GiB" if n >= 2**28 else f"{n / 2**20:,.1f} MiB"


@dataclass
class Item:
    name: str          # what needs it ("wind synthesis")
    cause: str         # the scene keys and figure it grows with
    host: int = 0
    device: int = 0


@dataclass
class Estimate:
    items: list = field(default_factory=list)
    loop_frames: int = 0
    substeps: int = 0
    harmonics: int = 0
    oscillator_steps: int = 0          # work of the dynamics plan: oscillators x integration steps
    texels: int = 0

    @property
    def host(self) -> int:
        return sum(i.host for i in self.items)

    @property
    def device(self) -> int:
        return sum(i.device for i in self.items)

    def lines(self) -> list:
        out = [f"  {i.name}: host {gib(i.host)}, device {gib(i.device)} ({i.cause})" for i in self.items]
        out.append(f"  total: host {gib(self.host)}, device {gib(self.device)}; dynamics work "
                   f"{self.oscillator_steps:,} oscillator steps")
        return out


def estimate(scene, rig=None, *, texels=None, batch_frames: int = 8) -> Estimate:
    """Host and device memory, and the dynamics plan's work, of rendering ``scene``.

    Parameters
    ----------
    scene : dyntex_cl.scene.parse.Scene
    rig : dyntex_cl.scene.rig.Rig, optional
        Built from ``scene`` when not given.
    texels : list of int, optional
        Per layer, the texels of its box of non-transparent texels once read; by default
        the header's ``width * height`` (an upper bound).
    batch_frames : int
        Frames rendered per device launch.
    """
    from .dynamics.plan import DEFAULT_CHECKPOINT_FRAMES, choose_substeps, plan_memory_bytes, wind_window_nodes
    from .dynamics.wind import WINDOW_HOST_BYTES_PER_NODE, SegmentedSeries, decay_hop, is_blocked, segment_layout
    from .raster.atlas import TEXTURE_FLOAT_BUDGET_BYTES
    from .scene.rig import build_rig

    rig = build_rig(scene) if rig is None else rig
    F = scene.loop_frames
    M = choose_substeps(rig, scene.fps, rig.max_modes)
    N = F * M
    K = max(0, -(-F // 2) - 1)
    est = Estimate(loop_frames=F, substeps=M, harmonics=K)
    loop = (f"scene.period x scene.fps = {scene.period_s:g} s x {scene.fps:g} = {F:,} loop frames, "
            f"x {M} substeps = {N:,} wind nodes")
    if is_blocked(N):
        window = wind_window_nodes(scene, rig, M)
        n_seg, fft_len = segment_layout(N, M, decay_hop(rig, scene.fps, M))
        K = fft_len // (2 * M)
        est.harmonics = K
        est.items.append(Item("wind synthesis", f"{loop}, in {n_seg:,} segments of {fft_len:,}-point FFTs; "
                              f"windows of {window:,} nodes", host=WINDOW_HOST_BYTES_PER_NODE * window
                              + 2 * SegmentedSeries.CACHE * 8 * fft_len + WIND_HOST_BYTES_PER_HARMONIC * K))
        wind_host, table = 16 * window, f"{window:,}-node wind window"
    else:
        est.items.append(Item("wind synthesis", f"{loop}; {K:,} harmonics",
                              host=WIND_HOST_BYTES_PER_NODE * N + WIND_HOST_BYTES_PER_HARMONIC * K))
        wind_host, table = 16 * N, f"{N:,}-node wind table"
    plan = plan_memory_bytes(scene, frames_per_request=batch_frames, rig=rig)
    osc = sum(rig.max_modes * len(lv) for lv in rig.levels)
    # pass 1 and pass 2 over the loop, and for a child level the base, sum and chained replays
    passes = sum(rig.max_modes * len(lv) * (2 if d == 0 else 8) for d, lv in enumerate(rig.levels))
    est.oscillator_steps = int(passes * N)
    est.items.append(Item("dynamics plan", f"{len(rig.names):,} skeletons, {osc:,} oscillators, "
                          f"checkpoints every {DEFAULT_CHECKPOINT_FRAMES} of scene.period x scene.fps = {scene.period_s:g} s x "
                          f"{scene.fps:g} = {F:,} loop frames and the {table}",
                          host=wind_host, device=plan))
    if texels is None:
        texels = [layer.width * layer.height for layer in scene.layers]
    total = int(sum(texels))
    est.texels = total
    tex_dev = 16 * total if 16 * total <= TEXTURE_FLOAT_BUDGET_BYTES else 8 * total
    biggest = max(range(len(texels)), key=lambda i: texels[i]) if texels else None
    where = (f"{total:,} texels; the largest, {scene.layers[biggest].key}.image, {texels[biggest]:,}"
             if biggest is not None else "no layers")
    widest = max((layer.width * layer.height for layer in scene.layers), default=0)
    reading = READ_BYTES_PER_BAND_TEXEL * min(widest, READ_BAND_TEXELS)
    est.items.append(Item("textures", where, host=TEXTURE_HOST_BYTES_PER_TEXEL * total + reading,
                          device=tex_dev))
    vertices = sum(max(t // 64, 4) for t in texels)                     # ~8 px grid
    mesh = vertices * (8 * batch_frames + 48) + 2 * vertices * 12
    est.items.append(Item("meshes", f"{vertices:,} vertices (~8 px grids over the textures) and "
                          f"{rig.point_count:,} skeleton points", host=vertices * 64 + rig.point_count * 64,
                          device=mesh))
    frames = batch_frames * scene.width * scene.height * FRAME_BYTES_PER_PIXEL
    est.items.append(Item("frames", f"scene.width x scene.height = {scene.width} x {scene.height} px, "
                          f"{batch_frames} frames per launch", host=frames, device=frames))
    return est


def budgets(max_memory=None, device_bytes=None) -> tuple:
    """(host, device) budgets in bytes; ``max_memory`` (bytes or a size text) replaces both."""
    if max_memory is not None:
        b = parse_size(max_memory) if isinstance(max_memory, str) else int(max_memory)
        return b, b
    return physical_memory_bytes() // 2, device_bytes


def check(est: Estimate, max_memory=None, device_bytes=None) -> None:
    """Refuse (InputError, exit 2) an estimate over a budget, naming the largest item and its cause."""
    host_budget, device_budget = budgets(max_memory, device_bytes)
    how = "--max-memory" if max_memory is not None else "half the physical memory; --max-memory raises it"
    if est.host > host_budget:
        top = max(est.items, key=lambda i: i.host)
        raise InputError(f"{top.cause}: the {top.name} needs ~{gib(top.host)} of host memory (~{gib(est.host)} "
                         f"in all); the budget is {gib(host_budget)} ({how})")
    if device_budget is not None and est.device > device_budget:
        top = max(est.items, key=lambda i: i.device)
        dev_how = "--max-memory" if max_memory is not None else "the device's memory"
        raise InputError(f"{top.cause}: the {top.name} needs ~{gib(top.device)} of device memory "
                         f"(~{gib(est.device)} in all); the budget is {gib(device_budget)} ({dev_how})")


def check_scene(scene, rig=None, *, max_memory=None, device_bytes=None, texels=None,
                batch_frames: int = 8) -> Estimate:
    """:func:`estimate` then :func:`check`; returns the estimate."""
    est = estimate(scene, rig, texels=texels, batch_frames=batch_frames)
    check(est, max_memory, device_bytes)
    return est
