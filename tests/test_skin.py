"""The skinning kernel (dyntex_cl/mesh/skin.cl, METHOD.md section 7) against a plain float64 reference, and
its guarantees: an undeformed pose returns the rest vertices bit for bit, vertices no skeleton owns and
the ground below a root stay still, and a hard sway neither folds nor tears the mesh.

Scene helpers come from test_mesh.py (pytest puts this folder on sys.path)."""

from __future__ import annotations

import numpy as np
import pytest

from dyntex_cl.mesh.meshes import ROOT_FADE_PX, build_meshes
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.device.arrays import empty
from dyntex_cl.mesh.skin import Skinner
from test_mesh import disk, make_scene, over, stroke, three_sprites

cl = pytest.importorskip("pyopencl")


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


def bend(rig, angles_rad):
    """Deformed polylines: segment j of skeleton s turns by angles_rad[s] * (j + 1/2) / n about its
    start, chained from the root, so segment lengths are kept (METHOD.md section 6's way)."""
    out = np.asarray(rig.rest_points, np.float64).copy()
    for s in range(rig.count):
        a, b = rig.offsets[s], rig.offsets[s + 1]
        p = rig.rest_points[a:b]
        d = np.diff(p, axis=0)
        n = len(d)
        q = [p[0]]
        for j in range(n):
            th = angles_rad[s] * (j + 0.5) / n
            c, si = np.cos(th), np.sin(th)
            q.append(q[-1] + (c * d[j, 0] - si * d[j, 1], si * d[j, 0] + c * d[j, 1]))
        out[a:b] = q
    return out


def frame_on(P, lens, seg, along):
    """Curve point and unit normal of the skinning frame on polyline P (deformed or rest), with the rest
    segment lengths ``lens`` placing ``along`` and sizing the joint windows (half the shorter segment)."""
    P = np.asarray(P, np.float64)
    n = len(P) - 1
    t = [(P[j + 1] - P[j]) / np.hypot(*(P[j + 1] - P[j])) for j in range(n)]
    C = P[seg] + along / lens[seg] * (P[seg + 1] - P[seg])
    h_start = 0.5 * min(lens[seg - 1], lens[seg]) if seg > 0 else 0.0
    h_end = 0.5 * min(lens[seg], lens[seg + 1]) if seg < n - 1 else 0.0
    if seg > 0 and along < h_start:
        beta = min(max(0.5 + 0.5 * along / h_start, 0.0), 1.0)
        T = (1 - beta) * t[seg - 1] + beta * t[seg]
    elif seg < n - 1 and along > lens[seg] - h_end:
        beta = min(max(0.5 * (along - (lens[seg] - h_end)) / h_end, 0.0), 1.0)
        T = (1 - beta) * t[seg] + beta * t[seg + 1]
    else:
        T = t[seg]
    T = T / np.hypot(*T)
    return C, np.array([-T[1], T[0]])


def skin_reference(rig, meshes, points):
    """float64, one vertex at a time: v + sum_k w_k [(C'_k - C_k) + d_k (N'_k - N_k)], the displacement
    fading linearly to 0 over min(ROOT_FADE_PX, l_0 / 2) below the root of a skeleton without parent."""
    out = []
    for m in meshes:
        for v in range(m.vertex_count):
            p = m.rest[v].astype(np.float64) + np.asarray(m.offset)
            disp = np.zeros(2)
            for k in range(2):
                s = int(m.skeleton[v, k])
                if s < 0:
                    continue
                a, b = rig.offsets[s], rig.offsets[s + 1]
                rest = rig.rest_points[a:b]
                lens = np.hypot(*np.diff(rest, axis=0).T)
                seg, al, d = int(m.segment[v, k]), float(m.along_px[v, k]), float(m.normal_px[v, k])
                C0, N0 = frame_on(rest, lens, seg, al)
                C1, N1 = frame_on(points[a:b], lens, seg, al)
                dk = (C1 - C0) + d * (N1 - N0)
                if seg == 0 and al < 0 and rig.parent[s] < 0:
                    dk *= np.clip(1 + al / min(ROOT_FADE_PX, 0.5 * lens[0]), 0, 1)
                disp += float(m.weight[v, k]) * dk
            out.append(p + disp)
    return np.array(out)


def test_skinning_matches_the_float64_reference(rt):
    """Three frames of different bends, crossing skeletons, a child skeleton. float32 evaluates
    differences of positions of ~100 px (ulp 8e-6) and normals scaled by offsets of ~20 px:
    tolerance 1e-4 px."""
    scene, textures = three_sprites()
    rig = build_rig(scene)
    meshes = build_meshes(scene, rig, textures)
    sk = Skinner(rt, rig, meshes)
    rng = np.random.default_rng(0)
    frames = np.stack([bend(rig, rng.uniform(-0.9, 0.9, rig.count)) for _ in range(3)])
    out = empty(rt, (3, sk.vertex_count, 2), np.float32, fill=np.nan)   # an unwritten vertex fails
    got = sk.vertices_dev(frames.astype(np.float32), out=out).get()
    for f in range(3):
        ref = skin_reference(rig, meshes, frames[f])
        err = np.abs(got[f] - ref).max()
        assert err < 1e-4, f"frame {f}: max error {err:.3g} px / tolerance 1e-4"
    moved = np.abs(got[0] - sk.vertex_rest).max()
    assert moved > 5, f"the bend moved vertices by only {moved:.3g} px"


