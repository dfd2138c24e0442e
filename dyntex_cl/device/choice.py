"""Which OpenCL device renders: every device the ICD loader sees, whether it can build the project's
programs, and the choice among those that can.

Order: the ``--device`` option, the ``PYOPENCL_CTX`` variable, else the first usable GPU, else the
usable CPU implementation that renders fastest on an x86-64 CPU (:data:`CPU_PREFERENCE`, measured by
``bench/bench_devices.py``, docs/DESIGN.md "Devices"), else any usable device.

*Usable* means the device built every program of :data:`PROBE_BUILDS` (the real kernels, with this
device's tunables): a probe run once per device identity, kernel sources, dyntex-cl and PyOpenCL
version, its verdict kept in the user cache (``probes/`` beside the compiled programs). A device that
fails is skipped with one note naming the implementation, the compiler's reason and the fix.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import warnings
from dataclasses import dataclass

from .._version import __version__
from ..errors import DeviceError, InputError
from ..io.cachefile import note_once, printable, read_regular, why, write_record
from .icd import register_cpu_runtimes
from .sources import binary_store, build_options, kernel_path, kernel_sources_digest, refused

FIX_HELP = ("the fix is another OpenCL implementation: on Debian/Ubuntu 'apt-get install pocl-opencl-icd' "
            "(the distribution's PoCL), or pip install 'dyntex-cl[cpu]' (Intel's CPU runtime beside PoCL)")

_NO_PLATFORM_HELP = (
    "no OpenCL platform found. Install a driver for your GPU, or a CPU implementation: "
    "pip install 'dyntex-cl[cpu]' (Intel's CPU runtime and PoCL) or 'dyntex-cl[pocl]' (PoCL only), "
    "or, on Debian/Ubuntu, apt-get install pocl-opencl-icd."
)

#: CPU implementations by platform name, fastest first on an x86-64 CPU (docs/DESIGN.md, "Devices")
CPU_PREFERENCE = ("Intel(R) OpenCL", "Portable Computing Language")

_SHARED = dict(NCOEF=15, NPAR=4, NMOM=3, F_WRITE_CKPT=1, F_WRITE_MOMENTS=2, F_RECORD_MODAL=4, F_WRITE_STATE=8,
               C_P00=0, C_P01=1, C_P10=2, C_P11=3, C_G00=4, C_G01=5, C_G10=6, C_G11=7, C_M0=8, C_M1=9,
               C_A0=10, C_A1=11, C_BETA=12, C_EX=13, C_EY=14, P_WEIGHT=0, P_ALONG=1, P_ACROSS=2, P_MEAN=3,
               D_GW=0, D_GB=1, D_OUT=2, D_QBAR=3)
_RASTER = dict(DT_TEX_BORDER=1, DT_SUBPIXEL_LOG2=8, DT_CODE_SHIFT=15, DT_LUT8_ALPHA=65536, DT_LUT16_ALPHA=65536,
               DT_TEX16=0, DT_TEX_FLOAT=0, DT_OUT_FLOAT=0, DT_OUT_SRGB8=1, DT_OUT_HALF=2)
_TILE = dict(_RASTER, DT_RASTER_ITEM_W=4, DT_RASTER_ITEM_H=4, DT_BG_IMAGE=1, DT_SKIP=0)

#: the probe: every kernel file, built with the ``-D`` constants its launcher passes (the names are
#: checked against a real render's builds by tests/test_devices.py); the tunables are the device's
PROBE_BUILDS = (
    ("dynamics/oscillator.cl", dict(_SHARED, R_MAX=3, SUBSTEPS=4, CKPT_FRAMES=64, HAS_BASE=1, RECORD_ACCEL=1,
                                    G_D=0, G_C=6, G_LEVER_P=9, G_LEVER_C=11, G_NORMAL=13, NGEO=15)),
    ("dynamics/periodic.cl", _SHARED),
    ("pose/pose.cl", dict(R_MAX=3)),
    ("mesh/skin.cl", {}),
    ("raster/setup.cl", _RASTER),
    ("raster/bin.cl", _RASTER),
    ("raster/resolve.cl", _RASTER),
    ("raster/tile.cl", dict(_TILE, DT_OUTPUT=0, DT_TILE_ALGO=0, DT_CELLS=0, DT_COMPRESS=0)),
    ("raster/tile.cl", dict(_TILE, DT_OUTPUT=1, DT_TILE_ALGO=1, DT_CELLS=1, DT_COMPRESS=1, DT_ONLY8=0,
                            DT_VCOMP=0, DT_FRAG_CAP=64, DT_SLOT_CAP=64)),
    # the skipping, vectorised composite that is the default on PoCL (Rasterizer.use_tile_algo)
    ("raster/tile.cl", dict(_TILE, DT_OUTPUT=1, DT_TILE_ALGO=1, DT_CELLS=1, DT_COMPRESS=1, DT_ONLY8=1,
                            DT_VCOMP=1, DT_SKIP=1, DT_FRAG_CAP=64, DT_SLOT_CAP=64)),
    # the passes beside the beauty (raster/passes.py), every pass on
    ("raster/passes.cl", dict(_RASTER, DT_PASS_LAYERS=1, DT_PASS_CRYPTO=1, DT_PASS_MOTION=1, DT_CRYPTO_CAP=16,
                              DT_CRYPTO_DEPTH=8)),
    # the calibration kernel of 'dyntex bench' (device/peak.py)
    ("device/peak.cl", {}),
)


def _platforms():
    register_cpu_runtimes()                 # before the ICD loader's first look (dyntex_cl/device/icd.py)
    import pyopencl as cl

    try:
        platforms = cl.get_platforms()
    except cl.LogicError as exc:  # clGetPlatformIDs fails with -1001 when no ICD is installed
        raise DeviceError(_NO_PLATFORM_HELP) from exc
    if not platforms:
        raise DeviceError(_NO_PLATFORM_HELP)
    return platforms


def list_devices():
    """Every (platform index, device index, platform, device) the ICD loader sees."""
    out = []
    for ip, platform in enumerate(_platforms()):
        try:
            devices = platform.get_devices()
        except Exception as exc:  # a broken platform must not hide the others
            raise DeviceError(f"OpenCL platform '{platform.name}' failed to list its devices: {exc}") from exc
        for idev, device in enumerate(devices):
            out.append((ip, idev, platform, device))
    return out


def device_identity(platform, device) -> str:
    """Platform, device and driver as one string: what float32 results and compiled binaries depend on."""
    return "|".join(x.strip() for x in (platform.name, platform.version, device.name, device.version,
                                        device.driver_version))


def implementation(platform) -> str:
    """The OpenCL implementation, short: the platform's name and version up to its first comma."""
    version = " ".join(platform.version.split(",")[0].split())
    return f"{platform.name.strip()} ({version})"


