"""End-to-end batch rendering: frames per second to EXR, PNG and TIFF beside the render-only rate.

User scenario: a farm task renders a chunk of the 1,000-skeleton demo at 1280x720 to files. The
render-only rate (device work, frames copied back, no encoding) is measured in the same run, so
the cost of encoding that the encoder pool fails to hide is visible as the ratio.

    python bench/bench_batch.py [--skeletons 1000] [--frames 48] [--repeats 3]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skeletons", type=int, default=1000)
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default=None)
    args = ap.parse_args()

    from dyntex_cl import Renderer, Runtime, load_scene, write_demo
    from dyntex_cl.commands.render import render_command

    w, h = map(int, args.size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="dyntex-bench-"))
    try:
        scene_path = write_demo(tmp / "scene", skeletons=args.skeletons, size=(w, h), seed=1)
        scene = load_scene(scene_path)
        rt = Runtime.get(args.device)
        renderer = Renderer(rt, scene)
        batch = renderer.batch_size()
        frames = np.arange(args.frames)

        def render_only(encoding):
            t0 = time.perf_counter()
            for i in range(0, len(frames), batch):
                renderer.render(frames[i:i + batch], encoding)
            return len(frames) / (time.perf_counter() - t0)

        render_only("srgb8")  # warm-up: JIT builds, caches
        base8 = statistics.median(render_only("srgb8") for _ in range(args.repeats))
        basef = statistics.median(render_only("half") for _ in range(args.repeats))
        print(f"device: {rt.description}; demo {args.skeletons} skeletons {w}x{h}; {args.frames} frames "
              f"per run, batch {batch}, median of {args.repeats}")
        print(f"{'case':34s} {'frames/s':>9s} {'vs render-only':>15s}")
        print(f"{'render only (8-bit)':34s} {base8:9.1f} {1.0:15.2f}")
        print(f"{'render only (half, EXR)':34s} {basef:9.1f} {1.0:15.2f}")
        cases = [("EXR half, piz", "exr", dict(exr_compression="piz"), basef),
                 ("EXR half, zip", "exr", dict(exr_compression="zip"), basef),
                 ("PNG, zlib level 3", "png", dict(png_level=3), base8),
                 ("PNG, zlib level 6", "png", dict(png_level=6), base8),
                 ("TIFF, lzw (default)", "tif", dict(tiff_compression="lzw"), base8),
                 ("TIFF, zip", "tif", dict(tiff_compression="zip"), base8),
                 ("TIFF, none", "tif", dict(tiff_compression="none"), base8)]
        for name, ext, opt, base in cases:
            rates = []
            for r in range(args.repeats):
                out = tmp / f"out-{ext}-{r}"
                ns = SimpleNamespace(frames=f"0-{args.frames - 1}", output=str(out / f"f.####.{ext}"),
                                     skip_existing=False, quiet=True, report=None, batch=0, workers=0,
                                     exr_compression="zip", exr_float=False, png_level=3, jpeg_quality=95,
                                     tiff_compression="lzw", device=args.device, dask=None, chunk=24)
                for k, v in opt.items():
                    setattr(ns, k, v)
                t0 = time.perf_counter()
                render_command(scene_path, ns, renderer=renderer)
                rates.append(args.frames / (time.perf_counter() - t0))
                shutil.rmtree(out)
            rate = statistics.median(rates)
            print(f"{'end to end: ' + name:34s} {rate:9.1f} {rate / base:15.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
