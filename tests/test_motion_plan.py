"""The motion plan as a value, and the calibration as pure NumPy (dyntex_cl/dynamics/plan.py, calibration.py).

* A plan written to disk array by array (``np.save``), loaded memory-mapped and served gives the
  same bits as the plan it came from, for a hierarchy of skeletons (issue 11 will store plans so).
* The plan holds no OpenCL object: only arrays and JSON-able fields.
* The gains and the lean solve their equations exactly, against direct NumPy statistics.
"""

import json

import numpy as np
import pytest

from dyntex_cl.device.runtime import Runtime
from dyntex_cl.dynamics import calibration
from dyntex_cl.dynamics.motion import Motion
from dyntex_cl.dynamics.plan import MotionPlan, plan_motion
from dyntex_cl.pose.pose import Poser
from dyntex_cl.scene.parse import parse_scene
from dyntex_cl.scene.rig import build_rig
from test_physics import scene_text, stem


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


def hierarchy_scene(tmp_path):
    skels = [stem("trunk", 300.0, f=0.6, amp=8.0, modes=3, height=400.0, lean=4.0),
             dict(name="branch", points=[[301.0, 550.0], [380.0, 500.0], [450.0, 480.0]], frequency=1.4,
                  amplitude=4.0, damping_time=0.8, modes=2, parent="trunk"),
             dict(name="twig", points=[[420.0, 484.0], [440.0, 440.0]], frequency=3.0, amplitude=2.0,
                  damping_time=0.4, modes=2, parent="branch"),
             stem("grass", 900.0, f=1.8)]
    return parse_scene(scene_text(skels, period=6.0), tmp_path / "scene.toml", check_images=False)


def test_a_stored_plan_serves_the_same_bits(rt, tmp_path):
    sc = hierarchy_scene(tmp_path)
    rig = build_rig(sc)
    plan = plan_motion(rt, sc, rig, checkpoint_frames=16)
    arrays, fields = plan.to_arrays()
    text = json.dumps(fields)                                   # plain fields only
    for name, a in arrays.items():
        assert isinstance(a, np.ndarray), name
        np.save(tmp_path / f"{name}.npy", a)
    loaded = MotionPlan.from_arrays({name: np.load(tmp_path / f"{name}.npy", mmap_mode="r") for name in arrays},
                                    json.loads(text))
    frames = np.array([0, 5, 17, 16, 179, 3, 180, 400])
    poser = Poser(rt, rig, plan.r_max)
    a, b = Motion(rt, rig, plan), Motion(rt, rig, loaded)
    assert np.array_equal(a.modal(frames), b.modal(frames))
    assert np.array_equal(poser.points(a, frames), poser.points(b, frames))
    assert np.array_equal(a.wind(frames), b.wind(frames))
    assert np.array_equal(loaded.gain, plan.gain) and loaded.notes == plan.notes
    # a Motion made in one step serves what the plan serves
    assert np.array_equal(Motion.from_scene(rt, sc, rig, checkpoint_frames=16).modal(frames), a.modal(frames))


def test_modal_dev_takes_only_sorted_distinct_loop_frames(rt, tmp_path):
    sc = hierarchy_scene(tmp_path)
    motion = Motion.from_scene(rt, sc, build_rig(sc))
    with pytest.raises(ValueError, match="unique"):
        motion.modal_dev(np.array([3, 1]))
    u, inv = motion.unique([sc.loop_frames + 2, 2, 1])
    assert u.tolist() == [1, 2] and inv.tolist() == [1, 1, 0]


def test_wind_gain_meets_the_amplitude():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 3, 2)) + [1.0, -2.0]               # (frames, skeletons, xy) at unit gain
    sums = np.stack([d[..., 0].sum(0), d[..., 1].sum(0), (d ** 2).sum(-1).sum(0)])
    amp = np.array([3.0, 0.5, 0.0])
    notes = []
    g, mean = calibration.wind_gains(sums, amp, 50, ["a", "b", "c"], notes)
    sway = np.sqrt(((g[None, :, None] * (d - d.mean(0))) ** 2).sum(-1).mean(0))
    assert np.allclose(sway, amp, rtol=1e-12) and np.allclose(mean, g[:, None] * d.mean(0), rtol=1e-12)
    assert notes == []
    g, _ = calibration.wind_gains(np.zeros((3, 1)), np.array([2.0]), 50, ["still"], notes)
    assert g[0] == 0.0 and "'still'" in notes[0] and "cannot sway" in notes[0]


def test_base_gain_meets_the_amplitude_of_wind_plus_base():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(80, 2, 2))
    b = 0.3 * w + rng.normal(size=(80, 2, 2))                   # correlated with the wind

    def moments(x):
        return np.stack([x[..., 0].sum(0), x[..., 1].sum(0), (x ** 2).sum(-1).sum(0)])

    amp = np.array([2.0, 5.0])
    alpha = calibration.sum_weight(moments(w), amp, 80)
    s = alpha[None, :, None] * w + b
    g, mean = calibration.base_gains(moments(w), moments(b), moments(s), alpha, amp, 80, ["a", "b"], [])
    y = g[None, :, None] * w + b
    sway = np.sqrt(((y - y.mean(0)) ** 2).sum(-1).mean(0))
    assert np.allclose(sway, amp, rtol=1e-10) and np.allclose(mean, y.mean(0), rtol=1e-10)


def test_lean_offsets_put_the_mean_tip_along_the_wind():
    kept = np.array([[True, True, False]])
    beta, omega = np.array([[0.78, 0.43, 0.25]]), np.array([[6.0, 37.0, 100.0]])
    tip = np.array([[[2.0, 0.1], [-2.0, 0.3], [9.0, 9.0]]])
    d_wind = np.array([1.0, 0.0])
    mean_dyn = np.array([[0.5, 0.2]])
    qbar = calibration.lean_offsets(np.array([6.0]), kept, beta, omega, tip, d_wind, np.array([1.0]), mean_dyn,
                                    ["s"], notes := [])
    assert qbar[0, 2] == 0.0 and notes == []
    tip_mean = np.einsum("sr,srk->sk", qbar, tip) + mean_dyn
    assert tip_mean[0] @ d_wind == pytest.approx(6.0, rel=1e-12)
