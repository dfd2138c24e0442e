"""Found skeletons: a tree of polylines per sprite, from the layer's alpha.

Segmented layers make automatic skeletons easy (the sketch says so): each
sprite's medial axis is a good skeleton. A layer with ``skeletons = "auto"``
gets them when the scene loads; ``dyntex skeletonize SCENE`` writes them into
a scene file for the artist to edit.

Method (:func:`find_skeletons`)
-------------------------------
1. Shape: texels with alpha >= ``alpha_threshold`` (for a scene layer: times
   the layer's most opaque texel, so that layer opacity does not matter);
   each 8-connected piece is one sprite.
2. Medial axis: ``skimage.morphology.skeletonize`` (one pixel wide, same
   connectivity as the shape) and the Euclidean distance transform (local
   half-width ``r``). The skeleton pixels become a graph with m-adjacency
   (a diagonal step only where no orthogonal path exists), so a staircase is a
   chain and not a chain of triangles.
3. Spurs: repeatedly, every end branch (end pixel to the first junction)
   shorter than ``max(min_length, SPUR_WIDTHS * r_junction)`` is removed, all
   of one round at once so that the two short arms of a fork go together.
4. Root: the end pixel nearest to the ``root`` side of the image ("bottom": the
   lowest; "top", "left", "right"). Shortest paths from the root make the
   graph a tree (a hole in a sprite only cuts a loop open).
5. Tree of polylines: from the root, follow the child whose subtree reaches
   farthest; that path is the sprite's main skeleton. Every other child starts
   a side branch that becomes a child skeleton of the branch it leaves,
   recursively; side branches shorter than ``min_length`` are dropped. Near a
   fork the medial axis bridges across it, so a child starts two fork
   half-widths past the junction and is rooted where its start direction,
   followed back, meets its parent's polyline (where the rig attaches it).
6. Polylines: pixel centres ``(col + 0.5, row + 0.5)``, smoothed (3-point
   average, ends kept), simplified (Ramer-Douglas-Peucker within
   ``simplify`` px). Thinning stops about ``r`` short of the ends and bends
   its last pixels towards a corner, so the last ``1.5 r`` of a root or a tip
   is cut and the end extended along the direction before it to the shape's
   boundary.

Kinematic parameters (:func:`kinematics`)
-----------------------------------------
Per-layer defaults are those of a skeleton ``reference_length`` px long; a
skeleton of length ``L`` gets::

    frequency = min(frequency * (reference_length / L) ** length_exponent, 0.45 * fps)
    amplitude = amplitude * L / reference_length,   lean = lean * L / reference_length

so that longer blades sway slower and further (a cantilever's first frequency
goes as ``t / L**2``; for blades of one shape, thickness ``t`` grows with
``L``, hence the default exponent 1). The cap keeps a very short blade below
the frame rate's limit (METHOD.md section 2). Damping time, modes and base
excitation are taken as given.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import nearest_on_polyline, simplify_polyline
from .model import RANGES
from .write import toml_text, write_scene_file

SPUR_WIDTHS = 2.0          # an end branch shorter than this many half-widths at its junction is a spur
MAX_FREQ_FRACTION = 0.45   # derived frequencies stay below this fraction of the frame rate (Nyquist is 0.5)
ROOT_SIDES = ("bottom", "top", "left", "right")

# Keys of [rig] and of a layer table that set how a layer's skeletons are made (README, "Layered files").
RIG_DEFAULTS = {
    "frequency": 1.0,           # Hz, first natural frequency of a skeleton reference_length long
    "amplitude": 10.0,          # px, RMS tip sway of a skeleton reference_length long
    "damping_time": 1.0,        # s
    "lean": 0.0,                # px, mean tip displacement of a skeleton reference_length long
    "modes": 3,
    "base_excitation": 1.0,
    "reference_length": 100.0,  # px
    "length_exponent": 1.0,     # frequency ~ L ** -length_exponent
    "root": "bottom",           # auto skeletons: the side of the image their roots face
    "min_length": 8.0,          # px, auto skeletons: shorter branches are spurs
    "simplify": 1.0,            # px, auto skeletons: polyline tolerance
    "alpha_threshold": 0.5,     # auto skeletons: texels this opaque (relative to the layer's peak) make the shape
}
# The ranges of the numeric rig keys; the skeletons they make are then checked by the
# scene's own ranges (docs/LIMITS.md). length_exponent within 4 keeps L ** -exponent finite.
RIG_RANGES = {name[4:]: (r.lo, r.hi, f" {r.unit}" if r.unit else "") for name, r in RANGES.items()
              if name.startswith("rig.")}


@dataclass(frozen=True)
class FoundSkeleton:
    """One skeleton found in a layer.

    Attributes
    ----------
    points : ndarray (N, 2) float64
        Layer pixels, root first.
    parent : int
        Index in the list :func:`find_skeletons` returns, -1 for a sprite's main skeleton.
    sprite : int
        1-based label of the sprite (8-connected piece of the shape).
    length_px : float
        Arc length of ``points``.
    width_px : float
        Mean width of the shape along the branch (twice the mean distance to the boundary).
    """

    points: np.ndarray
    parent: int
    sprite: int
    length_px: float
    width_px: float


# ---------------------------------------------------------------------------
# the skeleton graph


def _graph(skel: np.ndarray):
    """Nodes (rows, cols) and m-adjacency edges (i, j, length) of a one-pixel-wide skeleton."""
    rows, cols = np.nonzero(skel)
    H, W = skel.shape
    index = np.full((H + 2, W + 2), -1, np.int64)      # padded so that neighbours never wrap
    index[rows + 1, cols + 1] = np.arange(len(rows))
    on = index >= 0
    ei, ej, ew = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):   # each undirected edge once
        nb = index[rows + 1 + dr, cols + 1 + dc]
        ok = nb >= 0
        if dr and dc:
            # m-adjacency: skip a diagonal step when an orthogonal two-step path joins the pixels
            ok &= ~(on[rows + 1 + dr, cols + 1] | on[rows + 1, cols + 1 + dc])
        ei.append(np.nonzero(ok)[0])
        ej.append(nb[ok])
        ew.append(np.full(int(ok.sum()), math.sqrt(2.0) if dr and dc else 1.0))
    return rows, cols, np.concatenate(ei), np.concatenate(ej), np.concatenate(ew)


def _prune_spurs(n, ei, ej, ew, radius, min_length_px):
    """Alive mask of the nodes after spur removal (method step 3)."""
    nbrs = [dict() for _ in range(n)]
    for a, b, w in zip(ei.tolist(), ej.tolist(), ew.tolist()):
        nbrs[a][b] = w
        nbrs[b][a] = w
    alive = np.ones(n, bool)
    while True:
        remove = []
        for e in range(n):
            if not alive[e] or len(nbrs[e]) != 1:
                continue
            path, length, prev, cur = [e], 0.0, -1, e
            while True:
                nxt = [k for k in nbrs[cur] if k != prev]
                if len(nbrs[cur]) > 2 or (cur != e and len(nbrs[cur]) == 1) or not nxt:
                    break
                length += nbrs[cur][nxt[0]]
                prev, cur = cur, nxt[0]
                path.append(cur)
            if len(nbrs[cur]) <= 2:
                continue                     # a bare chain with two ends: nothing to prune it from
            if length < max(min_length_px, SPUR_WIDTHS * radius[cur]):
                remove.extend(path[:-1])     # the junction itself stays
        if not remove:
            return alive
        for v in set(remove):
            alive[v] = False
            for k in nbrs[v]:
                nbrs[k].pop(v, None)
            nbrs[v] = {}


def _root_on_parent(parent: np.ndarray, pts: np.ndarray, along_px: float, reach_px: float) -> np.ndarray:
    """Where a child branch ``pts`` (past its fork) meets its parent's polyline.

    The branch's start direction, over ``along_px``, is followed back to the
    parent (the first crossing within ``reach_px``): that is where the branch
    would meet the parent's axis. Where it does not cross (the branch leaves
    the parent at a grazing angle), the nearest point of the parent.
    """
    from_start = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    ahead = pts[np.nonzero(from_start <= along_px)[0][-1]] if len(pts) > 1 else pts[0]
    d = pts[0] - ahead                                  # pointing back towards the parent
    n = math.hypot(*d)
    if n > 0:
        d = d / n
        a, e = parent[:-1], np.diff(parent, axis=0)
        # solve pts[0] + s d = a + t e for every parent segment
        det = e[:, 0] * d[1] - e[:, 1] * d[0]
        ok = np.abs(det) > 1e-12
        rel = a - pts[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            s_ = (e[:, 0] * rel[:, 1] - e[:, 1] * rel[:, 0]) / det
            t_ = (d[0] * rel[:, 1] - d[1] * rel[:, 0]) / det
        hit = ok & (s_ >= 0) & (s_ <= reach_px) & (t_ >= 0) & (t_ <= 1)
        if hit.any():
            return pts[0] + d * float(s_[hit].min())
    return nearest_on_polyline(parent, pts[0]).point


def _smooth(pts: np.ndarray) -> np.ndarray:
    if len(pts) < 3:
        return pts
    out = pts.copy()
    out[1:-1] = (pts[:-2] + pts[1:-1] + pts[2:]) / 3.0
    return out


def _trim_end(pts: np.ndarray, trim_px: float, dir_px: float):
    """Cut ``trim_px`` of arc length off the last end of a pixel chain; return it and its end direction.

    Thinning bends the last half-width or so of an end towards a corner of the
    shape (a hook), so that part is cut and the direction is measured over the
    ``dir_px`` before the new end. At most a third of the chain goes.
    """
    seg = np.hypot(*np.diff(pts, axis=0).T)
    from_end = np.r_[np.cumsum(seg[::-1])[::-1], 0.0]           # arc length from each point to the end
    total = float(from_end[0])
    cut = min(trim_px, total / 3.0)
    kept = pts[from_end >= cut]
    if len(kept) < 2:
        kept = pts[[0, -1]]
    rest = from_end[from_end >= cut] - from_end[from_end >= cut][-1]
    back = kept[np.nonzero(rest >= min(dir_px, float(rest[0])))[0][-1]]
    d = kept[-1] - back
    n = math.hypot(*d)
    return kept, (d / n if n > 0 else None)


def _extend(pts: np.ndarray, at_start: bool, mask: np.ndarray, limit_px: float, d) -> np.ndarray:
    """Prolong a polyline end along the unit direction ``d`` to the boundary of ``mask`` (method step 6)."""
    if d is None or limit_px <= 0:
        return pts
    end = pts[0] if at_start else pts[-1]
    H, W = mask.shape
    step = 0.125
    q = end + d * (step * np.arange(1, int(limit_px / step) + 1))[:, None]
    r, c = np.floor(q[:, 1]).astype(np.int64), np.floor(q[:, 0]).astype(np.int64)
    inb = (r >= 0) & (r < H) & (c >= 0) & (c < W)
    ok = inb & mask[np.clip(r, 0, H - 1), np.clip(c, 0, W - 1)]
    n_in = int(np.argmin(ok)) if not ok.all() else len(ok)     # samples inside before the first outside
    if n_in == 0:
        return pts
    # the boundary lies between the last sample inside and the first one outside
    best = np.clip(q[n_in - 1] + d * (step / 2), [0.0, 0.0], [float(W), float(H)])
    return np.vstack([best[None], pts]) if at_start else np.vstack([pts, best[None]])


@dataclass(frozen=True)
class _MedialGraph:
    """The pruned medial axis of a layer's shape as a graph (method steps 1 to 3)."""

    mask: np.ndarray        # (H, W) bool, the shape
    rows: np.ndarray        # (n,) pixel row of each node
    cols: np.ndarray        # (n,) pixel column
    radius: np.ndarray      # (n,) distance to the shape's boundary (local half-width)
    sprite: np.ndarray      # (n,) sprite label
    alive: np.ndarray       # (n,) bool, not removed as a spur
    graph: object           # (n, n) scipy CSR matrix of the surviving edges, both directions


