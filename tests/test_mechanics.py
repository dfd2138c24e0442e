"""Modal mechanics (METHOD.md section 2): mode shapes, coefficients and the exact discretisation.

References are float64: numerical quadrature and finite differences for the
mode shapes, and Van Loan's construction with scipy.linalg.expm (slow,
obviously correct) for the step coefficients.
"""

from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import quad

from dyntex_cl.dynamics import mechanics
from dyntex_cl.errors import InputError
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.scene.parse import parse_scene

R4 = np.arange(4)


def test_roots_solve_the_frequency_equation():
    b = np.array(mechanics.cantilever_roots())
    residual = np.cos(b) * np.cosh(b) + 1.0
    # |d/db (cos b cosh b)| is about cosh b, so the residual allowed grows with it
    tol = 4e-16 * np.cosh(b) * b
    assert np.all(np.abs(residual) < tol), f"residual {residual} / tol {tol}"
    assert np.allclose(b, [1.875104, 4.694091, 7.854757, 10.995541], atol=1e-6)


@pytest.mark.parametrize("r", range(4))
def test_mode_shape_normalisation_and_boundary_conditions(r):
    norm, _ = quad(lambda s: float(mechanics.mode_shape(r, s)) ** 2, 0, 1, epsabs=1e-13)
    assert abs(norm - 1.0) < 1e-9, f"integral V^2 = {norm}"
    assert abs(abs(mechanics.tip_value(r)) - 2.0) < 1e-9
    assert mechanics.tip_value(r) == pytest.approx(2.0 * (-1) ** r, abs=1e-9)
    # clamped root: V(0) = V'(0) = 0
    assert abs(mechanics.mode_shape(r, 0.0)) < 1e-12
    assert abs(mechanics.mode_slope(r, 0.0)) < 1e-9


def test_participation_matches_quadrature_and_method_table():
    beta = mechanics.participation(R4)
    for r in range(4):
        ref, _ = quad(lambda s: float(mechanics.mode_shape(r, s)), 0, 1, epsabs=1e-13)
        assert abs(beta[r] - ref) < 1e-10, f"mode {r}: {beta[r]} vs quadrature {ref}"
    assert np.allclose(beta, [0.7830, 0.4339, 0.2544, 0.1819], atol=5e-5)


@pytest.mark.parametrize("r", range(4))
def test_mode_slope_is_the_derivative(r):
    s = np.linspace(0.05, 0.95, 19)
    d = 1e-6
    fd = (mechanics.mode_shape(r, s + d) - mechanics.mode_shape(r, s - d)) / (2 * d)
    err = np.abs(mechanics.mode_slope(r, s) - fd).max()
    tol = 1e-6 * (1 + np.abs(fd).max())
    assert err < tol, f"err {err:.3g} / tol {tol:.3g}"


def test_frequencies_and_damping_coefficient():
    f = np.array([0.5, 2.0])
    tau = np.array([1.5, 0.4])
    omega, c = mechanics.modal_frequencies(f, tau, 4)
    assert np.allclose(omega[:, 0], 2 * np.pi * f, rtol=1e-15)
    assert np.allclose(omega / omega[:, :1], [1, 6.267, 17.547, 34.386], atol=1e-3)
    assert np.allclose(c, 2.0 / ((2 * np.pi * f) ** 2 * tau), rtol=1e-15)
    # mode 1's free decay envelope exp(-c w^2 t / 2) is exp(-t / tau)
    assert np.allclose(c * omega[:, 0] ** 2 / 2, 1.0 / tau, rtol=1e-14)


def van_loan(w, z, beta, h):
    """Exact P, g0, g1 in the physical basis (q, q') from scipy's expm of the augmented matrix."""
    aug = np.zeros((4, 4))
    aug[:2, :2] = [[0.0, 1.0], [-w * w, -2.0 * z * w]]
    aug[1, 2] = beta
    aug[2, 3] = 1.0
    e = scipy.linalg.expm(aug * h)
    ga, gb = e[:2, 2], e[:2, 3] / h
    return e[:2, :2], ga - gb, gb


CASES = [  # (omega rad/s, zeta, expected basis)
    (4.0, 0.05, mechanics.BASIS_ROTATION),
    (40.0, 0.6, mechanics.BASIS_ROTATION),
    (30.0, 0.985, mechanics.BASIS_PHYSICAL),
    (30.0, 1.0, mechanics.BASIS_PHYSICAL),
    (30.0, 1.015, mechanics.BASIS_PHYSICAL),
    (60.0, 1.5, mechanics.BASIS_DIAGONAL),
    (2000.0, 30.0, mechanics.BASIS_DIAGONAL),   # stiff: the fast eigenvalue times h is -1e4
    (0.01, 0.3, mechanics.BASIS_ROTATION),      # slow: |lambda h| tiny, phi functions by series
]


