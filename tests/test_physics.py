"""Physics read back from the motion cache alone (CONTRACT.md "Motion cache", METHOD.md sections 2-6).

Each scene is planned, written with ``write_motion_cache`` and read back with
``numpy.load``; everything measured below comes from the file.

What ``amplitude`` and ``lean`` mean (issue 3 follow-up): the RMS about its
mean of the 2-D posed tip point in ``points``, and the mean displacement of
that point from its rest position along the wind direction. The planner makes
both exact for the pose linearised in ``q``, ``d = sum_r q_r e_r`` with
``e_r = sum_k slope_{k,r} perp(e_k)`` (each segment turned about its own
direction); the tests below check that

* from the points alone, with tolerances derived from the bending angles they
  show (:func:`posed_tip`): the second-order terms the linearisation drops;
* from the ``modal`` array and a float64 ``e_r`` computed here from the rest
  polylines (:func:`linear_tip`), to float32 rounding.

The scalar ``sum_r V_r(1) q_r`` (:func:`tip`, ``V_r(1) = +2, -2, +2, -2``) is
still a linear readout of the sway, used where only its time course matters
(spectra, decay, delays).
"""

import functools
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from scipy.optimize import brentq

from dyntex_cl.dynamics.motion import Motion
from dyntex_cl.dynamics.plan import plan_memory_bytes
from dyntex_cl.pose.pose import Poser
from dyntex_cl.io.motion_cache import FrameArray, write_motion_cache
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.scene.parse import parse_scene

TIP = np.array([2.0, -2.0, 2.0, -2.0])
EPS32 = 2.0 ** -24


def scene_text(skeletons, *, period=8.0, fps=30, speed=400.0, direction=0.0, turbulence=0.35, gust=300.0,
               strength=1.0, seed=1):
    body = ""
    for sk in skeletons:
        body += "\n[[layers.skeletons]]\n" + "\n".join(f"{k} = {v!r}" if isinstance(v, str) else f"{k} = {v}"
                                                     for k, v in sk.items()).replace("'", '"') + "\n"
    return f"""
[scene]
width = 2000
height = 800
fps = {fps}
period = {period}
seed = {seed}
[wind]
speed = {speed}
direction = {direction}
turbulence = {turbulence}
gust_size = {gust}
strength = {strength}
[[layers]]
name = "plants"
image = "plants.png"
offset = [0, 0]
{body}"""


def stem(name, x, *, f=1.0, amp=10.0, tau=1.5, lean=0.0, modes=3, height=300.0, **extra):
    d = dict(name=name, points=[[x, 750.0], [x + 2.0, 750.0 - height / 2], [x + 6.0, 750.0 - height]],
             frequency=f, amplitude=amp, damping_time=tau, lean=lean, modes=modes)
    d.update(extra)
    return d


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


def arc(x, radius, n, side=1.0, y0=750.0):
    """A quarter circle of n points from (x, y0) going up, curving towards +x (side 1) or -x (side -1)."""
    phi = np.linspace(0.0, np.pi / 2, n)
    return [[float(x + side * radius * (1 - np.cos(p))), float(y0 - radius * np.sin(p))] for p in phi]


def s_curve(x, height, n, width=25.0, y0=750.0):
    """An S of n points from (x, y0): a full sine period across, height up."""
    s = np.linspace(0.0, 1.0, n)
    return [[float(x + width * np.sin(2 * np.pi * si)), float(y0 - height * si)] for si in s]


def straight(x, length, n, tilt_deg=0.0, y0=750.0):
    """A straight stem of n points from (x, y0), tilted tilt_deg from upright towards +x."""
    t = np.deg2rad(tilt_deg)
    return [[float(x + length * si * np.sin(t)), float(y0 - length * si * np.cos(t))]
            for si in np.linspace(0.0, 1.0, n)]


def arc_length(points):
    return float(np.hypot(*np.diff(np.asarray(points, np.float64), axis=0).T).sum())


def simulate_with_notes(rt, tmp_path, text, frames=None, name="motion.npz", **motion_args):
    """The motion cache of a scene, read back from its file, and the planner's notes."""
    sc = parse_scene(text, tmp_path / "scene.toml", check_images=False)
    rig = build_rig(sc)
    motion = Motion.from_scene(rt, sc, rig, **motion_args)
    frames = np.arange(sc.loop_frames) if frames is None else np.asarray(frames)
    path = tmp_path / name
    write_motion_cache(path, sc, rig, motion, Poser(rt, rig, motion.r_max), frames)
    with np.load(path) as z:
        return {k: z[k] for k in z.files}, list(motion.notes)