def _medial_graph(alpha, alpha_threshold: float, min_length: float):
    """Shape, sprites, medial axis and spur removal (method steps 1 to 3); None for no skeleton pixel."""
    from scipy import ndimage
    from scipy.sparse import coo_matrix
    from skimage.morphology import skeletonize

    mask = np.asarray(alpha, np.float64) >= alpha_threshold
    labels, nsprites = ndimage.label(mask, structure=np.ones((3, 3), bool))
    if nsprites == 0:
        return None
    skel = skeletonize(mask)
    radius_img = ndimage.distance_transform_edt(mask)
    rows, cols, ei, ej, ew = _graph(skel)
    n = len(rows)
    if n == 0:
        return None
    radius = radius_img[rows, cols]
    alive = _prune_spurs(n, ei, ej, ew, radius, min_length)
    keep = alive[ei] & alive[ej]
    ei, ej, ew = ei[keep], ej[keep], ew[keep]
    G = coo_matrix((np.r_[ew, ew], (np.r_[ei, ej], np.r_[ej, ei])), shape=(n, n)).tocsr()
    return _MedialGraph(mask=mask, rows=rows, cols=cols, radius=radius, sprite=labels[rows, cols], alive=alive,
                        graph=G)


def _sprite_roots(mg: _MedialGraph, root: str) -> list:
    """Per sprite, in label order, the end node furthest towards the ``root`` side (method step 4).

    A sprite whose skeleton is a loop has no end: its node furthest that way. Ties go to the node
    nearest the middle of the skeleton across that side.
    """
    rows, cols, lab = mg.rows, mg.cols, mg.sprite
    key = {"bottom": rows, "top": -rows, "right": cols, "left": -cols}[root].astype(np.float64)
    tie = -np.abs(cols - cols.mean()) if root in ("bottom", "top") else -np.abs(rows - rows.mean())

    def last_per_sprite(cand):
        # per sprite label, the candidate with the largest (key, tie)
        order = cand[np.lexsort((tie[cand], key[cand], lab[cand]))]
        last = np.r_[lab[order][1:] != lab[order][:-1], True]
        return dict(zip(lab[order][last].tolist(), order[last].tolist()))

    degree = np.diff(mg.graph.indptr)
    ends = last_per_sprite(np.nonzero(mg.alive & (degree == 1))[0])
    loops = last_per_sprite(np.nonzero(mg.alive)[0])
    return [ends.get(s, loops[s]) for s in sorted(loops)]


