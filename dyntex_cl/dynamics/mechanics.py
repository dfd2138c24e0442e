"""Modal mechanics of a skeleton (METHOD.md section 2) and the exact discretisation of eq. 2.

A skeleton is a clamped-free (cantilever) beam of arc length ``L``. Its lateral
deflection is ``v(x, t) = sum_r V_r(x / L) q_r(t)`` (eq. 1) and each modal
coordinate obeys (eq. 2)::

    q_r'' + c w_r^2 q_r' + w_r^2 q_r = beta_r F(t)

with ``w_1 = 2 pi f``, ``w_r = w_1 (b_r / b_1)^2``, ``c = 2 / (w_1^2 tau)`` (so that
mode 1 decays as ``exp(-t / tau)``) and ``beta_r = integral_0^1 V_r ds`` (the load
participation of a load spread uniformly along the beam). ``F`` is the modal
force per unit ``beta``: the skeleton's gain times its normalised drag, minus
its base excitation (``oscillator.cl`` assembles it).

Everything here runs on the host in float64: the device only runs the
recurrence ``y <- P y + g0 F_k + g1 F_{k+1}`` (``dynamics/oscillator.cl``) with
the coefficients computed by :func:`discretise`.

Examples
--------
>>> import numpy as np
>>> omega, c = modal_frequencies(np.array([1.0]), np.array([2.0]), 3)
>>> np.round(omega[0] / omega[0, 0], 3)
array([ 1.   ,  6.267, 17.547])
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import InputError
from ..scene.parse import MAX_MODES

# Basis choice per oscillator (see :func:`discretise`).
BASIS_ROTATION = 0      # underdamped: y = (q, (q' - sigma q) / omega_d), P is a scaled rotation
BASIS_DIAGONAL = 1      # overdamped: y = the two real eigen-components, q = y0 + y1
BASIS_PHYSICAL = 2      # near critical: y = (q, q' / w), P from a Taylor series of expm
BASIS_NONE = 3          # a padding slot (mode past the skeleton's count): all coefficients 0

# Within this distance of critical damping the two eigen-bases become
# ill-conditioned (their basis matrix is singular at zeta = 1), so a scaled
# physical basis is used instead; at |zeta - 1| = 0.02 the eigen-bases have a
# condition number of about 5, well inside what float32 coefficients tolerate.
CRITICAL_BAND = 0.02


@lru_cache(maxsize=None)
def cantilever_roots() -> tuple:
    """The first :data:`MAX_MODES` roots ``b_r`` of ``cos b cosh b = -1`` (float64).

    Returns
    -------
    tuple of float
        ``(1.875104..., 4.694091..., 7.854757..., 10.995541...)``.
    """
    roots = []
    for b in (1.875104, 4.694091, 7.854757, 10.995541)[:MAX_MODES]:     # METHOD.md section 2, 7 digits
        # Newton on cos b + 1 / cosh b = 0, which stays of order one near the
        # higher roots (cosh 11 is 3e4); from 7 digits, 4 steps reach float64.
        for _ in range(4):
            f = math.cos(b) + 1.0 / math.cosh(b)
            df = -math.sin(b) - math.tanh(b) / math.cosh(b)
            b -= f / df
        roots.append(b)
    return tuple(roots)


def _k(r: np.ndarray) -> np.ndarray:
    b = np.asarray(cantilever_roots())[r]
    return (np.cosh(b) + np.cos(b)) / (np.sinh(b) + np.sin(b))


def mode_shape(r, s) -> np.ndarray:
    """Cantilever mode shape ``V_r(s)`` (METHOD.md section 2), ``r`` 0-based, ``s = x / L``.

    Normalised so that ``integral_0^1 V_r^2 ds = 1`` and ``V_r(1) = +-2``.

    Parameters
    ----------
    r : int or array of int
        Mode index, 0 for the first mode.
    s : float or array
        Arc length fraction in [0, 1]; broadcast against ``r``.

    Returns
    -------
    numpy.ndarray
        float64 values of ``V_r(s)``.
    """
    r = np.asarray(r)
    s = np.asarray(s, np.float64)
    b = np.asarray(cantilever_roots())[r]
    k = _k(r)
    x = b * s
    # cosh x - k sinh x = ((1 - k) e^x + (1 + k) e^-x) / 2: k is within 1e-4 of 1 for
    # the higher modes, and this form avoids cancelling two numbers of size e^x.
    hyper = 0.5 * ((1.0 - k) * np.exp(x) + (1.0 + k) * np.exp(-x))
    return hyper - np.cos(x) + k * np.sin(x)


def mode_slope(r, s) -> np.ndarray:
    """``dV_r / ds`` at ``s`` (same conventions as :func:`mode_shape`)."""
    r = np.asarray(r)
    s = np.asarray(s, np.float64)
    b = np.asarray(cantilever_roots())[r]
    k = _k(r)
    x = b * s
    # d/dx (cosh x - k sinh x) = sinh x - k cosh x = ((1 - k) e^x - (1 + k) e^-x) / 2
    hyper = 0.5 * ((1.0 - k) * np.exp(x) - (1.0 + k) * np.exp(-x))
    return b * (hyper + np.sin(x) + k * np.cos(x))


def participation(r) -> np.ndarray:
    """``beta_r = integral_0^1 V_r(s) ds`` in closed form (0.7830, 0.4339, 0.2544, 0.1819)."""
    r = np.asarray(r)
    b = np.asarray(cantilever_roots())[r]
    k = _k(r)
    # integral of cosh - cos - k (sinh - sin) = [sinh - sin - k (cosh + cos)] / b from 0 to 1
    return (np.sinh(b) - np.sin(b) - k * (np.cosh(b) + np.cos(b)) + 2.0 * k) / b


def tip_value(r) -> np.ndarray:
    """``V_r(1)``, the tip value of each mode (+2, -2, +2, -2)."""
    return mode_shape(r, 1.0)


def check_frequencies(names, freq_hz, fps: float, keys=None) -> None:
    """Refuse a first natural frequency at or above half the frame rate (METHOD.md section 2).

    Such motion cannot be shown by the frames; it is a scene error (exit status 2).

    Raises
    ------
    InputError
        Naming the first offending skeleton (and its key path when ``keys`` is given).
    """
    freq_hz = np.asarray(freq_hz, np.float64)
    bad = np.flatnonzero(~(freq_hz < fps / 2.0))
    if bad.size:
        i = int(bad[0])
        where = f"{keys[i]}.frequency" if keys is not None else "frequency"
        raise InputError(f"skeleton '{names[i]}': {where}: got {freq_hz[i]:g} Hz; expected less than half "
                         f"the frame rate ({fps / 2:g} Hz at {fps:g} fps); faster motion cannot be shown")


def modal_frequencies(freq_hz, damping_time_s, r_max: int):
    """Natural angular frequencies ``w_r`` (rad/s) and the damping coefficient ``c`` (s).

    Parameters
    ----------
    freq_hz, damping_time_s : array, shape (S,)
        First natural frequency and damping time of each skeleton.
    r_max : int
        Number of modes to tabulate (1 to 4).

    Returns
    -------
    omega : ndarray, shape (S, r_max)
        ``w_r = 2 pi f (b_r / b_1)^2``.
    c : ndarray, shape (S,)
        ``2 / (w_1^2 tau)``: stiffness-proportional damping, damping ratio ``c w_r / 2``.
    """
    b = np.asarray(cantilever_roots()[:r_max])
    w1 = 2.0 * np.pi * np.asarray(freq_hz, np.float64)
    omega = w1[:, None] * (b / b[0])[None, :] ** 2
    c = 2.0 / (w1 ** 2 * np.asarray(damping_time_s, np.float64))
    return omega, c


def _phi12(x: np.ndarray):
    """``phi_1(x) = (e^x - 1) / x`` and ``phi_2(x) = (e^x - 1 - x) / x^2`` for complex or real ``x``.

    These are the integrals of the exact discretisation with a piecewise linear
    force; for small ``|x|`` the closed forms cancel, so a Taylor series is used.
    """
    x = np.asarray(x)
    small = np.abs(x) < 0.1
    xs = np.where(small, x, 0.0)
    xl = np.where(small, 1.0, x)
    # Taylor series: phi_1 = sum x^n / (n+1)!, phi_2 = sum x^n / (n+2)!; 12 terms
    # leave a remainder below 0.1^12 / 13! ~ 2e-22.
    p1 = np.zeros_like(xs)
    p2 = np.zeros_like(xs)
    term1 = np.ones_like(xs)          # x^n / (n+1)!
    term2 = np.full_like(xs, 0.5)     # x^n / (n+2)!
    for n in range(12):
        p1 = p1 + term1
        p2 = p2 + term2
        term1 = term1 * xs / (n + 2)
        term2 = term2 * xs / (n + 3)
    em1 = np.expm1(xl)
    big1 = em1 / xl
    big2 = (em1 - xl) / (xl * xl)
    return np.where(small, p1, big1), np.where(small, p2, big2)


def _expm_taylor(m: np.ndarray) -> np.ndarray:
    """Batched matrix exponential by scaling and squaring a Taylor series (float64).

    Used only for the near-critical oscillators, whose matrices are not stiff;
    ``scipy.linalg.expm`` does the same job but takes seconds for 10^4 small
    matrices.
    """
    out = np.empty_like(m)
    norms = np.abs(m).sum(axis=-2).max(axis=-1)          # 1-norm of each matrix
    squarings = np.maximum(0, np.ceil(np.log2(np.maximum(norms, 1e-300) / 0.25))).astype(int)
    eye = np.eye(m.shape[-1])
    for s in np.unique(squarings):
        sel = squarings == s
        x = m[sel] / 2.0 ** s
        acc = np.broadcast_to(eye, x.shape).copy()
        term = acc.copy()
        for n in range(1, 18):                            # |x| <= 0.25: remainder < 0.25^18 / 18!
            term = term @ x / n
            acc = acc + term
        for _ in range(s):
            acc = acc @ acc
        out[sel] = acc
    return out


@dataclass(frozen=True)
class Discretisation:
    """Per-oscillator coefficients of the exact recurrence, float64, flat over oscillators.

    The state ``y`` lives in a basis chosen per oscillator (``basis``); the
    physical state is ``x = (q, q') = T y``. One step of length ``h`` with the
    force linear between ``F_k`` and ``F_{k+1}`` is exact::

        y_{k+1} = P y_k + g0 F_k + g1 F_{k+1}

    Readouts: ``q = m . y``, ``q' = md . y``, ``q'' = ma . y + beta F`` (from eq. 2).
    """

    basis: np.ndarray     # (n,) int, BASIS_*
    P: np.ndarray         # (n, 2, 2)
    g0: np.ndarray        # (n, 2)
    g1: np.ndarray        # (n, 2)
    m: np.ndarray         # (n, 2)
    md: np.ndarray        # (n, 2)
    ma: np.ndarray        # (n, 2)
    beta: np.ndarray      # (n,)
    T: np.ndarray         # (n, 2, 2) basis matrix, x = T y
    decay_time_s: np.ndarray   # (n,) 1 / slowest decay rate (0 for padding)


def _rotation_basis(w, z, bt, h: float):
    """``(P, g0, g1, T, decay_time_s)`` of underdamped oscillators (:func:`discretise`), the rotation form."""
    # Underdamped: eigenvalues sigma +- i wd, eigenvector v = (1, lambda) = vr + i vi;
    # T = [vr, vi] = [[1, 0], [sigma, wd]]. With zeta_c = y0 - i y1 = 2 alpha (alpha the
    # complex eigen-coordinate), zeta_c' = lambda zeta_c + 2 gamma F, 2 gamma = -i beta / wd.
    sigma = -z * w
    wd = w * np.sqrt(1.0 - z * z)
    lam = sigma + 1j * wd
    e = np.exp(sigma * h)
    P = np.stack([np.stack([e * np.cos(wd * h), e * np.sin(wd * h)], -1),
                  np.stack([-e * np.sin(wd * h), e * np.cos(wd * h)], -1)], -2)
    p1, p2 = _phi12(lam * h)
    two_gamma = -1j * bt / wd
    k_a = two_gamma * h * p1          # response to a constant force over the step
    k_b = two_gamma * h * p2          # response to a unit ramp (F_{k+1} - F_k)
    ga = np.stack([k_a.real, -k_a.imag], -1)
    gb = np.stack([k_b.real, -k_b.imag], -1)
    g0, g1 = ga - gb, gb
    T = np.stack([np.stack([np.ones_like(w), np.zeros_like(w)], -1),
                  np.stack([sigma, wd], -1)], -2)
    with np.errstate(divide="ignore"):     # an undamped test oscillator never decays
        decay = 1.0 / (z * w)
    return P, g0, g1, T, decay


def _diagonal_basis(w, z, bt, h: float):
    """``(P, g0, g1, T, decay_time_s)`` of overdamped oscillators (:func:`discretise`), the eigenbasis."""
    # Overdamped: real eigenvalues l1 (slow) and l2 (fast); T = [[1, 1], [l1, l2]],
    # each eigen-component is a scalar first-order system y_i' = l_i y_i + c_i F.
    root = np.sqrt(z * z - 1.0)
    # The slow root -w (z - root) cancels for large z; z - root = 1 / (z + root).
    l1 = -w / (z + root)
    l2 = -w * (z + root)
    lam = np.stack([l1, l2], -1)
    cin = np.stack([-bt / (l2 - l1), bt / (l2 - l1)], -1)   # T^-1 (0, beta)
    P = np.einsum("ni,ij->nij", np.exp(lam * h), np.eye(2))
    p1, p2 = _phi12(lam * h)
    ga = cin * h * p1
    gb = cin * h * p2
    g0, g1 = ga - gb, gb
    T = np.stack([np.stack([np.ones_like(w), np.ones_like(w)], -1),
                  np.stack([l1, l2], -1)], -2)
    decay = -1.0 / l1
    return P, g0, g1, T, decay


def _physical_basis(w, z, bt, h: float):
    """``(P, g0, g1, T, decay_time_s)`` of near-critical oscillators (:func:`discretise`), a physical basis."""
    # Near critical: scaled physical basis y = (q, q'/w), where the system matrix
    # w [[0, 1], [-1, -2 zeta]] is well scaled; Van Loan's augmented matrix
    # [[A, b, 0], [0, 0, 1], [0, 0, 0]] gives P and the two input integrals.
    k = w.size
    aug = np.zeros((k, 4, 4))
    aug[:, 0, 1] = w
    aug[:, 1, 0] = -w
    aug[:, 1, 1] = -2.0 * z * w
    aug[:, 1, 2] = bt / w
    aug[:, 2, 3] = 1.0
    e = _expm_taylor(aug * h)
    P = e[:, :2, :2]
    ga = e[:, :2, 2]
    gb = e[:, :2, 3] / h
    g0, g1 = ga - gb, gb
    T = np.stack([np.stack([np.ones_like(w), np.zeros_like(w)], -1),
                  np.stack([np.zeros_like(w), w], -1)], -2)
    # Within the band the slowest rate is at least 0.8 w, and the t e^{-w t}
    # term of a critical pair decays like e^{-w t / 2} or faster: 2 / w bounds it.
    decay = 2.0 / w
    return P, g0, g1, T, decay


def discretise(omega, zeta, beta, step_s: float) -> Discretisation:
    """Exact discretisation of eq. 2 for a flat batch of oscillators.

    Parameters
    ----------
    omega : array, shape (n,)
        Natural angular frequency ``w_r`` in rad/s; 0 marks a padding slot.
    zeta : array, shape (n,)
        Damping ratio ``c w_r / 2``.
    beta : array, shape (n,)
        Load participation (multiplies the modal force).
    step_s : float
        Step ``h`` in seconds.

    Returns
    -------
    Discretisation
        Coefficients in the basis that keeps float32 rounding small:

        * underdamped (``zeta < 1 - CRITICAL_BAND``): the rotation form
          ``P = e^{sigma h} [[cos wd h, sin wd h], [-sin wd h, cos wd h]]``
          (docs/DESIGN.md, float32 conventions: rounding its entries perturbs the eigenvalues by
          about one float32 ulp, where the two-coefficient form drifts);
        * overdamped (``zeta > 1 + CRITICAL_BAND``): the diagonal eigenbasis,
          ``P = diag(e^{l1 h}, e^{l2 h})``, exact however stiff the fast mode;
        * near critical: a scaled physical basis ``(q, q'/w)`` with ``P`` from
          a Taylor series of the 4x4 Van Loan matrix.
    """
    omega = np.asarray(omega, np.float64).ravel()
    zeta = np.asarray(zeta, np.float64).ravel()
    beta = np.asarray(beta, np.float64).ravel()
    n = omega.size
    h = float(step_s)
    basis = np.full(n, BASIS_NONE, np.int64)
    active = omega > 0
    basis[active & (zeta < 1.0 - CRITICAL_BAND)] = BASIS_ROTATION
    basis[active & (zeta > 1.0 + CRITICAL_BAND)] = BASIS_DIAGONAL
    basis[active & (np.abs(zeta - 1.0) <= CRITICAL_BAND)] = BASIS_PHYSICAL

    P = np.zeros((n, 2, 2))
    g0 = np.zeros((n, 2))
    g1 = np.zeros((n, 2))
    T = np.zeros((n, 2, 2))
    decay = np.zeros(n)

    # Each basis has its own exact form (see the helpers); padding slots keep all coefficients 0.
    for kind, form in ((BASIS_ROTATION, _rotation_basis), (BASIS_DIAGONAL, _diagonal_basis),
                       (BASIS_PHYSICAL, _physical_basis)):
        sel = basis == kind
        if sel.any():
            P[sel], g0[sel], g1[sel], T[sel], decay[sel] = form(omega[sel], zeta[sel], beta[sel], h)

    m = T[:, 0, :].copy()
    md = T[:, 1, :].copy()
    w2 = omega ** 2
    ma = -w2[:, None] * m - (2.0 * zeta * omega)[:, None] * md
    return Discretisation(basis=basis, P=P, g0=g0, g1=g1, m=m, md=md, ma=ma,
                          beta=np.where(active, beta, 0.0), T=T, decay_time_s=decay)


def period_transition(P32: np.ndarray, steps: int) -> np.ndarray:
    """``P^steps`` in float64 for the float32-rounded step matrices the device runs.

    The periodic state ``x0 = (I - Phi_T)^-1 x(T)`` (METHOD.md section 4) closes
    the loop to rounding only if ``Phi_T`` is the transition of the recurrence
    actually run: rounding ``P`` to float32 shifts a lightly damped mode's phase
    by about 1e-7 per step, 1e-3 over 10^4 steps, which ``expm(A T)`` would miss.

    Parameters
    ----------
    P32 : array, shape (n, 2, 2)
        Step matrices as stored on the device (float32).
    steps : int
        Steps per period.
    """
    return np.linalg.matrix_power(np.asarray(P32, np.float64), int(steps))


def segment_slopes(rig, r_max: int) -> np.ndarray:
    """Slope of each segment per unit modal coordinate: (P, r_max) float64.

    Row ``k`` (the segment from point ``k`` to ``k + 1`` of its skeleton) holds
    ``(V_r(s_{k+1}) - V_r(s_k)) / |e_k|``: the deflection slope ``dv/dx`` averaged
    over the segment (see ``pose/pose.cl`` for why the secant). The last
    point of each skeleton starts no segment; its row is 0, as are modes past
    a skeleton's count.
    """
    P = rig.point_count
    out = np.zeros((P, r_max))
    if P == 0:
        return out
    counts = np.diff(rig.offsets)
    owner = np.repeat(np.arange(rig.count), counts)                  # skeleton of each point
    seg = np.hypot(*np.diff(rig.rest_points, axis=0).T)              # (P-1,), across skeletons too
    starts = np.ones(P, bool)
    starts[rig.offsets[1:] - 1] = False                              # a skeleton's last point
    seg = np.where(starts[:-1], seg, 0.0)
    x = np.concatenate([[0.0], np.cumsum(seg)])                      # running arc length
    x_local = x - x[rig.offsets[:-1]][owner]
    s_frac = x_local / rig.length_px[owner]
    v = mode_shape(np.arange(r_max)[None, :], s_frac[:, None])        # (P, r_max)
    k = np.flatnonzero(starts)
    kept = np.arange(r_max)[None, :] < rig.modes[owner[k]][:, None]
    out[k] = np.where(kept, (v[k + 1] - v[k]) / seg[k][:, None], 0.0)
    return out


def tip_vectors(rig, r_max: int) -> np.ndarray:
    """Linearised 2-D displacement of each skeleton's posed tip per unit modal coordinate: (S, r_max, 2).

    The pose (``pose/pose.cl``, METHOD.md section 6) turns segment ``k`` by
    ``atan(m_k)``, ``m_k = sum_r q_r slope_{k,r}`` (:func:`segment_slopes`),
    and chains the segments from the root; to first order in ``q`` that moves
    the tip by ``sum_k m_k perp(e_k)``, ``perp(x, y) = (-y, x)``, so::

        d_tip = sum_r q_r e_r,     e_r = sum_k slope_{k,r} perp(e_k)

    with ``e_k`` the rest segment vector (px). For a straight skeleton the
    secant slopes telescope and ``e_r = V_r(1) n``; for a curved one each
    segment turns about its own direction and ``e_r`` is neither ``V_r(1)``
    long nor along the chord normal. This is what the gains of
    ``dynamics.calibration`` calibrate. A child's ``e_r`` is
    in its own frame, which its parent carries.

    Parameters
    ----------
    rig : dyntex_cl.scene.rig.Rig
    r_max : int
        Modes to tabulate; modes past a skeleton's count are 0.

    Returns
    -------
    numpy.ndarray
        float64 ``(S, r_max, 2)``, output-frame pixels per pixel of ``q_r``.

    Examples
    --------
    A straight stem: ``e_r`` is ``V_r(1) = +-2`` times its normal (+x for a stem drawn upwards).

    >>> from types import SimpleNamespace
    >>> rig = SimpleNamespace(point_count=3, offsets=np.array([0, 3]), count=1, modes=np.array([2]),
    ...                       rest_points=np.array([[0.0, 0.0], [0.0, -5.0], [0.0, -10.0]]),
    ...                       length_px=np.array([10.0]))
    >>> np.round(tip_vectors(rig, 2)[0], 9) + 0.0
    array([[ 2.,  0.],
           [-2.,  0.]])
    """
    out = np.zeros((rig.count, r_max, 2))
    P = rig.point_count
    if P < 2:
        return out
    slopes = segment_slopes(rig, r_max)                                  # (P, r_max), 0 on last points
    seg = np.diff(rig.rest_points, axis=0)                               # (P-1, 2); across skeletons x 0
    perp = np.stack([-seg[:, 1], seg[:, 0]], -1)
    owner = np.repeat(np.arange(rig.count), np.diff(rig.offsets))[:-1]   # skeleton of each segment start
    np.add.at(out, owner, slopes[:-1, :, None] * perp[:, None, :])
    return out

