"""Texture morphing end to end (METHOD.md section 7): skeleton polylines -> skinned meshes ->
rasterized frames, against an independent reference (scikit-image's PiecewiseAffineTransform applied
to the exported ``--with-mesh`` arrays), and the properties a viewer sees: an opaque bar swaying hard
shows no hole and keeps its area; awkward layers (1x1, partly outside the frame, fully transparent, a
stem one pixel wide, two crossing skeletons) render sensibly.

Scene helpers come from test_mesh.py and test_skin.py (pytest puts this folder on sys.path)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dyntex_cl.geometry import polyline_distance
from dyntex_cl.mesh.meshes import build_meshes, mesh_arrays
from dyntex_cl.io.layered import load_background
from dyntex_cl.raster.atlas import build_atlas
from dyntex_cl.raster.rasterizer import Rasterizer
from dyntex_cl.raster.reference import composite_reference
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.mesh.skin import Skinner
from test_mesh import make_scene, over, stroke
from test_skin import bend

cl = pytest.importorskip("pyopencl")
transform = pytest.importorskip("skimage.transform")


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


def pipeline(rt, scene, textures, points, encoding="float", cell_px=8):
    """Frames and exported mesh arrays of deformed polylines ``points`` (F, P, 2)."""
    rig = build_rig(scene)
    meshes = build_meshes(scene, rig, textures, cell_px=cell_px)
    sk = Skinner(rt, rig, meshes)
    ra = Rasterizer(rt, scene, build_atlas(scene, textures, meshes, memory_bytes=rt.memory_bytes()), meshes,
                    load_background(scene))
    points = np.ascontiguousarray(points, np.float32)
    F = len(points)
    frames = ra.render(sk.vertices_dev(points), F, encoding)
    arrays = mesh_arrays(meshes, sk.vertices(points))
    return frames, arrays, rig


def skimage_frame(scene, textures, arrays, f):
    """Frame f composited from scratch: each layer warped by scikit-image's piecewise-affine map from
    the exported output-frame vertices to the rest vertices (pixel centres: ours at +0.5, skimage's at
    0), bilinear, transparent outside; then "over" onto the background."""
    out = np.broadcast_to(np.asarray(scene.background, np.float64), (scene.height, scene.width, 4)).copy()
    for i, tex in enumerate(textures):
        rest = arrays[f"mesh{i}_rest"].astype(np.float64)
        if len(rest) == 0:
            continue
        verts = arrays[f"mesh{i}_vertices"][f].astype(np.float64)
        tform = transform.PiecewiseAffineTransform.from_estimate(verts - 0.5, rest - 0.5)
        assert tform, f"layer {i}: {tform}"
        layer = transform.warp(tex.astype(np.float32).astype(np.float16).astype(np.float64), tform,
                               output_shape=(scene.height, scene.width), order=1, mode="constant", cval=0.0,
                               preserve_range=True)
        out = layer + (1.0 - layer[..., 3:4]) * out
    return out


def bar_texture(h, w, x_axis, y_top, y_bottom, width_px, rgb=(0.7, 0.35, 0.1)):
    """A bar with a colour gradient along it and antialiased sides (texture detail to follow)."""
    tex = stroke(h, w, np.array([[x_axis, y_bottom], [x_axis, y_top]]), width_px, rgb)
    yy = np.mgrid[0:h, 0:w][0] + 0.5
    tex[..., 1] *= (0.5 + 0.5 * np.cos(yy / 9.0)).astype(np.float32)
    return tex


def test_rigid_swing_matches_scikit_image_exactly(rt):
    """A two-point skeleton rotates its bar rigidly about the root (the bar starts well above the root,
    so no vertex is in the root's fade): every mesh cell stays a parallelogram and any triangulation of
    it gives the same affine map, so scikit-image must agree to float rounding: the rest position is
    off by < 1e-4 px in float32, times a texture gradient < 1 per px: tolerance 2e-4."""
    tex = bar_texture(110, 40, 20.0, 8.0, 78.0, 7.0)
    root = np.array([20.0, 100.0])
    scene = make_scene(90, 120, [((25, 6), [np.array([root, [20.0, 8.0]])])])
    rig = build_rig(scene)
    frames = []
    for theta in (0.0, 0.35, -0.6):
        c, s = np.cos(theta), np.sin(theta)
        pivot = rig.rest_points[0]
        d = rig.rest_points - pivot
        frames.append(pivot + d @ np.array([[c, s], [-s, c]]))
    out, arrays, _ = pipeline(rt, scene, [tex], np.stack(frames))
    for f in range(3):
        ref = skimage_frame(scene, [tex], arrays, f)
        err = np.abs(out[f] - ref).max()
        assert err < 2e-4, f"frame {f}: max error {err:.3g} / tolerance 2e-4"
    assert np.abs(out[1] - out[0]).max() > 0.5, "the swing should move the bar"


def quad_defect(arrays, i, f):
    """Largest |a + c - b - d| / 2 over the deformed mesh cells: how far the two triangulations of a
    cell (ours, or scikit-image's Delaunay choice) can disagree, in output pixels."""
    rest = arrays[f"mesh{i}_rest"].astype(np.float64)
    v = arrays[f"mesh{i}_vertices"][f].astype(np.float64)
    index = {tuple(p): k for k, p in enumerate(rest)}
    cell = np.diff(np.unique(rest[:, 0]))[0]
    worst = 0.0
    for x, y in rest:
        corners = [(x, y), (x + cell, y), (x + cell, y + cell), (x, y + cell)]
        if all(c in index for c in corners):
            a, b, c, d = (v[index[c]] for c in corners)
            worst = max(worst, float(np.hypot(*(a + c - b - d))) / 2)
    return worst


def test_bent_bar_matches_scikit_image_within_the_triangulation_defect(rt):
    """A smooth bend: cells are no longer parallelograms, and scikit-image triangulates them its own
    way (Delaunay). The two piecewise-affine maps then differ by at most the cell defect
    |a + c - b - d| / 2 in position, so the frames differ by at most that times the texture gradient
    (antialiased sides: 1 per px), with 10% for the map's stretch, plus 1e-3."""
    tex = bar_texture(110, 40, 20.0, 8.0, 100.0, 7.0)
    poly = np.column_stack([np.full(9, 20.0), np.linspace(100.0, 8.0, 9)])
    scene = make_scene(100, 120, [((30, 6), [poly])])
    rig = build_rig(scene)
    points = np.stack([bend(rig, [a]) for a in (0.25, -0.4)])
    out, arrays, _ = pipeline(rt, scene, [tex], points, cell_px=6)
    for f in range(2):
        ref = skimage_frame(scene, [tex], arrays, f)
        tol = 1.1 * quad_defect(arrays, 0, f) + 1e-3
        err = np.abs(out[f] - ref)
        assert err.max() < tol, f"frame {f}: max error {err.max():.3g} / tolerance {tol:.3g}"
        assert err.mean() < 0.05 * tol, f"frame {f}: mean error {err.mean():.3g} / {0.05 * tol:.3g}"


def test_opaque_bar_swaying_hard_has_no_hole_and_keeps_its_area(rt):
    """Frames of a sway up to the tip bending past horizontal: inside the deformed bar (1.5 px from its
    sides and ends) alpha is 1, outside it 0, and the total alpha stays within 1% of the rest area
    (a length-preserving bend keeps a band's area; the 1% covers the piecewise-linear mesh)."""
    half_w, length = 5, 150
    h, w = length + 20, 40
    tex = np.zeros((h, w, 4), np.float32)
    tex[10:10 + length, 20 - half_w:20 + half_w] = (0.2, 0.5, 0.1, 1.0)
    poly = np.column_stack([np.full(11, 20.0), np.linspace(10.0 + length, 10.0, 11)])
    scene = make_scene(260, 200, [((110, 25), [poly])])
    rig = build_rig(scene)
    angles = (0.0, 0.6, -1.2, 1.9, -2.4)
    points = np.stack([bend(rig, [a]) for a in angles])
    out, _, _ = pipeline(rt, scene, [tex], points)
    rest_area = float(out[0, ..., 3].sum())
    assert abs(rest_area - 2 * half_w * length) < 1e-3
    yy, xx = np.mgrid[0:scene.height, 0:scene.width] + 0.5
    centres = np.column_stack([xx.ravel(), yy.ravel()])
    for f, a in enumerate(angles):
        alpha = out[f, ..., 3]
        area = float(alpha.sum())
        assert abs(area / rest_area - 1) < 0.01, f"angle {a}: area {area:.1f} vs {rest_area:.1f}"
        axis = points[f]
        d = polyline_distance(centres, axis).reshape(alpha.shape)
        # distance along the axis from each end, to keep 1.5 px off the bar's ends
        root, tip = axis[0], axis[-1]
        t_root = ((centres - root) @ (axis[1] - root) / np.hypot(*(axis[1] - root))).reshape(alpha.shape)
        t_tip = ((centres - tip) @ (axis[-2] - tip) / np.hypot(*(axis[-2] - tip))).reshape(alpha.shape)
        inside = (d < half_w - 1.5) & (t_root > 1.5) & (t_tip > 1.5)
        outside = d > half_w + 1.5
        holes = inside & (alpha < 0.999)
        assert not holes.any(), f"angle {a}: {holes.sum()} pixels inside the bar with alpha < 1 " \
                                f"(min {alpha[inside].min():.3f}) at {np.argwhere(holes)[:3].tolist()}"
        spill = outside & (alpha > 0)
        assert not spill.any(), f"angle {a}: {spill.sum()} pixels outside the bar are not transparent"


def test_awkward_layers(rt):
    """One scene with a fully transparent layer (with a skeleton), a 1x1 layer, a layer partly outside
    the frame whose stem sways, a stem one pixel wide and two crossing skeletons on one sprite.
    At rest it reproduces the still composite; deformed, the frames are finite, the thin stem stays
    one connected line and the crossing sprite stays in one piece with its area."""
    from skimage.measure import label

    thin = np.array([[8.0, 58.0], [8.0, 30.0], [8.5, 4.0]])
    cross_a = np.array([[6.0, 44.0], [18.0, 24.0], [30.0, 4.0]])
    cross_b = np.array([[30.0, 44.0], [18.0, 25.0], [6.0, 5.0]])
    edge_stem = np.array([[10.0, 38.0], [10.0, 20.0], [10.0, 3.0]])
    textures = [np.zeros((20, 20, 4), np.float32),
                np.array([[[0.4, 0.1, 0.1, 1.0]]], np.float32),
                stroke(40, 20, edge_stem, 5),
                stroke(62, 16, thin, 1.0, (0.8, 0.8, 0.2)),
                over(stroke(48, 36, cross_a, 4), stroke(48, 36, cross_b, 4, (0.1, 0.3, 0.9)))]
    layers = [((10, 10), [np.array([[5.0, 15.0], [5.0, 2.0]])]), ((50, 40), []), ((-6, 30), [edge_stem]),
              ((60, 4), [thin]), ((22, 20), [cross_a, cross_b])]
    scene = make_scene(90, 72, layers)
    scene = dataclasses.replace(scene, background=(0.05, 0.1, 0.2, 1.0))
    rig = build_rig(scene)
    rng = np.random.default_rng(3)
    points = np.stack([rig.rest_points, bend(rig, rng.uniform(-0.8, 0.8, rig.count)),
                       bend(rig, rng.uniform(-0.8, 0.8, rig.count))])
    out, arrays, _ = pipeline(rt, scene, textures, points)
    assert arrays["mesh0_triangles"].shape == (0, 3) and arrays["mesh0_vertices"].shape == (3, 0, 2)
    ref = composite_reference(scene, [t.astype(np.float64) for t in textures])   # float4 textures: exact
    err = np.abs(out[0] - ref).max()
    assert err < 1e-5, f"rest frame: max error {err:.3g} / tolerance 1e-5"
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out[1:, 40, 50], out[:1, 40, 50].repeat(2, axis=0))   # the 1x1 layer stays
    def layer_points(li, f):
        """The deformed points of layer li's skeletons in frame f (they are contiguous in the rig)."""
        ks = np.flatnonzero(rig.layer == li)
        return points[f:f + 1, rig.offsets[ks[0]]:rig.offsets[ks[-1] + 1]]

    for f in (1, 2):
        # each layer alone, over transparency: the thin stem stays one line, the crossing one piece
        for li, what in ((3, "the 1 px stem"), (4, "the crossing sprite")):
            alone, _, _ = pipeline(rt, make_scene(90, 72, [layers[li]]), [textures[li]], layer_points(li, f))
            a = alone[0, ..., 3]
            pieces = label(a > 0.1, connectivity=2).max()
            assert pieces == 1, f"frame {f}: {what} is in {pieces} pieces"
            ratio = a.sum() / textures[li][..., 3].sum()
            assert abs(ratio - 1) < 0.05, f"frame {f}: {what} has {ratio:.3f} of its area"