def _shortest_path_tree(mg: _MedialGraph, roots: list) -> tuple:
    """Shortest paths from the roots make the graph a tree (method steps 4 and 5).

    Returns
    -------
    dist : ndarray (n,)
        Path length from the node's root (inf where unreached).
    children : list of list of int
        Per node, its children in the tree, farthest-reaching first.
    best : ndarray (n,) int64
        Per node, the child whose subtree reaches farthest from the root (-1 at a tip).
    """
    from scipy.sparse.csgraph import dijkstra

    n = len(mg.rows)
    dist, pred, _ = dijkstra(mg.graph, directed=False, indices=roots, min_only=True, return_predecessors=True)
    # far[v]: the longest root distance in v's subtree, and the child that reaches it
    reached = np.nonzero(np.isfinite(dist) & mg.alive)[0]
    order = reached[np.argsort(-dist[reached], kind="stable")]
    far = np.where(np.isfinite(dist), dist, -1.0)
    best = np.full(n, -1, np.int64)
    children = [[] for _ in range(n)]
    for v in order.tolist():
        p = int(pred[v])
        if p >= 0:
            children[p].append(v)
            if best[p] < 0 or far[v] > far[p]:
                far[p] = max(far[p], far[v])
                best[p] = v
    return dist, children, best


def _branch_points(mg: _MedialGraph, chain: np.ndarray, parent_points, simplify: float) -> np.ndarray:
    """The polyline of one branch, a chain of nodes root first (method steps 5 and 6).

    Pixel centres, cut at the ends where thinning hooks them, smoothed and simplified, then
    extended to the shape's boundary. A side branch (``parent_points`` given) starts past its fork,
    rooted on its parent's polyline.
    """
    radius = mg.radius
    pts = np.c_[mg.cols[chain] + 0.5, mg.rows[chain] + 0.5].astype(np.float64)
    half = float(np.median(radius[chain]))              # the branch's half-width
    trim, along = 1.5 * half, max(2.0 * half, 3.0)
    pts, d_tip = _trim_end(pts, trim, along)
    d_root = None
    if parent_points is None:
        rev, d_root = _trim_end(pts[::-1], trim, along)
        pts = rev[::-1]
    else:
        # Around a fork the medial axis of the union is not that of either branch (it bridges
        # across the fork): start the child past the fork, rooted on its parent's polyline.
        fork = float(radius[chain[0]])
        from_start = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
        pts = pts[from_start >= min(2.0 * fork, from_start[-1] / 3.0)]
        pts = np.vstack([_root_on_parent(parent_points, pts, along, 4.0 * fork + 3.0), pts])
    pts = simplify_polyline(_smooth(pts), simplify)
    pts = _extend(pts, False, mg.mask, trim + half + 3.0, d_tip)
    pts = _extend(pts, True, mg.mask, trim + half + 3.0, d_root)
    return simplify_polyline(pts, simplify)       # an extension in line with its segment adds no point


