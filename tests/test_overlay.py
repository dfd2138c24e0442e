"""Rig overlay (issue 6): skeletons, roots and mesh edges land on the pixels they pass through, in
the colours documented, over both frame encodings; `dyntex render --overlay` draws them on frames.

Reference colours are computed here from the "over" operator on straight sRGB bytes (uint8
frames) or on premultiplied linear floats (EXR frames); uint8 results are exact up to the final
rounding (<= 1 code), floats to float32 rounding (1e-6).
"""

from __future__ import annotations

import numpy as np
import pytest

from dyntex_cl.io.images import read_image, srgb_to_linear
from dyntex_cl.commands.overlay import (DEPTH_RGB, MESH_ALPHA, MESH_RGB, ROOT_RGB, draw_overlay, mesh_edges,
                               skeleton_depths)

from conftest import run_cli


def test_mesh_edges_are_unique_undirected_pairs():
    tri = np.array([[0, 1, 2], [2, 1, 3]])
    assert mesh_edges(tri).tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]]
    assert mesh_edges(np.zeros((0, 3), np.int32)).shape == (0, 2)


def _scene_arrays():
    # skeleton 0: vertical, root (10.5, 28.5); skeleton 1 (child): horizontal from (10.5, 15.5)
    points = np.array([[10.5, 28.5], [10.5, 4.5], [10.5, 15.5], [25.5, 15.5]])
    offsets = np.array([0, 2, 4])
    depth = np.array([0, 1])
    vertices = np.array([[30.0, 2.0], [38.0, 2.0], [30.0, 10.0]])
    edges = np.array([[0, 1], [0, 2], [1, 2]])
    return points, offsets, depth, vertices, edges


def test_overlay_on_uint8_frames():
    img = np.zeros((32, 40, 4), np.uint8)
    img[..., :3], img[..., 3] = (10, 20, 30), 255
    points, offsets, depth, vertices, edges = _scene_arrays()
    draw_overlay(img, points, offsets, depth, vertices, edges)
    assert tuple(img[20, 10]) == (*DEPTH_RGB[0], 255), "root skeleton line, depth colour 0"
    assert tuple(img[15, 20]) == (*DEPTH_RGB[1], 255), "child skeleton line, depth colour 1"
    assert tuple(img[28, 10]) == (*ROOT_RGB, 255) and tuple(img[28, 13]) == (*ROOT_RGB, 255), "root dot, radius 3.5"
    assert tuple(img[15, 12]) == (*ROOT_RGB, 255) and tuple(img[15, 13]) != (*ROOT_RGB, 255), "child root, radius 2.5"
    # a mesh edge pixel, "over" an opaque background: straight sRGB mix
    ref = np.round(np.array(MESH_RGB) * MESH_ALPHA + np.array([10, 20, 30]) * (1 - MESH_ALPHA))
    assert np.abs(img[2, 34, :3].astype(int) - ref).max() <= 1 and img[2, 34, 3] == 255
    assert tuple(img[25, 35]) == (10, 20, 30, 255), "pixels away from the rig are untouched"


def test_overlay_on_transparent_float_frames():
    img = np.zeros((32, 40, 4), np.float32)
    points, offsets, depth, vertices, edges = _scene_arrays()
    draw_overlay(img, points, offsets, depth, vertices, edges)
    lin = srgb_to_linear(np.array(DEPTH_RGB[0]) / 255.0)
    assert np.allclose(img[20, 10], [*lin, 1.0], atol=1e-6), img[20, 10]
    mesh = srgb_to_linear(np.array(MESH_RGB) / 255.0) * MESH_ALPHA
    assert np.allclose(img[2, 34], [*mesh, MESH_ALPHA], atol=1e-6), "premultiplied over transparent"
    assert not img[25, 35].any()


def test_skeleton_depths_from_the_rig_levels():
    class FakeRig:
        count = 4
        levels = (np.array([0, 3]), np.array([1]), np.array([2]))

    assert skeleton_depths(FakeRig).tolist() == [0, 1, 2, 0]


def test_render_overlay_draws_the_rig_on_frames(tiny_scene, tmp_path):
    out = tmp_path / "out"
    run_cli("render", tiny_scene, "-o", out / "o.####.png", "--frames", "0-1", "--overlay", "--quiet", check=True)
    run_cli("render", tiny_scene, "-o", out / "p.####.png", "--frames", "0-1", "--quiet", check=True)
    for f in (0, 1):
        o = np.round(read_image(out / f"o.{f:04d}.png")[..., :3] ** (1 / 2.2) * 255)   # rough, for "differs"
        p = np.round(read_image(out / f"p.{f:04d}.png")[..., :3] ** (1 / 2.2) * 255)
        assert (np.abs(o - p).max(axis=-1) > 2).sum() > 50, "the overlay changes the frame"
    # the root of stem-a (back layer, no offset) does not move: the root dot sits on it in every frame
    from dyntex_cl.io.images import srgb_to_linear as dec

    got = read_image(out / "o.0001.png")[61, 20, :3]
    assert np.allclose(got, dec(np.array(ROOT_RGB) / 255.0), atol=2e-3), got


def test_overlay_refuses_loop_files(tiny_scene, tmp_path):
    p = run_cli("render", tiny_scene, "-o", tmp_path / "loop.mp4", "--overlay")
    assert p.returncode == 2 and "--overlay" in p.stderr
    assert not (tmp_path / "loop.mp4").exists()


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_points_outside_the_frame_are_clipped(dtype):
    img = np.zeros((8, 8, 4), dtype)
    pts = np.array([[-50.0, 4.0], [60.0, 4.0]])
    draw_overlay(img, pts, np.array([0, 2]), np.array([0]), np.array([[-1e6, -1e6], [1e6, 1e6]]), np.array([[0, 1]]))
    assert img[4, :, 3].min() > 0, "the visible part of the line is drawn"
