"""A/B of tile-stage kernel variants in one process: the same binned batch, runs interleaved, medians.

User scenario: a kernel change to ``tile.cl`` timed against the kernel of today on the same device, in
the same process, on the demo scenes (``dyntex demo``), so the noise of a shared machine is common to
both. Each variant is a tile configuration of :meth:`Rasterizer.use_tile_algo` (``fragments``,
``fragments-skip``, ``fragments-nocells``, ``spans``) plus optional extra ``-D`` constants after a colon
(``fragments-skip:DT_X=1``), and the pixel block of a work item after an ``@`` (``spans@1``: the GPU
layout, a pixel per work item; default: the device's). Per variant: median ms per frame of
``raster_tiles`` writing 8-bit sRGB (encoding included, setup and binning excluded: they are shared),
wall-clock and CPU time of the process (all threads: steadier than wall-clock time on a loaded
machine), and the maximum 8-bit difference of its frames from the first variant's (0: bit for bit).
A plain ``fragments`` takes the device's default for ``vcomp`` (``rasterizer.auto_on``);
``:DT_VCOMP=0`` turns it off. The profiling builds of
``tile.cl`` (``:DT_PROF=1``: no compositing; ``2``: pass 1 only) time the parts of the stage (their
frames differ, of course); ``rasterizer.fragment_counts`` counts what the stage meets.

Variants are separated by ``;`` when any of them has a comma (``--variants "fragments;spans@1"``).

    python bench/ab_tile.py DIR [DIR ...] [--variants fragments,fragments-skip] [--frames 8] [--repeats 5]
                           [--device 0:0]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np


def configure(ra, variant: str) -> None:
    """Switch ``ra``'s tile stage to ``variant`` (see the module docstring)."""
    algo, _, extra = variant.partition(":")
    algo, _, item_px = algo.partition("@")
    item_px = int(item_px) if item_px else ra.tile_size if ra.rt.is_cpu else 1
    if item_px != ra.item_w:
        ra.use_item_px(item_px)
    name, *options = algo.split("-")
    unknown = set(options) - {"skip", "nocells"}
    if unknown:
        raise SystemExit(f"--variants: unknown option(s) {sorted(unknown)} in {variant!r}")
    ra.use_tile_algo(name, skip="skip" in options, cells="nocells" not in options)
    for item in filter(None, extra.split(",")):
        key, _, value = item.partition("=")
        ra._tile_defs[key] = int(value or 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--variants", default="fragments,fragments-skip")
    ap.add_argument("--frames", type=int, default=8, help="frames of the batch (one launch)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default=None)
    args = ap.parse_args()
    variants = args.variants.split(";") if ";" in args.variants else args.variants.split(",")

    from dyntex_cl.device.runtime import Runtime
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    rt = Runtime.get(args.device)
    q = rt.queue
    print(f"device: {rt.description}; batch of {args.frames} frames, median of {args.repeats} runs")
    for folder in args.scenes:
        path = Path(folder)
        scene = load_scene(path / "scene.toml" if path.is_dir() else path)
        renderer = Renderer(rt, scene)
        ra = renderer.raster
        n = args.frames
        v = renderer.skinner.vertices_dev(renderer.poser.points_dev(renderer.motion, np.arange(n))).copy()
        b = ra.new_batch(n)
        ra.setup(b, v, 0, n)
        ra.bin(b, n)
        kernels, frames = {}, {}
        times, cpu = {var: [] for var in variants}, {var: [] for var in variants}
        for var in variants:
            configure(ra, var)
            kernels[var] = ra.tile_kernel("srgb8"), ra.class8_dev, ra.classf_dev, ra.items_per_tile
        for r in range(args.repeats + 1):           # run 0 is the warm-up (and sorts the bins)
            for var in variants:
                knl, ra.class8_dev, ra.classf_dev, ra.items_per_tile = kernels[var]
                ra._k_tile = {"srgb8": knl}
                q.finish()
                t0, c0 = time.perf_counter(), time.process_time()
                ra.tile(b, n, "srgb8")
                q.finish()
                dt, dc = time.perf_counter() - t0, time.process_time() - c0
                if r == 0:
                    frames[var] = ra.download(b.frame, n, "srgb8")
                else:
                    times[var].append(dt / n)
                    cpu[var].append(dc / n)
        ref = frames[variants[0]].astype(np.int16)
        print(f"\n{folder}: {scene.width}x{scene.height}, {ra.tri_count} triangles")
        print(f"{'variant':40s} {'ms/frame':>9s} {'x first':>8s} {'cpu ms':>9s} {'x first':>8s} {'max diff':>9s} "
              f"{'pixels differ':>14s}")
        m0, c0 = statistics.median(times[variants[0]]), statistics.median(cpu[variants[0]])
        for var in variants:
            m, c = statistics.median(times[var]), statistics.median(cpu[var])
            d = np.abs(frames[var].astype(np.int16) - ref)
            print(f"{var:40s} {1e3 * m:9.2f} {m0 / m:8.2f} {1e3 * c:9.2f} {c0 / c:8.2f} {int(d.max()):9d} "
                  f"{int((d.max(axis=-1) > 0).sum()):14d}")


if __name__ == "__main__":
    main()