def _trace_sprite(mg: _MedialGraph, tree: tuple, r: int, min_length: float, simplify: float, found: list) -> None:
    """Append the skeletons of the sprite rooted at node ``r`` to ``found`` (method step 5).

    From the root, follow the child whose subtree reaches farthest: the main skeleton. Every other
    child starts a side branch, a child skeleton of the branch it leaves; short ones are dropped.
    """
    dist, children, best = tree
    stack = [(r, -1, None)]              # (first node, parent skeleton, junction node)
    while stack:
        start, parent, junction = stack.pop()
        chain = [] if junction is None else [junction]
        v = start
        while v >= 0:
            chain.append(v)
            for c in children[v]:
                if c != best[v]:
                    stack.append((c, len(found), v))
            v = int(best[v])
        chain = np.asarray(chain)
        length = float(dist[chain[-1]] - dist[chain[0]])
        if length < min_length:
            # a short side branch, or a sprite too small for a skeleton; its own side
            # branches (pushed above) are shorter still and are dropped in turn
            stack = [t for t in stack if t[1] != len(found)]
            continue
        pts = _branch_points(mg, chain, found[parent].points if parent >= 0 else None, simplify)
        seg = np.hypot(*np.diff(pts, axis=0).T)
        found.append(FoundSkeleton(points=pts, parent=parent, sprite=int(mg.sprite[r]), length_px=float(seg.sum()),
                                   width_px=float(2.0 * mg.radius[chain].mean())))