def simulate(rt, tmp_path, text, frames=None, name="motion.npz", **motion_args):
    return simulate_with_notes(rt, tmp_path, text, frames, name, **motion_args)[0]


def tip(cache):
    R = cache["modal"].shape[2]
    return (cache["modal"].astype(np.float64) * TIP[:R]).sum(-1)        # (F, S)


def wind_unit(direction_deg):
    t = np.deg2rad(direction_deg)
    return np.array([np.cos(t), np.sin(t)])


def rms_about_mean(d):
    """sqrt(mean_t |d(t) - mean_t d|^2) of a (F, 2) series: the sway of a 2-D point."""
    return float(np.sqrt(((d - d.mean(0)) ** 2).sum(1).mean()))


def posed_tip(cache, s, d_wind):
    """RMS sway and mean along-wind displacement of skeleton s's posed tip, from the points alone.

    Also returns bounds on the second-order terms the calibration neglects. The
    pose turns each rest segment e_k by the angle theta_k the points show
    (measured here against the rest segment) and chains them, so the tip moves
    by d = sum_k (R(theta_k) - I) e_k exactly, while the calibrated linear
    displacement is sum_k tan(theta_k) perp(e_k) (tan theta_k being the slope
    the pose turned by). Per segment they differ by
    l_k |(sin theta - tan theta, cos theta - 1)| ~ l_k theta^2 / 2, so the
    difference r(t) is at most B(t) = the sum of those: second order,
    B ~ L (A / L)^2. The RMS about the mean is a seminorm, so the posed RMS is
    within sqrt(mean B^2) of the linear one; the mean along the wind is within
    mean B of the linear one. Rounding: the points are float32, the tip built
    from n segments, allowed (n + 2) ulp of the largest coordinate (1e-3 px
    here, which also covers the float32 gains: 1e-6 of the sway).
    Root skeletons only: a child's points also carry its parent's motion.
    """
    o, e = cache["skeleton_offsets"][s], cache["skeleton_offsets"][s + 1]
    rest = cache["rest_points"][o:e].astype(np.float64)
    pts = cache["points"][:, o:e].astype(np.float64)
    d = pts[:, -1] - rest[-1]
    seg_rest = np.diff(rest, axis=0)                                      # (n, 2)
    seg = np.diff(pts, axis=1)                                            # (F, n, 2)
    theta = np.arctan2(seg_rest[:, 0] * seg[..., 1] - seg_rest[:, 1] * seg[..., 0], (seg_rest * seg).sum(-1))
    length = np.hypot(*seg_rest.T)
    bound = (length * np.hypot(np.sin(theta) - np.tan(theta), np.cos(theta) - 1.0)).sum(1)     # B(t), px
    ulp = EPS32 * 2.0 * np.abs(rest).max()
    return dict(rms=rms_about_mean(d), lean=float(d.mean(0) @ d_wind),
                rms_bound=float(np.sqrt((bound ** 2).mean())), mean_bound=float(bound.mean()),
                rounding=(e - o + 1) * ulp)


@functools.lru_cache(maxsize=None)
def cantilever_root(r):
    """b_r of cos b cosh b = -1 (METHOD.md section 2), float64 by Brent's method."""
    guess = (1.875104, 4.694091, 7.854757, 10.995541)[r]
    return brentq(lambda b: np.cos(b) * np.cosh(b) + 1.0, guess - 0.01, guess + 0.01, xtol=1e-15)


def mode_shape_ref(r, s):
    """V_r(s) = cosh - cos - k (sinh - sin) of b_r s, written out (float64)."""
    b = cantilever_root(r)
    k = (np.cosh(b) + np.cos(b)) / (np.sinh(b) + np.sin(b))
    x = b * np.asarray(s, np.float64)
    return np.cosh(x) - np.cos(x) - k * (np.sinh(x) - np.sin(x))


def tip_vectors_ref(cache):
    """e_r (S, R, 2) of every skeleton from its rest polyline, by a plain loop over segments (float64)."""
    off = cache["skeleton_offsets"]
    rest = cache["rest_points"].astype(np.float64)
    S, R = len(off) - 1, cache["modal"].shape[2]
    out = np.zeros((S, R, 2))
    for s in range(S):
        poly = rest[off[s]:off[s + 1]]
        seg = np.diff(poly, axis=0)
        length = np.hypot(*seg.T)
        frac = np.concatenate([[0.0], np.cumsum(length)]) / length.sum()
        for r in range(R):
            for k in range(len(seg)):
                slope = (mode_shape_ref(r, frac[k + 1]) - mode_shape_ref(r, frac[k])) / length[k]
                out[s, r] += slope * np.array([-seg[k, 1], seg[k, 0]])
    return out


