"""Per-layer triangle meshes bound to the skeletons (METHOD.md section 7).

Stage order (docs/DESIGN.md): scene -> rig -> dynamics -> pose -> **mesh/skin** -> raster -> output.
This module plans on the host, once per scene; ``skin.py`` moves the vertices on the device.

Mesh
----
A grid of square cells (``cell_px``) over each layer, aligned to texel corners,
keeping the cells whose footprint dilated by ``margin_px`` touches a
non-transparent texel; each kept cell is two triangles. A grid rather than
strips along the skeletons because

* it covers every non-transparent texel of any shape (leaves, flowers, ground
  with no skeleton, a stem one pixel wide) whatever the skeletons look like;
* its triangles never overlap at rest and their vertices lie on integer layer
  pixels, so an undeformed triangle maps onto the texture exactly and a rest
  render reproduces the layer composite;
* with the margin, the mesh boundary lies at least ``margin_px`` texels beyond
  every non-transparent texel, so triangle edges at the silhouette lie on
  transparent texels and antialiasing comes from the texture.

Diagonals alternate in a checkerboard so that a bend to the left and a bend
to the right are approximated alike.

Ownership and binding
---------------------
Sprites are the connected components (8-connected) of a layer's
non-transparent texels. A skeleton belongs to the sprite that most of its
polyline lies on (or nearest to). A vertex belongs to the sprite of its nearest
non-transparent texel and is bound to the nearest one or two skeletons of that
sprite; vertices of a sprite without skeletons stay still.

Each binding is a point on a skeleton plus an offset in the skeleton's frame:
segment ``j``, arc length ``along`` from the segment's start (rest pixels)
and signed distance ``normal`` along the frame normal, solving
``v = C(s) + normal * N(s)`` at rest. The frame ``T(s), N(s)`` is the
segment's unit tangent, blended with the neighbouring segment's over a window
of half-width ``JOINT_WINDOW * min(l_{j-1}, l_j)`` around each joint, so that
the normal turns smoothly through a bent joint and the texture neither folds
on the inner side nor tears on the outer side. Below the root (``s < 0``) the
root segment's frame extends; for a skeleton without parent the displacement
fades linearly to zero over ``min(ROOT_FADE_PX, l_0 / 2)`` below the root, so the
ground stays still.
Past the tip the tip tangent extends. Two skeletons of a sprite blend with
weights that fall off smoothly with the difference of their distances, over
``blend_px`` (see :func:`blend_weights`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..color import visible_texels
from ..geometry import polyline_distance, resample_polylines

JOINT_WINDOW = 0.5        # half-window at a joint, as a fraction of the shorter adjacent segment (<= 0.5)
ROOT_FADE_PX = 8.0        # root skeletons: displacement fades out this far below the root
DEFAULT_CELL_PX = 8
DEFAULT_MARGIN_PX = 2
DEFAULT_BLEND_PX = 6.0
_BINDING_BATCH = 65536        # build_meshes puts this many vertices' bindings in their frames at a time
_BRUTE_FORCE_SKELETONS = 32   # sprites with more skeletons find candidates with a k-d tree


@dataclass(frozen=True)
class LayerMesh:
    """The triangle mesh of one layer and the skinning bindings of its vertices.

    Attributes
    ----------
    layer_index : int
    offset : tuple
        The layer's offset (x, y) in the output frame.
    triangles : ndarray (T, 3) int32
        Vertex indices, positive orientation (y down), row-major cell order.
    rest : ndarray (V, 2) float32
        Rest positions in layer pixels (integers: texel corners).
    sprite : ndarray (V,) int32
        Sprite label of each vertex (1..; 0 only in an empty mesh).
    skeleton : ndarray (V, 2) int32
        Rig skeleton index of each binding, -1 for none.
    segment : ndarray (V, 2) int32
        Segment of that skeleton.
    along_px : ndarray (V, 2) float32
        Rest arc length from the segment's start (< 0 below the root, > length past the tip).
    normal_px : ndarray (V, 2) float32
        Signed offset along the frame normal ``N = (-T_y, T_x)``.
    weight : ndarray (V, 2) float32
        Blend weights; they sum to 1, or 0 for a vertex no skeleton owns.
    cell_px, margin_px : int
    """

    layer_index: int
    offset: tuple
    triangles: np.ndarray
    rest: np.ndarray
    sprite: np.ndarray
    skeleton: np.ndarray
    segment: np.ndarray
    along_px: np.ndarray
    normal_px: np.ndarray
    weight: np.ndarray
    cell_px: int
    margin_px: int

    @property
    def vertex_count(self) -> int:
        return len(self.rest)

    @property
    def triangle_count(self) -> int:
        return len(self.triangles)


# ---------------------------------------------------------------------------
# skeleton frames


@dataclass(frozen=True)
class SkeletonGeometry:
    """Rest skeleton data the skinning frame needs, per point of the rig (output-frame pixels)."""

    offsets: np.ndarray        # (S+1,) int64, as rig.offsets
    points: np.ndarray         # (P, 2) float64 rest polylines
    seg_len: np.ndarray        # (P,) rest length of the segment starting at each point (0 at a tip)
    half_window: np.ndarray    # (P,) half-width of the joint window at each point (0 at root and tip)
    cum: np.ndarray            # (P,) rest arc length of each point from its skeleton's root
    length: np.ndarray         # (S,) arc length L
    root_fade_px: np.ndarray   # (S,) fade width below the root; 0 for a skeleton with a parent


def skeleton_geometry(rig) -> SkeletonGeometry:
    """Segment lengths, joint windows and root fades of every skeleton of ``rig``.

    Parameters
    ----------
    rig : dyntex_cl.scene.rig.Rig

    Returns
    -------
    SkeletonGeometry
    """
    offsets = np.asarray(rig.offsets, np.int64)
    pts = np.asarray(rig.rest_points, np.float64).reshape(-1, 2)
    P, S = len(pts), len(offsets) - 1
    seg_len = np.zeros(P)
    half = np.zeros(P)
    cum = np.zeros(P)
    length = np.zeros(S)
    fade = np.zeros(S)
    counts = np.diff(offsets)
    # Element-wise quantities over all segments at once; per skeleton, the running sum and the sum,
    # grouped by segment count: a row of a (G, n) array sums and accumulates exactly as the 1-D
    # array of its skeleton's lengths did (one reduction per row, in the same order).
    d = pts[1:] - pts[:-1]
    ls_all = np.hypot(d[:, 0], d[:, 1])
    is_seg = np.ones(max(P - 1, 0), bool)
    is_seg[offsets[1:-1] - 1] = False
    seg_len[:-1][is_seg] = ls_all[is_seg]
    inner = np.ones(P, bool)
    inner[offsets[:-1]] = inner[offsets[1:] - 1] = False
    inner_idx = np.flatnonzero(inner)
    half[inner_idx] = JOINT_WINDOW * np.minimum(seg_len[inner_idx - 1], seg_len[inner_idx])
    for n in np.unique(counts - 1).tolist():
        ks = np.flatnonzero(counts - 1 == n)
        cols = offsets[ks][:, None] + np.arange(n)
        rows = seg_len[cols]
        cum[cols + 1] = np.cumsum(rows, axis=1)
        length[ks] = rows.sum(axis=1)
    if S:
        h = 0.5 * seg_len[offsets[:-1]]
        root = np.asarray(rig.parent[:S]) < 0
        fade = np.where(root, np.where(h < ROOT_FADE_PX, h, ROOT_FADE_PX), 0.0)
    return SkeletonGeometry(offsets=offsets, points=pts, seg_len=seg_len, half_window=half, cum=cum,
                            length=length, root_fade_px=fade)


def _unit(v):
    n = np.hypot(v[..., 0], v[..., 1])
    return v / np.maximum(n, 1e-300)[..., None]


# Columns of the per-point table that :func:`_frame_core` gathers from.
_X, _Y, _DX, _DY, _TX, _TY, _LEN, _H0, _H1, _CUM = range(10)


def _frame_table(pts, seg_len, half_window, cum):
    """Everything :func:`_frame_core` reads at global point ``g``, one row per point, float64.

    Columns: the point, the segment vector ``pts[g + 1] - pts[g]`` and its unit tangent (zero after
    the last point), the rest segment length, the joint half-windows at ``g`` and ``g + 1``, and the
    rest arc length ``cum``. One row gather per evaluation replaces a dozen separate gathers and
    ``_unit`` calls; the values are the same element-wise operations, so results are bit-identical.
    """
    P = len(pts)
    tab = np.zeros((P, 10))
    tab[:, _X:_Y + 1] = pts
    tab[:-1, _DX:_DY + 1] = pts[1:] - pts[:-1]
    tab[:, _TX:_TY + 1] = _unit(tab[:, _DX:_DY + 1])
    tab[:, _LEN] = seg_len
    tab[:, _H0] = half_window
    tab[:-1, _H1] = half_window[1:]
    tab[:, _CUM] = cum
    return tab, np.ascontiguousarray(tab[:, _TX:_TY + 1])   # contiguous: np.take copies a strided source


def _frame_core(tab, tan, g, seg, nseg, along, row=None):
    """``C, T`` at global segment start ``g`` (see :func:`frame_at`) from :func:`_frame_table`.

    ``row`` is ``tab[g]`` when the caller has gathered it already.
    """
    r = np.take(tab, g, axis=0) if row is None else row
    lrest = r[:, _LEN]
    C = r[:, _X:_Y + 1] + (along / lrest)[:, None] * r[:, _DX:_DY + 1]
    T = _joint_tangent(tan, r[:, _TX:_TY + 1], g, seg, nseg, along, lrest, r[:, _H0], r[:, _H1])
    return C, T


def _joint_tangent(tan, t, g, seg, nseg, along, lrest, h0, h1):
    """The frame tangent: the segment's unit tangent ``t``, blended with a neighbour's in a joint window.

    Index arrays and ``np.take`` rather than boolean masks: the same values, several times faster.
    """
    start = np.flatnonzero((seg > 0) & (along < h0))
    near_end = (seg < nseg - 1) & (along > lrest - h1)
    near_end[start] = False
    end = np.flatnonzero(near_end)
    if not (start.size or end.size):
        return t
    T = t.copy()
    if start.size:
        tp = np.take(tan, np.take(g, start) - 1, axis=0)
        beta = np.clip(0.5 + 0.5 * np.take(along, start) / np.take(h0, start), 0.0, 1.0)[:, None]
        T[start] = _unit((1 - beta) * tp + beta * np.take(t, start, axis=0))
    if end.size:
        tn = np.take(tan, np.take(g, end) + 1, axis=0)
        h1e = np.take(h1, end)
        beta = np.clip(0.5 * (np.take(along, end) - (np.take(lrest, end) - h1e)) / h1e, 0.0, 1.0)[:, None]
        T[end] = _unit((1 - beta) * np.take(t, end, axis=0) + beta * tn)
    return T


def skin_frame(points, seg_len, half_window, g, seg, nseg, along):
    """The host skinning frame: curve point ``C`` and unit tangent ``T`` of ``mesh/skin.cl``'s
    ``dt_frame``, float64, the one host copy (:func:`frame_at`, the glTF export's joints).

    Parameters
    ----------
    points : ndarray (..., P, 2)
        Polylines, packed as ``rig.rest_points`` (rest or deformed; leading axes: e.g. frames).
    seg_len, half_window : ndarray (P,)
        Rest segment length and joint half-window at each point (:class:`SkeletonGeometry`).
    g, seg, nseg : int arrays (N,)
        Global index of the segment's start point, the segment within its skeleton, its segment count.
    along : float array (N,)
        Rest arc length from the segment's start.

    Returns
    -------
    C, T : ndarray (..., N, 2)
        The normal is ``N = (-T_y, T_x)``. The same element-wise operations as the mesh builder's
        table-driven evaluation (:func:`invert_frames`), so the same bits.
    """
    pts = np.asarray(points, np.float64)
    g, seg, nseg = (np.asarray(x, np.int64) for x in (g, seg, nseg))
    along = np.asarray(along, np.float64)
    a, d = pts[..., g, :], pts[..., g + 1, :] - pts[..., g, :]
    lrest = seg_len[g]
    C = a + (along / lrest)[:, None] * d
    t = _unit(d)
    h0 = half_window[g]
    h1 = half_window[np.minimum(g + 1, len(half_window) - 1)]
    start = np.flatnonzero((seg > 0) & (along < h0))
    near_end = (seg < nseg - 1) & (along > lrest - h1)
    near_end[start] = False
    end = np.flatnonzero(near_end)
    if not (start.size or end.size):
        return C, t
    T = t.copy()
    if start.size:
        gs = g[start]
        tp = _unit(pts[..., gs, :] - pts[..., gs - 1, :])
        beta = np.clip(0.5 + 0.5 * along[start] / h0[start], 0.0, 1.0)[:, None]
        T[..., start, :] = _unit((1 - beta) * tp + beta * t[..., start, :])
    if end.size:
        ge = g[end]
        tn = _unit(pts[..., ge + 2, :] - pts[..., ge + 1, :])
        h1e = h1[end]
        beta = np.clip(0.5 * (along[end] - (lrest[end] - h1e)) / h1e, 0.0, 1.0)[:, None]
        T[..., end, :] = _unit((1 - beta) * t[..., end, :] + beta * tn)
    return C, T


def frame_at(geom: SkeletonGeometry, skel, seg, along, points=None):
    """Curve point ``C`` and unit tangent ``T`` of the skinning frame, vectorized, float64.

    Parameters
    ----------
    geom : SkeletonGeometry
    skel, seg : int arrays (N,)
        Skeleton and segment.
    along : float array (N,)
        Rest arc length from the segment's start.
    points : ndarray (P, 2), optional
        Polylines to evaluate (deformed); default the rest polylines.

    Returns
    -------
    C, T : ndarray (N, 2)
        The normal is ``N = (-T_y, T_x)``.
    """
    pts = geom.points if points is None else np.asarray(points, np.float64)
    skel = np.asarray(skel, np.int64)
    seg = np.asarray(seg, np.int64)
    along = np.asarray(along, np.float64)
    g = geom.offsets[skel] + seg
    nseg = geom.offsets[skel + 1] - geom.offsets[skel] - 1
    return skin_frame(pts, geom.seg_len, geom.half_window, g, seg, nseg, along)


def invert_frames(geom: SkeletonGeometry, skel, v, iterations: int = 52):
    """Binding coordinates of points ``v`` on skeletons ``skel``: ``v = C(s) + normal * N(s)``.

    Solves ``(v - C(s)) . T(s) = 0`` for the arc length ``s`` by bisection on
    ``[-|v - root| - 1, L + |v - tip| + 1]``, where the left end is positive and
    the right end negative (the frame extends straight past both ends).

    Parameters
    ----------
    geom : SkeletonGeometry
    skel : int array (N,)
    v : ndarray (N, 2)
        Points in output-frame pixels (the rig's frame).

    Returns
    -------
    seg : int64 (N,), along : float64 (N,), normal : float64 (N,)
    """
    skel = np.asarray(skel, np.int64)
    v = np.asarray(v, np.float64).reshape(-1, 2)
    if len(skel) == 0:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    # Points in skeleton order: each point's arithmetic is its own, and the searches and gathers of
    # neighbouring points then touch neighbouring memory.
    order = np.argsort(skel, kind="stable")
    seg, along, normal = _invert_sorted(geom, skel[order], v[order], iterations)
    out = (np.empty_like(seg), np.empty_like(along), np.empty_like(normal))
    for o, r in zip(out, (seg, along, normal)):
        o[order] = r
    return out


def _invert_sorted(geom: SkeletonGeometry, skel, v, iterations):
    """:func:`invert_frames` of points sorted by skeleton."""
    L = geom.length[skel]
    # Search keys: skeleton k's points at base[k] + cum, ranges disjoint (base over the whole rig, so
    # the keys are those of the whole rig). Only the skeletons in ``skel`` are gathered, renumbered
    # contiguously ("local" points): the bisection then searches and gathers a table of this layer's
    # skeletons instead of the rig's, with the same values.
    S = len(geom.length)
    base = np.zeros(S)
    base[1:] = np.cumsum(geom.length[:-1] + 1.0)
    used, inv = np.unique(skel, return_inverse=True)
    count = geom.offsets[used + 1] - geom.offsets[used]
    loc_off = np.zeros(len(used) + 1, np.int64)
    loc_off[1:] = np.cumsum(count)
    pidx = np.repeat(geom.offsets[used] - loc_off[:-1], count) + np.arange(loc_off[-1])   # rig point index
    keys = np.repeat(base[used], count) + geom.cum[pidx]
    pts = geom.points[pidx]
    first = loc_off[inv]
    last = loc_off[inv + 1] - 1

    # Everything that does not depend on the arc length, hoisted out of the 52 bisection steps.
    base_skel = base[skel]
    last_seg = last - first - 1
    nseg = last - first
    tab, tan = _frame_table(pts, geom.seg_len[pidx], geom.half_window[pidx], geom.cum[pidx])

    def search(s):
        return np.searchsorted(keys, base_skel + np.clip(s, 0.0, L), side="right") - 1

    def locate(s, gidx):
        seg = np.clip(gidx - first, 0, last_seg)
        g = first + seg
        row = np.take(tab, g, axis=0)
        return g, seg, s - row[:, _CUM], row

    lo = -np.hypot(*(v - pts[first]).T) - 1.0
    hi = L + np.hypot(*(v - pts[last]).T) + 1.0
    lo, hi = _bisect(tab, tan, keys, base_skel, L, first, nseg, v, lo, hi, iterations)
    s = 0.5 * (lo + hi)
    g, seg, along, row = locate(s, search(s))
    C, T = _frame_core(tab, tan, g, seg, nseg, along, row)
    normal = (v[:, 0] - C[:, 0]) * -T[:, 1] + (v[:, 1] - C[:, 1]) * T[:, 0]
    return seg, along, normal


def _bisect(tab, tan, keys, base_skel, L, first, nseg, v, lo, hi, iterations):
    """The bisection of :func:`invert_frames` on ``(v - C(s)) . T(s) > 0``: its final ``lo, hi``.

    Every step does the arithmetic of :func:`_frame_core`, element for element, so the result is
    bit-identical to evaluating the frame afresh at each mid. The key search is monotone in s (clip
    and a rounded addition are), so once lo and hi find the same key, every mid between them does
    too: the point's segment is fixed. The joint-window tests (``along < h0``, ``along > lrest - h1``)
    are monotone in s too (``along = s - cum`` is), so once they give the same answer at lo and at
    hi, every later mid is in the same case: plain segment, start window or end window. From then
    on the point needs none of the search, gathers and case analysis of the general step; it leaves
    the general loop for :func:`_finish_confined`, which runs its remaining steps with the same
    arithmetic on per-point constants (:func:`_confined_step`).
    """
    N = len(lo)
    out_lo, out_hi = np.array(lo, np.float64), np.array(hi, np.float64)
    idx = np.arange(N)
    v0, v1 = np.ascontiguousarray(v[:, 0]), np.ascontiguousarray(v[:, 1])
    base_skel, L, first, nseg = base_skel.copy(), L.copy(), first.copy(), nseg.copy()

    def search(s, i=None):
        b, lim = (base_skel, L) if i is None else (base_skel[i], L[i])
        return np.searchsorted(keys, b + np.clip(s, 0.0, lim), side="right") - 1

    g_lo, g_hi = search(lo), search(hi)
    pools = _ConfinedPools()
    columns = [np.ascontiguousarray(tab[:, k]) for k in range(_CUM + 1)]
    for it in range(iterations):
        mid = 0.5 * (lo + hi)
        open_ = np.flatnonzero(g_lo != g_hi)
        g_mid = g_lo.copy()
        g_mid[open_] = search(mid[open_], open_)
        seg = np.clip(g_mid - first, 0, nseg - 1)
        g = first + seg
        x, y, dx, dy, tx, ty, lrest, h0, h1, cum = (np.take(c, g) for c in columns)
        along = mid - cum
        q = along / lrest
        T = _joint_tangent(tan, np.take(tan, g, axis=0), g, seg, nseg, along, lrest, h0, h1)
        pos = (v0 - (x + q * dx)) * T[:, 0] + (v1 - (y + q * dy)) * T[:, 1] > 0
        lo = np.where(pos, mid, lo)
        hi = np.where(pos, hi, mid)
        g_lo = np.where(pos, g_mid, g_lo)
        g_hi = np.where(pos, g_hi, g_mid)
        if it + 1 == iterations:
            break
        # Which points are confined to one segment and one case for every later mid (see above)?
        closed = np.flatnonzero(g_lo == g_hi)
        if not closed.size:
            continue
        cases = _confined_cases(closed, lo, hi, seg, nseg, cum, h0, h1, lrest)
        if not any(c.size for c in cases):
            continue
        rem = iterations - it - 1
        cols = dict(x=x, y=y, dx=dx, dy=dy, lrest=lrest, cum=cum, v0=v0, v1=v1, lo=lo, hi=hi)
        c_plain, c_start, c_end = cases
        pools.add_plain(idx[c_plain], rem, {**{k: a[c_plain] for k, a in cols.items()},
                                            "tx": tx[c_plain], "ty": ty[c_plain]})
        for sel, start in ((c_start, True), (c_end, False)):
            if sel.size:
                pools.add_window(idx[sel], rem, {k: a[sel] for k, a in cols.items()}, start,
                                 tan, g[sel], tx[sel], ty[sel], h0[sel], h1[sel])
        stay = np.ones(len(lo), bool)
        for c in cases:
            stay[c] = False
        keep = np.flatnonzero(stay)
        lo, hi, g_lo, g_hi, idx = lo[keep], hi[keep], g_lo[keep], g_hi[keep], idx[keep]
        v0, v1, base_skel, L, first, nseg = v0[keep], v1[keep], base_skel[keep], L[keep], first[keep], nseg[keep]
    out_lo[idx], out_hi[idx] = lo, hi
    pools.finish(out_lo, out_hi)
    return out_lo, out_hi


def _confined_cases(closed, lo, hi, seg, nseg, cum, h0, h1, lrest):
    """Of the points ``closed`` (one segment for every later mid), those confined to one case: plain,
    start window, end window (index arrays). The window tests are monotone in s, so testing them at lo
    and at hi decides every mid between."""
    al_lo, al_hi = lo[closed] - cum[closed], hi[closed] - cum[closed]
    sg, h0c = seg[closed], h0[closed]
    s_ok, e_ok = sg > 0, sg < nseg[closed] - 1
    start_lo, start_hi = s_ok & (al_lo < h0c), s_ok & (al_hi < h0c)
    thr = lrest[closed] - h1[closed]
    end_lo, end_hi = e_ok & (al_lo > thr), e_ok & (al_hi > thr)
    return (closed[~start_lo & ~end_hi], closed[start_hi], closed[~start_lo & end_lo])


_CONFINED_CHUNK = 16384      # points per block of confined steps: the temporaries stay in cache


class _ConfinedPools:
    """Points that left :func:`_bisect`'s general loop, with the constants of their fixed case.

    Two pools: plain segment (``T = t``) and joint window (``T = unit((1 - beta) A + beta B)``, with
    ``beta = clip(c0 + 0.5 (along - k) / h, 0, 1)``: for a start window ``A`` is the previous
    segment's tangent, ``B = t``, ``k = 0``, ``h = h0``, ``c0 = 0.5``; for an end window ``A = t``,
    ``B`` the next segment's tangent, ``k = lrest - h1``, ``h = h1`` and ``c0 = -0.0``, the exact
    additive identity, so that both reproduce :func:`_joint_tangent`'s expressions bit for bit).
    Points are added in order of leaving, so their remaining step counts never increase.
    """

    def __init__(self):
        self.parts = {"plain": [], "window": []}

    def add_plain(self, idx, rem, cols):
        if len(idx):
            self.parts["plain"].append((idx, np.full(len(idx), rem), cols))

    def add_window(self, idx, rem, cols, start, tan, g, tx, ty, h0, h1):
        n = len(idx)
        if start:
            a = np.take(tan, g - 1, axis=0)
            cols.update(A0=np.ascontiguousarray(a[:, 0]), A1=np.ascontiguousarray(a[:, 1]), B0=tx, B1=ty,
                        k=np.zeros(n), h=h0, c0=np.full(n, 0.5))
        else:
            b = np.take(tan, g + 1, axis=0)
            cols.update(A0=tx, A1=ty, B0=np.ascontiguousarray(b[:, 0]), B1=np.ascontiguousarray(b[:, 1]),
                        k=cols["lrest"] - h1, h=h1, c0=np.full(n, -0.0))
        self.parts["window"].append((idx, np.full(n, rem), cols))

    def finish(self, out_lo, out_hi):
        for kind, parts in self.parts.items():
            if not parts:
                continue
            idx = np.concatenate([p[0] for p in parts])
            rem = np.concatenate([p[1] for p in parts])
            cols = {k: np.concatenate([p[2][k] for p in parts]) for k in parts[0][2]}
            for a in range(0, len(idx), _CONFINED_CHUNK):
                sl = slice(a, a + _CONFINED_CHUNK)
                lo, hi = _confined_steps(kind, rem[sl], {k: c[sl] for k, c in cols.items()})
                out_lo[idx[sl]], out_hi[idx[sl]] = lo, hi


def _confined_steps(kind, rem, c):
    """Run each point's ``rem`` remaining bisection steps (``rem`` non-increasing): its final lo, hi."""
    lo, hi = c["lo"].copy(), c["hi"].copy()
    n = len(rem)
    # active[k]: how many points (a prefix) still take step k
    active = np.searchsorted(-rem, -np.arange(int(rem[0]) if n else 0), side="left")
    buf = [np.empty(n) for _ in range(6)]
    for m in active.tolist():
        view = {k: a[:m] for k, a in c.items()}
        _confined_step(kind, view, lo[:m], hi[:m], [b[:m] for b in buf])
    return lo, hi


def _confined_step(kind, c, lo, hi, buf):
    """One bisection step, in place on ``lo, hi``, with :func:`_bisect`'s arithmetic for a fixed case."""
    mid, along, q, t0, t1, w = buf
    np.add(lo, hi, out=mid)
    np.multiply(0.5, mid, out=mid)
    np.subtract(mid, c["cum"], out=along)
    np.divide(along, c["lrest"], out=q)
    if kind == "plain":
        t0, t1 = c["tx"], c["ty"]
    else:
        np.subtract(along, c["k"], out=w)          # beta = clip(c0 + 0.5 (along - k) / h, 0, 1)
        np.multiply(0.5, w, out=w)
        np.divide(w, c["h"], out=w)
        np.add(c["c0"], w, out=w)
        np.clip(w, 0.0, 1.0, out=w)
        np.multiply(w, c["B0"], out=t0)            # T = unit((1 - beta) A + beta B)
        np.multiply(w, c["B1"], out=t1)
        np.subtract(1, w, out=w)
        t0 += w * c["A0"]
        t1 += w * c["A1"]
        np.hypot(t0, t1, out=w)
        np.maximum(w, 1e-300, out=w)
        np.divide(t0, w, out=t0)
        np.divide(t1, w, out=t1)
    # pos = (v0 - (x + q dx)) T0 + (v1 - (y + q dy)) T1 > 0
    np.multiply(q, c["dx"], out=w)
    w += c["x"]
    np.subtract(c["v0"], w, out=w)
    w *= t0
    np.multiply(q, c["dy"], out=q)
    q += c["y"]
    np.subtract(c["v1"], q, out=q)
    q *= t1
    w += q
    pos = w > 0
    np.copyto(lo, mid, where=pos)
    np.copyto(hi, mid, where=~pos)


# ---------------------------------------------------------------------------
# ownership


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def blend_weights(d1, d2, d3, blend_px: float):
    """Weights of the nearest and second-nearest skeleton from the three nearest distances.

    With ``d_ref = min(d1 + blend_px, d3)``, ``w_i = smoothstep((d_ref - d_i) / blend_px)``,
    normalised. A weight reaches 0 exactly where the skeleton stops being among
    the two nearest (``d2 = d3``) or falls ``blend_px`` behind the nearest, so
    the weights are continuous in the vertex position: no tear where the
    owner changes. Missing skeletons have distance ``inf``.

    Returns
    -------
    w1, w2 : ndarray
    """
    d1, d2, d3 = (np.asarray(d, np.float64) for d in (d1, d2, d3))
    d_ref = np.minimum(d1 + blend_px, d3)
    w1 = _smoothstep((d_ref - d1) / blend_px)
    w2 = np.where(np.isfinite(d2), _smoothstep((d_ref - d2) / blend_px), 0.0)
    total = w1 + w2
    none = total <= 0          # three skeletons exactly equidistant: give it to the first
    w1 = np.where(none, 1.0, w1 / np.where(none, 1.0, total))
    w2 = np.where(none, 0.0, w2 / np.where(none, 1.0, total))
    return w1, w2


def _three_nearest(points, polys):
    """Indices (N, 3) into ``polys`` and exact distances (N, 3) of the three nearest polylines."""
    N, S = len(points), len(polys)
    if S <= _BRUTE_FORCE_SKELETONS:
        cand = np.broadcast_to(np.arange(S), (N, S))
    else:
        # Candidates from densely resampled polylines (spacing <= 1 px); exact distances below.
        from scipy.spatial import cKDTree

        samples, owner = resample_polylines(polys, 1.0)
        kq = min(len(samples), 64)
        _, nn = cKDTree(samples).query(points, k=kq)
        nn = nn.reshape(N, kq)
        ids = owner[nn]
        cand = np.full((N, 6), -1, np.int64)
        for r in range(N):
            u = list(dict.fromkeys(ids[r].tolist()))[:6]
            cand[r, :len(u)] = u
    dist = np.full(cand.shape, np.inf)
    for k in np.unique(cand[cand >= 0]):
        rows, cols = np.nonzero(cand == k)
        dist[rows, cols] = polyline_distance(points[rows], polys[k])
    order = np.argsort(dist, axis=1, kind="stable")[:, :3]
    idx = np.take_along_axis(np.asarray(cand), order, axis=1)
    d = np.take_along_axis(dist, order, axis=1)
    if idx.shape[1] < 3:
        pad = 3 - idx.shape[1]
        idx = np.concatenate([idx, np.full((N, pad), -1)], axis=1)
        d = np.concatenate([d, np.full((N, pad), np.inf)], axis=1)
    idx = np.where(np.isfinite(d), idx, -1)
    return idx, d


def _dilate_square(a, r):
    """Binary dilation of ``a`` by a (2r + 1)^2 square, zeros outside: separable, rows then columns.

    Equal to ``ndimage.binary_dilation(a, np.ones((2r + 1, 2r + 1)))`` (a square is the product of
    two segments) at a fraction of its cost.
    """
    rows = a.copy()
    for s in range(1, r + 1):
        rows[:, s:] |= a[:, :-s]
        rows[:, :-s] |= a[:, s:]
    out = rows.copy()
    for s in range(1, r + 1):
        out[s:] |= rows[:-s]
        out[:-s] |= rows[s:]
    return out


# ---------------------------------------------------------------------------
# meshes


def _empty_mesh(index, offset, cell_px, margin_px) -> LayerMesh:
    z2i = np.zeros((0, 2), np.int32)
    z2f = np.zeros((0, 2), np.float32)
    return LayerMesh(layer_index=index, offset=tuple(offset), triangles=np.zeros((0, 3), np.int32), rest=z2f,
                     sprite=np.zeros(0, np.int32), skeleton=z2i, segment=z2i, along_px=z2f, normal_px=z2f,
                     weight=z2f, cell_px=cell_px, margin_px=margin_px)


@dataclass(frozen=True)
class _Grid:
    """The cell grid over a layer's non-transparent texels, and the texels around it."""

    x0: int                 # grid origin, layer px
    y0: int
    ncx: int                # cells across and down
    ncy: int
    keep: np.ndarray        # (ncy, ncx) bool, the cells of the mesh
    ex0: int                # origin of ``ext``, layer px: the grid extent plus a margin on every side
    ey0: int
    ext: np.ndarray         # (eh, ew) bool, non-transparent texels over that extent


def _grid(mask: np.ndarray, cell_px: int, margin_px: int) -> _Grid:
    """Cells aligned to texel corners, kept where their footprint dilated by the margin touches paint."""
    h, w = mask.shape
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    gx0, gy0 = int(cols[0]) - margin_px, int(rows[0]) - margin_px          # grid origin, layer px
    ncx = -(-(int(cols[-1]) + 1 + margin_px - gx0) // cell_px)
    ncy = -(-(int(rows[-1]) + 1 + margin_px - gy0) // cell_px)

    # The grid extent plus a margin on every side, in texels; ex0, ey0 = its origin.
    ex0, ey0 = gx0 - margin_px, gy0 - margin_px
    ew, eh = ncx * cell_px + 2 * margin_px, ncy * cell_px + 2 * margin_px
    ext = np.zeros((eh, ew), bool)
    sx0, sy0 = max(ex0, 0), max(ey0, 0)
    sx1, sy1 = min(ex0 + ew, w), min(ey0 + eh, h)
    ext[sy0 - ey0:sy1 - ey0, sx0 - ex0:sx1 - ex0] = mask[sy0:sy1, sx0:sx1]

    # Keep a cell when its footprint dilated by the margin touches a non-transparent texel.
    dil = _dilate_square(ext, margin_px)
    cells = dil[margin_px:margin_px + ncy * cell_px, margin_px:margin_px + ncx * cell_px]
    keep = cells.reshape(ncy, cell_px, ncx, cell_px).any(axis=(1, 3))
    return _Grid(x0=gx0, y0=gy0, ncx=ncx, ncy=ncy, keep=keep, ex0=ex0, ey0=ey0, ext=ext)


def _grid_triangles(grid: _Grid, cell_px: int) -> tuple:
    """Rest vertices (V, 2) float64 on the kept cells' corners and two triangles (T, 3) int32 per cell.

    Diagonals alternate in a checkerboard (module docstring).
    """
    keep = grid.keep
    used = np.zeros((grid.ncy + 1, grid.ncx + 1), bool)
    used[:-1, :-1] |= keep
    used[:-1, 1:] |= keep
    used[1:, :-1] |= keep
    used[1:, 1:] |= keep
    vid = np.full(used.shape, -1, np.int64)
    vid[used] = np.arange(int(used.sum()))
    cj, ci = np.nonzero(used)
    rest = np.column_stack([grid.x0 + ci * cell_px, grid.y0 + cj * cell_px]).astype(np.float64)

    kj, ki = np.nonzero(keep)
    a, b = vid[kj, ki], vid[kj, ki + 1]
    c, d = vid[kj + 1, ki + 1], vid[kj + 1, ki]
    even = ((ki + kj) % 2 == 0)[:, None]
    t1 = np.where(even, np.column_stack([a, b, c]), np.column_stack([a, b, d]))
    t2 = np.where(even, np.column_stack([a, c, d]), np.column_stack([b, c, d]))
    return rest, np.stack([t1, t2], axis=1).reshape(-1, 3).astype(np.int32)


class _Sprites:
    """Sprites of a layer (8-connected pieces of its paint) and the sprite of any point.

    The sprite of a point is that of the non-transparent texel whose centre is nearest (a k-d tree
    over the texel centres: exact for vertices on texel corners, and for skeleton points).
    :meth:`lookup` answers from the texels around each point where it can; :meth:`resolve` asks the
    tree for the rest (:func:`_layer_sprites` does both on a second thread).
    """

    def __init__(self, grid: _Grid):
        from skimage.measure import label

        self.grid = grid
        self.labels = label(grid.ext, connectivity=2)
        # The texels in row-major order (as np.nonzero gives them) and their labels; a texel is
        # labelled exactly where the mask is set, and a bool mask is the faster one to scan.
        flat = self.labels.ravel()
        idx = np.flatnonzero(grid.ext.ravel())
        ew = self.labels.shape[1]
        ty = idx // ew
        centres = np.empty((len(idx), 2))
        np.add(idx - ty * ew, grid.ex0 + 0.5, out=centres[:, 0])
        np.add(ty, grid.ey0 + 0.5, out=centres[:, 1])
        self.centres = centres
        self.texel_sprite = flat[idx].astype(np.int32, copy=False)

    def lookup(self, p: np.ndarray, squares) -> np.ndarray:
        """Sprite labels (N,) int32 of points ``p`` (N, 2), layer px, from the texels ``squares``; 0: ask the tree.

        The k-d tree's nearest texel t to p and any non-transparent texel c whose closed square
        contains p are both within sqrt(1/2) (+ rounding) of p, so their centres are at most
        sqrt(2) apart: t and c are 8-neighbours (or equal), hence of one sprite. So c's label is
        the tree's answer, whichever of several equidistant texels the tree picks; only points
        with no such c need the tree.
        """
        g, labels = self.grid, self.labels
        eh, ew = labels.shape
        out = np.zeros(len(p), np.int32)
        ix0 = np.floor(p[:, 0]).astype(np.int64) - g.ex0
        iy0 = np.floor(p[:, 1]).astype(np.int64) - g.ey0
        for dx, dy in squares:
            ix, iy = ix0 + dx, iy0 + dy
            todo = np.flatnonzero((out == 0) & (ix >= 0) & (ix < ew) & (iy >= 0) & (iy < eh))
            out[todo] = labels[iy[todo], ix[todo]]
        return out

    def resolve(self, queries):
        """For each ``(p, out)`` of :meth:`lookup`, fill ``out``'s zeros from the tree (in place); returns ``queries``."""
        todo = [np.flatnonzero(out == 0) for _, out in queries]
        if any(t.size for t in todo):
            from scipy.spatial import cKDTree

            tree = cKDTree(self.centres)
            for (p, out), t in zip(queries, todo):
                if t.size:
                    out[t] = self.texel_sprite[tree.query(p[t])[1]]
        return queries

    def of(self, p: np.ndarray, squares) -> np.ndarray:
        """:meth:`lookup` then :meth:`resolve`: the sprite of every point."""
        out = self.lookup(p, squares)
        self.resolve([(p, out)])
        return out


def _skeleton_sprites(owner, lab, count) -> np.ndarray:
    """The sprite of each of ``count`` skeletons: the one most of its resampled polyline lies on (or nearest to).

    ``owner, lab``: the skeleton and sprite of every sample. The label counted most often per
    skeleton, the smallest on a tie.
    """
    skel_sprite = np.zeros(count, np.int64)
    if len(lab):
        lab = lab.astype(np.int64)
        nlab = int(lab.max()) + 1
        key = owner * nlab + lab
        if count * nlab <= 4 * len(lab) + 65536:             # a dense (skeleton, label) table is cheap
            table = np.bincount(key, minlength=count * nlab).reshape(count, nlab)
            return np.argmax(table, axis=1).astype(np.int64)
        keys, counts = np.unique(key, return_counts=True)
        k_skel, k_lab = keys // nlab, keys % nlab
        order = np.lexsort((k_lab, -counts, k_skel))
        best = order[np.r_[True, k_skel[order][1:] != k_skel[order][:-1]]]
        skel_sprite[k_skel[best]] = k_lab[best]
    return skel_sprite


def _blend_owners(rest, sprite, skel_sprite, skeleton_ids, skeleton_points, blend_px: float) -> tuple:
    """Per vertex, its one or two skeletons (V, 2) int64 (-1: none) and their blend weights (V, 2).

    A sprite without skeletons stays still; a sprite with one gives it all its vertices (both by
    look-up, all sprites at once); only sprites with several skeletons blend, one at a time.
    """
    V = len(rest)
    bskel = np.full((V, 2), -1, np.int64)
    bweight = np.zeros((V, 2))
    if V == 0:
        return bskel, bweight
    ids = np.asarray(skeleton_ids, np.int64)
    nl = int(max(sprite.max(), skel_sprite.max() if len(skel_sprite) else 0)) + 1
    count = np.bincount(skel_sprite, minlength=nl)
    owner = np.full(nl, -1, np.int64)                 # the one skeleton of a one-skeleton sprite
    single = np.flatnonzero(count == 1)
    if single.size:
        at = np.flatnonzero(count[skel_sprite] == 1)
        owner[skel_sprite[at]] = ids[at]
    one = np.flatnonzero(count[sprite] == 1)
    bskel[one, 0] = owner[sprite[one]]
    bweight[one, 0] = 1.0
    multi = np.flatnonzero(count[sprite] > 1)
    if multi.size:
        order = multi[np.argsort(sprite[multi], kind="stable")]
        sp_sorted = sprite[order]
        cuts = np.flatnonzero(np.diff(sp_sorted)) + 1
        for verts in np.split(order, cuts):
            members = np.flatnonzero(skel_sprite == sprite[verts[0]])
            idx, dist = _three_nearest(rest[verts], [skeleton_points[m] for m in members])
            w1, w2 = blend_weights(dist[:, 0], dist[:, 1], dist[:, 2], blend_px)
            mids = ids[members]
            bskel[verts, 0] = mids[idx[:, 0]]
            second = (idx[:, 1] >= 0) & (w2 > 0)
            bskel[verts[second], 1] = mids[idx[second, 1]]
            bweight[verts, 0] = w1
            bweight[verts[second], 1] = w2[second]
    return bskel, bweight


def _frame_bindings(geom: SkeletonGeometry | None, plans) -> list:
    """Segment, along and normal (each (V, 2)) of every binding of every plan (zeros unbound).

    One :func:`invert_frames` over the bindings of all layers: each point's bisection is its own, so
    the result is that of one call per layer, without the per-call overhead 60 times over.
    """
    rows, skel, v_out = [], [], []
    for p in plans:
        rows_b, cols_b = np.nonzero(p.bskel >= 0) if p is not None else (np.zeros(0, np.int64),) * 2
        rows.append((rows_b, cols_b))
        if p is not None:
            skel.append(p.bskel[rows_b, cols_b])
            v_out.append(p.rest[rows_b] + np.asarray(p.offset, np.float64))
    total = sum(len(r) for r, _ in rows)
    if total:
        sg, al, nm = invert_frames(geom, np.concatenate(skel), np.concatenate(v_out))
    out, start = [], 0
    for p, (rows_b, cols_b) in zip(plans, rows):
        if p is None:
            out.append(None)
            continue
        V = len(p.rest)
        seg, along, normal = np.zeros((V, 2), np.int64), np.zeros((V, 2)), np.zeros((V, 2))
        if len(rows_b):
            end = start + len(rows_b)
            seg[rows_b, cols_b], along[rows_b, cols_b], normal[rows_b, cols_b] = \
                sg[start:end], al[start:end], nm[start:end]
            start = end
        out.append((seg, along, normal))
    return out


@dataclass(frozen=True)
class _LayerPlan:
    """A layer's mesh and ownership, before its bindings are put in the skeletons' frames."""

    offset: tuple
    rest: np.ndarray        # (V, 2) float64 layer px
    triangles: np.ndarray
    sprite: np.ndarray
    bskel: np.ndarray       # (V, 2) int64
    bweight: np.ndarray     # (V, 2) float64


def _start_layer(texture, skeleton_points, cell_px, margin_px, executor=None):
    """The first half of a layer's plan: everything up to the sprites the k-d tree decides (submitted).

    Returns None for a layer without visible texels, else ``(rest, triangles, owner, future)``:
    the vertices, the triangles, the skeleton of each skeleton sample, and a future of
    :func:`_layer_sprites`' answer (on ``executor``, or already done when it is None).
    """
    if cell_px < 1 or margin_px < 1:
        raise ValueError(f"cell_px and margin_px must be >= 1 (got {cell_px}, {margin_px})")
    mask = visible_texels(texture)
    if not mask.any():
        return None
    grid = _grid(mask, cell_px, margin_px)
    rest, triangles = _grid_triangles(grid, cell_px)
    samples, owner = resample_polylines(skeleton_points, 0.5)
    if executor is not None:
        return rest, triangles, owner, executor.submit(_layer_sprites, grid, rest, samples)
    from concurrent.futures import Future

    done = Future()
    done.set_result(_layer_sprites(grid, rest, samples))
    return rest, triangles, owner, done


def _layer_sprites(grid, rest, samples):
    """Sprite labels of the vertices ``rest`` and of the skeleton ``samples``: ``(sprite, sample_sprite)``.

    Labelling, texel look-ups and the k-d tree's build and queries, all in C most of the time with
    the GIL released: build_meshes runs this on a second thread, several layers ahead.
    """
    sprites = _Sprites(grid)
    # Vertices lie on texel corners: the four texels around one contain it.
    sprite = sprites.lookup(rest, ((0, 0), (-1, 0), (0, -1), (-1, -1)))
    sample_sprite = sprites.lookup(samples, ((0, 0),))
    sprites.resolve([(rest, sprite), (samples, sample_sprite)])
    return sprite, sample_sprite


def _finish_layer(started, offset, skeleton_ids, skeleton_points, blend_px):
    """The :class:`_LayerPlan` of a layer from :func:`_start_layer`'s result (None: no visible texel)."""
    if started is None:
        return None
    rest, triangles, owner, future = started
    sprite, sample_sprite = future.result()
    skel_sprite = _skeleton_sprites(owner, sample_sprite, len(skeleton_points))
    bskel, bweight = _blend_owners(rest, sprite, skel_sprite, skeleton_ids, skeleton_points, blend_px)
    return _LayerPlan(offset=offset, rest=rest, triangles=triangles, sprite=sprite, bskel=bskel, bweight=bweight)


def _plan_layer(texture, offset, skeleton_ids, skeleton_points, cell_px, margin_px, blend_px):
    """The :class:`_LayerPlan` of one layer, or None when it has no visible texel."""
    started = _start_layer(texture, skeleton_points, cell_px, margin_px)
    return _finish_layer(started, offset, skeleton_ids, skeleton_points, blend_px)


def _layer_mesh(index, offset, plan, frames, cell_px, margin_px) -> LayerMesh:
    if plan is None:
        return _empty_mesh(index, offset, cell_px, margin_px)
    seg, along, normal = frames
    return LayerMesh(layer_index=index, offset=tuple(float(o) for o in offset), triangles=plan.triangles,
                     rest=plan.rest.astype(np.float32), sprite=plan.sprite, skeleton=plan.bskel.astype(np.int32),
                     segment=seg.astype(np.int32), along_px=along.astype(np.float32),
                     normal_px=normal.astype(np.float32), weight=plan.bweight.astype(np.float32),
                     cell_px=int(cell_px), margin_px=int(margin_px))


def build_layer_mesh(index, texture, offset, skeleton_ids, skeleton_points, geom: SkeletonGeometry | None, *,
                     cell_px: int = DEFAULT_CELL_PX, margin_px: int = DEFAULT_MARGIN_PX,
                     blend_px: float = DEFAULT_BLEND_PX) -> LayerMesh:
    """Mesh and bindings of one layer.

    Parameters
    ----------
    index : int
        Layer index.
    texture : ndarray (h, w, 4)
        Premultiplied RGBA; a texel is non-transparent when any channel is non-zero.
    offset : (x, y)
        Layer offset in the output frame.
    skeleton_ids : sequence of int
        Rig indices of the skeletons drawn on this layer.
    skeleton_points : sequence of ndarray (n, 2)
        Their rest polylines in layer pixels.
    geom : SkeletonGeometry or None
        The rig's skeleton geometry (None when the layer has no skeletons).
    cell_px, margin_px, blend_px :
        Grid cell side, transparent margin and skeleton blend width, pixels.

    Returns
    -------
    LayerMesh
    """
    plan = _plan_layer(texture, offset, skeleton_ids, skeleton_points, cell_px, margin_px, blend_px)
    return _layer_mesh(index, offset, plan, _frame_bindings(geom, [plan])[0], cell_px, margin_px)


def build_meshes(scene, rig, textures, *, cell_px: int = DEFAULT_CELL_PX, margin_px: int = DEFAULT_MARGIN_PX,
                 blend_px: float = DEFAULT_BLEND_PX) -> list:
    """One :class:`LayerMesh` per layer of ``scene`` (empty for a fully transparent layer).

    Parameters
    ----------
    scene : Scene
    rig : dyntex_cl.scene.rig.Rig
        Built from ``scene`` (its skeleton indices are the bindings' indices).
    textures : list of ndarray (h, w, 4)
        Premultiplied linear RGBA per layer (``images.read_image``).
    cell_px : int
        Grid cell side in pixels (8 to 16 is reasonable).
    margin_px : int
        Transparent margin around non-transparent texels, at least 2 for edges on transparent texels
        with room to spare.
    blend_px : float
        Distance difference over which two skeletons of a sprite blend.

    Returns
    -------
    list of LayerMesh

    Examples
    --------
    >>> meshes = build_meshes(scene, build_rig(scene), textures)   # doctest: +SKIP
    >>> meshes[0].triangles.shape                                  # doctest: +SKIP
    (5120, 3)
    """
    if len(textures) != len(scene.layers):
        raise ValueError(f"got {len(textures)} textures for {len(scene.layers)} layers")
    geom = skeleton_geometry(rig) if rig.count else None
    layer_of = np.asarray(rig.layer[:rig.count])
    ids = [np.flatnonzero(layer_of == li).tolist() for li in range(len(scene.layers))]
    pts = [[np.asarray(scene.skeletons[k].points, np.float64) for k in i] for i in ids]
    # Two passes: the k-d tree work of every layer runs on a second thread while the host prepares
    # the next layers, then puts the bindings of the layers whose trees have answered in their frames
    # (in batches) while the later trees grow; each layer's result is the same as _plan_layer's alone
    # followed by its own _frame_bindings.
    from concurrent.futures import ThreadPoolExecutor

    plans, frames, batch = [], [], []
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="dyntex-mesh") as executor:
        started = [_start_layer(tex, p, cell_px, margin_px, executor) for tex, p in zip(textures, pts)]
        for li, (st, layer) in enumerate(zip(started, scene.layers)):
            plans.append(_finish_layer(st, layer.offset, ids[li], pts[li], blend_px))
            started[li] = None                                  # its memory can go
            batch.append(plans[-1])
            if li + 1 == len(started) or sum(len(b.rest) for b in batch if b is not None) >= _BINDING_BATCH:
                frames += _frame_bindings(geom, batch)
                batch = []
    return [_layer_mesh(li, layer.offset, plan, fr, cell_px, margin_px)
            for li, (layer, plan, fr) in enumerate(zip(scene.layers, plans, frames))]


def mesh_arrays(meshes, vertices_per_frame) -> dict:
    """The ``--with-mesh`` arrays of the motion cache (CONTRACT.md).

    Parameters
    ----------
    meshes : list of LayerMesh
        One per layer, in layer order.
    vertices_per_frame : ndarray (F, V, 2)
        Deformed vertices of all layers, concatenated in layer order, output-frame
        pixels (``skin.Skinner.vertices``).

    Returns
    -------
    dict
        ``mesh{i}_triangles`` (T, 3) int32, ``mesh{i}_rest`` (V_i, 2) float32 layer
        pixels and ``mesh{i}_vertices`` (F, V_i, 2) float32 output-frame pixels.
    """
    verts = np.asarray(vertices_per_frame, np.float32)
    total = sum(m.vertex_count for m in meshes)
    if verts.ndim != 3 or verts.shape[1:] != (total, 2):
        raise ValueError(f"vertices_per_frame has shape {verts.shape}; expected (F, {total}, 2)")
    out = {}
    start = 0
    for i, m in enumerate(meshes):
        V = m.vertex_count
        out[f"mesh{i}_triangles"] = np.ascontiguousarray(m.triangles, np.int32)
        out[f"mesh{i}_rest"] = np.ascontiguousarray(m.rest, np.float32)
        out[f"mesh{i}_vertices"] = np.ascontiguousarray(verts[:, start:start + V])
        start += V
    return out