def find_skeletons(alpha, *, root: str = "bottom", min_length: float = 8.0, simplify: float = 1.0,
                   alpha_threshold: float = 0.5) -> list:
    """Skeleton trees of every sprite of a layer (see the module docstring for the method).

    Parameters
    ----------
    alpha : ndarray (H, W)
        The layer's alpha, 0..1.
    root : {"bottom", "top", "left", "right"}
        The side of the image the roots face.
    min_length : float
        Pixels; shorter branches are spurs and shorter sprites get no skeleton.
    simplify : float
        Pixels; polylines stay within this distance of the smoothed medial axis.
    alpha_threshold : float
        Texels with at least this alpha make the shape.

    Returns
    -------
    list of FoundSkeleton
        Sprites in label order (row-major by their first texel), each main
        skeleton followed by its side branches; parents come before children.

    Examples
    --------
    >>> a = np.zeros((40, 9)); a[4:36, 3:6] = 1.0
    >>> [s.points.round(1).tolist() for s in find_skeletons(a)]
    [[[4.5, 35.9], [4.5, 3.9]]]
    """
    if root not in ROOT_SIDES:
        raise ValueError(f"root must be one of {ROOT_SIDES}, got {root!r}")
    mg = _medial_graph(alpha, alpha_threshold, min_length)           # steps 1-3
    if mg is None:
        return []
    roots = _sprite_roots(mg, root)                                   # step 4
    if not roots:
        return []
    tree = _shortest_path_tree(mg, roots)                             # steps 4-5
    found: list = []
    for r in roots:
        _trace_sprite(mg, tree, r, min_length, simplify, found)       # steps 5-6
    return found


# ---------------------------------------------------------------------------
# parameters


