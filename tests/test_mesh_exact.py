"""The fast mesh-building paths (issue 11) against the plain loops they replaced: equal bit for bit.

Each reference below is the code as it was before it was vectorised (per skeleton, per sprite, per
channel); the fast code must give the same arrays, dtypes included, on random inputs chosen to hit
the edge cases (long skeletons for the pairwise sums, zeros of both signs and NaN for the texel
rule, sprites with zero, one and several skeletons, points on joint-window boundaries).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dyntex_cl.color import visible_texels
from dyntex_cl.mesh import meshes as M
from dyntex_cl.mesh.meshes import JOINT_WINDOW, ROOT_FADE_PX, SkeletonGeometry, skeleton_geometry


def _visible_texels_reference(texture):
    texture = np.asarray(texture)
    mask = texture[..., 0] != 0
    for ch in range(1, texture.shape[-1]):
        mask |= texture[..., ch] != 0
    return mask


@pytest.mark.parametrize("dtype", [np.float32, np.float16, np.float64, np.uint8, np.uint16, np.int32, bool])
@pytest.mark.parametrize("channels", [1, 2, 3, 4, 8])
def test_visible_texels_matches_the_channel_loop(dtype, channels):
    rng = np.random.default_rng(channels)
    values = [1.0, -0.0, 0.0, np.nan, -2.0, 1e-40, np.inf] if np.dtype(dtype).kind == "f" else [0, 1, 7, 0]
    t = np.where(rng.random((13, 17, channels)) < 0.3, rng.choice(values, (13, 17, channels)), 0)
    with np.errstate(all="ignore"):
        t = t.astype(dtype)
    for a in (t, t[:, ::2], t[::-1], t.astype(t.dtype.newbyteorder()), np.asfortranarray(t)):
        got = visible_texels(a)
        assert got.dtype == bool and np.array_equal(got, _visible_texels_reference(a))


def _skeleton_geometry_reference(rig) -> SkeletonGeometry:
    offsets = np.asarray(rig.offsets, np.int64)
    pts = np.asarray(rig.rest_points, np.float64).reshape(-1, 2)
    P, S = len(pts), len(offsets) - 1
    seg_len, half, cum = np.zeros(P), np.zeros(P), np.zeros(P)
    length, fade = np.zeros(S), np.zeros(S)
    for k in range(S):
        a, b = int(offsets[k]), int(offsets[k + 1])
        ls = np.hypot(*np.diff(pts[a:b], axis=0).T)
        seg_len[a:b - 1] = ls
        cum[a + 1:b] = np.cumsum(ls)
        length[k] = ls.sum()
        half[a + 1:b - 1] = JOINT_WINDOW * np.minimum(ls[:-1], ls[1:])
        fade[k] = min(ROOT_FADE_PX, 0.5 * ls[0]) if rig.parent[k] < 0 else 0.0
    return SkeletonGeometry(offsets=offsets, points=pts, seg_len=seg_len, half_window=half, cum=cum,
                            length=length, root_fade_px=fade)


def test_skeleton_geometry_matches_the_per_skeleton_loop():
    rng = np.random.default_rng(5)
    polys = []
    for _ in range(400):          # 2 to 300 points: row sums both below and above numpy's pairwise blocks
        n = int(rng.choice([2, 3, 5, 9, 17, 40, 140, 300]))
        polys.append(rng.normal(0, 1, (n, 2)) * 10 ** rng.uniform(-3, 3))
    offsets = np.r_[0, np.cumsum([len(p) for p in polys])]
    rig = SimpleNamespace(offsets=offsets, rest_points=np.vstack(polys), parent=rng.integers(-1, 5, len(polys)))
    got, ref = skeleton_geometry(rig), _skeleton_geometry_reference(rig)
    for f in ref.__dataclass_fields__:
        a, b = getattr(got, f), getattr(ref, f)
        assert a.dtype == b.dtype and np.array_equal(a, b), f
    empty = SimpleNamespace(offsets=np.zeros(1, np.int64), rest_points=np.zeros((0, 2)), parent=np.zeros(0))
    assert skeleton_geometry(empty).length.shape == (0,)


def _skeleton_sprites_reference(owner, lab, count):
    skel_sprite = np.zeros(count, np.int64)
    lab = lab.astype(np.int64)
    nlab = int(lab.max()) + 1
    keys, counts = np.unique(owner * nlab + lab, return_counts=True)
    k_skel, k_lab = keys // nlab, keys % nlab
    order = np.lexsort((k_lab, -counts, k_skel))
    best = order[np.r_[True, k_skel[order][1:] != k_skel[order][:-1]]]
    skel_sprite[k_skel[best]] = k_lab[best]
    return skel_sprite


@pytest.mark.parametrize("labels", [3, 40, 5000])
def test_skeleton_sprites_dense_and_sparse_counts_match_the_sort(labels):
    rng = np.random.default_rng(labels)
    count = 300
    owner = np.sort(rng.integers(0, count, 4000))
    owner = np.concatenate([np.arange(count), owner])            # every skeleton has its first sample
    owner.sort()
    lab = rng.integers(1, labels + 1, len(owner)).astype(np.int32)   # many ties on few labels
    got = M._skeleton_sprites(owner, lab, count)
    assert got.dtype == np.int64 and np.array_equal(got, _skeleton_sprites_reference(owner, lab, count))


def _blend_owners_reference(rest, sprite, skel_sprite, skeleton_ids, skeleton_points, blend_px):
    V = len(rest)
    bskel = np.full((V, 2), -1, np.int64)
    bweight = np.zeros((V, 2))
    for sp in np.unique(sprite):
        members = np.flatnonzero(skel_sprite == sp)
        verts = np.flatnonzero(sprite == sp)
        if members.size == 0:
            continue
        if members.size == 1:
            bskel[verts, 0] = skeleton_ids[members[0]]
            bweight[verts, 0] = 1.0
            continue
        idx, dist = M._three_nearest(rest[verts], [skeleton_points[m] for m in members])
        w1, w2 = M.blend_weights(dist[:, 0], dist[:, 1], dist[:, 2], blend_px)
        ids = np.asarray(skeleton_ids)[members]
        bskel[verts, 0] = ids[idx[:, 0]]
        second = (idx[:, 1] >= 0) & (w2 > 0)
        bskel[verts[second], 1] = ids[idx[second, 1]]
        bweight[verts, 0] = w1
        bweight[verts[second], 1] = w2[second]
    return bskel, bweight


def test_blend_owners_matches_the_per_sprite_loop():
    rng = np.random.default_rng(2)
    rest = rng.integers(0, 200, (3000, 2)).astype(np.float64)
    sprite = rng.integers(1, 30, len(rest)).astype(np.int32)
    # sprites 1..9 without skeletons, 10..19 with one, 20..29 with two to forty (some over the k-d tree limit)
    skel_sprite = np.concatenate([np.arange(10, 20)] + [np.full(int(rng.integers(2, 41)), s) for s in range(20, 30)])
    rng.shuffle(skel_sprite)
    ids = (np.arange(len(skel_sprite)) * 3 + 7).tolist()
    polys = [rng.uniform(0, 200, (int(rng.integers(2, 6)), 2)) for _ in ids]
    got = M._blend_owners(rest, sprite, skel_sprite, ids, polys, 6.0)
    ref = _blend_owners_reference(rest, sprite, skel_sprite, ids, polys, 6.0)
    for a, b in zip(got, ref):
        assert a.dtype == b.dtype and np.array_equal(a, b)


def test_sprites_of_points_on_texel_grid_is_the_tree_answer():
    """:class:`_Sprites` texel table: centres in row-major order, as np.nonzero gave them."""
    rng = np.random.default_rng(4)
    mask = rng.random((40, 60)) < 0.15
    grid = M._grid(mask, 8, 2)
    sp = M._Sprites(grid)
    ty, tx = np.nonzero(sp.labels)
    assert np.array_equal(sp.centres, np.column_stack([tx + grid.ex0 + 0.5, ty + grid.ey0 + 0.5]))
    assert sp.texel_sprite.dtype == np.int32 and np.array_equal(sp.texel_sprite, sp.labels[ty, tx])
    from scipy.spatial import cKDTree

    p = rng.uniform(-5, 65, (500, 2))
    tree = cKDTree(sp.centres)
    assert np.array_equal(sp.of(p, ((0, 0),)), np.where(
        sp.lookup(p, ((0, 0),)) > 0, sp.lookup(p, ((0, 0),)), sp.texel_sprite[tree.query(p)[1]]))


def test_build_meshes_two_passes_equal_one_layer_at_a_time(tmp_path):
    """build_meshes (k-d trees on a second thread, one bisection for all layers) = build_layer_mesh per layer."""
    from dyntex_cl.demo.painter import write_demo
    from dyntex_cl.io.layered import read_layer
    from dyntex_cl.scene.parse import load_scene
    from dyntex_cl.scene.rig import build_rig

    scene = load_scene(write_demo(tmp_path / "demo", skeletons=60, size=(320, 180), seed=3))
    rig = build_rig(scene)
    textures = [read_layer(layer.image, layer.subimage) for layer in scene.layers]
    together = M.build_meshes(scene, rig, textures)
    geom = skeleton_geometry(rig)
    layer_of = np.asarray(rig.layer[:rig.count])
    for li, (layer, tex) in enumerate(zip(scene.layers, textures)):
        ids = np.flatnonzero(layer_of == li).tolist()
        pts = [np.asarray(scene.skeletons[k].points, np.float64) for k in ids]
        alone = M.build_layer_mesh(li, tex, layer.offset, ids, pts, geom)
        for f in alone.__dataclass_fields__:
            a, b = getattr(together[li], f), getattr(alone, f)
            assert (np.array_equal(a, b) and a.dtype == b.dtype) if isinstance(a, np.ndarray) else a == b, f


def test_resample_polylines_with_empty_and_one_point_polylines_anywhere():
    """Inner samples are placed by position (each after the first points so far): empty polylines
    (no first point) and one-point polylines (no segment) anywhere in the list must not shift them."""
    from dyntex_cl.geometry import resample_polylines

    rng = np.random.default_rng(8)
    polys = [rng.uniform(-20, 80, (int(rng.choice([0, 1, 2, 5])), 2)) for _ in range(60)]
    samples, owner = resample_polylines(polys, 0.5)
    for k, poly in enumerate(polys):
        ref = [poly[:1]]
        for a, b in zip(poly[:-1], poly[1:]):
            n = max(1, int(np.ceil(np.hypot(*(b - a)) / 0.5)))
            ref.append(a + (np.arange(1, n + 1) / n)[:, None] * (b - a))
        ref = np.concatenate(ref)
        assert np.array_equal(samples[owner == k], ref), k
