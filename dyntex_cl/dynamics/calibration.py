"""Gains and lean of each skeleton from the moments of its unit-gain motion (docs/METHOD.md section 4).

Pure NumPy, no device: the planner (``plan.py``) integrates unit systems on the device and sums, per
skeleton and in float64, the posed tip's linearised displacement ``d`` over the ``F`` frames of the
loop: ``sums = (sum d_x, sum d_y, sum |d|^2)``, shape ``(NMOM, count)``. The system is linear, so
one unit-gain solution rescaled meets the amplitude exactly, and a static offset meets the lean.

The sway is the RMS of the 2-D tip point about its mean, ``sqrt(mean |d - mean d|^2) = sqrt(Var d_x +
Var d_y)``, what a reader of the motion cache's ``points`` measures; every variance below is that sum
of the two components' variances, and so is linear algebra's ``Var(g w + b) = g^2 Var w + 2 g Cov(w,
b) + Var b``.

Examples
--------
>>> import numpy as np
>>> sums = np.array([[0.0], [0.0], [40.0]])          # mean 0, |d|^2 summing to 40 over 10 frames
>>> g, mean = wind_gains(sums, np.array([2.0]), 10, ["stem"], [])
>>> float(g[0])                                       # RMS 2 px at unit gain: gain 1
1.0
"""

from __future__ import annotations

import math

import numpy as np

# Below this |cos| between the wind and the static tip deflection, meeting ``lean`` along the wind
# would take a static deflection over 1 / LEAN_MIN_COS times the lean, far outside the linear range
# the calibration is exact in, and its direction flips with a small change of shape: such a skeleton
# (one lying nearly along the wind) keeps the lean along its own deflection instead.
LEAN_MIN_COS = 0.2


def mean_var(sums: np.ndarray, frames: float):
    """Mean tip displacement (count, 2) and its variance ``Var d_x + Var d_y`` (count,) from ``sums``."""
    m = sums[:2].T / frames
    return m, np.maximum(sums[2] / frames - (m * m).sum(1), 0.0)


def sum_weight(sums_w: np.ndarray, amp: np.ndarray, frames: float) -> np.ndarray:
    """Weight ``alpha`` of the wind system in the sum system ``s = alpha w + b`` of a base-excited level.

    The wind gain the skeleton would get alone, which brings the two parts of ``s`` to the size of the
    sway, so that the polarisation loses no more than float rounding; 1 where that is undefined.
    """
    var_w = sums_w[2] / frames - ((sums_w[:2] / frames) ** 2).sum(0)
    return np.where((var_w > 0) & (amp > 0), amp / np.sqrt(np.maximum(var_w, 1e-300)), 1.0)


def wind_gains(sums_w: np.ndarray, amp: np.ndarray, frames: float, names, notes: list):
    """Wind gain of root skeletons, so that the RMS posed-tip sway about the mean is ``amp``.

    Parameters
    ----------
    sums_w : ndarray (NMOM, count)
        Moments of the unit wind system.
    amp : ndarray (count,)
        Target sway, ``amplitude * strength`` (px).
    frames : float
        Frames of the loop.
    names : sequence of str
        Skeleton names, for the notes.
    notes : list of str
        Appended: skeletons whose amplitude cannot be met, and why.

    Returns
    -------
    g : ndarray (count,)
    mean_dyn : ndarray (count, 2)
        Mean over the frames of the dynamic tip displacement at gain ``g`` (px).
    """
    mw, vw = mean_var(sums_w, frames)
    g = np.zeros(len(amp))
    ok = vw > 0
    g[ok] = amp[ok] / np.sqrt(vw[ok])
    for i in np.flatnonzero(~ok & (amp > 0)):
        notes.append(f"skeleton '{names[i]}': the wind exerts no fluctuating force on it "
                     "(turbulence 0, a loop too short for a gust, or no cross-wind on a skeleton "
                     "that lies along the wind), so it cannot sway; amplitude ignored")
    return g, g[:, None] * mw


