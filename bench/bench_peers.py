"""The peer a CPU farm node would pick: the same meshes drawn by OpenGL on Mesa's llvmpipe, beside ours.

User scenario: rendering frames of the procedural demo (``dyntex demo``) on a CPU node, 1,000
skeletons at 1280x720 and 20,000 at 1920x1080. The meshes and their vertices per frame are the ones
``dyntex simulate --with-mesh`` exports (``mesh{i}_triangles``, ``mesh{i}_rest``, ``mesh{i}_vertices``),
the textures are the scene's layer images; the peer draws them through moderngl on a headless EGL
context on llvmpipe (multithreaded, LLVM JIT), each layer back to front with premultiplied "over"
blending (``ONE, ONE_MINUS_SRC_ALPHA``) onto the scene's background image, in two ways:

* ``llvmpipe 8-bit``: ``SRGB8_ALPHA8`` textures holding the premultiplied linear colour sRGB-encoded
  (the sampler decodes before filtering, so bilinear filtering is of premultiplied linear values,
  like ours) and an ``SRGB8_ALPHA8`` target with ``GL_FRAMEBUFFER_SRGB`` (blending in linear);
  the frame read back as 8-bit codes;
* ``llvmpipe 8-bit UNORM``: the common shortcut and llvmpipe's fastest path: ``RGBA8`` textures holding
  the 8-bit sRGB codes premultiplied by alpha in sRGB space, an ``RGBA8`` target, blending on the sRGB
  codes as if they were linear (so edges and semi-transparent layers come out darker than they are);
* ``llvmpipe half``: ``RGBA16F`` premultiplied linear textures and an ``RGBA16F`` target, the frame
  read back as half floats.

Per peer frame: the frame's vertices uploaded (one buffer for all layers), the background blitted
into the target, one indexed draw per layer with its texture, and the frame read back into host
memory (``fbo.read``, which waits for the draws: the work is really done). Ours: the project's
renderer (``Renderer.render(frames, encoding)``: dynamics, skinning, rasterizing, encoding on the
device and the frames copied to host arrays; no file encoding), in batches of
``Renderer.batch_size()`` frames. Both include the read back of every frame. Times are marginal
milliseconds per frame: the median over ``--repeats`` timed runs of ``--frames`` frames (ours) or
over the timed frames (peer), after a warm-up run that absorbs kernel builds and shader JIT.

Image quality: the 8-bit peer frame against ours (8-bit straight sRGB), max and mean absolute
difference in 8-bit codes over the RGBA of frame 0, and the half peer against ours in half floats
encoded to 8-bit the same way.

With ``--spans`` ours is also timed with the tile stage's older algorithm (``Rasterizer.use_tile_algo
("spans")``, the same frames bit for bit) in the same run, a column "ours 8-bit, spans ms": the A/B of
the fragment-list tile stage (tile.cl) against the walk it replaced.

With ``--today`` likewise with the "fragments" tile stage as before issue 27 (``use_tile_algo(skip=False,
vcomp=False)``: no skipping and no vectorised composite, which are on by default on PoCL only; the same
frames bit for bit).

    python bench/bench_peers.py [--cases 1000:1280x720,20000:1920x1080] [--frames 16] [--repeats 3] [--spans]
                                [--today]

Needs ``moderngl`` (``pip install -e .[bench]``) and Mesa's EGL + llvmpipe
(``apt-get install libegl1 libgl1-mesa-dri``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from dyntex_cl.bench.peer import (Peer, premultiplied_to_straight8, srgb_codes)  # noqa: E402,F401  (shared)

def peer_frame_to_straight8(frame: np.ndarray, precision: str) -> np.ndarray:
    if precision == "8u":           # premultiplied sRGB codes: divide by alpha in code space
        a = frame[..., 3:4] / 255.0
        rgb = np.where(a > 0, frame[..., :3] / np.where(a > 0, a, 1), 0.0)
        return np.concatenate([np.round(np.clip(rgb, 0, 255)), frame[..., 3:4]], -1).astype(np.uint8)
    if precision == "8":
        from dyntex_cl.io.images import srgb_to_linear

        rgb = srgb_to_linear(frame[..., :3] / 255.0)
        lin = np.concatenate([rgb, frame[..., 3:4] / 255.0], axis=-1)
        if (frame[..., 3] == 255).all():                # opaque: the codes are ours already
            return frame.copy()
        return premultiplied_to_straight8(lin)
    return premultiplied_to_straight8(frame.astype(np.float64))


def time_ours(renderer, frames: np.ndarray, encoding: str, repeats: int):
    """Median seconds per frame of ours (``dyntex bench``'s timing), and frame 0."""
    from dyntex_cl.bench.timing import time_render

    runs = time_render(renderer, len(frames), repeats, encoding, start=int(frames[0]))
    out = np.asarray(renderer.render(frames[:1], encoding)[0]).copy()
    return statistics.median(runs), out


def peer_textures(scene, scene_path: Path, tmp: Path, nframes: int) -> tuple:
    """What a :class:`Peer` of ``scene`` draws from: (layer textures, background, motion cache of
    ``nframes`` frames with meshes from ``dyntex simulate --with-mesh``)."""
    from dyntex_cl.io.layered import load_background, read_layer

    cache_path = tmp / f"motion-{os.getpid()}-{len(scene.layers)}-{scene.width}x{scene.height}.npz"
    subprocess.run([sys.executable, "-m", "dyntex_cl", "simulate", str(scene_path), "-o", str(cache_path),
                    "--with-mesh", "--frames", f"0-{nframes - 1}", "--quiet"], check=True)
    textures = [read_layer(layer.image, layer.subimage) for layer in scene.layers]
    bg = load_background(scene)
    background = (np.broadcast_to(np.float32(scene.background), (scene.height, scene.width, 4)).copy()
                  if bg is None else bg.astype(np.float32))
    cache = dict(np.load(cache_path))
    os.unlink(cache_path)
    return textures, background, cache


def run_case(rt, ctx, tmp: Path, skeletons: int, size, nframes: int, repeats: int, spans: bool = False,
             today: bool = False):
    from dyntex_cl import Renderer, load_scene

    folder = tmp / f"demo-{skeletons}"
    py = [sys.executable, "-m", "dyntex_cl"]
    subprocess.run(py + ["demo", str(folder), "--skeletons", str(skeletons), "--size", f"{size[0]}x{size[1]}"],
                   check=True, stdout=subprocess.DEVNULL)
    scene = load_scene(folder / "scene.toml")
    textures, background, cache = peer_textures(scene, folder / "scene.toml", tmp, nframes)

    renderer = Renderer(rt, scene)
    frames = np.arange(nframes)
    ours8, frame8 = time_ours(renderer, frames, "srgb8", repeats)
    oursh, frameh = time_ours(renderer, frames, "half", repeats)
    row = dict(case=f"{skeletons:,} skeletons, {size[0]}x{size[1]}", ours8=ours8, oursh=oursh)
    if spans:
        algo = renderer.raster.tile_algo
        renderer.raster.use_tile_algo("spans")
        row["ours8_spans"], frame_spans = time_ours(renderer, frames, "srgb8", repeats)
        renderer.raster.use_tile_algo(algo)
        assert np.array_equal(np.asarray(frame_spans), np.asarray(frame8)), "tile algorithms disagree"
    if today:
        ra = renderer.raster
        algo, skip, vcomp = ra.tile_algo, ra.skip, ra.vcomp
        ra.use_tile_algo(algo, skip=False, vcomp=False)
        row["ours8_today"], frame_today = time_ours(renderer, frames, "srgb8", repeats)
        ra.use_tile_algo(algo, skip=skip, vcomp=vcomp)
        assert np.array_equal(np.asarray(frame_today), np.asarray(frame8)), "skip / vcomp change the frames"
    ours_codes = np.asarray(frame8)
    for precision in ("8", "8u", "half"):
        peer = Peer(ctx, scene, textures, background, cache, precision)
        t = peer.time(nframes)
        codes = peer_frame_to_straight8(peer.draw(0), precision)
        d = np.abs(codes.astype(np.int16) - ours_codes.astype(np.int16))
        row[f"peer{precision}"] = t
        row[f"dmax{precision}"] = int(d.max())
        row[f"dmean{precision}"] = float(d.mean())
        row["triangles"] = peer.triangles
        peer.release()
    oh = premultiplied_to_straight8(np.asarray(frameh, np.float64))
    row["dmax_ours_half"] = int(np.abs(oh.astype(np.int16) - ours_codes.astype(np.int16)).max())
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="1000:1280x720,20000:1920x1080", help="SKELETONS:WxH,...")
    ap.add_argument("--frames", type=int, default=16, help="frames per timed run (ours) / timed frames (peer)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of ours")
    ap.add_argument("--device", default=None, help="OpenCL device of ours, as dyntex's --device (default: "
                    "dyntex's choice; 'dyntex devices' lists them)")
    ap.add_argument("--spans", action="store_true", help="also time ours with the 'spans' tile algorithm")
    ap.add_argument("--today", action="store_true",
                    help="also time ours without skipping and the vectorised composite (issue 27's baseline)")
    args = ap.parse_args()

    import moderngl

    from dyntex_cl import Runtime

    ctx = moderngl.create_context(standalone=True, backend="egl")
    renderer = ctx.info["GL_RENDERER"]
    rt = Runtime.get(args.device)
    print(f"ours: {rt.description}, {rt.implementation}")
    print(f"peer: moderngl {moderngl.__version__}, GL_RENDERER {renderer}, GL_VERSION {ctx.info['GL_VERSION']}")
    if "llvmpipe" not in renderer:
        print(f"warning: the GL renderer is {renderer!r}, not llvmpipe", file=sys.stderr)
    tmp = Path(tempfile.mkdtemp(prefix="dyntex-bench-peers-"))
    rows = []
    try:
        for spec in args.cases.split(","):
            n, wh = spec.split(":")
            size = tuple(int(v) for v in wh.split("x"))
            rows.append(run_case(rt, ctx, tmp, int(n), size, args.frames, args.repeats, args.spans,
                                 args.today))
            r = rows[-1]
            print(f"  {r['case']}: ours 8-bit {r['ours8'] * 1e3:.1f} ms, ours half {r['oursh'] * 1e3:.1f} ms, "
                  f"llvmpipe 8-bit {r['peer8'] * 1e3:.1f} ms, 8-bit UNORM {r['peer8u'] * 1e3:.1f} ms, half {r['peerhalf'] * 1e3:.1f} ms", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.spans:
        print("\nours 8-bit with the tile stage's 'spans' algorithm, same run:")
        for r in rows:
            print(f"  {r['case']}: spans {r['ours8_spans'] * 1e3:.1f} ms, fragments {r['ours8'] * 1e3:.1f} ms "
                  f"(x{r['ours8_spans'] / r['ours8']:.2f})")
        print()
    if args.today:
        print("\nours 8-bit without skipping and the vectorised composite (skip=False, vcomp=False), same run:")
        for r in rows:
            print(f"  {r['case']}: without {r['ours8_today'] * 1e3:.1f} ms, default {r['ours8'] * 1e3:.1f} ms "
                  f"(x{r['ours8_today'] / r['ours8']:.2f}); llvmpipe 8-bit UNORM / without "
                  f"{r['peer8u'] / r['ours8_today']:.2f}x, / default {r['peer8u'] / r['ours8']:.2f}x")
    print(f"\nmarginal ms per frame, readback included in every column; ours: median of {args.repeats} runs of "
          f"{args.frames} frames; llvmpipe: median of {args.frames} frames; |d|: 8-bit codes vs ours 8-bit, frame 0")
    print("| case | ours on | triangles | ours 8-bit ms | ours half ms | llvmpipe 8-bit sRGB ms (/ ours 8-bit) "
          "| llvmpipe 8-bit UNORM ms (/ ours 8-bit) | llvmpipe half ms (/ ours half) "
          "| \\|d\\| max / mean: 8-bit sRGB | 8-bit UNORM | half |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['case']} | {rt.short_implementation} | {r['triangles'] / 1e3:.1f}k | {r['ours8'] * 1e3:.1f} | {r['oursh'] * 1e3:.1f} "
              f"| {r['peer8'] * 1e3:.1f} ({r['peer8'] / r['ours8']:.2f}x) "
              f"| {r['peer8u'] * 1e3:.1f} ({r['peer8u'] / r['ours8']:.2f}x) "
              f"| {r['peerhalf'] * 1e3:.1f} ({r['peerhalf'] / r['oursh']:.2f}x) "
              f"| {r['dmax8']} / {r['dmean8']:.3f} | {r['dmax8u']} / {r['dmean8u']:.3f} "
              f"| {r['dmaxhalf']} / {r['dmeanhalf']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
