"""Polyline geometry shared by the scene and mesh stages: nearest point, distance, simplify, resample.

A polyline is an (n, 2) float64 array of points, ``n >= 2`` for the segment functions. Every
function here is the single implementation its callers share; where two computations look alike
but are kept apart, the comment says why (the demo's pixel hashes depend on their last bits).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class NearestPoint(NamedTuple):
    """The point of a polyline nearest to a query point."""

    segment: int           # index j of segment poly[j] -> poly[j + 1]
    t: float               # position along it, 0..1
    distance: float        # Euclidean distance to the query point
    point: np.ndarray      # (2,) the nearest point, poly[j] + t (poly[j + 1] - poly[j])


def nearest_on_polyline(poly, p) -> NearestPoint:
    """The point of polyline ``poly`` nearest to point ``p``, all segments at once.

    Each segment's foot point is clamped to the segment; the first of equally near segments wins.
    Where a rig attaches a child skeleton (:mod:`dyntex_cl.scene.rig`) and where a found branch is
    rooted on its parent (:mod:`dyntex_cl.scene.skeletonize`).

    >>> nearest_on_polyline(np.array([[0.0, 0.0], [10.0, 0.0]]), [4.0, 3.0])[:3]
    (0, 0.4, 3.0)
    """
    poly = np.asarray(poly, np.float64)
    p = np.asarray(p, np.float64)
    a = poly[:-1]
    d = poly[1:] - a
    len2 = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", p[None, :] - a, d) / np.maximum(len2, 1e-300), 0.0, 1.0)
    q = a + t[:, None] * d
    dist = np.hypot(*(q - p[None, :]).T)
    j = int(np.argmin(dist))
    return NearestPoint(j, float(t[j]), float(dist[j]), q[j])


def polyline_distance(points, poly) -> np.ndarray:
    """Euclidean distance from each of ``points`` (N, 2) to the polyline ``poly`` (n, 2).

    The many-points form of :func:`nearest_on_polyline`, kept apart from it on purpose: it loops
    over segments so that memory stays (N,) for a mesh's thousands of vertices, and its dot
    product is a matrix-vector product (``@``), whose rounding may differ from the ``einsum`` of
    the one-point form in the last bit; mesh bindings (and so the demo's pixels) depend on it.
    """
    points = np.asarray(points, np.float64).reshape(-1, 2)
    poly = np.asarray(poly, np.float64).reshape(-1, 2)
    best = np.full(len(points), np.inf)
    for a, b in zip(poly[:-1], poly[1:]):
        d = b - a
        t = np.clip(((points - a) @ d) / max(d @ d, 1e-300), 0.0, 1.0)
        q = a + t[:, None] * d
        best = np.minimum(best, np.hypot(*(points - q).T))
    return best


def simplify_polyline(points: np.ndarray, tol_px: float) -> np.ndarray:
    """Ramer-Douglas-Peucker: the fewest points within ``tol_px`` of the polyline; ends kept, duplicates dropped."""
    pts = np.asarray(points, np.float64)
    if len(pts) > 1:
        keep_d = np.ones(len(pts), bool)
        keep_d[1:] = np.any(np.diff(pts, axis=0) != 0, axis=1)
        pts = pts[keep_d]
    if len(pts) <= 2:
        return pts
    keep = np.zeros(len(pts), bool)
    keep[0] = keep[-1] = True
    stack = [(0, len(pts) - 1)]
    while stack:
        a, b = stack.pop()
        if b <= a + 1:
            continue
        seg = pts[b] - pts[a]
        rel = pts[a + 1:b] - pts[a]
        L = math.hypot(*seg)
        if L == 0:
            dist = np.hypot(rel[:, 0], rel[:, 1])
        else:
            dist = np.abs(seg[0] * rel[:, 1] - seg[1] * rel[:, 0]) / L
        k = int(np.argmax(dist))
        if dist[k] > tol_px:
            j = a + 1 + k
            keep[j] = True
            stack.append((a, j))
            stack.append((j, b))
    return pts[keep]


def resample_polylines(polys, spacing):
    """Polylines resampled at spacing <= ``spacing``, concatenated, and the polyline of each sample.

    Each polyline contributes its first point, then for every segment ``a -> b`` split into
    ``n = max(1, ceil(|b - a| / spacing))`` parts the points ``a + (k / n) (b - a)``, k = 1..n.
    All polylines at once: one array expression instead of a Python loop per segment.

    Returns
    -------
    samples : ndarray (M, 2) float64
    owner : ndarray (M,) int64
        Index into ``polys`` of each sample.
    """
    polys = [np.asarray(p, np.float64).reshape(-1, 2) for p in polys]
    npts = np.array([len(p) for p in polys], np.int64)
    if len(polys) == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    pts = np.concatenate(polys)
    ends = np.cumsum(npts)
    starts = ends - npts
    # Segments a -> b: every point but the last of its polyline starts one.
    is_seg = np.ones(len(pts), bool)
    is_seg[ends[npts > 0] - 1] = False
    seg_a = np.flatnonzero(is_seg)
    a = pts[seg_a]
    d = pts[seg_a + 1] - a
    n = np.maximum(1, np.ceil(np.hypot(d[:, 0], d[:, 1]) / spacing).astype(np.int64))
    seg_poly = np.repeat(np.arange(len(polys)), np.maximum(npts - 1, 0))
    # Output layout per polyline: its first point, then its segments' samples in order.
    per_poly = np.bincount(seg_poly, weights=n, minlength=len(polys)).astype(np.int64) + (npts > 0)
    out_start = np.cumsum(per_poly) - per_poly
    total = int(per_poly.sum())
    samples = np.empty((total, 2))
    first = npts > 0
    samples[out_start[first]] = pts[starts[first]]
    m = int(n.sum())
    k = np.arange(1, m + 1) - np.repeat(np.cumsum(n) - n, n)     # 1..n within each segment
    t = k / np.repeat(n, n)
    # The m inner samples in order, each after the first points of its polyline and those before.
    pos = np.arange(m) + np.repeat(np.cumsum(first)[seg_poly], n)
    vals = np.repeat(d, n, axis=0)           # a + t d, as rows repeated rather than gathered
    vals *= t[:, None]
    vals += np.repeat(a, n, axis=0)
    samples[pos] = vals
    owner = np.repeat(np.arange(len(polys)), per_poly)
    return samples, owner