def linear_tip(cache):
    """The linearised posed-tip displacement sum_r q_r e_r of every skeleton, (F, S, 2), from ``modal``.

    Modes past a skeleton's count hold q = 0 in the cache, so every e_r may be summed.
    """
    return np.einsum("fsr,srk->fsk", cache["modal"].astype(np.float64), tip_vectors_ref(cache))


# ---------------------------------------------------------------------------- contract


def test_cache_holds_the_contract_arrays(rt, tmp_path):
    text = scene_text([stem("a", 200.0, modes=2), stem("b", 600.0, modes=4), stem("c", 900.0, modes=1)], period=2.0)
    frames = np.array([0, 1, 2, 3, 59, 60, 61])            # past the loop too: 60 wraps to 0
    c = simulate(rt, tmp_path, text, frames)
    S, P, R, F = 3, 9, 4, frames.size
    expect = {"fps": ((), np.float64), "period": ((), np.float64), "frame": ((F,), np.int64),
              "time": ((F,), np.float64), "skeleton_offsets": ((S + 1,), np.int64),
              "rest_points": ((P, 2), np.float32), "points": ((F, P, 2), np.float32),
              "modal": ((F, S, R), np.float32), "wind": ((F, S), np.float32)}
    for name, (shape, dtype) in expect.items():
        assert c[name].shape == shape and c[name].dtype == dtype, f"{name}: {c[name].shape} {c[name].dtype}"
    assert c["skeleton_names"].dtype.kind == "U" and list(c["skeleton_names"]) == ["a", "b", "c"]
    assert c["fps"] == 30.0 and c["period"] == 2.0
    assert np.array_equal(c["frame"], frames)
    assert np.allclose(c["time"], (frames % 60) / 30.0)
    assert np.array_equal(c["modal"][0], c["modal"][5]) and np.array_equal(c["points"][0], c["points"][5])
    # 0 past a skeleton's modes
    assert not np.any(c["modal"][:, 0, 2:]) and not np.any(c["modal"][:, 2, 1:])
    assert np.any(c["modal"][:, 1, 3])
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())


