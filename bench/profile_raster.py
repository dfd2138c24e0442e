"""Per-stage cost of the rasterizer on the device: where a frame's time goes (issue 12, "profile, then cut").

User scenario: rendering a demo scene (``python3 -m dyntex_cl demo DIR --skeletons N --size WxH``) in
batches, as ``dyntex render`` does. The poses of every frame come from the pipeline (dynamics, pose,
skin) once, before timing; then each stage of :class:`~dyntex_cl.raster.rasterizer.Rasterizer` is
enqueued alone and waited for, batch after batch:

* ``setup``     ``raster_setup.cl``: edge functions, boxes, rest maps per triangle and frame;
* ``bin``       ``raster_bin.cl`` with its overflow check (:class:`~dyntex_cl.raster.binner.Binner`);
* ``tile``      ``raster_tiles`` writing float pixels (no encoding), ordering of the bins included;
* ``encode``    ``raster_tiles`` writing 8-bit sRGB minus ``tile``: the cost of the 8-bit encoding;
* ``download``  the 8-bit frames copied to the host;
* ``frame``     the whole of :meth:`Rasterizer.render` to 8-bit (not the sum: no waits between stages).

Each line: stage, median milliseconds per frame over ``--repeats`` timed runs of all batches after a
warm-up run (kernel builds), and the share of ``frame``. ``encode`` is a difference of two timings, so
on a loaded machine it can even come out negative: compare medians of runs made close together, and
a kernel change against the old kernel in the same process where it can be switched.

    python bench/profile_raster.py DIR [DIR ...] [--frames 16] [--batch 8] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np


def _timed(fn, queue) -> float:
    queue.finish()
    t0 = time.perf_counter()
    fn()
    queue.finish()
    return time.perf_counter() - t0


def profile(renderer, frames: int, batch: int, repeats: int) -> dict:
    """Median seconds per frame of each stage (see the module docstring) of ``renderer.raster``."""
    ra, q = renderer.raster, renderer.runtime.queue
    starts = list(range(0, frames - batch + 1, batch))
    verts = [renderer.skinner.vertices_dev(renderer.poser.points_dev(renderer.motion, np.arange(f0, f0 + batch)))
             .copy() for f0 in starts]
    b = ra.new_batch(batch)
    out8 = np.empty((batch, ra.height, ra.width, 4), np.uint8)
    # The tile stage may reorder a bin in place: each tile timing gets freshly binned triangles.
    stages = {
        "setup": lambda v: ra.setup(b, v, 0, batch),
        "bin": lambda v: ra.bin(b, batch),
        "tile": lambda v: ra.tile(b, batch, "float"),
        "rebin": lambda v: ra.bin(b, batch),
        "tile+encode": lambda v: ra.tile(b, batch, "srgb8"),
        "download": lambda v: ra.download(b.frame, batch, "srgb8", out8),
    }
    runs = {name: [] for name in list(stages) + ["frame"]}
    for r in range(repeats + 1):                  # run 0 is the warm-up
        sums = dict.fromkeys(runs, 0.0)
        for v in verts:
            for name, fn in stages.items():
                sums[name] += _timed(lambda: fn(v), q)
            sums["frame"] += _timed(lambda: ra.render(v, batch, "srgb8"), q)
        if r:
            for name, s in sums.items():
                runs[name].append(s / (len(starts) * batch))
    med = {name: statistics.median(v) for name, v in runs.items()}
    med["encode"] = med.pop("tile+encode") - med["tile"]
    del med["rebin"]
    return med


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+", help="demo folders (scene.toml inside)")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default=None)
    args = ap.parse_args()

    from dyntex_cl.device.runtime import Runtime
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    rt = Runtime.get(args.device)
    print(f"device: {rt.description}; {args.frames} frames per run in batches of {args.batch}, "
          f"median of {args.repeats} runs")
    for folder in args.scenes:
        path = Path(folder)
        scene = load_scene(path / "scene.toml" if path.is_dir() else path)
        renderer = Renderer(rt, scene)
        ra = renderer.raster
        med = profile(renderer, args.frames, args.batch, args.repeats)
        print(f"\n{folder}: {scene.width}x{scene.height}, {ra.tri_count} triangles, {ra.tile_count} tiles, "
              f"item {ra.item_w}x{ra.item_h} px")
        print(f"{'stage':10s} {'ms/frame':>9s} {'share':>6s}")
        for name in ("setup", "bin", "tile", "encode", "download", "frame"):
            print(f"{name:10s} {1e3 * med[name]:9.2f} {med[name] / med['frame']:6.2f}")


if __name__ == "__main__":
    main()
