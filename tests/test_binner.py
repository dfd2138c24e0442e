"""raster/binner.py tile_counts: triangles per tile from their pixel boxes, against a brute-force count."""

from __future__ import annotations

import numpy as np

from dyntex_cl.raster.binner import tile_counts
from dyntex_cl.raster.params import SUBPIXEL


def brute(vertices, triangles, width, height, tile):
    tiles_x, tiles_y = -(-width // tile), -(-height // tile)
    out = np.zeros((tiles_y, tiles_x), np.int64)
    for t in triangles:
        q = np.rint(np.asarray(vertices, np.float64)[t[:3]] * SUBPIXEL).astype(np.int64)
        lo, hi = q.min(axis=0), q.max(axis=0)
        # pixel centres (k + 1/2) inside [lo, hi], clipped to the frame
        x0 = max(-((-(lo[0] - SUBPIXEL // 2)) // SUBPIXEL), 0)
        y0 = max(-((-(lo[1] - SUBPIXEL // 2)) // SUBPIXEL), 0)
        x1 = min((hi[0] - SUBPIXEL // 2) // SUBPIXEL, width - 1)
        y1 = min((hi[1] - SUBPIXEL // 2) // SUBPIXEL, height - 1)
        if x0 <= x1 and y0 <= y1:
            out[y0 // tile:y1 // tile + 1, x0 // tile:x1 // tile + 1] += 1
    return out.ravel()


def test_tile_counts_match_a_brute_force_count():
    rng = np.random.default_rng(5)
    width, height, tile = 203, 117, 16
    vertices = rng.uniform(-40, 250, (300, 2))
    triangles = rng.integers(0, 300, (400, 4))
    got = tile_counts(vertices, triangles, width, height, tile)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, brute(vertices, triangles, width, height, tile))
    assert tile_counts(vertices, triangles[:0], width, height, tile).sum() == 0
