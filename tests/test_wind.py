"""Wind by the Fourier method (METHOD.md section 3), against direct float64 evaluation."""

from pathlib import Path

import numpy as np
import pytest

from dyntex_cl.dynamics import wind
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.scene.parse import parse_scene


def make_scene(*, fps=30, period=8.0, seed=1, speed=400.0, direction=0.0, turbulence=0.35, gust=300.0,
               roots=((100.0, 500.0),)):
    skel = "".join(f"""
[[layers.skeletons]]
name = "s{i}"
points = [[{x}, {y}], [{x}, {y - 100}], [{x + 5}, {y - 200}]]
frequency = 1.0
""" for i, (x, y) in enumerate(roots))
    text = f"""
[scene]
width = 1000
height = 600
fps = {fps}
period = {period}
seed = {seed}
[wind]
speed = {speed}
direction = {direction}
turbulence = {turbulence}
gust_size = {gust}
[[layers]]
image = "a.png"
{skel}"""
    return parse_scene(text, Path("/tmp/wind/scene.toml"), check_images=False)


def test_series_harmonics_normalisation_and_spectrum():
    sc = make_scene(fps=30, period=8.0, speed=400.0, gust=300.0)
    g, h = wind.synthesize(sc)
    F = sc.loop_frames
    T = F / sc.fps
    k = np.rint(g.freq_hz * T)
    assert np.allclose(g.freq_hz * T, k, atol=1e-12), "harmonics of 1/T"
    assert k[0] == 1 and k[-1] == np.ceil(F / 2) - 1 and np.all(np.diff(k) == 1)
    assert g.freq_hz.max() < sc.fps / 2
    assert g.variance() == pytest.approx(1.0, rel=1e-14)
    assert h.variance() == pytest.approx(1.0, rel=1e-14)
    corner = 400.0 / (2 * np.pi * 300.0)
    shape = (1 + (g.freq_hz / corner) ** 2) ** (-5 / 6)
    ratio = g.amp ** 2 / shape
    assert np.allclose(ratio, ratio[0], rtol=1e-12), "a_k^2 proportional to the von Karman shape"
    assert not np.allclose(g.phase, h.phase), "h has its own phases"


def test_seeded_and_reproducible():
    a = wind.synthesize(make_scene(seed=7))[0]
    b = wind.synthesize(make_scene(seed=7))[0]
    c = wind.synthesize(make_scene(seed=8))[0]
    assert np.array_equal(a.phase, b.phase)
    assert not np.allclose(a.phase, c.phase)


def test_tables_are_the_series_at_the_nodes():
    sc = make_scene(period=4.0)
    rig = build_rig(sc)
    wf = wind.WindField(sc, rig, substeps=3)
    t = np.arange(wf.table_len) * wf.step_s
    err = max(np.abs(wf.g_table - wf.g(t)).max(), np.abs(wf.h_table - wf.h(t)).max())
    assert err < 1e-11, f"err {err:.3g}"
    tab = wf.device_table()
    assert tab.shape == (wf.table_len, 4) and tab.dtype == np.float32
    assert np.array_equal(tab[5], np.float32([wf.g_table[4], wf.g_table[5], wf.h_table[4], wf.h_table[5]]))
    assert np.array_equal(tab[0, [0, 2]], np.float32([wf.g_table[-1], wf.h_table[-1]]))


def test_unit_variance_and_zero_mean_at_the_frames():
    sc = make_scene(period=5.0)
    wf = wind.WindField(sc, build_rig(sc), substeps=4)
    g_frames = wf.g_table[::4]
    # harmonics below the frame Nyquist frequency are orthogonal on the frame grid
    assert abs(g_frames.mean()) < 1e-12
    assert g_frames.var() == pytest.approx(1.0, rel=1e-12)


def test_frozen_turbulence_delay_against_direct_evaluation():
    roots = ((0.0, 500.0), (200.0, 500.0), (333.3, 480.0))
    sc = make_scene(roots=roots, speed=400.0, direction=20.0)
    wf = wind.WindField(sc, build_rig(sc), substeps=4)
    d = np.array([np.cos(np.deg2rad(20.0)), np.sin(np.deg2rad(20.0))])
    delay = np.array(roots) @ d / 400.0
    assert np.allclose(wf.delay_s, delay, rtol=1e-14)
    nodes = np.arange(0, wf.table_len, 7)
    got = wf.sample(wf.g_table, nodes)
    ref = wf.g(nodes[:, None] * wf.step_s - delay[None, :])
    # linear interpolation between nodes: error <= h^2 / 8 max|g''|
    bound = wf.step_s ** 2 / 8 * np.sum(wf.g.amp * (2 * np.pi * wf.g.freq_hz) ** 2)
    err = np.abs(got - ref).max()
    assert err <= bound, f"err {err:.3g} / bound {bound:.3g}"

    # along the wind (direction 0), a skeleton 200 px downstream sees the same gust
    # 200 / speed = 0.5 s (60 steps) later; reversed wind, 0.5 s earlier
    for direction, later in ((0.0, 60), (180.0, -60)):
        sc = make_scene(roots=((0.0, 500.0), (200.0, 500.0)), speed=400.0, direction=direction)
        wf = wind.WindField(sc, build_rig(sc), substeps=4)
        nodes = np.arange(wf.table_len)
        a = wf.sample(wf.g_table, nodes)
        assert np.abs(a[:, 1] - np.roll(a[:, 0], later)).max() < 1e-12


