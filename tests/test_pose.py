"""The pose kernel (dyntex_cl/pose/pose.cl): modal coordinates -> polylines, against a float64 NumPy pose."""

from pathlib import Path

import numpy as np
import pyopencl as cl
import pytest

from dyntex_cl.dynamics import mechanics
from dyntex_cl.device.arrays import to_device
from dyntex_cl.pose.pose import Poser
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.scene.parse import parse_scene

EPS32 = 2.0 ** -24

SCENE = """
[scene]
width = 1000
height = 800
fps = 30
period = 2.0
[[layers]]
image = "a.png"
offset = [10, 20]
[[layers.skeletons]]
name = "trunk"
points = [[300, 760], [305, 600], [300, 450], [310, 300], [320, 150]]
frequency = 0.5
modes = 4
[[layers.skeletons]]
name = "branch"
points = [[306, 520], [380, 470], [460, 440]]
frequency = 1.0
modes = 3
parent = "trunk"
[[layers.skeletons]]
name = "twig"
points = [[420, 455], [450, 400]]
frequency = 2.0
modes = 2
parent = "branch"
[[layers.skeletons]]
name = "blade"
points = [[700, 760], [690, 700], [700, 640]]
frequency = 1.5
modes = 1
[[layers.skeletons]]
name = "stem"
points = [[850, 760], [850, 700], [850, 520]]
frequency = 1.5
modes = 3
"""


@pytest.fixture(scope="module")
def setup():
    rt = Runtime.get()
    rig = build_rig(parse_scene(SCENE, Path("/tmp/pose/scene.toml"), check_images=False))
    return rt, rig, Poser(rt, rig, 4)


def pose_reference(rig, modal, r_max=4):
    """float64: rotate each segment by atan(secant slope), chain, then ride on the parent."""
    slopes = mechanics.segment_slopes(rig, r_max)
    F = modal.shape[0]
    pts = np.zeros((F, rig.point_count, 2))
    rot = np.zeros((F, rig.point_count))                      # world angle of each segment
    for lv in rig.levels:
        for s in lv:
            o, e = rig.offsets[s], rig.offsets[s + 1]
            rest = rig.rest_points[o:e]
            for f in range(F):
                theta = np.arctan(slopes[o:e - 1] @ modal[f, s])
                seg = rest[1:] - rest[:-1]
                c, sn = np.cos(theta), np.sin(theta)
                turned = np.stack([c * seg[:, 0] - sn * seg[:, 1], sn * seg[:, 0] + c * seg[:, 1]], -1)
                local = rest[0] + np.concatenate([[[0.0, 0.0]], np.cumsum(turned, 0)])
                dth = 0.0
                if rig.parent[s] >= 0:
                    p = rig.parent[s]
                    j = rig.offsets[p] + rig.attach_segment[s]
                    t = rig.attach_t[s]
                    A = rig.rest_points[j] + t * (rig.rest_points[j + 1] - rig.rest_points[j])
                    A_def = pts[f, j] + t * (pts[f, j + 1] - pts[f, j])
                    dth = rot[f, j]
                    cc, ss = np.cos(dth), np.sin(dth)
                    rel = local - A
                    local = A_def + np.stack([cc * rel[:, 0] - ss * rel[:, 1], ss * rel[:, 0] + cc * rel[:, 1]], -1)
                pts[f, o:e] = local
                rot[f, o:e - 1] = theta + dth
                rot[f, e - 1] = dth
    return pts


def nan_prefilled_pose(setup, modal, frame_row):
    """Pose into arrays pre-filled with NaN (so an unwritten point fails the comparison)."""
    rt, rig, poser = setup
    pts, rot = poser.pose(to_device(rt, modal, np.float32), frame_row, fill=np.nan)
    return pts.get(), rot.get()


def random_modal(rig, n, scale, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, rig.count, 4)) * scale * np.array([1.0, 0.3, 0.1, 0.05])
    q[:, np.arange(4)[None, :] >= rig.modes[:, None]] = 0.0           # 0 past a skeleton's modes
    return q