def short_implementation(platform) -> str:
    """'PoCL 3.0-rc2', 'Intel(R) OpenCL 3.1': a table column's worth of :func:`implementation`."""
    words = platform.version.split()
    if "PoCL" in words and words.index("PoCL") + 1 < len(words):
        return f"PoCL {words[words.index('PoCL') + 1]}"
    return f"{platform.name.strip()} {words[1] if len(words) > 1 else ''}".strip()


@dataclass(frozen=True)
class Tunables:
    """Per-device compile-time constants (passed to every build as ``-D``)."""

    vec_width: int  # lanes of the oscillator's explicit vector type
    tile_log2: int  # rasterizer tile side, log2 pixels

    def defines(self) -> dict:
        return {"DT_VEC_WIDTH": self.vec_width, "DT_TILE_LOG2": self.tile_log2}


def tunables_for(device) -> Tunables:
    import pyopencl as cl

    if device.type & cl.device_type.CPU:
        # Explicit vectors: PoCL's own vectoriser leaves the oscillator
        # recurrence scalar (docs/DESIGN.md, PoCL notes). Use the native float width.
        width = int(device.preferred_vector_width_float or 4)
        width = max(w for w in (1, 2, 4, 8, 16) if w <= max(width, 1))
        # 32 x 32 tiles: a triangle meets fewer tiles, so the tile stage pays its per-triangle setup
        # less often (x1.13 CPU time on the 20,000-skeleton demo, x1.02 at 1,000, frames the same).
        # The same constants pay on Intel's CPU runtime (docs/DESIGN.md, "Devices").
        return Tunables(vec_width=width, tile_log2=5)
    return Tunables(vec_width=1, tile_log2=4)


@dataclass(frozen=True)
class Usability:
    """The probe's verdict on one device: ``reason`` is the compiler's first meaningful line when not."""

    usable: bool
    reason: str = ""


def first_meaningful_line(text: str) -> str:
    """The line of a build log that says why: the first naming an error, else the first non-empty one."""
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    for ln in lines:
        low = ln.lower()
        if "error" in low and not low.startswith(("build on", "clbuildprogram failed")):
            return ln[:300]
    return lines[0][:300] if lines else "the build failed without a log"


def _probe_key(platform, device) -> str:
    import pyopencl as cl

    h = hashlib.sha256()
    for part in (device_identity(platform, device), kernel_sources_digest(), __version__, cl.VERSION_TEXT,
                 repr(PROBE_BUILDS), str(refused(platform))):
        h.update(part.encode() + b"\0")
    return h.hexdigest()