def base_gains(sums_w, sums_b, sums_s, alpha, amp, frames: float, names, notes: list):
    """Wind gain of base-excited skeletons: ``Var(g y_w + y_b) = amp^2``, its non-negative root.

    ``sums_w``, ``sums_b``, ``sums_s``: moments (NMOM, count) of the unit wind system, of the base
    excitation alone and of ``alpha w + b`` (:func:`sum_weight`), whose variance gives ``Cov(w, b)`` by
    polarisation. Returns ``g`` (count,) and the mean dynamic tip displacement at ``g`` (count, 2),
    px; ``notes`` as in :func:`wind_gains`.
    """
    mw, vw = mean_var(sums_w, frames)
    mb, vb = mean_var(sums_b, frames)
    _, vs = mean_var(sums_s, frames)
    g = np.zeros(len(amp))
    cwb = (vs - alpha ** 2 * vw - vb) / (2.0 * alpha)     # Var(a w + b) = a^2 Vw + 2 a C + Vb
    for i in range(len(amp)):
        if vw[i] <= 0:
            if amp[i] > 0 and abs(math.sqrt(vb[i]) - amp[i]) > 1e-6 * amp[i]:
                notes.append(f"skeleton '{names[i]}': the wind exerts no fluctuating force on it; its sway "
                             f"comes from its parent alone (RMS {math.sqrt(vb[i]):.3g} px, "
                             f"amplitude {amp[i]:.3g} px ignored)")
            continue
        disc = cwb[i] ** 2 - vw[i] * (vb[i] - amp[i] ** 2)
        root = (-cwb[i] + math.sqrt(disc)) / vw[i] if disc >= 0 else -1.0
        if root >= 0:
            g[i] = root
        else:
            g[i] = max(0.0, -cwb[i] / vw[i])       # the least sway reachable
            rms = math.sqrt(max(g[i] ** 2 * vw[i] + 2 * g[i] * cwb[i] + vb[i], 0.0))
            notes.append(f"skeleton '{names[i]}': its parent alone shakes it by more than its amplitude "
                         f"({rms:.3g} px RMS with the least wind; amplitude {amp[i]:.3g} px)")
    return g, g[:, None] * mw + mb


def lean_offsets(target, kept, beta, omega, tip_vec, d_wind, along, mean_dyn, names, notes: list):
    """Static offsets ``qbar`` (count, R) that put the mean posed tip ``target`` px along the wind.

    ``qbar_r = k beta_r / w_r^2``, the shape of the static response to a uniform mean load (eq. 2 with
    ``q'' = q' = 0``), moves the tip by ``k E`` to first order, ``E = sum_r (beta_r / w_r^2) e_r``.
    ``k`` solves ``(k E + mean_dyn) . d_wind = target``. Where ``|E . d_wind| < LEAN_MIN_COS |E|`` (a
    skeleton lying nearly along the wind) the lean is instead measured along ``E`` itself, on the side
    the mean drag pushes (the sign of ``n . d_wind``, ``along``), which for a straight skeleton is the
    scalar tip deflection ``sum_r V_r(1) qbar_r``; a note says so.

    Parameters
    ----------
    target : ndarray (count,)
        ``lean * strength`` (px).
    kept, beta, omega : ndarray (count, R)
        Which modes the skeleton has, their participation and angular frequency (rad/s).
    tip_vec : ndarray (count, R, 2)
        ``e_r`` (``mechanics.tip_vectors``).
    d_wind : ndarray (2,)
        Unit wind direction.
    along : ndarray (count,)
        ``n . d_wind``.
    mean_dyn : ndarray (count, 2)
        Mean dynamic tip displacement (px).
    names : sequence of str
    notes : list of str
        Appended: skeletons whose lean is not met along the wind, and why.

    Returns
    -------
    ndarray (count, R)
    """
    shape = np.where(kept, beta / np.where(kept, omega, 1.0) ** 2, 0.0)             # (count, R)
    E = np.einsum("sr,srk->sk", shape, tip_vec)                                      # (count, 2)
    E_len = np.hypot(E[:, 0], E[:, 1])
    E_wind = E @ d_wind
    k = np.zeros(len(target))
    along_wind = np.abs(E_wind) >= LEAN_MIN_COS * E_len
    ok = along_wind & (E_len > 0)
    k[ok] = (target[ok] - mean_dyn[ok] @ d_wind) / E_wind[ok]
    side = np.where(along < 0, -1.0, 1.0)                      # downwind side of the chord normal
    for i in np.flatnonzero(~ok):
        if E_len[i] == 0.0:
            if target[i] != 0.0:
                notes.append(f"skeleton '{names[i]}': its modes move its tip by nothing to first order "
                             f"(a polyline that closes on itself?), so it cannot lean; lean "
                             f"{target[i]:.3g} px ignored")
            continue
        u = side[i] * E[i] / E_len[i]
        k[i] = side[i] * (target[i] - mean_dyn[i] @ u) / E_len[i]
        if target[i] != 0.0:
            cos = abs(E_wind[i]) / E_len[i]
            notes.append(f"skeleton '{names[i]}': it lies nearly along the wind (its tip deflects at "
                         f"{math.degrees(math.acos(min(cos, 1.0))):.0f} degrees to the wind), so its "
                         f"lean of {target[i]:.3g} px is set along its own deflection instead of "
                         "along the wind")
    return shape * k[:, None]