def test_pose_matches_the_float64_reference(setup):
    rt, rig, poser = setup
    modal = random_modal(rig, 6, 40.0)          # large deflections: tens of pixels, slopes up to ~0.5
    rows = np.array([0, 3, 5, 1, 1, 2, 4])      # reordered and repeated rows
    got, rot = nan_prefilled_pose(setup, modal.astype(np.float32), rows)
    ref = pose_reference(rig, modal.astype(np.float32).astype(np.float64)[rows])
    assert not np.isnan(got).any() and not np.isnan(rot).any()
    # float32: each chained segment adds a few roundings of coordinates up to |p| (~1000 px)
    tol = 64 * EPS32 * np.abs(ref).max() * 4
    err = np.abs(got - ref).max()
    assert err < tol, f"max error {err:.3g} px / tol {tol:.3g} px"
    assert np.abs(got - rig.rest_points).max() > 5.0, "the test deflects the skeletons"


def test_rest_pose_is_exact(setup):
    rt, rig, _ = setup
    got, rot = nan_prefilled_pose(setup, np.zeros((3, rig.count, 4), np.float32), [0, 1, 2])
    assert np.array_equal(got, np.broadcast_to(rig.rest_points.astype(np.float32), got.shape))
    assert not np.any(rot)


def test_segment_lengths_are_preserved(setup):
    rt, rig, _ = setup
    modal = random_modal(rig, 4, 150.0, seed=3)      # very large: slopes beyond 1
    got, _ = nan_prefilled_pose(setup, modal, np.arange(4))
    for s in range(rig.count):
        o, e = rig.offsets[s], rig.offsets[s + 1]
        rest_len = np.hypot(*np.diff(rig.rest_points[o:e], axis=0).T)
        lens = np.hypot(*np.diff(got[:, o:e].astype(np.float64), axis=1).transpose(2, 0, 1))
        tol = 32 * EPS32 * 1000.0
        err = np.abs(lens - rest_len).max()
        assert err < tol, f"{rig.names[s]}: length change {err:.3g} px / tol {tol:.3g} px"


def test_small_deflection_reproduces_eq1_and_sign(setup):
    """For small q the tip moves by sum_r V_r(1) q_r along the normal (+x for an upward stem)."""
    rt, rig, _ = setup
    s = rig.names.index("stem")
    modal = np.zeros((1, rig.count, 4), np.float32)
    modal[0, s, :3] = [0.5, 0.2, -0.1]
    got, _ = nan_prefilled_pose(setup, modal, [0])
    o, e = rig.offsets[s], rig.offsets[s + 1]
    disp = got[0, e - 1].astype(np.float64) - rig.rest_points[e - 1]
    chord = rig.rest_points[e - 1] - rig.rest_points[o]
    normal = np.array([-chord[1], chord[0]]) / np.hypot(*chord)
    along = disp @ normal
    # V_r(1) = +2, -2, +2: the tip sits at 2 (0.5 - 0.2 - 0.1) = 0.4 px; the bending is second
    # order in the slope (< 0.01 here), float32 at 800 px resolves 6e-5 px
    assert along == pytest.approx(0.4, abs=2e-4), "tip deflection sum_r V_r(1) q_r"
    assert normal[0] > 0.99 and disp[0] > 0


def test_children_stay_attached(setup):
    rt, rig, _ = setup
    modal = random_modal(rig, 5, 60.0, seed=7)
    got, rot = nan_prefilled_pose(setup, modal, np.arange(5))
    for s in range(rig.count):
        p = rig.parent[s]
        if p < 0:
            continue
        j = rig.offsets[p] + rig.attach_segment[s]
        t = rig.attach_t[s]
        A = rig.rest_points[j] + t * (rig.rest_points[j + 1] - rig.rest_points[j])
        lever = rig.rest_points[rig.offsets[s]] - A          # child's root relative to A at rest
        A_def = got[:, j] + t * (got[:, j + 1] - got[:, j])
        sn, cm1 = rot[:, j, 0].astype(np.float64), rot[:, j, 1].astype(np.float64)
        root_ref = A_def + np.stack([(1 + cm1) * lever[0] - sn * lever[1], sn * lever[0] + (1 + cm1) * lever[1]], -1)
        err = np.abs(got[:, rig.offsets[s]] - root_ref).max()
        tol = 64 * EPS32 * 1000.0
        assert err < tol, f"{rig.names[s]}: root off its attachment by {err:.3g} px / tol {tol:.3g} px"
        # and the first segment turns with the parent's tangent there
        parent_turn = np.arctan2(sn, 1 + cm1)
        assert np.abs(parent_turn).max() > 1e-3, "the test turns the parents"