def test_drag_reference_and_mean():
    sc = make_scene(roots=((0.0, 500.0), (400.0, 500.0)), turbulence=0.8)
    rig = build_rig(sc)
    wf = wind.WindField(sc, rig, substeps=2)
    nodes = np.arange(wf.table_len)
    f = wf.drag(nodes)
    u = 1 + 0.8 * wf.sample(wf.g_table, nodes)
    v = 0.4 * wf.sample(wf.h_table, nodes)
    n = wind.skeleton_normals(rig)
    d = np.array([1.0, 0.0])
    dp = np.array([0.0, 1.0])
    vx = u * d[0] + v * dp[0]
    vy = u * d[1] + v * dp[1]
    speed = np.hypot(vx, vy)
    ref = speed * (vx * n[:, 0] + vy * n[:, 1]) - wf.mean_drag
    assert np.abs(f - ref).max() < 1e-12
    # whole-step delays (400 px / 400 px/s = 1 s = 60 steps): the mean is exactly removed
    assert abs(f[:, 1].mean()) < 1e-12 and abs(f[:, 0].mean()) < 1e-12


def test_normals_follow_the_pose_convention():
    sc = make_scene(roots=((100.0, 500.0),))
    n = wind.skeleton_normals(build_rig(sc))
    chord = np.array([5.0, -200.0]) / np.hypot(5.0, 200.0)
    assert np.allclose(n[0], [-chord[1], chord[0]])        # (x, y) -> (-y, x); upward stem -> +x
    assert n[0, 0] > 0.99


def test_root_speed_turbulence_and_mean():
    sc = make_scene(period=20.0, turbulence=0.3, speed=500.0, roots=((0.0, 500.0), (250.0, 500.0)))
    wf = wind.WindField(sc, build_rig(sc), substeps=4)
    u = wf.root_speed(np.arange(sc.loop_frames))
    assert u.dtype == np.float32 and u.shape == (sc.loop_frames, 2)
    assert np.allclose(u.mean(0), 500.0, rtol=1e-6)
    intensity = u.std(0) / u.mean(0)
    # whole-frame delay (0 and 0.5 s): exactly the turbulence at the frames
    assert np.allclose(intensity, 0.3, rtol=1e-5), intensity
    # frames past the loop wrap
    assert np.array_equal(wf.root_speed([3, 3 + sc.loop_frames]), wf.root_speed([3, 3]))


def test_gust_size_sets_the_correlation_time():
    """A gust of size L passes in about L / U: the wind's correlation time scales with gust_size."""
    from scipy.integrate import quad
    from scipy.optimize import brentq

    lags = {}
    for gust in (100.0, 400.0):
        sc = make_scene(period=60.0, gust=gust, speed=400.0)
        wf = wind.WindField(sc, build_rig(sc), substeps=8)
        g = wf.g_table
        acf = np.fft.irfft(np.abs(np.fft.rfft(g)) ** 2, g.size) / (g.size * g.var())
        lags[gust] = lag = np.argmax(acf < np.exp(-1)) * wf.step_s
        # the continuous spectrum (1 + (f/fc)^2)^(-5/6), fc = U / (2 pi L), cut at fps / 2
        fc, top = 400.0 / (2 * np.pi * gust), sc.fps / 2
        spec = lambda f: (1 + (f / fc) ** 2) ** (-5 / 6)  # noqa: E731
        var = quad(spec, 0, top, limit=400)[0]

        def rho(tau):
            return quad(spec, 0, top, weight="cos", wvar=2 * np.pi * tau, limit=400)[0] / var - np.exp(-1)

        expected = brentq(rho, 1e-4, 5.0)
        tol = 0.05 * expected + wf.step_s
        assert abs(lag - expected) < tol, f"gust {gust}: lag {lag:.4g} s, expected {expected:.4g} s, tol {tol:.3g} s"
    assert 3.0 < lags[400.0] / lags[100.0] < 4.5, lags
