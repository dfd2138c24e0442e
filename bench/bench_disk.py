"""Frames on disk against the render: the CLI's marginal time per frame to TIFF and EXR, beside the
in-process render and the llvmpipe + OpenImageIO peer writing the same TIFFs, in one run.

User scenario: ``dyntex render scene.toml -o out/f.####.tif --tiff-compression none`` (and ``.exr``,
half, its default zip compression) on a CPU node. The marginal time per frame is (time of 120 frames
- time of 60 frames) / 60: a fresh process each time, so start-up, device set-up and kernel builds
cancel out. Beside it, in the same run:

* ``render only``: ``Renderer.render`` of the same frames to 8-bit host arrays in its own batches, in
  this process (120 minus 60 frames, after a warm-up run);
* ``llvmpipe + OIIO``: ``bench_peers.Peer`` (moderngl on llvmpipe, the 8-bit UNORM path, the fastest
  of the peer's) drawing each frame and OpenImageIO writing it as an uncompressed TIFF (one
  ``ImageOutput`` per frame, the way a script using both would), 120 minus 60 frames. Needs moderngl.

Each case is measured ``--repeats`` times, alternating the columns, and the medians are printed.

    python bench/bench_disk.py [--cases 1000:1280x720,20000:1920x1080] [--repeats 3] [--device P:D]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def cli_marginal(scene: Path, work: Path, ext: str, extra: list, device, counts=(60, 120), checkout=None) -> tuple:
    """Seconds per frame of the CLI writing ``ext`` frames: (t[120] - t[60]) / 60, and t[120]; the CLI of
    ``checkout`` (a folder holding dyntex_cl) if given, else this one."""
    times, cpu = {}, {}
    env = dict(os.environ, PYTHONPATH=str(checkout or HERE.parent))
    for n in counts:
        out = work / f"out-{ext}"
        shutil.rmtree(out, ignore_errors=True)
        cmd = [sys.executable, "-P", "-m", "dyntex_cl", "render", str(scene), "-o", str(out / f"f.####.{ext}"),
               "--frames", f"0-{n - 1}", "--quiet", "--cache", str(work / "cache"), *extra]
        if device:
            cmd += ["--device", device]
        t0, c0 = time.perf_counter(), _child_cpu()
        subprocess.run(cmd, check=True, env=env, cwd=str(checkout or HERE.parent))
        times[n] = time.perf_counter() - t0
        cpu[n] = _child_cpu() - c0
        assert len(list(out.iterdir())) == n
    a, b = counts
    return (times[b] - times[a]) / (b - a), (cpu[b] - cpu[a]) / (b - a)


def _child_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _self_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def render_marginal(renderer, counts=(60, 120)) -> float:
    batch = renderer.batch_size()
    times = {}
    for n in counts:
        t0 = time.perf_counter()
        for i in range(0, n, batch):
            renderer.render(np.arange(i, min(i + batch, n)), "srgb8")
        times[n] = time.perf_counter() - t0
    a, b = counts
    return (times[b] - times[a]) / (b - a)


def peer_marginal(peer, work: Path, counts=(60, 120)) -> float:
    import OpenImageIO as oiio

    out = work / "peer"
    out.mkdir(exist_ok=True)
    times = {}
    for n in counts:
        t0 = time.perf_counter()
        for f in range(n):
            img = peer.draw(f % peer.frames)
            spec = oiio.ImageSpec(peer.W, peer.H, 4, oiio.UINT8)
            spec.attribute("compression", "none")
            o = oiio.ImageOutput.create(str(out / f"f.{f:04d}.tif"))
            o.open(str(out / f"f.{f:04d}.tif"), spec)
            o.write_image(img)
            o.close()
        times[n] = time.perf_counter() - t0
    a, b = counts
    return (times[b] - times[a]) / (b - a)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="1000:1280x720,20000:1920x1080", help="SKELETONS:WxH,...")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default=None, help="OpenCL device (dyntex's --device)")
    ap.add_argument("--no-peer", action="store_true", help="leave out the llvmpipe + OIIO column")
    ap.add_argument("--formats", default="tif,exr", help="CLI columns: tif, exr")
    ap.add_argument("--against", type=Path, help="another checkout (e.g. `git worktree add /tmp/base main`): its "
                    "CLI's TIFF and EXR times too, runs alternating with ours")
    args = ap.parse_args()

    from dyntex_cl import Renderer, Runtime, load_scene
    from dyntex_cl.bench.timing import demo_scene

    rt = Runtime.get(args.device)
    ctx = None
    if not args.no_peer:
        try:
            import moderngl

            ctx = moderngl.create_context(standalone=True, backend="egl")
            print(f"peer: moderngl {moderngl.__version__}, {ctx.info['GL_RENDERER']}")
        except Exception as exc:            # noqa: BLE001 - no peer on this machine: say so, go on
            print(f"peer: none ({exc})")
    print(f"ours: {rt.description}, {rt.implementation}; {os.cpu_count()} cores")
    work = Path(tempfile.mkdtemp(prefix="dyntex-bench-disk-"))
    formats = args.formats.split(",")
    rows = []
    try:
        for spec in args.cases.split(","):
            n, wh = spec.split(":")
            w, h = (int(v) for v in wh.split("x"))
            scene_path = demo_scene(int(n), w, h)
            scene = load_scene(scene_path)
            renderer = Renderer(rt, scene)
            render_marginal(renderer, (0, 8))          # warm-up: kernel builds
            peer = None
            if ctx is not None:
                from bench_peers import Peer, peer_textures

                peer = Peer(ctx, scene, *peer_textures(scene, scene_path, work, 120), "8u")
                peer.draw(0)
            before = [f"{f} before" for f in formats] if args.against else []
            for f in formats:          # warm-up: each CLI's prepared rig stored, kernels built, before any timing
                cli_marginal(scene_path, work, f, [], args.device, counts=(1, 2))
                if args.against:
                    cli_marginal(scene_path, work, f, [], args.device, counts=(1, 2), checkout=args.against.resolve())
            cols = {k: [] for k in ("render", *formats, *before, "peer")}
            cpus = {}
            for r in range(args.repeats):
                cols["render"].append(render_marginal(renderer))
                for f in formats:
                    extra = ["--tiff-compression", "none"] if f == "tif" else []
                    wall, cpu = cli_marginal(scene_path, work, f, extra, args.device)
                    cols[f].append(wall)
                    cpus.setdefault(f, []).append(cpu)
                    if args.against:
                        wall, cpu = cli_marginal(scene_path, work, f, extra, args.device,
                                                 checkout=args.against.resolve())
                        cols[f"{f} before"].append(wall)
                        cpus.setdefault(f"{f} before", []).append(cpu)
                if peer is not None:
                    cols["peer"].append(peer_marginal(peer, work))
                print(f"  {n} {wh} run {r + 1}: " + ", ".join(f"{k} {1e3 * v[-1]:.1f} ms" for k, v in cols.items()
                                                             if v) + "; CPU " + ", ".join(
                    f"{k} {1e3 * v[-1]:.1f} ms" for k, v in cpus.items()), flush=True)
            if peer is not None:
                peer.release()
            rows.append((f"{int(n):,} skeletons, {wh}", {k: statistics.median(v) for k, v in cols.items() if v},
                         {k: statistics.median(v) for k, v in cpus.items()}))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\nmarginal ms per frame ((120 frames - 60 frames) / 60), medians of {args.repeats}; ours on "
          f"{rt.short_implementation}")
    before = [f"{f} before" for f in formats] if args.against else []
    head = (["render only"] + [f"CLI {f} (/ render)" for f in formats] + [f"{b} (/ render)" for b in before]
            + (["llvmpipe + OIIO TIFF (/ CLI tif)"] if ctx is not None else []))
    print("| case | " + " | ".join(head) + " |")
    print("| --- |" + " ---: |" * len(head))
    for case, m, _ in rows:
        cells = [f"{1e3 * m['render']:.1f}"]
        cells += [f"{1e3 * m[f]:.1f} ({m[f] / m['render']:.2f}x)" for f in formats + before]
        if "peer" in m:
            ref = m.get("tif")
            cells.append(f"{1e3 * m['peer']:.1f}" + (f" ({m['peer'] / ref:.2f}x)" if ref else ""))
        print(f"| {case} | " + " | ".join(cells) + " |")
    print("\nCPU seconds of the CLI process per marginal frame (user + sys, all its threads), medians:")
    for case, _, c in rows:
        print(f"  {case}: " + ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in c.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

