"""Long loops: the wind synthesised by segments (dynamics/wind.py SegmentedSeries, METHOD.md section 3).

A wind table of more than ``wind.BLOCKED_WIND_NODES`` nodes is never held whole: the planner and the
frame server read windows of nodes made on demand. ``DYNTEX_WIND_BLOCKED_NODES=0`` forces that path
on a short loop, where the physics tests' statistics can be measured over every frame; the memory of
a 10^6 s loop is checked by estimate and by the peak resident memory of rendering its frame 0.
"""

import os
import resource
import subprocess
import sys

import numpy as np
import pytest

from dyntex_cl import budget
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.dynamics import wind
from dyntex_cl.dynamics.motion import Motion
from dyntex_cl.dynamics.plan import choose_substeps, plan_memory_bytes
from dyntex_cl.scene.parse import load_scene, parse_scene
from dyntex_cl.scene.rig import build_rig

from conftest import write_tiny_scene
from test_physics import decay_time, linear_tip, rms_about_mean, scene_text, simulate, stem, tip, wind_unit

GIB = 2 ** 30


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


@pytest.fixture(scope="module")
def forced():
    """The segmented synthesis on every table, with hops of 1024 nodes (or 32 damping times)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DYNTEX_WIND_BLOCKED_NODES", "0")
        mp.setenv("DYNTEX_WIND_SEGMENT_NODES", "1024")
        yield


def one_loop_scene(tmp_path, **kw):
    skels = [stem(f"tau{tau}", 300.0 + 500.0 * i, f=2.0, amp=12.0, tau=tau, modes=1, lean=4.0 * i)
             for i, tau in enumerate((0.5, 1.0, 2.0))]
    return scene_text(skels, period=300.0, speed=2000.0, gust=30.0, turbulence=0.4, **kw)


@pytest.fixture(scope="module")
def resonant(rt, forced, tmp_path_factory):
    """test_physics's three 2 Hz skeletons (damping 0.5, 1, 2 s, a 300 s loop) on the segmented wind."""
    folder = tmp_path_factory.mktemp("blocked")
    sc = parse_scene(one_loop_scene(folder), folder / "scene.toml", check_images=False)
    motion = Motion.from_scene(rt, sc, build_rig(sc))
    assert motion.windfield.blocked and motion.windfield.g_table is None
    assert motion.windfield.segments >= 4
    return simulate(rt, folder, one_loop_scene(folder)), motion


def test_short_loops_keep_the_whole_table(tmp_path):
    sc = parse_scene(one_loop_scene(tmp_path), tmp_path / "scene.toml", check_images=False)
    wf = wind.WindField(sc, build_rig(sc), 4)
    assert not wf.blocked and wf.g_table.shape == (wf.table_len,) and wf.coefficients().segments == 0


def test_segmented_series_is_periodic_unit_variance_and_random_access(forced, tmp_path):
    sc = parse_scene(one_loop_scene(tmp_path), tmp_path / "scene.toml", check_images=False)
    wf = wind.WindField(sc, build_rig(sc), 4)
    N = wf.table_len
    g = wf.g.span(0, N)
    assert np.array_equal(wf.g.span(N - 50, N + 50), np.concatenate([g[-50:], g[:50]]))      # exactly periodic
    nodes = np.random.default_rng(0).integers(-3 * N, 3 * N, 2000)
    assert np.array_equal(wf.g(nodes), g[np.mod(nodes, N)])
    assert abs(g.mean()) < 1e-12 and abs(g.var() - 1.0) < 1e-9
    h = wf.h.span(0, N)
    assert abs(np.corrcoef(g, h)[0, 1]) < 0.1                       # independent streams
    # no jumps at the cross-fades: the largest step is an ordinary one
    steps = np.abs(np.diff(g))
    assert steps.max() < 8 * np.median(steps) + 10 * np.std(steps)
    # stored and rebuilt: the same values
    again = wind.WindField.from_coefficients(wf.coefficients())
    assert np.array_equal(again.g.span(0, N), g) and np.array_equal(again.mean_drag, wf.mean_drag)


