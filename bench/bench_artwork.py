"""Real artwork in: automatic skeletons, SVG rigs and the rig overlay, against plain baselines.

User scenarios, each timed on the host (these stages run on the CPU by design):

* ``auto N blades``: a scene loads a 1280x720 meadow layer of N grass blades with
  ``skeletons = "auto"``. Baseline: ``skimage.morphology.skeletonize`` plus
  ``scipy.ndimage.label`` of the same mask (the thinning any skeletoniser starts from); the ratio
  is the cost of the graph, pruning, tree and polylines on top.
* ``svg N paths``: reading a drawn rig of N cubic paths. Baseline: ``xml.etree`` parsing the file.
* ``overlay``: drawing a rig over a 1280x720 uint8 frame (N skeletons, a 8 px mesh grid).
  Baseline: ``cv2.polylines`` drawing the same skeleton polylines and mesh edges (OpenCV).

    python bench/bench_artwork.py [--repeats 7] [--blades 200,1000]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np


def median_s(fn, repeats):
    fn()                                               # warm-up: imports, caches
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def meadow(n, w=1280, h=720, seed=1):
    """A layer alpha of ``n`` tapered, leaning blades rooted on the bottom row."""
    from skimage.draw import polygon

    rng = np.random.default_rng(seed)
    a = np.zeros((h, w))
    for x0 in rng.uniform(10, w - 10, n):
        height, lean, half = rng.uniform(60, 300), rng.uniform(-40, 40), rng.uniform(1.5, 3.0)
        rr, cc = polygon([h - 1, h - 1, h - 1 - height], [x0 - half, x0 + half, x0 + lean], (h, w))
        a[rr, cc] = 1.0
    return a


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--blades", default="200,1000")
    args = ap.parse_args()

    import cv2
    from scipy import ndimage
    from skimage.morphology import skeletonize

    from dyntex_cl.commands.overlay import draw_overlay
    from dyntex_cl.scene.skeletonize import find_skeletons
    from dyntex_cl.scene.svgrig import read_svg_rig

    device = f"host {platform.processor() or platform.machine()}"
    rows = []
    for n in (int(v) for v in args.blades.split(",")):
        alpha = meadow(n)
        ours = median_s(lambda: find_skeletons(alpha), args.repeats)
        base = median_s(lambda: ndimage.label(skeletonize(alpha >= 0.5), structure=np.ones((3, 3))), args.repeats)
        rows.append((f"auto {n} blades 1280x720 ({len(find_skeletons(alpha))} skeletons)", ours, base,
                     "skimage skeletonize+label"))

    with tempfile.TemporaryDirectory() as tmp:
        for n in (100, 1000):
            rng = np.random.default_rng(2)
            paths = "\n".join(
                f'<path id="p{k}" d="M {x:.1f} 700 C {x:.1f} 500 {x + 20:.1f} 400 {x + 30:.1f} 300"/>'
                for k, x in enumerate(rng.uniform(0, 1200, n)))
            f = Path(tmp) / f"rig{n}.svg"
            f.write_text(f'<svg xmlns="http://www.w3.org/2000/svg" width="1280" height="720">{paths}</svg>')
            ours = median_s(lambda: read_svg_rig(f), args.repeats)
            base = median_s(lambda: ET.parse(f), args.repeats)
            rows.append((f"svg {n} cubic paths", ours, base, "xml.etree parse"))

    found = find_skeletons(meadow(1000))
    pts = np.concatenate([s.points for s in found])
    offsets = np.r_[0, np.cumsum([len(s.points) for s in found])]
    depth = np.array([0 if s.parent < 0 else 1 for s in found])
    gx, gy = np.meshgrid(np.arange(0, 1281, 8.0), np.arange(0, 721, 8.0))
    verts = np.c_[gx.ravel(), gy.ravel()]
    idx = np.arange(len(verts)).reshape(gx.shape)
    edges = np.concatenate([np.c_[idx[:, :-1].ravel(), idx[:, 1:].ravel()], np.c_[idx[:-1].ravel(), idx[1:].ravel()],
                            np.c_[idx[:-1, :-1].ravel(), idx[1:, 1:].ravel()]])
    frame = np.zeros((720, 1280, 4), np.uint8)
    ours = median_s(lambda: draw_overlay(frame.copy(), pts, offsets, depth, verts, edges), args.repeats)
    polys = [np.round(pts[offsets[s]:offsets[s + 1]]).astype(np.int32) for s in range(len(found))]
    segs = [np.round(verts[e]).astype(np.int32) for e in edges]

    def opencv():
        img = frame.copy()
        cv2.polylines(img, segs, False, (255, 255, 255, 90))
        cv2.polylines(img, polys, False, (255, 48, 48, 255))

    base = median_s(opencv, args.repeats)
    rows.append((f"overlay 1280x720, {len(found)} skeletons, {len(edges)} edges, 8 px grid", ours, base,
                 "cv2.polylines"))

    print(f"median of {args.repeats} after one warm-up; ratio = ours / baseline (same run)")
    print(f"{'case':58s} {'device':22s} {'ms':>9s} {'baseline ms':>12s} {'ratio':>7s}  baseline")
    for case, t, b, what in rows:
        print(f"{case:58s} {device[:22]:22s} {t * 1e3:9.2f} {b * 1e3:12.2f} {t / b:7.2f}  {what}")


if __name__ == "__main__":
    main()