def test_rest_pose_returns_the_rest_vertices_exactly(rt):
    scene, textures = three_sprites()
    rig = build_rig(scene)
    sk = Skinner(rt, rig, build_meshes(scene, rig, textures))
    pts = np.repeat(rig.rest_points.astype(np.float32)[None], 2, axis=0)
    got = sk.vertices(pts)
    assert got.dtype == np.float32 and got.shape == (2, sk.vertex_count, 2)
    np.testing.assert_array_equal(got[0], sk.vertex_rest)
    np.testing.assert_array_equal(got[1], sk.vertex_rest)


def ground_scene():
    """A stem rooted in a mound of ground painted on the same sprite, and a stone without skeleton."""
    h, w = 80, 60
    stem = np.array([[30.0, 50.0], [30.0, 30.0], [31.0, 12.0], [33.0, 4.0]])
    tex = over(stroke(h, w, stem, 5), disk(h, w, 30, 62, 14, (0.3, 0.2, 0.1)), disk(h, w, 8, 70, 4, (0.5, 0.5, 0.5)))
    return make_scene(80, 90, [((5, 3), [stem])]), [tex]


def test_ground_below_the_root_and_unowned_vertices_stay_still(rt):
    scene, textures = ground_scene()
    rig = build_rig(scene)
    meshes = build_meshes(scene, rig, textures)
    m = meshes[0]
    sk = Skinner(rt, rig, meshes)
    got = sk.vertices(bend(rig, [0.8]).astype(np.float32)[None])[0]
    fade = min(ROOT_FADE_PX, 0.5 * np.hypot(*np.diff(rig.polyline(0), axis=0).T)[0])
    below = (m.skeleton[:, 0] == 0) & (m.segment[:, 0] == 0) & (m.along_px[:, 0] <= -fade)
    unowned = m.weight.sum(axis=1) == 0
    assert below.sum() > 5 and unowned.sum() > 3, "the scene should have ground and a stone"
    np.testing.assert_array_equal(got[below], sk.vertex_rest[below])
    np.testing.assert_array_equal(got[unowned], sk.vertex_rest[unowned])
    top = m.along_px[:, 0] + (m.segment[:, 0] > 0) * 100 > 30
    assert np.abs(got[top] - sk.vertex_rest[top]).max() > 10, "the stem's upper part should sway"


def bar_scene(height=140, width_px=8, points=9):
    """An opaque bar with a straight skeleton along its axis, rooted at the bottom."""
    h, w = height + 20, 40
    tex = np.zeros((h, w, 4), np.float32)
    x0 = 20 - width_px // 2
    tex[10:10 + height, x0:x0 + width_px] = (0.6, 0.3, 0.1, 1.0)
    poly = np.column_stack([np.full(points, 20.0), np.linspace(10 + height - 0.5, 10.5, points)])
    return make_scene(200, 200, [((80, 20), [poly])]), [tex]


@pytest.mark.parametrize("angle", [-1.6, -0.9, 0.5, 1.2, 1.8])
def test_hard_sway_neither_folds_nor_tears(rt, angle):
    """Every triangle keeps its orientation and no edge stretches or shrinks by more than 2x, however
    hard the bar sways (1.8 rad: the tip bends past horizontal)."""
    scene, textures = bar_scene()
    rig = build_rig(scene)
    meshes = build_meshes(scene, rig, textures)
    m = meshes[0]
    sk = Skinner(rt, rig, meshes)
    got = sk.vertices(bend(rig, [angle]).astype(np.float32)[None])[0].astype(np.float64)
    r = m.rest.astype(np.float64)
    for name, pos in (("rest", r), ("deformed", got)):
        p = pos[m.triangles]
        area2 = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                 - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0]))
        assert np.all(area2 > 0), f"{name}: {(area2 <= 0).sum()} triangles folded at angle {angle}"
    edges = np.concatenate([m.triangles[:, [0, 1]], m.triangles[:, [1, 2]], m.triangles[:, [2, 0]]])
    ratio = np.hypot(*(got[edges[:, 0]] - got[edges[:, 1]]).T) / np.hypot(*(r[edges[:, 0]] - r[edges[:, 1]]).T)
    assert 0.5 < ratio.min() and ratio.max() < 2.0, f"edge length ratios {ratio.min():.2f} .. {ratio.max():.2f}"


def test_points_buffer_size_is_checked(rt):
    scene, textures = bar_scene()
    rig = build_rig(scene)
    sk = Skinner(rt, rig, build_meshes(scene, rig, textures))
    small = empty(rt, (2, 1, 2), np.float32)
    with pytest.raises(ValueError, match=r"points is float32\(2, 1, 2\); expected float32\(2, "):
        sk.vertices_dev(small)
    with pytest.raises(ValueError, match="expected"):
        sk.vertices_dev(np.zeros((1, 3, 2), np.float32))
    with pytest.raises(ValueError, match="out is"):
        sk.vertices_dev(np.repeat(rig.rest_points[None], 2, 0), out=empty(rt, (1, sk.vertex_count, 2), np.float32))