@pytest.mark.parametrize("w,z,basis", CASES)
def test_discretisation_matches_van_loan(w, z, basis):
    h = 1.0 / 120.0
    beta = 0.78
    d = mechanics.discretise([w], [z], [beta], h)
    assert d.basis[0] == basis
    Phi, G0, G1 = van_loan(w, z, beta, h)
    T = d.T[0]
    # back to the physical basis: x = T y
    P_phys = T @ d.P[0] @ np.linalg.inv(T)
    g0_phys, g1_phys = T @ d.g0[0], T @ d.g1[0]
    scale_p = np.abs(Phi).max()
    scale_g = max(np.abs(G0).max(), np.abs(G1).max())
    e_p = np.abs(P_phys - Phi).max() / scale_p
    e_g = max(np.abs(g0_phys - G0).max(), np.abs(g1_phys - G1).max()) / scale_g
    assert e_p < 1e-10, f"P: relative error {e_p:.3g} / tol 1e-10"
    assert e_g < 1e-9, f"g0, g1: relative error {e_g:.3g} / tol 1e-9"
    # readouts: q = m . y, q' = md . y, q'' = ma . y + beta F
    y = np.array([0.3, -0.7])
    x = T @ y
    assert d.m[0] @ y == pytest.approx(x[0], rel=1e-12, abs=1e-12)
    assert d.md[0] @ y == pytest.approx(x[1], rel=1e-12, abs=1e-12)
    qdd = -w * w * x[0] - 2 * z * w * x[1] + beta * 0.9
    assert d.ma[0] @ y + d.beta[0] * 0.9 == pytest.approx(qdd, rel=1e-12, abs=1e-9 * w * w)


def test_rotation_form_structure():
    d = mechanics.discretise([5.0, 9.0], [0.1, 0.4], [1.0, 1.0], 0.01)
    P = d.P
    assert np.array_equal(P[:, 0, 0], P[:, 1, 1]) and np.array_equal(P[:, 0, 1], -P[:, 1, 0])
    radius = np.hypot(P[:, 0, 0], P[:, 0, 1])
    assert np.allclose(radius, np.exp(-np.array([0.1 * 5.0, 0.4 * 9.0]) * 0.01), rtol=1e-14)


def test_padding_slots_are_zero():
    d = mechanics.discretise([0.0, 3.0], [0.0, 0.2], [0.5, 0.5], 0.01)
    assert d.basis[0] == mechanics.BASIS_NONE
    for a in (d.P[0], d.g0[0], d.g1[0], d.m[0], d.ma[0]):
        assert not np.any(a)
    assert d.beta[0] == 0.0


def test_period_transition_is_the_power_of_the_rounded_step():
    d = mechanics.discretise([5.0, 40.0, 100.0], [0.02, 0.9, 3.0], [1, 1, 1], 1 / 120)
    P32 = d.P.astype(np.float32)
    steps = 1000
    ref = np.repeat(np.eye(2)[None], 3, 0)
    for _ in range(steps):
        ref = np.einsum("nij,njk->nik", P32.astype(np.float64), ref)
    got = mechanics.period_transition(P32, steps)
    err = np.abs(got - ref).max()
    assert err < 1e-13, f"err {err:.3g}"


def test_frequency_at_or_above_half_the_frame_rate_is_refused():
    with pytest.raises(InputError, match="skeleton 'fast'.*half the frame rate"):
        mechanics.check_frequencies(["slow", "fast"], [1.0, 15.0], 30.0)
    mechanics.check_frequencies(["slow"], [14.99], 30.0)
    text = """
[scene]
width = 100
height = 100
fps = 24
period = 4.0
[[layers]]
image = "a.png"
[[layers.skeletons]]
name = "quick"
points = [[10, 90], [10, 10]]
frequency = 12.0
"""
    with pytest.raises(InputError) as info:
        parse_scene(text, Path("/tmp/scene.toml"), check_images=False)
    assert "skeletons[0].frequency" in str(info.value) and "half the frame rate" in str(info.value)