def kinematics(length_px: float, defaults: dict, fps: float) -> dict:
    """Scene skeleton keys for a skeleton ``length_px`` long, from per-layer ``defaults`` (module docstring)."""
    ratio = max(length_px, 1e-9) / defaults["reference_length"]
    freq = defaults["frequency"] * ratio ** (-defaults["length_exponent"])
    return {
        # within the scene's range: at most 0.45 fps, at least its 1e-3 Hz (a very long found branch)
        "frequency": float(max(min(freq, MAX_FREQ_FRACTION * fps), RIG_RANGES["frequency"][0])),
        "amplitude": float(defaults["amplitude"] * ratio),
        "damping_time": float(defaults["damping_time"]),
        "lean": float(defaults["lean"] * ratio),
        "modes": int(defaults["modes"]),
        "base_excitation": float(defaults["base_excitation"]),
    }






# ---------------------------------------------------------------------------
# writing a scene back (dyntex skeletonize)


def _rel(path, folder: Path) -> str:
    return Path(os.path.relpath(str(path), str(folder))).as_posix()


def scene_document(scene, out_path) -> dict:
    """``scene`` as the TOML document of a scene file (CONTRACT.md form), every skeleton written out.

    Paths are made relative to the folder of ``out_path``; numbers are plain Python ints and floats,
    which tomli-w writes in their shortest form that reads back to the same value.
    """
    folder = Path(out_path).resolve().parent
    bg = scene.background
    if isinstance(bg, Path):
        background = _rel(bg, folder)
    else:
        a = bg[3]
        background = [float(c / a if a > 0 else 0.0) for c in bg[:3]] + [float(a)]   # straight, as written
    w = scene.wind
    layers = []
    for layer in scene.layers:
        ref = _rel(layer.image, folder) + (f"#{layer.subimage}" if layer.subimage is not None else "")
        skeletons = [{"name": s.name, "points": [[float(x), float(y)] for x, y in s.points],
                      "frequency": float(s.freq_hz), "amplitude": float(s.amplitude_px),
                      "damping_time": float(s.damping_time_s), "lean": float(s.lean_px), "modes": int(s.modes),
                      "parent": s.parent, "base_excitation": float(s.base_excitation)} for s in layer.skeletons]
        table = {"name": layer.name, "image": ref, "offset": [float(layer.offset[0]), float(layer.offset[1])]}
        if skeletons:                  # a layer without any reads back without any
            table["skeletons"] = skeletons
        layers.append(table)
    return {
        "scene": {"width": int(scene.width), "height": int(scene.height), "fps": float(scene.fps),
                  "period": float(scene.period_s), "background": background, "seed": int(scene.seed)},
        "wind": {"speed": float(w.speed_px_s), "direction": float(w.direction_deg), "turbulence": float(w.turbulence),
                 "gust_size": float(w.gust_size_px), "strength": float(w.strength)},
        "layers": layers,
    }


def scene_toml(scene, out_path) -> str:
    """The TOML text of ``scene`` with every skeleton written out (CONTRACT.md form).

    Paths are made relative to the folder of ``out_path``. Reading the text
    back with :func:`dyntex_cl.scene.parse.parse_scene` at ``out_path`` gives the same
    scene.
    """
    return toml_text(scene_document(scene, out_path), _header(scene))


def _header(scene) -> str:
    return f"Written by 'dyntex skeletonize' from {scene.path.name}: edit freely."


def write_scene(scene, out_path) -> None:
    """Write :func:`scene_toml` to ``out_path`` (a private temporary, every write checked, fsync,
    rename; removed on failure)."""
    write_scene_file(out_path, scene_document(scene, out_path), _header(scene))


def svg_layers(scene) -> list:
    """(layer name, skeleton dicts in canvas pixels) per layer, for :func:`svgrig.write_svg_rig`."""
    out = []
    for layer in scene.layers:
        off = np.asarray(getattr(layer, "canvas_offset", (0.0, 0.0)), np.float64)
        skels = []
        for s in layer.skeletons:
            skels.append({"name": s.name, "points": np.asarray(s.points, np.float64) + off,
                          "frequency": s.freq_hz, "amplitude": s.amplitude_px, "damping_time": s.damping_time_s,
                          "lean": s.lean_px, "modes": s.modes, "base_excitation": s.base_excitation,
                          "parent": s.parent})
        out.append((layer.name, skels))
    return out