def test_cache_write_is_atomic_and_takes_extra_arrays(rt, tmp_path):
    sc = parse_scene(scene_text([stem("a", 200.0)], period=1.0), tmp_path / "scene.toml", check_images=False)
    rig = build_rig(sc)
    motion = Motion.from_scene(rt, sc, rig)
    poser = Poser(rt, rig, motion.r_max)
    frames = np.arange(5)
    extra = {"mesh0_triangles": np.array([[0, 1, 2]], np.int32),
             "mesh0_vertices": FrameArray((3, 2), np.float32, lambda f: np.repeat(f[:, None, None], 6, 1)
                                          .reshape(-1, 3, 2).astype(np.float32))}
    path = tmp_path / "m.npz"
    write_motion_cache(path, sc, rig, motion, poser, frames, extra, chunk_bytes=16)     # chunks of one frame
    with np.load(path) as z:
        assert np.array_equal(z["mesh0_triangles"], extra["mesh0_triangles"])
        assert np.array_equal(z["mesh0_vertices"][:, 0, 0], frames.astype(np.float32))
        assert np.array_equal(z["points"], poser.points(motion, frames))
    # a failure half way leaves neither a file nor a temporary one
    bad = {"mesh0_vertices": FrameArray((3, 2), np.float32, lambda f: np.zeros((len(f), 2, 2), np.float32))}
    with pytest.raises(ValueError, match="mesh0_vertices"):
        write_motion_cache(tmp_path / "bad.npz", sc, rig, motion, poser, frames, bad)
    assert not (tmp_path / "bad.npz").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]
    with pytest.raises(ValueError, match="points"):
        write_motion_cache(tmp_path / "x.npz", sc, rig, motion, poser, frames, {"points": np.zeros(1)})
    # the callable form: one call per chunk returns static and per-frame arrays together
    calls = []

    def mesh_arrays(chunk):
        calls.append(len(chunk))
        return {"mesh0_triangles": np.array([[0, 1, 2]], np.int32),          # static, one row
                "mesh0_vertices": np.repeat(chunk[:, None, None], 6, 1).reshape(-1, 3, 2).astype(np.float32)}

    write_motion_cache(tmp_path / "c.npz", sc, rig, motion, poser, np.arange(7), mesh_arrays, chunk_bytes=48)
    assert calls == [1, 2, 2, 2, 2, 1], calls              # two probes, then chunks of 2 frames (48 bytes)
    with np.load(tmp_path / "c.npz") as z:
        assert z["mesh0_triangles"].shape == (1, 3)
        assert np.array_equal(z["mesh0_vertices"][:, 2, 1], np.arange(7, dtype=np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz", "m.npz"]


def test_frames_are_the_same_in_any_chunking(rt, tmp_path):
    skels = [stem("trunk", 300.0, f=0.6, amp=8.0, modes=3, height=400.0),
             dict(name="branch", points=[[301.0, 550.0], [380.0, 500.0], [450.0, 480.0]], frequency=1.4,
                  amplitude=4.0, damping_time=0.8, modes=2, parent="trunk"),
             dict(name="twig", points=[[420.0, 484.0], [440.0, 440.0]], frequency=3.0, amplitude=2.0,
                  damping_time=0.4, modes=2, parent="branch"),
             stem("grass", 900.0, f=1.8)]
    sc = parse_scene(scene_text(skels, period=10.0), tmp_path / "scene.toml", check_images=False)
    rig = build_rig(sc)
    motion = Motion.from_scene(rt, sc, rig, checkpoint_frames=16)
    poser = Poser(rt, rig, motion.r_max)
    F = sc.loop_frames
    whole_q, whole_p = motion.modal(np.arange(100)), poser.points(motion, np.arange(100))
    assert np.array_equal(motion.modal(np.arange(10)), whole_q[:10]), "frames 0-9 alone vs 0-99"
    assert np.array_equal(poser.points(motion, np.arange(10)), whole_p[:10])
    pick = np.array([77, 3, 3, 50, 16, 15, 99, 3 + F, 64 - 2 * F])
    assert np.array_equal(motion.modal(pick), whole_q[pick % F])
    assert np.array_equal(poser.points(motion, pick), whole_p[pick % F])
    assert np.array_equal(motion.wind(pick), motion.wind(pick % F))
    # planning streamed one block at a time (the smallest memory budget) plans the same motion
    tight = Motion.from_scene(rt, sc, build_rig(sc), checkpoint_frames=16, stream_bytes=1)
    assert np.array_equal(tight.modal(np.arange(100)), whole_q)


# ---------------------------------------------------------------------------- sway statistics


@pytest.fixture(scope="module")
def resonant(rt, tmp_path_factory):
    """Three 2 Hz skeletons with damping times 0.5, 1 and 2 s, in near-white wind, a 300 s loop."""
    skels = [stem(f"tau{tau}", 300.0 + 500.0 * i, f=2.0, amp=12.0, tau=tau, modes=1, lean=4.0 * i)
             for i, tau in enumerate((0.5, 1.0, 2.0))]
    # corner frequency U / (2 pi L) = 2000 / (2 pi 30) = 10.6 Hz: the force is nearly white at 2 Hz
    text = scene_text(skels, period=300.0, speed=2000.0, gust=30.0, turbulence=0.4)
    return simulate(rt, tmp_path_factory.mktemp("resonant"), text)


def test_rms_sway_equals_amplitude(resonant):
    d = linear_tip(resonant)
    rms = np.array([rms_about_mean(d[:, s]) for s in range(3)])
    assert np.allclose(rms, 12.0, rtol=1e-5), f"RMS of the linearised tip {rms} px, amplitude 12 px"
    # from the polylines: the tip bends instead of growing, a second-order difference
    for s in range(3):
        st = posed_tip(resonant, s, wind_unit(0.0))
        err, tol = abs(st["rms"] - 12.0), st["rms_bound"] + st["rounding"]
        assert err <= tol, f"skeleton {s}: RMS of the tip point {st['rms']:.5g} px: error {err:.3g} / tol {tol:.3g}"


def test_mean_tip_displacement_equals_lean(resonant):
    mean = linear_tip(resonant).mean(axis=0) @ wind_unit(0.0)
    assert np.allclose(mean, [0.0, 4.0, 8.0], atol=1e-4), f"mean linearised tip along the wind {mean} px"
    # downwind (+x) in the points too
    for s, lean in ((0, 0.0), (1, 4.0), (2, 8.0)):
        st = posed_tip(resonant, s, wind_unit(0.0))
        err, tol = abs(st["lean"] - lean), st["mean_bound"] + st["rounding"]
        assert err <= tol, f"skeleton {s}: mean tip {st['lean']:.5g} px, lean {lean}: error {err:.3g} / tol {tol:.3g}"


def test_turbulence_is_the_intensity_of_the_wind(resonant):
    u = resonant["wind"].astype(np.float64)
    assert np.allclose(u.mean(0), 2000.0, rtol=1e-5)
    assert np.allclose(u.std(0) / u.mean(0), 0.4, rtol=1e-4)


def test_spectral_peak_at_the_natural_frequency(resonant):
    t = tip(resonant)
    F = t.shape[0]
    freq = np.fft.rfftfreq(F, 1 / 30.0)
    for s, tau in ((1, 1.0), (2, 2.0)):
        power = np.abs(np.fft.rfft(t[:, s] - t[:, s].mean())) ** 2
        smooth = np.convolve(power, np.ones(9) / 9, mode="same")          # +- 4 bins of 1/300 Hz
        peak = freq[np.argmax(smooth)]
        assert peak == pytest.approx(2.0, rel=0.03), f"tau {tau}: spectral peak at {peak:.3f} Hz, frequency 2 Hz"


def decay_time(x, fps):
    """Decay time of the envelope of the autocorrelation of x: a log-linear fit to its half-cycle extrema."""
    x = x - x.mean()
    acf = np.fft.irfft(np.abs(np.fft.rfft(x)) ** 2, x.size)[: x.size // 2]
    acf /= acf[0]
    a = np.abs(acf)
    ext = [k for k in range(1, a.size - 1) if a[k] >= a[k - 1] and a[k] > a[k + 1] and a[k] > 0.1]
    ext = [0] + [k for k in ext if k < ext[0] + 40 * 30][:40]
    lag = np.array(ext) / fps
    keep = a[ext] > np.exp(-2.0)                                         # within two decay times
    slope = np.polyfit(lag[keep], np.log(a[ext][keep]), 1)[0]
    return -1.0 / slope


def test_autocorrelation_decays_with_the_damping_time(resonant):
    t = tip(resonant)
    est = [decay_time(t[:, s], 30.0) for s in range(3)]
    for got, tau in zip(est, (0.5, 1.0, 2.0)):
        # a 300 s record holds 150 to 600 decay times: a statistical error near 10%
        assert got == pytest.approx(tau, rel=0.3), f"damping time {tau} s: autocorrelation decays in {got:.3g} s"
    assert est[0] < est[1] < est[2], f"decay times {est} not ordered like 0.5 < 1 < 2 s"


# ---------------------------------------------------------------------------- the posed tip of curved skeletons

# amplitude / length and lean / length: small enough that the second-order terms the
# calibration drops (~ L (A / L)^2) stay a few percent of what they are compared with
SWAY_RATIO, LEAN_RATIO = 0.02, 0.025


def curved_shapes(y0):
    return {"straight": straight(100.0, 250.0, 9, y0=y0), "tilted": straight(300.0, 250.0, 3, 30.0, y0=y0),
            "arc-down": arc(550.0, 160.0, 9, y0=y0), "arc-up": arc(1050.0, 160.0, 9, -1.0, y0=y0),
            "s-curve": s_curve(1250.0, 260.0, 12, y0=y0)}


@pytest.fixture(scope="module")
def curved(rt, tmp_path_factory):
    """Straight, tilted, quarter-circle (both ways) and S-shaped skeletons; without lean (y 750), with (y 380).

    Plus "lying", a straight skeleton along the wind, whose lean cannot be along it.
    """
    skels = []
    for i, (name, pts) in enumerate(curved_shapes(750.0).items()):
        L = arc_length(pts)
        skels.append(dict(name=f"sway-{name}", points=pts, frequency=0.8 + 0.3 * i, amplitude=SWAY_RATIO * L,
                          damping_time=1.2, lean=0.0, modes=1 + i % 4))
    for i, (name, pts) in enumerate(curved_shapes(380.0).items()):
        L = arc_length(pts)
        skels.append(dict(name=f"lean-{name}", points=pts, frequency=1.1 + 0.2 * i, amplitude=SWAY_RATIO * L,
                          damping_time=0.9, lean=LEAN_RATIO * L, modes=4 - i % 4))
    skels.append(dict(name="lying", points=[[1500.0, 100.0], [1600.0, 100.0], [1700.0, 100.0]], frequency=1.3,
                      amplitude=2.0, damping_time=1.0, lean=3.0, modes=2))
    cache, notes = simulate_with_notes(rt, tmp_path_factory.mktemp("curved"), scene_text(skels, period=20.0))
    return cache, notes, skels


def test_posed_tip_sway_equals_amplitude_on_curved_skeletons(curved):
    cache, _, skels = curved
    for s, sk in enumerate(skels):
        st = posed_tip(cache, s, wind_unit(0.0))
        amp = sk["amplitude"]
        err, tol = abs(st["rms"] - amp), st["rms_bound"] + st["rounding"]
        assert err <= tol, f"{sk['name']}: RMS of the posed tip {st['rms']:.5g} px, amplitude {amp:.4g} px: " \
                           f"error {err:.3g} / tol {tol:.3g}"
        if sk["lean"] == 0.0:
            # tight enough to see the 7% shortfall of the scalar V_r(1) q_r calibration on a curve
            assert tol < 0.03 * amp, f"{sk['name']}: tolerance {tol:.3g} px is {tol / amp:.1%} of the amplitude"


def test_mean_posed_tip_along_the_wind_equals_lean_on_curved_skeletons(curved):
    cache, _, skels = curved
    for s, sk in enumerate(skels[:-1]):
        st = posed_tip(cache, s, wind_unit(0.0))
        err, tol = abs(st["lean"] - sk["lean"]), st["mean_bound"] + st["rounding"]
        assert err <= tol, f"{sk['name']}: mean tip displacement along the wind {st['lean']:.5g} px, lean " \
                           f"{sk['lean']:.4g} px: error {err:.3g} / tol {tol:.3g}"
        if sk["lean"]:
            # the scalar calibration was 13% short on the tilted stem, 46% on the arcs, 8% on the S
            assert tol < 0.08 * sk["lean"], \
                f"{sk['name']}: tolerance {tol:.3g} px is {tol / sk['lean']:.1%} of the lean"


def test_linearised_tip_meets_amplitude_and_lean_to_rounding(curved):
    """The calibrated quantity itself: sum_r q_r e_r from ``modal``, with e_r computed here."""
    cache, _, skels = curved
    d = linear_tip(cache)
    for s, sk in enumerate(skels[:-1]):
        rms, mean = rms_about_mean(d[:, s]), d[:, s].mean(0) @ wind_unit(0.0)
        # float32 modal coordinates and moments: a few ulp of the sway per frame
        tol = 1e-5 * (sk["amplitude"] + sk["lean"])
        assert abs(rms - sk["amplitude"]) < tol and abs(mean - sk["lean"]) < tol, \
            f"{sk['name']}: linearised RMS {rms:.7g} (amplitude {sk['amplitude']:.7g}), mean along the wind " \
            f"{mean:.7g} (lean {sk['lean']:.7g}) / tol {tol:.3g} px"


def test_a_skeleton_along_the_wind_leans_along_its_own_deflection_and_says_so(curved):
    cache, notes, skels = curved
    s = len(skels) - 1
    d = linear_tip(cache)[:, s]
    normal = np.array([0.0, 1.0])                     # chord (+x) turned by +90 degrees, image y down
    mean = d.mean(0)
    assert abs(mean @ normal - 3.0) < 1e-4 and abs(mean @ wind_unit(0.0)) < 1e-4, \
        f"mean linearised tip {mean} px: lean 3 px along the normal, none along the wind"
    st = posed_tip(cache, s, normal)
    assert abs(st["lean"] - 3.0) <= st["mean_bound"] + st["rounding"]
    assert rms_about_mean(d) == pytest.approx(2.0, rel=1e-5), "it still sways, driven by the cross-wind"
    assert len(notes) == 1, notes
    assert "'lying'" in notes[0] and "along the wind" in notes[0] and "3 px" in notes[0], notes[0]


# ---------------------------------------------------------------------------- the wind crosses the image


@pytest.mark.parametrize("direction,sign", [(0.0, 1), (180.0, -1)])
def test_gust_delay_between_two_equal_skeletons(rt, tmp_path, direction, sign):
    """B stands 200 px downstream of A (upstream with the wind reversed): it sways 200/400 s later."""
    skels = [stem("A", 200.0, f=0.8, amp=10.0), stem("B", 400.0, f=0.8, amp=10.0)]
    c = simulate(rt, tmp_path, scene_text(skels, period=20.0, speed=400.0, direction=direction))
    t = tip(c)
    a, b = t[:, 0] - t[:, 0].mean(), t[:, 1] - t[:, 1].mean()
    xcorr = np.fft.irfft(np.conj(np.fft.rfft(a)) * np.fft.rfft(b), a.size)    # xcorr[k] = sum a[n] b[n + k]
    lag = (np.argmax(xcorr) + a.size // 2) % a.size - a.size // 2
    expected = sign * round(200.0 / 400.0 * 30)                                # 15 frames
    assert lag == expected, f"B lags A by {lag} frames; expected {expected}"
    # frozen turbulence: B's sway is A's, shifted (the same force, 60 steps later)
    err = np.abs(np.roll(a, expected) - b).max()
    assert err < 1e-4 * np.abs(a).max(), f"shifted sways differ by {err:.3g} px"


# ---------------------------------------------------------------------------- strength


def test_strength_scales_sway_and_lean_linearly(rt, tmp_path):
    skels = [stem("a", 200.0, amp=10.0, lean=3.0), stem("b", 700.0, f=1.7, amp=6.0, modes=2),
             dict(name="c", points=[[202.0, 600.0], [260.0, 560.0]], frequency=2.5, amplitude=3.0,
                  damping_time=0.5, modes=2, parent="a"),
             dict(name="arc", points=arc(1200.0, 150.0, 9), frequency=1.2, amplitude=4.0, damping_time=1.0,
                  lean=5.0, modes=3)]
    caches = {s: simulate(rt, tmp_path, scene_text(skels, period=6.0, strength=s), name=f"m{s}.npz")
              for s in (0.0, 1.0, 2.0)}
    still = caches[0.0]
    assert not np.any(still["modal"]), "strength 0: modal coordinates are exactly 0"
    assert np.array_equal(still["points"], np.broadcast_to(still["rest_points"], still["points"].shape)), \
        "strength 0: every skeleton at rest, exactly"
    one, two = caches[1.0]["modal"].astype(np.float64), caches[2.0]["modal"].astype(np.float64)
    err = np.abs(two - 2 * one).max()
    tol = 1e-5 * np.abs(two).max()
    assert err < tol, f"strength 2 vs 2 x strength 1: {err:.3g} / tol {tol:.3g}"
    d2 = linear_tip(caches[2.0])
    rms = np.array([rms_about_mean(d2[:, s]) for s in range(4)])
    assert np.allclose(rms, [20.0, 12.0, 6.0, 8.0], rtol=1e-5), f"RMS of the linearised tips {rms} px"
    lean = d2.mean(0) @ wind_unit(0.0)
    assert lean[0] == pytest.approx(6.0, abs=1e-4) and lean[3] == pytest.approx(10.0, abs=1e-4), lean


def test_steady_wind_leans_without_swaying_and_says_so(rt, tmp_path):
    sc = parse_scene(scene_text([stem("calm", 300.0, lean=5.0)], period=4.0, turbulence=0.0),
                     tmp_path / "scene.toml", check_images=False)
    motion = Motion.from_scene(rt, sc, build_rig(sc))
    modal = motion.modal(np.arange(sc.loop_frames)).astype(np.float64)
    assert np.ptp(modal, axis=0).max() == 0.0, "no turbulence: a still pose"
    e = tip_vectors_ref({"skeleton_offsets": motion.rig.offsets, "rest_points": motion.rig.rest_points,
                         "modal": modal})
    lean = modal[0, 0] @ e[0] @ wind_unit(0.0)
    assert lean == pytest.approx(5.0, abs=1e-5), f"tip {lean} px along the wind, lean 5 px"
    assert len(motion.notes) == 1 and "'calm'" in motion.notes[0] and "cannot sway" in motion.notes[0]


# ---------------------------------------------------------------------------- hierarchy


def test_children_stay_attached_keep_lengths_and_sway(rt, tmp_path):
    skels = [stem("trunk", 500.0, f=0.5, amp=20.0, tau=2.0, modes=3, height=500.0),
             dict(name="branch", points=[[502.0, 450.0], [600.0, 380.0], [700.0, 350.0]], frequency=1.2,
                  amplitude=8.0, damping_time=1.0, modes=2, parent="trunk"),
             dict(name="twig", points=[[650.0, 365.0], [680.0, 320.0]], frequency=2.5, amplitude=3.0,
                  damping_time=0.5, modes=2, parent="branch", base_excitation=1.0)]
    c = simulate(rt, tmp_path, scene_text(skels, period=12.0))
    sc = parse_scene(scene_text(skels, period=12.0), tmp_path / "scene.toml", check_images=False)
    rig = build_rig(sc)
    pts = c["points"].astype(np.float64)
    off = c["skeleton_offsets"]
    rest = c["rest_points"].astype(np.float64)
    for s in (1, 2):
        p = rig.parent[s]
        j = off[p] + rig.attach_segment[s]
        t = rig.attach_t[s]
        attach = pts[:, j] + t * (pts[:, j + 1] - pts[:, j])
        lever = rest[off[s]] - (rest[j] + t * (rest[j + 1] - rest[j]))     # root off the polyline at rest
        gap = np.hypot(*(pts[:, off[s]] - attach).T)
        assert np.abs(gap - np.hypot(*lever)).max() < 1e-3, f"{rig.names[s]} leaves its parent"
    for s in range(3):
        seg_rest = np.hypot(*np.diff(rest[off[s]:off[s + 1]], axis=0).T)
        seg = np.hypot(*np.diff(pts[:, off[s]:off[s + 1]], axis=1).transpose(2, 0, 1))
        assert np.abs(seg - seg_rest).max() < 1e-3, f"{rig.names[s]}: a segment changed length"
    # amplitudes hold for the total (wind + base) sway of the children, in their own frames
    d = linear_tip(c)
    rms = np.array([rms_about_mean(d[:, s]) for s in range(3)])
    assert np.allclose(rms, [20.0, 8.0, 3.0], rtol=1e-4), f"RMS of the linearised tips {rms} px"
    # the base excitation reaches the children: the twig's sway carries the trunk's 0.5 Hz
    twig = tip(c)[:, 2] - tip(c)[:, 2].mean()
    freq = np.fft.rfftfreq(twig.size, 1 / 30.0)
    spec = np.abs(np.fft.rfft(twig)) ** 2
    assert spec[(freq > 0.4) & (freq < 0.6)].sum() > spec[(freq > 0.8) & (freq < 1.0)].sum()


# ---------------------------------------------------------------------------- long loops


def test_memory_estimate_of_a_long_loop_is_under_2_gb(tmp_path):
    rng = np.random.default_rng(0)
    skels = [stem(f"s{i}", float(x), f=float(f), tau=float(t)) for i, (x, f, t) in
             enumerate(zip(rng.uniform(0, 1990, 10000), rng.uniform(0.4, 1.2, 10000), rng.uniform(0.8, 2.5, 10000)))]
    sc = parse_scene(scene_text(skels, period=600.0), tmp_path / "scene.toml", check_images=False)
    est = plan_memory_bytes(sc)
    assert est < 2 * 2 ** 30, f"estimated {est / 2 ** 30:.2f} GiB"


LONG_LOOP = """
import resource, sys
import numpy as np
sys.path.insert(0, {tests!r})
from test_physics import scene_text, stem
from dyntex_cl.dynamics.motion import Motion
from dyntex_cl.io.motion_cache import write_motion_cache
from dyntex_cl.pose.pose import Poser
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.scene.parse import parse_scene
from pathlib import Path
rng = np.random.default_rng(0)
n = 10000
skels = [stem(f"s{{i}}", float(x), f=float(f), tau=float(t)) for i, (x, f, t) in
         enumerate(zip(rng.uniform(0, 1990, n), rng.uniform(0.4, 1.2, n), rng.uniform(0.8, 2.5, n)))]
sc = parse_scene(scene_text(skels, period=600.0), Path({out!r}) / "scene.toml", check_images=False)
rig = build_rig(sc)
motion = Motion.from_scene(Runtime.get(), sc, rig)
# a chunk from the end of the loop, computed without simulating what comes before
frames = np.arange(sc.loop_frames - 200, sc.loop_frames + 100)
write_motion_cache(Path({out!r}) / "long.npz", sc, rig, motion, Poser(Runtime.get(), rig, motion.r_max), frames)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, motion.timings["total"])
"""


@pytest.mark.slow
def test_ten_thousand_skeletons_over_a_ten_minute_loop_stay_under_2_gb(tmp_path):
    """Peak host memory (PoCL device buffers included) of planning and writing a chunk of frames."""
    script = LONG_LOOP.format(tests=str(Path(__file__).parent), out=str(tmp_path))
    res = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True,
                         timeout=300, env=dict(os.environ))
    assert res.returncode == 0, res.stderr
    peak, plan_s = res.stdout.split()
    peak = int(peak)
    assert peak < 2 * 2 ** 30, f"peak resident memory {peak / 2 ** 30:.2f} GiB"
    with np.load(tmp_path / "long.npz") as z:
        assert z["points"].shape == (300, 30000, 2) and not np.isnan(z["points"]).any()
        assert z["modal"].shape == (300, 10000, 3) and np.abs(z["modal"]).max() > 0