def _run_probe(platform, device) -> Usability:
    """Build every program of :data:`PROBE_BUILDS` for ``device`` (compiler output kept quiet)."""
    import pyopencl as cl

    try:
        ctx = cl.Context([device])
    except cl.Error as exc:
        return Usability(False, f"cannot create a context: {first_meaningful_line(exc)}")
    tunables = tunables_for(device).defines()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", cl.CompilerWarning)
        for name, extra in PROBE_BUILDS:
            path = kernel_path(name)
            try:
                cl.Program(ctx, path.read_text()).build(options=build_options(path, dict(tunables, **extra),
                                                                              platform))
            except cl.Error as exc:
                return Usability(False, f"{name}: {first_meaningful_line(exc)}")
    return Usability(True)


_VERDICTS: dict = {}
_FROM_CACHE: set = set()                  # keys whose verdict this process read from the cache, not probed

VERDICT_LIMIT = 64 << 10                  # a verdict record is ~300 bytes; anything past this is not one
REASON_LIMIT = 2000


def _verdict_path(key: str):
    store = binary_store()
    return store / "probes" / f"{key}.json" if store is not None else None


def _read_verdict(path, identity: str) -> Usability | None:
    """The cached verdict at ``path`` when it is a regular file holding a record of this device, of the
    schema :func:`probe` writes (``usable`` a JSON boolean, ``reason`` a string); None otherwise, with one
    note when something other than nothing lies there."""
    try:
        data = json.loads(read_regular(path, VERDICT_LIMIT).decode("utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:           # a FIFO, a link, a device, a folder, too big, not JSON
        note_once(("verdict", str(path)), f"ignoring the cached device verdict {path} ({why(exc)}); "
                                          "probing the device again")
        return None
    ok = (type(data) is dict and set(data) == {"usable", "reason", "device"} and type(data["usable"]) is bool
          and type(data["reason"]) is str and len(data["reason"]) <= REASON_LIMIT and data["device"] == identity
          and (data["usable"] or data["reason"]))
    if not ok:
        note_once(("verdict", str(path)), f"ignoring the cached device verdict {path} (not a verdict dyntex "
                                          "wrote for this device); probing the device again")
        return None
    return Usability(data["usable"], data["reason"])


def probe(platform, device, *, fresh: bool = False) -> Usability:
    """Whether ``device`` builds the project's programs: kept per process and in the user cache.

    The cache is a hint (dyntex_cl/io/cachefile.py): a record that is not a regular file of the right
    schema is absent. ``fresh`` probes again whatever was kept (:func:`contradicted`)."""
    key = _probe_key(platform, device)
    verdict = None if fresh else _VERDICTS.get(key)
    if verdict is not None:
        return verdict
    path = _verdict_path(key)
    identity = device_identity(platform, device)
    verdict = _read_verdict(path, identity) if path is not None and not fresh else None
    if verdict is not None:
        _FROM_CACHE.add(key)
    else:
        _FROM_CACHE.discard(key)
        verdict = _run_probe(platform, device)
        if path is not None:                      # not written (read-only, a folder there): probe next time
            write_record(path, json.dumps({"usable": verdict.usable, "reason": verdict.reason,
                                           "device": identity}).encode())
    _VERDICTS[key] = verdict
    return verdict


def contradicted(platform, device) -> bool:
    """After a build on ``device`` failed: True when the verdict that chose it came from the cache and a
    fresh probe now finds the device unusable (the cached record is then replaced): the caller falls
    back to another device, as a fresh probe would have. False when the failure is not the cache's."""
    key = _probe_key(platform, device)
    if key not in _FROM_CACHE:
        return False
    return not probe(platform, device, fresh=True).usable


def unusable_text(entry, verdict: Usability) -> str:
    """'DEVICE [IMPLEMENTATION, P:D] cannot build dyntex-cl's programs: REASON'."""
    ip, idev, platform, device = entry
    return (f"{device.name.strip()} [{implementation(platform)}, {ip}:{idev}] cannot build dyntex-cl's "
            f"programs: {printable(verdict.reason)}")


_NOTED: set = set()


def _note_skipped(entry, verdict: Usability) -> None:
    """One note per skipped device and process, on stderr."""
    key = (entry[0], entry[1])
    if key not in _NOTED:
        _NOTED.add(key)
        print(f"dyntex: note: skipping {unusable_text(entry, verdict)}; if no other device works, {FIX_HELP}",
              file=sys.stderr)


def ranked(entries) -> list:
    """``entries`` in the order of preference: GPUs, then CPUs by :data:`CPU_PREFERENCE`, then others."""
    import pyopencl as cl

    def rank(e):
        dtype, name = e[3].type, e[2].name.strip()
        if dtype & cl.device_type.GPU:
            return (0, 0)
        if dtype & cl.device_type.CPU:
            return (1, CPU_PREFERENCE.index(name) if name in CPU_PREFERENCE else len(CPU_PREFERENCE))
        return (2, 0)

    return sorted(entries, key=lambda e: (rank(e), e[0], e[1]))


def _matching(entries, spec: str, source: str) -> list:
    """The devices ``spec`` names: 'P:D' or 'P' indices (one), or part of a device or platform name."""
    parts = spec.split(":")
    if all(p.isdigit() for p in parts if p) and 1 <= len(parts) <= 2 and parts[0]:
        ip = int(parts[0])
        idev = int(parts[1]) if len(parts) == 2 and parts[1] else 0
        found = [e for e in entries if e[0] == ip and e[1] == idev]
        if not found:
            raise InputError(f"{source}: no OpenCL device '{spec}'; run 'dyntex devices' to list them "
                             "(give 'PLATFORM:DEVICE' indices or part of a device name)")
        return found
    found = [e for e in entries if spec.lower() in e[3].name.lower() or spec.lower() in e[2].name.lower()]
    if not found:
        raise InputError(f"{source}: no OpenCL device matches '{spec}'; run 'dyntex devices' to list them")
    return found


def _select_device(spec: str | None):
    """Pick a device: ``spec`` ("P:D", "P", or a name substring), PYOPENCL_CTX, else the best usable one.

    An empty ``PYOPENCL_CTX`` counts as unset; a blank ``spec`` or a blank (spaces only) ``PYOPENCL_CTX``
    is an InputError (exit 2), never the first device.

    A named device that cannot build the programs is a DeviceError (exit 1) with the compiler's reason
    and the fix; a name that several devices hold picks the first usable of them.
    """
    entries = list_devices()
    if not entries:
        raise DeviceError(_NO_PLATFORM_HELP)
    source = "--device"
    if spec is None and os.environ.get("PYOPENCL_CTX"):       # set and empty: unset, dyntex chooses
        spec, source = os.environ["PYOPENCL_CTX"], "PYOPENCL_CTX"
    if spec is not None and not spec.strip():
        raise InputError(f"{source}: got {spec!r}, which names no device; give 'PLATFORM:DEVICE' indices or part of "
                         f"a device name ('dyntex devices' lists them){'' if source == '--device' else ', or unset it'}")
    if spec is not None:
        found = _matching(entries, spec.strip(), source)
        for e in found:
            if probe(e[2], e[3]).usable:             # memoized: the error below costs no second probe
                return e
        raise DeviceError(f"{source} '{spec}': {unusable_text(found[0], probe(found[0][2], found[0][3]))}; "
                          f"choose another device ('dyntex devices' lists them); {FIX_HELP}")
    for e in ranked(entries):
        verdict = probe(e[2], e[3])
        if verdict.usable:
            return e
        _note_skipped(e, verdict)
    raise DeviceError(f"no OpenCL device can build dyntex-cl's programs ('dyntex devices' says why); {FIX_HELP}")


def selected_device_identity(spec: str | None) -> str:
    """:func:`device_identity` of the device ``spec`` selects, without creating a context."""
    _, _, platform, device = _select_device(spec)
    return device_identity(platform, device)


def describe_devices(device_spec: str | None = None):
    """The text of ``dyntex devices`` (every platform and device, usable or not and why, the chosen one
    marked) and the error of the choice (None when a device is chosen)."""
    import pyopencl as cl

    entries = list_devices()
    try:
        chosen, problem = _select_device(device_spec), None
    except DeviceError as exc:
        chosen, problem = None, exc
    lines = []
    last_platform = None
    for ip, idev, platform, device in entries:
        if ip != last_platform:
            lines.append(f"platform {ip}: {platform.name.strip()} ({platform.version.strip()})")
            last_platform = ip
        kind = "GPU" if device.type & cl.device_type.GPU else "CPU" if device.type & cl.device_type.CPU else "other"
        mark = "*" if chosen is not None and (ip, idev) == (chosen[0], chosen[1]) else " "
        verdict = probe(platform, device)
        state = "usable" if verdict.usable else f"NOT usable: {printable(verdict.reason)}"
        lines.append(
            f" {mark} {ip}:{idev}  {device.name.strip()}  [{kind}, {device.max_compute_units} compute units, "
            f"{device.global_mem_size / 2**30:.1f} GiB, {device.version.strip()}]  {state}"
        )
    lines.append("* = the device dyntex uses (choose with --device P:D or PYOPENCL_CTX); usable = it builds "
                 "dyntex-cl's programs")
    return "\n".join(lines), problem
