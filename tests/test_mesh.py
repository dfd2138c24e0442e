"""Layer meshes and skinning bindings (dyntex_cl/mesh.py, METHOD.md section 7): the mesh covers every
non-transparent texel with a transparent margin and never overlaps itself at rest; vertices belong to
the nearest skeleton of their sprite; bindings reproduce the rest positions; ``--with-mesh`` arrays."""

from __future__ import annotations


import numpy as np
import pytest

from conftest import scene_of

from dyntex_cl.geometry import polyline_distance
from dyntex_cl.mesh.meshes import (DEFAULT_BLEND_PX, blend_weights, build_meshes, mesh_arrays,
                                   skeleton_geometry)
from dyntex_cl.scene.rig import build_rig


def make_scene(width, height, layers):
    """``layers``: list of (offset, [polyline, ...] in layer pixels[, [parent name or "", ...]])."""
    return scene_of(width, height, layers)


def disk(h, w, cx, cy, r, rgb=(0.5, 0.3, 0.1)):
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    a = np.clip(r - np.hypot(xx - cx, yy - cy) + 0.5, 0, 1)
    return np.concatenate([np.asarray(rgb) * a[..., None], a[..., None]], axis=-1).astype(np.float32)


def stroke(h, w, poly, width, rgb=(0.2, 0.6, 0.1)):
    """Antialiased polyline of the given width (coverage of pixel centres)."""
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    d = polyline_distance(np.column_stack([xx.ravel(), yy.ravel()]), poly).reshape(h, w)
    a = np.clip(width / 2 - d + 0.5, 0, 1)
    return np.concatenate([np.asarray(rgb) * a[..., None], a[..., None]], axis=-1).astype(np.float32)


def over(*layers):
    out = np.zeros_like(layers[0], np.float64)
    for src in layers:
        out = src + (1 - src[..., 3:4]) * out
    return out.astype(np.float32)


def bilinear(tex, u):
    """float64 bilinear sample at layer positions u (N, 2), zero outside the image."""
    h, w = tex.shape[:2]
    fx, fy = u[:, 0] - 0.5, u[:, 1] - 0.5
    x0, y0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    wx, wy = (fx - x0)[:, None], (fy - y0)[:, None]

    def tap(yy, xx):
        ok = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
        return np.where(ok[:, None], tex[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)], 0.0)

    return ((1 - wy) * ((1 - wx) * tap(y0, x0) + wx * tap(y0, x0 + 1))
            + wy * ((1 - wx) * tap(y0 + 1, x0) + wx * tap(y0 + 1, x0 + 1)))


