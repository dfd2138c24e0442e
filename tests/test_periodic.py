"""The periodic solution (METHOD.md eq. 3, section 4): kernels/dynamics/periodic.cl and the loop it closes.

* The sketch's truncated sum of N shifted responses converges to the closed
  form (I - Phi_T)^-1 x(T) as N grows, geometrically at the rate |Phi_T|.
* The periodic solution the planner computes equals the steady state computed
  independently in the frequency domain (float64).
* Integrating one period from the periodic state comes back to it: frame F is
  frame 0 to float rounding.
"""

from pathlib import Path

import numpy as np
import pyopencl as cl
import pytest

from dyntex_cl.dynamics import mechanics
from dyntex_cl.dynamics.motion import Motion
from dyntex_cl.dynamics.oscillator import PERIODIC_PARAMS, pack, periodic_kernel
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.scene.parse import parse_scene
from dyntex_cl.dynamics.wind import WindField

EPS32 = 2.0 ** -24


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


def run_periodic(rt, name, n, y_end, coef, n_shifts=None):
    mf = cl.mem_flags
    def ro(a):
        return cl.Buffer(rt.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a, np.float32))

    out = cl.Buffer(rt.ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=np.full(2 * n, np.nan, np.float32))
    method = name.removeprefix("periodic_")
    knl = periodic_kernel(rt, method)
    params = pack(PERIODIC_PARAMS, n=n, n_shifts=n_shifts if n_shifts is not None else 0)
    bufs = {"minv" if method == "closed" else "phi_t": ro(coef), "y_end": ro(y_end), "y0": out}  # alive until enqueued
    knl(rt.queue, (n,), None, p=params, **bufs)
    host = np.empty(2 * n, np.float32)
    cl.enqueue_copy(rt.queue, host, out)
    return host.reshape(2, n)


def test_truncated_sum_converges_to_the_closed_form(rt):
    rng = np.random.default_rng(0)
    n = 50
    omega = 2 * np.pi * rng.uniform(0.2, 5.0, n)
    zeta = np.r_[rng.uniform(0.005, 0.3, n - 10), rng.uniform(1.1, 4.0, 10)]
    d = mechanics.discretise(omega, zeta, np.ones(n), 1 / 120)
    steps = 240                                             # a 2 s period
    P32 = d.P.astype(np.float32)
    phi_t = mechanics.period_transition(P32, steps)
    minv = np.linalg.inv(np.eye(2)[None] - phi_t)
    y_end = rng.normal(size=(2, n)).astype(np.float32)
    exact = np.einsum("nij,jn->in", minv, y_end.astype(np.float64))       # float64 closed form
    closed = run_periodic(rt, "periodic_closed", n, y_end, minv.reshape(n, 4).T)
    cond = np.linalg.norm(minv, axis=(1, 2))
    tol = 8 * EPS32 * cond * np.abs(y_end).max(0) * 2
    err = np.abs(closed - exact).max(0)
    assert np.all(err < tol), f"closed form: worst error/tol {np.max(err / tol):.3g}"
    rho = np.abs(np.linalg.eigvals(phi_t)).max(1)           # |Phi_T|: the rate of convergence
    prev = None
    for shifts in (1, 2, 4, 8, 16, 64, 256, 2048):
        trunc = run_periodic(rt, "periodic_truncated", n, y_end, phi_t.reshape(n, 4).T, shifts)
        err = np.abs(trunc - exact).max(0)
        # the remainder of the geometric series after N terms, plus float32 rounding of the sum
        bound = rho ** shifts * cond * np.abs(y_end).max(0) * 2 + 4 * shifts * EPS32 * cond * np.abs(y_end).max(0) * 2
        assert np.all(err <= bound), f"{shifts} shifts: worst error/bound {np.max(err / bound):.3g}"
        if prev is not None:
            slow = rho ** shifts > 1e-3
            assert np.all(err[slow] <= prev[slow] * 1.01), "the truncated sum does not converge"
        prev = err
    assert np.all(np.abs(trunc - closed).max(0) < 8 * tol + 2048 * 4 * EPS32 * cond * np.abs(y_end).max(0) * 2)