@pytest.mark.parametrize("first,last", [(0, 400), (1000, 1600), (35000, 36100), (71950, 72000)])
def test_device_window_rows_are_the_table_rows(forced, tmp_path, first, last):
    """Skeletons upstream and downstream (delays of both signs): each reads from its window what it
    would read from the whole table, across the period's end too."""
    skels = [stem("a", 100.0), stem("b", 1900.0), stem("c", 900.0)]
    sc = parse_scene(scene_text(skels, period=300.0, speed=100.0), tmp_path / "scene.toml", check_images=False)
    wf = wind.WindField(sc, build_rig(sc), 4)
    N, table = wf.table_len, wf.device_table()
    off, rows = wf.device_window(first, last)
    assert rows.shape[0] < N
    for shift in list(wf.shift_index) + [0]:                     # 0: the padding lanes of a level
        j = np.mod(np.arange(first, last + 1) - shift, N)
        assert np.array_equal(rows[np.mod(j - off, N)], table[j])


def test_rms_sway_and_lean_are_met(resonant):
    cache, _ = resonant
    d = linear_tip(cache)
    rms = np.array([rms_about_mean(d[:, s]) for s in range(3)])
    assert np.allclose(rms, 12.0, rtol=1e-5), f"RMS of the linearised tip {rms} px, amplitude 12 px"
    mean = d.mean(axis=0) @ wind_unit(0.0)
    assert np.allclose(mean, [0.0, 4.0, 8.0], atol=1e-4), f"mean linearised tip along the wind {mean} px"


def test_turbulence_is_the_intensity_of_the_wind(resonant):
    u = resonant[0]["wind"].astype(np.float64)
    assert np.allclose(u.mean(0), 2000.0, rtol=1e-5)
    assert np.allclose(u.std(0) / u.mean(0), 0.4, rtol=1e-3)


def test_spectral_peak_and_damping_time(resonant):
    t = tip(resonant[0])
    freq = np.fft.rfftfreq(t.shape[0], 1 / 30.0)
    for s, tau in ((1, 1.0), (2, 2.0)):
        power = np.abs(np.fft.rfft(t[:, s] - t[:, s].mean())) ** 2
        peak = freq[np.argmax(np.convolve(power, np.ones(9) / 9, mode="same"))]
        assert peak == pytest.approx(2.0, rel=0.03), f"tau {tau}: spectral peak at {peak:.3f} Hz"
    est = [decay_time(t[:, s], 30.0) for s in range(3)]
    for got, tau in zip(est, (0.5, 1.0, 2.0)):
        assert got == pytest.approx(tau, rel=0.3), f"damping time {tau} s: autocorrelation decays in {got:.3g} s"


def test_the_loop_closes_and_the_seam_is_an_ordinary_step(resonant):
    cache, motion = resonant
    F = motion.loop_frames
    for x0, y_end in motion.period_closure():
        assert np.isfinite(x0).all() and np.isfinite(y_end).all()            # padding lanes included
        scale = np.abs(x0).max()
        err = np.abs(y_end - x0).max()
        assert err < F * motion.substeps * 16 * 2.0 ** -24 * scale, f"x(T) - x0 = {err:.3g}"
    q = motion.modal(np.array([0, F, F - 1, 2 * F - 1]))
    assert np.array_equal(q[0], q[1]) and np.array_equal(q[2], q[3])
    all_q = cache["modal"].astype(np.float64)
    assert np.array_equal(all_q[0], q[0])
    steps = np.abs(np.diff(all_q, axis=0)).max(axis=(1, 2))
    seam = np.abs(all_q[0] - all_q[-1]).max()
    assert seam <= steps.max() and seam <= 4 * np.median(steps), \
        f"seam {seam:.3g} px vs frame steps: median {np.median(steps):.3g}, max {steps.max():.3g}"


