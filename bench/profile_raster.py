"""Per-stage cost of the rasterizer on the device: where a frame's time goes (profile, then cut).

User scenario: rendering a demo scene (``python3 -m dyntex_cl demo DIR --skeletons N --size WxH``) in
batches, as ``dyntex render`` does. The poses of every frame come from the pipeline (dynamics, pose,
skin) once, before timing; then each stage of :class:`~dyntex_cl.raster.rasterizer.Rasterizer` is
enqueued alone and waited for, batch after batch:

* ``setup``     ``setup.cl``: edge functions, boxes, rest maps per triangle and frame;
* ``bin``       ``bin.cl`` with its overflow check (:class:`~dyntex_cl.raster.binner.Binner`);
* ``tile``      ``raster_tiles`` writing float pixels (no encoding), ordering of the bins included;
* ``encode``    ``raster_tiles`` writing 8-bit sRGB minus ``tile``: the cost of the 8-bit encoding;
* ``download``  the 8-bit frames copied to the host;
* ``frame``     the whole of :meth:`Rasterizer.render` to 8-bit (not the sum: no waits between stages).

Each line: stage, median milliseconds per frame over ``--repeats`` timed runs of all batches after a
warm-up run (kernel builds), and the share of ``frame``. ``encode`` is a difference of two timings, so
on a loaded machine it can even come out negative: compare medians of runs made close together, and
a kernel change against the old kernel in the same process where it can be switched.

``--tile-algos spans,fragments`` times each tile algorithm of ``tile.cl`` (the rasterizer's
``use_tile_algo``; the frames are the same bit for bit) in the same process, the runs interleaved, one
column each, with the ratio of the first to each other; ``fragments-skip`` also drops transparent and
hidden samples where that is exact (``raster/occlusion.py``), ``fragments-nocells`` does without the
window cells (``raster/atlas.py`` ``support_cells``).

    python bench/profile_raster.py DIR [DIR ...] [--frames 16] [--batch 8] [--repeats 5]
                                   [--tile-algos spans,fragments]
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import numpy as np


from dyntex_cl.bench.timing import _timed  # noqa: E402  (shared with dyntex bench)


def use(ra, algo: str) -> None:
    """Switch ``ra``'s tile stage to ``algo``: "spans" or "fragments", the latter optionally followed by
    "-skip" (drop transparent and hidden samples) and / or "-nocells" (no window cells)."""
    name, *options = algo.split("-")
    unknown = set(options) - {"skip", "nocells"}
    if unknown:
        raise SystemExit(f"--tile-algos: unknown option(s) {sorted(unknown)} in {algo!r}")
    ra.use_tile_algo(name, skip="skip" in options, cells="nocells" not in options)


def profile(renderer, frames: int, batch: int, repeats: int, algos=(None,)) -> dict:
    """Median seconds per frame of each stage (see the module docstring) of ``renderer.raster``, per tile
    algorithm in ``algos`` (None: the rasterizer's own), runs interleaved: {algo: {stage: seconds}}."""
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
    runs = {a: {name: [] for name in list(stages) + ["frame"]} for a in algos}
    for r in range(repeats + 1):                  # run 0 is the warm-up
        for a in algos:
            if a is not None:
                use(ra, a)
            sums = dict.fromkeys(runs[a], 0.0)
            for v in verts:
                for name, fn in stages.items():
                    sums[name] += _timed(lambda: fn(v), q)
                sums["frame"] += _timed(lambda: ra.render(v, batch, "srgb8"), q)
            if r:
                for name, s in sums.items():
                    runs[a][name].append(s / (len(starts) * batch))
    out = {}
    for a in algos:
        med = {name: statistics.median(v) for name, v in runs[a].items()}
        med["encode"] = med.pop("tile+encode") - med["tile"]
        del med["rebin"]
        out[a] = med
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+", help="demo folders (scene.toml inside)")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default=None)
    ap.add_argument("--tile-algos", default=None,
                    help="comma-separated tile algorithms to compare in this process: spans, fragments, "
                         "fragments-skip, fragments-nocells (default: the rasterizer's own)")
    args = ap.parse_args()
    algos = tuple(args.tile_algos.split(",")) if args.tile_algos else (None,)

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
        meds = profile(renderer, args.frames, args.batch, args.repeats, algos)
        print(f"\n{folder}: {scene.width}x{scene.height}, {ra.tri_count} triangles, {ra.tile_count} tiles, "
              f"item {ra.item_w}x{ra.item_h} px")
        if algos == (None,):
            med = meds[None]
            print(f"tile algorithm {ra.tile_algo}{' (skipping)' if ra.skip else ''}")
            print(f"{'stage':10s} {'ms/frame':>9s} {'share':>6s}")
            for name in ("setup", "bin", "tile", "encode", "download", "frame"):
                print(f"{name:10s} {1e3 * med[name]:9.2f} {med[name] / med['frame']:6.2f}")
            continue
        first = meds[algos[0]]
        print(f"{'stage':10s}" + "".join(f" {a:>17s}" for a in algos) + "   ms/frame (x: first / this)")
        for name in ("setup", "bin", "tile", "encode", "download", "frame"):
            cells = [f"{1e3 * meds[a][name]:9.2f}" + (f" x{first[name] / meds[a][name]:5.2f}"
                                                      if i and meds[a][name] > 0 else " " * 7)
                     for i, a in enumerate(algos)]
            print(f"{name:10s}" + "".join(f" {c:>17s}" for c in cells))


if __name__ == "__main__":
    main()