SCENE = """
[scene]
width = 1200
height = 700
fps = 30
period = {period}
seed = 4
[wind]
speed = 300.0
direction = 10.0
turbulence = 0.5
gust_size = 150.0
strength = 1.0
[[layers]]
image = "a.png"
[[layers.skeletons]]
name = "light"
points = [[100, 650], [104, 450], [110, 250]]
frequency = 0.9
amplitude = 12.0
damping_time = {tau}
modes = 3
[[layers.skeletons]]
name = "stiff"
points = [[700, 650], [700, 400]]
frequency = 2.5
amplitude = 5.0
damping_time = 0.3
lean = 3.0
modes = 2
"""


def steady_state(force, w, z, beta, step_s, aliases=400):
    """Periodic response at the nodes to the piecewise linear interpolant of ``force`` (float64).

    The interpolant's Fourier coefficient at harmonic m is X_(m mod N) sinc^2(pi m / N)
    (X the DFT of the samples / N); each harmonic is multiplied by
    H(w_m) = beta / (w^2 - w_m^2 + 2 i z w w_m), summed over the aliases m = k + p N.
    """
    N = force.shape[0]
    k = np.fft.fftfreq(N, 1.0 / N)                        # signed harmonic numbers
    G = np.zeros(N, complex)
    for p in range(-aliases, aliases + 1):
        m = k + p * N
        wm = 2 * np.pi * m / (N * step_s)
        x = np.pi * m / N
        sinc2 = np.where(m == 0, 1.0, np.sin(np.where(m == 0, 1.0, x)) ** 2 / np.where(m == 0, 1.0, x) ** 2)
        G += beta * sinc2 / (w * w - wm * wm + 2j * z * w * wm)
    return np.fft.ifft(np.fft.fft(force) * G).real


@pytest.mark.parametrize("periodic", ["closed", "truncated"])
def test_periodic_solution_equals_frequency_domain_steady_state(rt, periodic):
    sc = parse_scene(SCENE.format(period=6.0, tau=6.0), Path("/tmp/periodic/scene.toml"), check_images=False)
    rig = build_rig(sc)
    motion = Motion.from_scene(rt, sc, rig, periodic=periodic, n_shifts=4000)
    plan = motion.plan
    F, M = sc.loop_frames, motion.substeps
    got = motion.modal(np.arange(F)).astype(np.float64)
    wf = WindField(sc, rig, M)
    nodes = np.arange(F * M)
    drag = wf.drag(nodes) + (wf.mean_drag - wf.mean_drag.astype(np.float32))   # the device's float32 mean
    for s in range(rig.count):
        for r in range(int(rig.modes[s])):
            w, z, beta = plan.omega[s, r], plan.zeta[s, r], plan.beta[s, r]
            q_unit = steady_state(drag[:, s], w, z, beta, plan.step_s)[::M]
            ref = plan.gain[s] * q_unit + plan.qbar[s, r]
            scale = np.abs(ref).max() + np.abs(plan.gain[s] * q_unit).max()
            # both passes and, for the truncated sum, its 4000 terms, at <= 4 roundings a step
            tol = (2 * F * M + (4000 if periodic == "truncated" else 0)) * 4 * EPS32 * scale
            err = np.abs(got[:, s, r] - ref).max()
            assert err < tol, f"{rig.names[s]} mode {r + 1}: error {err:.3g} px / tol {tol:.3g} px"


def test_the_loop_closes_and_frame_F_is_frame_0(rt):
    sc = parse_scene(SCENE.format(period=4.0, tau=20.0), Path("/tmp/periodic/scene.toml"), check_images=False)
    motion = Motion.from_scene(rt, sc, build_rig(sc))
    F = sc.loop_frames
    for x0, y_end in motion.period_closure():
        scale = np.abs(x0).max()
        tol = F * motion.substeps * 4 * EPS32 * scale * 4
        err = np.abs(y_end - x0).max()
        assert err < tol, f"state after one period differs from the periodic state by {err:.3g} / tol {tol:.3g}"
    q = motion.modal(np.array([0, F, 2 * F, F - 1, 2 * F - 1]))
    assert np.array_equal(q[0], q[1]) and np.array_equal(q[0], q[2]) and np.array_equal(q[3], q[4])
    # no seam: the step from the last frame to the first is like any other step
    all_q = motion.modal(np.arange(F))
    steps = np.abs(np.diff(all_q, axis=0)).max(axis=(1, 2))
    seam = np.abs(all_q[0] - all_q[-1]).max()
    assert seam <= 1.5 * steps.max(), f"seam {seam:.3g} px vs largest frame step {steps.max():.3g} px"