@pytest.mark.parametrize("direction,sign", [(0.0, 1), (180.0, -1)])
def test_gust_delay_between_two_equal_skeletons(rt, forced, tmp_path, direction, sign):
    skels = [stem("A", 200.0, f=0.8, amp=10.0), stem("B", 400.0, f=0.8, amp=10.0)]
    c = simulate(rt, tmp_path, scene_text(skels, period=120.0, speed=400.0, direction=direction))
    t = tip(c)
    a, b = t[:, 0] - t[:, 0].mean(), t[:, 1] - t[:, 1].mean()
    xcorr = np.fft.irfft(np.conj(np.fft.rfft(a)) * np.fft.rfft(b), a.size)
    lag = (np.argmax(xcorr) + a.size // 2) % a.size - a.size // 2
    expected = sign * round(200.0 / 400.0 * 30)
    assert lag == expected, f"B lags A by {lag} frames; expected {expected}"
    err = np.abs(np.roll(a, expected) - b).max()
    assert err < 1e-4 * np.abs(a).max(), f"shifted sways differ by {err:.3g} px"


def long_loop(tmp_path, fps=30):
    scene = write_tiny_scene(tmp_path / "s", fps=fps)
    scene.write_text(scene.read_text().replace("period = 1.0", "period = 1e6"))
    return scene


def test_memory_estimate_of_a_million_second_loop_is_under_2_gb(tmp_path):
    sc = load_scene(long_loop(tmp_path))
    rig = build_rig(sc)
    N = sc.loop_frames * choose_substeps(rig, sc.fps, rig.max_modes)
    assert wind.is_blocked(N)
    assert plan_memory_bytes(sc) < 2 * GIB
    est = budget.estimate(sc)
    assert est.host + est.device < 2 * GIB, est.lines()
    item = next(i for i in est.items if i.name == "wind synthesis")
    assert "segments" in item.cause and item.host < 256 << 20


FRAME0 = """
import resource, subprocess, sys
res = subprocess.run([sys.executable, "-m", "dyntex_cl", "render", {scene!r}, "-o", {out!r}, "--frames", "0",
                      "--quiet", "--no-cache"], capture_output=True, text=True)
sys.stderr.write(res.stderr)
print(res.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024)
"""


@pytest.mark.slow
def test_frame_0_of_a_million_second_loop_renders_in_under_2_gb(tmp_path):
    """12 fps x 10^6 s = 1.2e7 frames, 4.8e7 wind nodes, planned (no prepared-rig cache) and rendered:
    about 40 s on two cores."""
    scene = long_loop(tmp_path, fps=12)
    out = tmp_path / "out" / "f.####.png"
    script = FRAME0.format(scene=str(scene), out=str(out))
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600,
                         env=dict(os.environ))
    rc, peak = res.stdout.split()
    assert rc == "0", res.stderr
    assert (tmp_path / "out" / "f.0000.png").is_file()
    assert int(peak) < 2 * GIB, f"peak resident memory {int(peak) / GIB:.2f} GiB"


def test_a_stored_plan_serves_the_same_frames(rt, resonant):
    """The segmented wind is stored as its seed, layout and normalisation (MotionPlan.to_arrays) and
    rebuilt bit for bit: the frames served from the stored plan are the planner's."""
    from dyntex_cl.dynamics.plan import MotionPlan

    _, motion = resonant
    arrays, fields = motion.plan.to_arrays()
    assert fields["wind"]["segments"] == motion.windfield.segments and arrays["wind.g_phase"].size == 0
    served = Motion(rt, motion.rig, MotionPlan.from_arrays(arrays, fields))
    frames = np.array([0, 1, 4000, motion.loop_frames - 1])
    assert np.array_equal(served.modal(frames), motion.modal(frames))
    assert np.array_equal(served.wind(frames), motion.wind(frames))