def test_segment_slopes_against_a_direct_loop():
    text = """
[scene]
width = 200
height = 200
fps = 30
period = 2.0
[[layers]]
image = "a.png"
[[layers.skeletons]]
points = [[10, 190], [12, 120], [20, 60], [35, 10]]
frequency = 1.0
modes = 3
[[layers.skeletons]]
points = [[100, 190], [100, 100]]
frequency = 1.0
modes = 1
"""
    rig = build_rig(parse_scene(text, Path("/tmp/scene.toml"), check_images=False))
    got = mechanics.segment_slopes(rig, 4)
    ref = np.zeros_like(got)
    for s in range(rig.count):
        poly = rig.polyline(s)
        seg = [np.hypot(*(poly[k + 1] - poly[k])) for k in range(len(poly) - 1)]
        x = np.concatenate([[0.0], np.cumsum(seg)]) / np.sum(seg)
        for k in range(len(poly) - 1):
            for r in range(int(rig.modes[s])):
                dv = mechanics.mode_shape(r, x[k + 1]) - mechanics.mode_shape(r, x[k])
                ref[rig.offsets[s] + k, r] = dv / seg[k]
    err = np.abs(got - ref).max()
    assert err < 1e-12, f"err {err:.3g}"
    # small deflection: summing the secant slopes over a straight skeleton gives V_r(1) exactly
    tip = (got[rig.offsets[1]:rig.offsets[2] - 1, 0] * 90.0).sum()
    assert tip == pytest.approx(2.0, abs=1e-12)


def test_tip_vectors_are_the_derivative_of_the_posed_tip():
    """e_r = d(tip)/dq_r at q = 0 of the stretch-free pose (METHOD.md section 6), by central differences.

    The reference pose is written out here in float64: each segment turned by
    atan of its secant slope, chained from the root. Its tip is smooth in q,
    so a central difference of step h has error ~ h^2 |d^3 tip / dq^3|, about
    h^2 L max|slope|^3 ~ 1e-10 px here; the tolerance is 1e-8 px per px of q.
    """
    text = """
[scene]
width = 400
height = 400
fps = 30
period = 2.0
[[layers]]
image = "a.png"
[[layers.skeletons]]
name = "arc"
points = [[10, 390], [12.2, 350.6], [20.4, 312.0], [34.2, 275.4], [53.3, 241.0], [77.2, 210.0], [105.6, 183.0]]
frequency = 1.0
modes = 4
[[layers.skeletons]]
name = "straight"
points = [[200, 390], [210, 300], [220, 210]]
frequency = 1.0
modes = 3
"""
    rig = build_rig(parse_scene(text, Path("/tmp/scene.toml"), check_images=False))
    got = mechanics.tip_vectors(rig, 4)
    assert got.shape == (2, 4, 2)
    slopes = mechanics.segment_slopes(rig, 4)

    def posed_tip(s, q):
        o, e = rig.offsets[s], rig.offsets[s + 1]
        rest = rig.rest_points[o:e]
        tip = rest[0].copy()
        for k in range(e - o - 1):
            theta = np.arctan(slopes[o + k] @ q)
            ex, ey = rest[k + 1] - rest[k]
            tip += [np.cos(theta) * ex - np.sin(theta) * ey, np.sin(theta) * ex + np.cos(theta) * ey]
        return tip

    h = 1e-3
    for s in range(rig.count):
        for r in range(4):
            dq = np.zeros(4)
            dq[r] = h
            fd = (posed_tip(s, dq) - posed_tip(s, -dq)) / (2 * h)
            err = np.abs(got[s, r] - fd).max()
            assert err < 1e-8, f"{rig.names[s]} mode {r}: e_r {got[s, r]} vs difference {fd}: error {err:.3g}"
    # a straight skeleton: V_r(1) along its normal, 0 past its 3 modes
    chord = rig.rest_points[rig.offsets[2] - 1] - rig.rest_points[rig.offsets[1]]
    normal = np.array([-chord[1], chord[0]]) / np.hypot(*chord)
    ref = mechanics.tip_value(np.arange(3))[:, None] * normal
    assert np.abs(got[1, :3] - ref).max() < 1e-12 and not got[1, 3].any()
    # the arc: its segments turn about their own directions, so e_r is not V_r(1) times the
    # chord normal (what issue 3's scalar calibration assumed): 10% off for mode 1, more above
    arc = rig.polyline(0)
    chord = arc[-1] - arc[0]
    normal = np.array([-chord[1], chord[0]]) / np.hypot(*chord)
    off = np.hypot(*(got[0] - mechanics.tip_value(np.arange(4))[:, None] * normal).T)
    assert off[0] > 0.15 and np.all(off[1:] > 0.5), f"|e_r - V_r(1) n| = {off}"