def cross(o, e, q):
    """z of (e - o) x (q - o), broadcast over leading axes."""
    return (e[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - (e[..., 1] - o[..., 1]) * (q[..., 0] - o[..., 0])


def cover_count(mesh, pts):
    """How many triangles of ``mesh`` contain each point (strictly inside; the points avoid edges)."""
    r = mesh.rest.astype(np.float64)[mesh.triangles]                 # (T, 3, 2)
    count = np.zeros(len(pts), np.int64)
    for k in range(0, len(r), 256):
        t = r[k:k + 256]
        a, b, c = t[:, 0][:, None], t[:, 1][:, None], t[:, 2][:, None]
        p = pts[None]
        inside = (cross(a, b, p) > 0) & (cross(b, c, p) > 0) & (cross(c, a, p) > 0)
        count += inside.sum(axis=0)
    return count


TEXTURES = {
    "blobs": lambda: over(disk(40, 50, 15, 20, 9), disk(40, 50, 33, 18, 6, (0.1, 0.2, 0.9)), disk(40, 50, 40, 33, 2.2)),
    "stem-1px-vertical": lambda: stroke(40, 20, np.array([[9.5, 37.0], [9.5, 3.0]]), 1.0),
    "stem-1px-diagonal": lambda: stroke(30, 30, np.array([[3.0, 27.0], [27.0, 3.0]]), 1.0),
    "1x1": lambda: np.array([[[0.2, 0.1, 0.0, 0.4]]], np.float32),
    "edges-of-image": lambda: np.pad(disk(12, 12, 6, 6, 7), ((0, 0), (0, 0), (0, 0))),   # opaque to the border
}


@pytest.mark.parametrize("name", list(TEXTURES))
@pytest.mark.parametrize("cell_px", [5, 8])
def test_mesh_covers_every_non_transparent_texel_with_a_transparent_margin(name, cell_px):
    tex = TEXTURES[name]()
    scene = make_scene(64, 64, [((0, 0), [])])
    mesh = build_meshes(scene, build_rig(scene), [tex], cell_px=cell_px)[0]
    assert mesh.triangle_count > 0 and mesh.triangles.dtype == np.int32 and mesh.rest.dtype == np.float32
    assert np.array_equal(mesh.rest, np.round(mesh.rest)), "vertices must lie on texel corners"
    r = mesh.rest.astype(np.float64)[mesh.triangles]
    area2 = cross(r[:, 0], r[:, 1], r[:, 2])
    assert np.all(area2 > 0), "every triangle has positive orientation (y down)"
    h, w = tex.shape[:2]
    # Points on a 1/4 px lattice shifted off every grid line and diagonal of the mesh.
    gx, gy = np.meshgrid(np.arange(-5, w + 5, 0.25) + 0.125, np.arange(-5, h + 5, 0.25) + 0.0625)
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    count = cover_count(mesh, pts)
    assert count.max() <= 1, f"{(count > 1).sum()} points covered by more than one triangle at rest"
    value = bilinear(tex.astype(np.float64), pts)
    missed = np.any(value != 0, axis=1) & (count == 0)
    assert not missed.any(), f"{missed.sum()} points with a non-zero sample lie outside the mesh: {pts[missed][:3]}"
    # Margin: the square of half-side margin + 1/2 around every non-transparent texel centre is meshed,
    # so the mesh boundary stays on transparent texels.
    m = mesh.margin_px + 0.5 - 1e-2
    ty, tx = np.nonzero(np.any(tex != 0, axis=-1))
    offs = np.array([(dx, dy) for dx in (-m, 0, m) for dy in (-m, 0, m)])
    probe = (np.column_stack([tx, ty]) + 0.5)[:, None, :] + offs[None]
    probe = probe.reshape(-1, 2) + (0.0013, 0.0007)          # off the grid lines
    inside = cover_count(mesh, probe) == 1
    assert inside.all(), f"{(~inside).sum()} margin points outside the mesh"


def test_fully_transparent_layer_has_an_empty_mesh():
    scene = make_scene(32, 32, [((0, 0), [])])
    mesh = build_meshes(scene, build_rig(scene), [np.zeros((10, 12, 4), np.float32)])[0]
    assert mesh.triangles.shape == (0, 3) and mesh.rest.shape == (0, 2) and mesh.weight.shape == (0, 2)


def three_sprites():
    """Layer with sprite A (one skeleton), sprite B (two crossing skeletons), sprite C (no skeleton),
    a second layer at an offset with a stem and a child twig on one sprite."""
    h, w = 60, 90
    a_poly = np.array([[12.0, 55.0], [12.5, 30.0], [14.0, 8.0]])
    b1 = np.array([[35.0, 55.0], [47.0, 30.0], [60.0, 6.0]])
    b2 = np.array([[60.0, 55.0], [48.0, 31.0], [36.0, 7.0]])
    tex = over(stroke(h, w, a_poly, 5), stroke(h, w, b1, 4), stroke(h, w, b2, 4), disk(h, w, 80, 50, 5))
    stem = np.array([[10.0, 46.0], [10.0, 25.0], [10.5, 5.0]])
    twig = np.array([[10.5, 25.0], [20.0, 18.0], [28.0, 14.0]])
    tex2 = over(stroke(50, 34, stem, 4), stroke(50, 34, twig, 3))
    scene = make_scene(120, 80, [((3, 4), [a_poly, b1, b2]), ((70, 20), [stem, twig], ["", "s1-0"])])
    return scene, [tex, tex2]


def sprite_labels(tex):
    from skimage.measure import label

    return label(np.any(tex != 0, axis=-1), connectivity=2)


def test_vertices_belong_to_the_nearest_skeleton_of_their_sprite():
    scene, textures = three_sprites()
    rig = build_rig(scene)
    meshes = build_meshes(scene, rig, textures)
    m = meshes[0]
    lab = sprite_labels(textures[0])
    ty, tx = np.nonzero(lab)
    centres = np.column_stack([tx, ty]) + 0.5
    polys = [np.asarray(s.points) for s in scene.layers[0].skeletons]
    for v in range(m.vertex_count):
        p = m.rest[v].astype(np.float64)
        dist = np.hypot(*(centres - p).T)
        nearest = np.argmin(dist)
        sprite = lab[ty[nearest], tx[nearest]]
        if np.any((dist - dist[nearest] < 1e-9) & (lab[ty, tx] != sprite)):
            continue                                        # equidistant from two sprites: either is right
        assert m.sprite[v] == sprite, f"vertex {v} at {p}: sprite {m.sprite[v]}, nearest texel's {sprite}"
        sk = [k for k in m.skeleton[v] if k >= 0]
        w = m.weight[v]
        if sprite == lab[50, 80]:                          # sprite C: no skeleton, stays still
            assert sk == [] and np.all(w == 0), f"vertex {v} of the skeleton-less sprite is bound: {sk}"
            continue
        assert abs(w.sum() - 1) < 1e-6, f"vertex {v}: weights {w} do not sum to 1"
        d = np.array([polyline_distance(p[None], q)[0] for q in polys])
        members = [0] if sprite == lab[40, 12] else [1, 2]
        nearest_sk = members[int(np.argmin(d[members]))]
        assert m.skeleton[v, 0] == nearest_sk, f"vertex {v} at {p}: owner {m.skeleton[v, 0]}, nearest {nearest_sk}"
        assert w[0] >= w[1]
        if members == [0]:
            assert sk == [0] and w[0] == 1
        elif abs(d[1] - d[2]) >= DEFAULT_BLEND_PX:
            assert w[0] == 1 and w[1] == 0, f"vertex {v}: blended although {abs(d[1] - d[2]):.2f} px apart"
        else:
            assert set(sk) == {1, 2}, f"vertex {v} near both skeletons ({d[1]:.2f}, {d[2]:.2f} px) binds {sk}"


def frame_reference(P, seg, along):
    """The skinning frame (mesh.py docstring), written out plainly: curve point and unit tangent on
    polyline P at rest arc length ``along`` from the start of segment ``seg``."""
    P = np.asarray(P, np.float64)
    n = len(P) - 1
    lens = [np.hypot(*(P[j + 1] - P[j])) for j in range(n)]
    t = [(P[j + 1] - P[j]) / lens[j] for j in range(n)]
    C = P[seg] + along / lens[seg] * (P[seg + 1] - P[seg])
    h_start = 0.5 * min(lens[seg - 1], lens[seg]) if seg > 0 else 0.0
    h_end = 0.5 * min(lens[seg], lens[seg + 1]) if seg < n - 1 else 0.0
    if seg > 0 and along < h_start:                     # window of the joint at the segment's start
        beta = min(max(0.5 + 0.5 * along / h_start, 0.0), 1.0)
        T = (1 - beta) * t[seg - 1] + beta * t[seg]
    elif seg < n - 1 and along > lens[seg] - h_end:      # window of the joint at its end
        beta = min(max(0.5 * (along - (lens[seg] - h_end)) / h_end, 0.0), 1.0)
        T = (1 - beta) * t[seg] + beta * t[seg + 1]
    else:
        T = t[seg]
    return C, T / np.hypot(*T)


def test_bindings_reproduce_the_rest_positions():
    scene, textures = three_sprites()
    rig = build_rig(scene)
    meshes = build_meshes(scene, rig, textures)
    worst = 0.0
    for m in meshes:
        for v in range(m.vertex_count):
            for k in range(2):
                s = m.skeleton[v, k]
                if s < 0:
                    continue
                P = rig.polyline(s)
                C, T = frame_reference(P, int(m.segment[v, k]), float(m.along_px[v, k]))
                N = np.array([-T[1], T[0]])
                pos = C + float(m.normal_px[v, k]) * N
                worst = max(worst, float(np.abs(pos - (m.rest[v] + np.asarray(m.offset))).max()))
    # along and normal are stored as float32 (relative 6e-8 of ~100 px): 1e-4 px is ample
    assert worst < 1e-4, f"binding reproduces the rest position to {worst:.3g} px / tolerance 1e-4"


def test_blend_weights_are_continuous_where_the_owners_change():
    d1 = np.array([2.0, 2.0, 2.0, 5.0, 1.0])
    d2 = np.array([2.0, 4.0, 9.0, 5.0, 3.0])
    d3 = np.array([np.inf, np.inf, np.inf, 5.0, 3.0])
    w1, w2 = blend_weights(d1, d2, d3, 6.0)
    assert np.allclose(w1 + w2, 1)
    assert w1[0] == w2[0] == 0.5                       # equidistant: even split
    assert w2[2] == 0 and w1[2] == 1                   # more than blend_px apart: single owner
    assert w1[3] == 1 and w2[3] == 0                   # three equidistant (a point): first takes it
    assert w2[4] == 0                                  # second ties with third: its weight is 0, so a swap is seamless
    # A small change of the distances changes the weights a little (smoothstep slope <= 1.5 / blend_px).
    rng = np.random.default_rng(0)
    d = np.sort(rng.uniform(0, 20, (2000, 3)), axis=1)
    e = d + rng.uniform(-1e-3, 1e-3, d.shape)
    e = np.sort(e, axis=1)
    a1, a2 = blend_weights(*d.T, 6.0)
    b1, b2 = blend_weights(*e.T, 6.0)
    assert np.abs(a1 - b1).max() < 5e-3 and np.abs(a2 - b2).max() < 5e-3


def test_skeleton_geometry_windows_and_fades():
    scene, textures = three_sprites()
    rig = build_rig(scene)
    g = skeleton_geometry(rig)
    a, b = rig.offsets[0], rig.offsets[1]
    lens = np.hypot(*np.diff(rig.polyline(0), axis=0).T)
    np.testing.assert_allclose(g.seg_len[a:b - 1], lens)
    np.testing.assert_allclose(g.half_window[a + 1], 0.5 * lens.min())
    assert g.half_window[a] == 0 and g.half_window[b - 1] == 0
    assert g.root_fade_px[0] > 0 and g.root_fade_px[4] == 0      # skeleton 4 (the twig) has a parent


def test_mesh_arrays_split_vertices_per_layer():
    scene, textures = three_sprites()
    meshes = build_meshes(scene, build_rig(scene), textures)
    V = [m.vertex_count for m in meshes]
    verts = np.arange(3 * sum(V) * 2, dtype=np.float32).reshape(3, sum(V), 2)
    arrays = mesh_arrays(meshes, verts)
    assert sorted(arrays) == sorted(f"mesh{i}_{k}" for i in range(2) for k in ("triangles", "rest", "vertices"))
    for i, m in enumerate(meshes):
        tri = arrays[f"mesh{i}_triangles"]
        assert tri.dtype == np.int32 and tri.shape == m.triangles.shape
        assert arrays[f"mesh{i}_rest"].dtype == np.float32 and arrays[f"mesh{i}_rest"].shape == (V[i], 2)
        assert arrays[f"mesh{i}_vertices"].dtype == np.float32
        np.testing.assert_array_equal(arrays[f"mesh{i}_vertices"], verts[:, sum(V[:i]):sum(V[:i + 1])])
    with pytest.raises(ValueError, match="expected"):
        mesh_arrays(meshes, verts[:, 1:])


def _resample_loop_reference(poly, spacing):
    """The per-segment loop that ``geometry.resample_polylines`` vectorises (float64, obviously correct)."""
    poly = np.asarray(poly, np.float64)
    out = [poly[:1]]
    for a, b in zip(poly[:-1], poly[1:]):
        n = max(1, int(np.ceil(np.hypot(*(b - a)) / spacing)))
        out.append(a + (np.arange(1, n + 1) / n)[:, None] * (b - a))
    return np.concatenate(out)


def test_vectorised_helpers_match_their_loop_and_scipy_references_exactly():
    """Mesh building must be bit-identical to the per-item formulation: the batched resampler equals
    the per-segment loop, and the separable square dilation equals scipy's, exactly."""
    from scipy import ndimage

    from dyntex_cl.geometry import resample_polylines
    from dyntex_cl.mesh.meshes import _dilate_square

    rng = np.random.default_rng(7)
    polys = [rng.uniform(-50, 500, (int(rng.integers(2, 7)), 2)) for _ in range(40)] + [np.array([[3.0, 4.0]])]
    for spacing in (0.5, 1.0):
        samples, owner = resample_polylines(polys, spacing)
        for k, poly in enumerate(polys):
            ref = _resample_loop_reference(poly, spacing)
            got = samples[owner == k]
            assert got.shape == ref.shape and np.array_equal(got, ref), \
                f"polyline {k}, spacing {spacing}: max |diff| {np.abs(got - ref).max() if got.shape == ref.shape else 'shape'}"
    for r in (1, 2, 3):
        for shape in ((1, 1), (3, 40), (37, 29)):
            a = rng.random(shape) < 0.05
            ref = ndimage.binary_dilation(a, structure=np.ones((2 * r + 1,) * 2, bool))
            got = _dilate_square(a, r)
            assert np.array_equal(got, ref), f"r={r} shape={shape}: {int((got != ref).sum())} texels differ"


# The bisection of invert_frames and the frame evaluation as they were before they kept frame rows
# between steps and gathered with index arrays: the new ones must agree bit for bit.
from dyntex_cl.mesh import meshes as M  # noqa: E402
from dyntex_cl.mesh.meshes import _CUM, _DX, _DY, _H0, _H1, _LEN, _TX, _TY, _X, _Y  # noqa: E402,F401


def _frame_core_reference(tab, tan, g, seg, nseg, along, row=None):
    """The frame evaluation before index-array gathers (boolean masks), as it was."""
    r = np.take(tab, g, axis=0) if row is None else row
    lrest = r[:, _LEN]
    C = r[:, _X:_Y + 1] + (along / lrest)[:, None] * r[:, _DX:_DY + 1]
    t = r[:, _TX:_TY + 1]
    T = t.copy()
    h0, h1 = r[:, _H0], r[:, _H1]
    start = (seg > 0) & (along < h0)
    if start.any():
        gs = g[start]
        tp = np.take(tan, gs - 1, axis=0)
        beta = np.clip(0.5 + 0.5 * along[start] / h0[start], 0.0, 1.0)[:, None]
        T[start] = M._unit((1 - beta) * tp + beta * t[start])
    end = ~start & (seg < nseg - 1) & (along > lrest - h1)
    if end.any():
        ge = g[end]
        tn = np.take(tan, ge + 1, axis=0)
        beta = np.clip(0.5 * (along[end] - (lrest[end] - h1[end])) / h1[end], 0.0, 1.0)[:, None]
        T[end] = M._unit((1 - beta) * t[end] + beta * tn)
    return C, T


def _invert_frames_reference(geom: SkeletonGeometry, skel, v, iterations: int = 52):
    """The bisection before its frame rows were kept between steps, as it was."""
    skel = np.asarray(skel, np.int64)
    v = np.asarray(v, np.float64).reshape(-1, 2)
    if len(skel) == 0:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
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
    tab, tan = M._frame_table(pts, geom.seg_len[pidx], geom.half_window[pidx], geom.cum[pidx])

    def search(s):
        return np.searchsorted(keys, base_skel + np.clip(s, 0.0, L), side="right") - 1

    def locate(s, gidx):
        seg = np.clip(gidx - first, 0, last_seg)
        g = first + seg
        row = np.take(tab, g, axis=0)
        return g, seg, s - row[:, _CUM], row

    lo = -np.hypot(*(v - pts[first]).T) - 1.0
    hi = L + np.hypot(*(v - pts[last]).T) + 1.0
    # The key search is monotone in s (clip and a rounded addition are), so once lo and hi find the
    # same key, every mid between them does too: search only where they still differ.
    g_lo, g_hi = search(lo), search(hi)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        g_mid = g_lo.copy()
        open_ = np.flatnonzero(g_lo != g_hi)
        g_mid[open_] = np.searchsorted(keys, base_skel[open_] + np.clip(mid[open_], 0.0, L[open_]),
                                       side="right") - 1
        g, seg, along, row = locate(mid, g_mid)
        C, T = _frame_core_reference(tab, tan, g, seg, nseg, along, row)
        pos = np.einsum("ij,ij->i", v - C, T) > 0
        lo = np.where(pos, mid, lo)
        hi = np.where(pos, hi, mid)
        g_lo = np.where(pos, g_mid, g_lo)
        g_hi = np.where(pos, g_hi, g_mid)
    s = 0.5 * (lo + hi)
    g, seg, along, row = locate(s, search(s))
    C, T = _frame_core_reference(tab, tan, g, seg, nseg, along, row)
    normal = (v[:, 0] - C[:, 0]) * -T[:, 1] + (v[:, 1] - C[:, 1]) * T[:, 0]
    return seg, along, normal


def test_invert_frames_matches_the_step_by_step_reference_exactly():
    """Bent polylines (joint windows), points near and far, on both sides and past both ends."""
    from types import SimpleNamespace

    rng = np.random.default_rng(11)
    polys, parent = [], []
    for k in range(60):
        n = int(rng.integers(2, 9))
        heading = np.cumsum(rng.normal(0, 0.9, n - 1)) - np.pi / 2       # bends at every joint
        steps = rng.uniform(1.0, 25.0, n - 1)[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
        root = rng.uniform(0, 400, 2)
        polys.append(np.vstack([root, root + np.cumsum(steps, axis=0)]))
        parent.append(-1 if k % 3 else max(k - 1, -1))
    offsets = np.zeros(len(polys) + 1, np.int64)
    offsets[1:] = np.cumsum([len(p) for p in polys])
    rig = SimpleNamespace(offsets=offsets, rest_points=np.vstack(polys), parent=np.asarray(parent))
    geom = skeleton_geometry(rig)
    skel = rng.integers(0, len(polys), 4000)
    pts = np.vstack(polys)
    near = pts[offsets[skel] + rng.integers(0, 2, len(skel))] + rng.normal(0, 12, (len(skel), 2))
    v = np.where(rng.random((len(skel), 1)) < 0.8, near, rng.uniform(-50, 450, (len(skel), 2)))
    for iterations in (52, 7):
        got = M.invert_frames(geom, skel, v, iterations)
        ref = _invert_frames_reference(geom, skel, v, iterations)
        for name, a, b in zip(("seg", "along", "normal"), got, ref):
            assert a.dtype == b.dtype and np.array_equal(a, b), \
                f"{name}, {iterations} steps: {int((a != b).sum())} of {len(a)} differ"
    C, T = M.frame_at(geom, skel, *got[:2])
    tab = M._frame_table(geom.points, geom.seg_len, geom.half_window, geom.cum)
    g = geom.offsets[skel] + got[0]
    Cr, Tr = _frame_core_reference(*tab, g, got[0], geom.offsets[skel + 1] - geom.offsets[skel] - 1, got[1])
    assert np.array_equal(C, Cr) and np.array_equal(T, Tr)


def test_invert_frames_confined_cases_match_the_reference_on_window_edges():
    """Points whose binding lies on a joint-window edge, a joint, the root or the tip, on straight,
    bent, short and long segments: they leave the general loop late, early or in a different case
    (plain, start window, end window), and must still reproduce the step-by-step bisection."""
    from types import SimpleNamespace

    rng = np.random.default_rng(23)
    polys, parent = [], []
    for k in range(80):
        n = int(rng.integers(2, 12))
        bend = 0.0 if k % 4 == 0 else 0.7                              # some straight: T constant
        heading = np.cumsum(rng.normal(0, bend, n - 1)) + rng.uniform(0, 2 * np.pi)
        steps = (10 ** rng.uniform(-2, 1.7, n - 1))[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
        root = rng.uniform(0, 300, 2)
        polys.append(np.vstack([root, root + np.cumsum(steps, axis=0)]))
        parent.append(-1 if k % 2 else 0)
    offsets = np.zeros(len(polys) + 1, np.int64)
    offsets[1:] = np.cumsum([len(p) for p in polys])
    rig = SimpleNamespace(offsets=offsets, rest_points=np.vstack(polys), parent=np.asarray(parent))
    geom = skeleton_geometry(rig)
    skel = rng.integers(0, len(polys), 6000)
    # arc lengths at window edges (cum +- half window), joints, root, tip, and random
    g = offsets[skel] + rng.integers(0, 1 + np.diff(offsets)[skel] - 1)
    g = np.minimum(g, offsets[skel + 1] - 1)
    pick = rng.integers(0, 5, len(skel))
    s = np.select([pick == 0, pick == 1, pick == 2, pick == 3],
                  [geom.cum[g] + geom.half_window[g], geom.cum[g] - geom.half_window[g], geom.cum[g],
                   rng.uniform(-20, 20, len(skel))], geom.length[skel] * rng.random(len(skel)))
    seg = np.clip(np.searchsorted(geom.cum, s) - 1 - offsets[skel], 0, np.diff(offsets)[skel] - 2)
    along = s - geom.cum[offsets[skel] + seg]
    C, T = M.frame_at(geom, skel, seg, along)
    normal = rng.choice([0.0, 1e-9, -3.0, 12.0, -40.0], len(skel))
    v = C + normal[:, None] * np.column_stack([-T[:, 1], T[:, 0]])
    for iterations in (52, 30, 1):
        got = M.invert_frames(geom, skel, v, iterations)
        ref = _invert_frames_reference(geom, skel, v, iterations)
        for name, a, b in zip(("seg", "along", "normal"), got, ref):
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), \
                f"{name}, {iterations} steps: {int((a != b).sum())} of {len(a)} differ"


def test_the_host_skinning_frame_is_one_frame():
    """skin_frame, the one host copy of skin.cl's frame (the glTF export's joints, frame_at), gives the
    bits of the mesh builder's table-driven evaluation, and a stack of polylines (frames) the bits of
    each polyline alone."""
    from types import SimpleNamespace

    from dyntex_cl.mesh.meshes import skeleton_geometry, skin_frame

    rng = np.random.default_rng(28)
    polys = []
    for k in range(40):
        n = int(rng.integers(2, 9))
        heading = np.cumsum(rng.normal(0, 0.8, n - 1)) + rng.uniform(0, 2 * np.pi)
        steps = (10 ** rng.uniform(-1, 1.5, n - 1))[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
        root = rng.uniform(0, 300, 2)
        polys.append(np.vstack([root, root + np.cumsum(steps, axis=0)]))
    offsets = np.zeros(len(polys) + 1, np.int64)
    offsets[1:] = np.cumsum([len(p) for p in polys])
    rig = SimpleNamespace(offsets=offsets, rest_points=np.vstack(polys), parent=-np.ones(len(polys), np.int64))
    geom = skeleton_geometry(rig)
    skel = rng.integers(0, len(polys), 3000)
    nseg = np.diff(offsets)[skel] - 1
    seg = rng.integers(0, nseg)
    g = offsets[skel] + seg
    # in joint windows at both ends, past them, and outside the segment
    along = geom.seg_len[g] * rng.choice([0.0, 0.01, 0.2, 0.5, 0.8, 0.99, 1.0, -0.1, 1.1], len(skel))
    C, T = skin_frame(geom.points, geom.seg_len, geom.half_window, g, seg, nseg, along)
    tab, tan = M._frame_table(geom.points, geom.seg_len, geom.half_window, geom.cum)
    C2, T2 = M._frame_core(tab, tan, g, seg, nseg, along)
    assert np.array_equal(C, C2) and np.array_equal(T, T2)
    assert np.abs(np.hypot(T[:, 0], T[:, 1]) - 1).max() < 1e-12
    moved = geom.points[None] + rng.normal(0, 2.0, (5,) + geom.points.shape)
    Cs, Ts = skin_frame(moved, geom.seg_len, geom.half_window, g, seg, nseg, along)
    for f in range(len(moved)):
        Cf, Tf = skin_frame(moved[f], geom.seg_len, geom.half_window, g, seg, nseg, along)
        assert np.array_equal(Cs[f], Cf) and np.array_equal(Ts[f], Tf)
