"""Wind by the Fourier method (METHOD.md section 3): frozen, T-periodic turbulence and its drag.

The along-wind speed at image position ``p`` is frozen turbulence carried
across the image at the convection speed ``U_c = wind.speed`` (px/s)::

    u(p, t) = U (1 + I g(t - (p . d) / U_c))

with ``g`` a zero-mean, unit-variance Fourier series on the harmonics ``k / T``
of the loop (so exactly T-periodic), ``a_k^2 ~ S(k / T)``,
``S(f) = (1 + (f / f_c)^2)^(-5/6)`` (von Karman-type) and the corner
``f_c = U_c / (2 pi gust_size)``: a gust of size ``L`` takes ``L / U_c`` seconds
to pass. Harmonics run up to just below ``fps / 2``: faster wind could not be
seen, and below the frame Nyquist frequency ``g`` sampled at the frames has
exactly unit variance.

A weaker, independent component ``h`` (same spectrum, its own phases) blows
across the wind direction, with intensity ``VERTICAL_RATIO * I``; for a
horizontal wind it is the vertical gusting that lets horizontal branches move.

Velocity in units of the mean wind ``U``::

    V = (1 + I g) d + I_v h d_perp,      drag = |V| V,      f_s = n_s . drag

``n_s`` is skeleton ``s``'s normal (its root-to-tip chord rotated by +90 degrees,
the same convention as the pose). All skeletons read the same two tables,
each at its own constant delay ``(root_s . d) / U_c``.

Random numbers: ``numpy.random.Generator(PCG64(scene.seed))``, phases of ``g``
first, then of ``h``; the same scene and seed give the same wind everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Intensity of the cross-wind component relative to the along-wind one. Field
# measurements of atmospheric turbulence put sigma_w / sigma_u near 0.5 close
# to the ground; we use that ratio.
VERTICAL_RATIO = 0.5


@dataclass(frozen=True)
class FourierSeries:
    """A real T-periodic series ``sum_k amp_k cos(2 pi freq_k t + phase_k)``."""

    freq_hz: np.ndarray   # (K,) harmonics k / T
    amp: np.ndarray       # (K,)
    phase: np.ndarray     # (K,) radians

    def __call__(self, t_s) -> np.ndarray:
        """Evaluate the series directly (float64, slow; a reference for tests)."""
        t = np.asarray(t_s, np.float64)
        arg = 2.0 * np.pi * self.freq_hz * t[..., None] + self.phase
        return (self.amp * np.cos(arg)).sum(axis=-1)

    def variance(self) -> float:
        """Time variance over one period: ``sum amp_k^2 / 2``."""
        return float((self.amp ** 2).sum() / 2.0)


def von_karman(freq_hz, corner_hz: float) -> np.ndarray:
    """Von Karman-type spectral shape ``(1 + (f / f_c)^2)^(-5/6)`` (unnormalised)."""
    return (1.0 + (np.asarray(freq_hz, np.float64) / corner_hz) ** 2) ** (-5.0 / 6.0)


def synthesize(scene) -> tuple:
    """The along-wind and cross-wind series ``(g, h)`` of ``scene`` (unit variance each).

    Parameters
    ----------
    scene : dyntex_cl.scene.parse.Scene

    Returns
    -------
    (FourierSeries, FourierSeries)
        Harmonics ``k / T`` for ``k = 1 .. ceil(F / 2) - 1`` with ``T = F / fps``;
        empty when the loop is too short to hold one (``F <= 2``).
    """
    frames = scene.loop_frames
    period_s = frames / scene.fps
    k = np.arange(1, int(np.ceil(frames / 2.0)))          # k / T < fps / 2
    freq = k / period_s
    corner = scene.wind.speed_px_s / (2.0 * np.pi * scene.wind.gust_size_px)
    power = von_karman(freq, corner)
    amp = np.sqrt(2.0 * power / power.sum()) if k.size else np.zeros(0)   # sum amp^2 / 2 = 1
    rng = np.random.Generator(np.random.PCG64(scene.seed))
    phase_g = rng.uniform(0.0, 2.0 * np.pi, k.size)
    phase_h = rng.uniform(0.0, 2.0 * np.pi, k.size)
    return FourierSeries(freq, amp, phase_g), FourierSeries(freq, amp.copy(), phase_h)


def skeleton_normals(rig) -> np.ndarray:
    """Unit normal of each skeleton: its root-to-tip chord rotated by +90 degrees, (S, 2).

    ``(x, y) -> (-y, x)`` in output-frame pixels (rows grow downwards), so a
    stem drawn upwards (tangent ``(0, -1)``) has the normal ``(1, 0)``. A
    skeleton whose tip returns to its root uses its first segment instead.
    """
    if rig.count == 0:
        return np.zeros((0, 2))
    first = rig.offsets[:-1]
    chord = rig.rest_points[rig.offsets[1:] - 1] - rig.rest_points[first]
    back = np.hypot(*chord.T) <= 1e-9 * np.maximum(rig.length_px, 1e-300)
    chord[back] = rig.rest_points[first[back] + 1] - rig.rest_points[first[back]]
    t = chord / np.hypot(*chord.T)[:, None]
    return np.stack([-t[:, 1], t[:, 0]], -1)


@dataclass(frozen=True)
class WindCoefficients:
    """A :class:`WindField` as plain data: the grid, the two series and each skeleton's view.

    ``freq_hz``, ``*_amp``, ``*_phase``: (K,) harmonics; ``direction``, ``across_direction``: (2,);
    ``normal``: (S, 2); ``along``, ``across``, ``delay_s``, ``shift_weight``, ``mean_drag``: (S,)
    float64; ``shift_index``: (S,) int64 (see :class:`WindField` for their meaning and units).
    """

    fps: float
    loop_frames: int
    substeps: int
    speed_px_s: float
    turbulence: float
    cross_turbulence: float
    corner_hz: float
    freq_hz: np.ndarray
    g_amp: np.ndarray
    g_phase: np.ndarray
    h_amp: np.ndarray
    h_phase: np.ndarray
    direction: np.ndarray
    across_direction: np.ndarray
    normal: np.ndarray
    along: np.ndarray
    across: np.ndarray
    delay_s: np.ndarray
    shift_index: np.ndarray
    shift_weight: np.ndarray
    mean_drag: np.ndarray


class WindField:
    """The wind of a scene sampled on the integration grid, and each skeleton's view of it.

    Parameters
    ----------
    scene : dyntex_cl.scene.parse.Scene
    rig : dyntex_cl.scene.rig.Rig
    substeps : int
        Integration steps per frame; the tables have ``F * substeps`` nodes,
        node ``k`` at time ``k / (fps * substeps)``.

    Attributes
    ----------
    g, h : FourierSeries
        Along-wind and cross-wind turbulence (unit variance).
    g_table, h_table : ndarray (N,)
        ``g`` and ``h`` at the nodes, float64.
    delay_s : ndarray (S,)
        ``(root . d) / U_c`` of each skeleton.
    shift_index, shift_weight : ndarray (S,)
        The delay in steps, ``i + w`` with ``0 <= w < 1``: a skeleton reads
        ``g`` at node ``k`` as ``w g[k - i - 1] + (1 - w) g[k - i]`` (indices mod N).
    along, across : ndarray (S,)
        ``n_s . d`` and ``n_s . d_perp``.
    mean_drag : ndarray (S,)
        Mean of ``f_s`` over the nodes (subtracted on the device, eq. 2 is
        integrated for the fluctuating part; the lean is set separately).
    """

    def __init__(self, scene, rig, substeps: int):
        w = scene.wind
        theta = np.deg2rad(w.direction_deg)
        self._set_grid(float(scene.fps), scene.loop_frames, substeps)
        self.speed_px_s = w.speed_px_s
        self.turbulence = w.turbulence
        self.cross_turbulence = VERTICAL_RATIO * w.turbulence
        self.corner_hz = w.speed_px_s / (2.0 * np.pi * w.gust_size_px)
        self.direction = np.array([np.cos(theta), np.sin(theta)])
        self.across_direction = np.array([-np.sin(theta), np.cos(theta)])
        self.g, self.h = synthesize(scene)
        self.g_table = self._table(self.g)
        self.h_table = self._table(self.h)

        roots = rig.rest_points[rig.offsets[:-1]] if rig.count else np.zeros((0, 2))
        self.normal = skeleton_normals(rig)
        self.along = self.normal @ self.direction
        self.across = self.normal @ self.across_direction
        self.delay_s = (roots @ self.direction) / self.speed_px_s
        pos = np.mod(self.delay_s / self.step_s, self.table_len)
        idx = np.floor(pos)
        self.shift_weight = pos - idx
        self.shift_index = np.mod(idx.astype(np.int64), self.table_len)
        u = 1.0 + self.turbulence * self.g_table
        v = self.cross_turbulence * self.h_table
        speed = np.hypot(u, v)
        # The mean over a period of n . |V| V is n . mean(|V| V): a delay only
        # shifts the period. That is exact for whole-step delays; a fractional
        # one smooths g slightly and leaves a tiny constant force, which is
        # still T-periodic and whose static response the lean calibration
        # absorbs (calibration.lean_offsets measures the mean deflection it sets).
        self.mean_drag = self.along * (speed * u).mean() + self.across * (speed * v).mean()

    def _set_grid(self, fps: float, loop_frames: int, substeps: int) -> None:
        self.fps = float(fps)
        self.loop_frames = int(loop_frames)
        self.substeps = int(substeps)
        self.table_len = self.loop_frames * self.substeps
        self.period_s = self.loop_frames / self.fps
        self.step_s = 1.0 / (self.fps * self.substeps)

    def coefficients(self) -> "WindCoefficients":
        """What defines this field, as plain arrays and numbers (a stored motion plan holds it)."""
        return WindCoefficients(
            fps=self.fps, loop_frames=self.loop_frames, substeps=self.substeps, speed_px_s=float(self.speed_px_s),
            turbulence=float(self.turbulence), cross_turbulence=float(self.cross_turbulence),
            corner_hz=float(self.corner_hz), freq_hz=self.g.freq_hz, g_amp=self.g.amp, g_phase=self.g.phase,
            h_amp=self.h.amp, h_phase=self.h.phase, direction=self.direction, across_direction=self.across_direction,
            normal=self.normal, along=self.along, across=self.across, delay_s=self.delay_s,
            shift_index=self.shift_index, shift_weight=self.shift_weight, mean_drag=self.mean_drag)

    @classmethod
    def from_coefficients(cls, c: "WindCoefficients") -> "WindField":
        """The field of :meth:`coefficients`: the same tables, bit for bit (the same inverse FFT)."""
        wf = cls.__new__(cls)
        wf._set_grid(c.fps, c.loop_frames, c.substeps)
        for name in ("speed_px_s", "turbulence", "cross_turbulence", "corner_hz"):
            setattr(wf, name, getattr(c, name))
        for name in ("direction", "across_direction", "normal", "along", "across", "delay_s", "shift_index",
                     "shift_weight", "mean_drag"):
            setattr(wf, name, np.asarray(getattr(c, name)))
        wf.g = FourierSeries(np.asarray(c.freq_hz), np.asarray(c.g_amp), np.asarray(c.g_phase))
        wf.h = FourierSeries(np.asarray(c.freq_hz), np.asarray(c.h_amp), np.asarray(c.h_phase))
        wf.g_table = wf._table(wf.g)
        wf.h_table = wf._table(wf.h)
        return wf

    def _table(self, series: FourierSeries) -> np.ndarray:
        """Series values at the N nodes, by an inverse real FFT (exact harmonics, float64)."""
        n = self.table_len
        spec = np.zeros(n // 2 + 1, np.complex128)
        k = np.rint(series.freq_hz * self.period_s).astype(np.int64)
        spec[k] = 0.5 * n * series.amp * np.exp(1j * series.phase)
        return np.fft.irfft(spec, n)

    def device_table(self) -> np.ndarray:
        """The (N, 4) float32 table the oscillator kernel reads: ``(g[j-1], g[j], h[j-1], h[j])``."""
        tab = np.empty((self.table_len, 4), np.float32)
        tab[:, 0] = np.roll(self.g_table, 1)
        tab[:, 1] = self.g_table
        tab[:, 2] = np.roll(self.h_table, 1)
        tab[:, 3] = self.h_table
        return tab

    def sample(self, table: np.ndarray, nodes, skeletons=None) -> np.ndarray:
        """``table`` as skeletons see it at absolute ``nodes``: (len(nodes), S) float64.

        The same delayed linear interpolation as the kernel, in float64.
        """
        sk = np.arange(self.shift_index.size) if skeletons is None else np.asarray(skeletons)
        nodes = np.asarray(nodes, np.int64)
        j = np.mod(nodes[:, None] - self.shift_index[sk][None, :], self.table_len)
        w = self.shift_weight[sk][None, :]
        return w * table[j - 1] + (1.0 - w) * table[j]      # j - 1 = -1 wraps to N - 1

    def drag(self, nodes, skeletons=None) -> np.ndarray:
        """Fluctuating normalised drag ``f_s - mean_s`` at ``nodes``, (len(nodes), S) float64.

        A float64 reference of what the oscillator kernel computes.
        """
        sk = np.arange(self.shift_index.size) if skeletons is None else np.asarray(skeletons)
        u = 1.0 + self.turbulence * self.sample(self.g_table, nodes, sk)
        v = self.cross_turbulence * self.sample(self.h_table, nodes, sk)
        return np.hypot(u, v) * (u * self.along[sk] + v * self.across[sk]) - self.mean_drag[sk]

    def root_speed(self, frames) -> np.ndarray:
        """Along-wind speed ``U (1 + I g)`` at each root for absolute ``frames``: (F, S) float32."""
        loop = np.mod(np.asarray(frames, np.int64), self.loop_frames)
        g = self.sample(self.g_table, loop * self.substeps)
        return (self.speed_px_s * (1.0 + self.turbulence * g)).astype(np.float32)
