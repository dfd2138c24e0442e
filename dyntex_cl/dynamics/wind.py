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

**Segmented synthesis** of long loops (:class:`SegmentedSeries`, METHOD.md section 3): a table of
more than :func:`blocked_threshold` nodes is never held whole. The period of ``N`` nodes is split
into ``n`` segments of ``H = N / n`` nodes; segment ``c`` is its own random-phase series with the
same spectrum on the harmonics of its FFT length ``L >= 2 H + 4``, its phases drawn from
``Generator(PCG64([seed, stream, c]))``, and ``g`` is the power-complementary cross-fade of
neighbouring segments (``cos^2 + sin^2 = 1`` weights, the Vorbis window, smooth at both ends).
Segment indices and node times are taken mod ``n`` and ``N``, so ``g`` is exactly ``N``-periodic,
and any range of nodes is two small FFTs per segment it covers, whatever the loop's length.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.fft

from ..env import get as env_get

# Intensity of the cross-wind component relative to the along-wind one. Field
# measurements of atmospheric turbulence put sigma_w / sigma_u near 0.5 close
# to the ground; we use that ratio.
VERTICAL_RATIO = 0.5
# Tables of more nodes than this are synthesised by segments (an (N, 4) float32 table of 2^24
# nodes is 256 MiB on the device, and the whole-loop inverse FFT needs ~56 bytes per node on the
# host). DYNTEX_WIND_BLOCKED_NODES overrides it (0 forces the segmented synthesis).
BLOCKED_WIND_NODES = 1 << 24
# Nodes per segment of the segmented synthesis (at 30 fps x 4 substeps, 273 s); DYNTEX_WIND_SEGMENT_NODES
# overrides it.
SEGMENT_NODES = (1 << 15) - 4          # 2 H + 4 <= 2^16: segments of 65,536-point FFTs
# A segment lasts at least this many of the scene's longest damping times: its line spectrum then
# has many lines within every resonance, and the response decays within a segment as it would in
# a continuous spectrum.
SEGMENT_DECAY_TIMES = 32.0
# Host bytes per node of a device window while it is made (float64 values, weights and indices).
WINDOW_HOST_BYTES_PER_NODE = 160


def blocked_threshold() -> int:
    """Tables with more nodes than this use the segmented synthesis."""
    return env_get("DYNTEX_WIND_BLOCKED_NODES", BLOCKED_WIND_NODES)


def segment_nodes() -> int:
    """Nodes per segment of the segmented synthesis (at least 8)."""
    return max(8, env_get("DYNTEX_WIND_SEGMENT_NODES", SEGMENT_NODES))


def is_blocked(table_len: int) -> bool:
    """Whether a table of ``table_len`` nodes is synthesised by segments."""
    return int(table_len) > blocked_threshold() and int(table_len) >= 16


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


def segment_layout(table_len: int, substeps: int, min_hop: int = 0) -> tuple:
    """``(segments, fft_len)`` of the segmented synthesis of a table of ``table_len`` nodes.

    Hops of :func:`segment_nodes` nodes, or ``min_hop`` if longer (:func:`decay_hop`); at least two
    segments. The FFT length is a power of two of at least ``2 ceil(H) + 4`` nodes (a segment spans
    ``2 H`` nodes) and ``4 substeps`` (so that it holds a harmonic below ``fps / 2``).
    """
    n = max(2, -(-int(table_len) // max(segment_nodes(), int(min_hop))))
    hop = -(-int(table_len) // n)
    return n, 1 << int(np.ceil(np.log2(max(2 * hop + 4, 4 * int(substeps)))))


def decay_hop(rig, fps: float, substeps: int) -> int:
    """Nodes of :data:`SEGMENT_DECAY_TIMES` of the rig's longest damping time."""
    tau = float(np.max(rig.damping_time_s)) if rig.count else 0.0
    return int(np.ceil(SEGMENT_DECAY_TIMES * tau * fps * substeps)) if np.isfinite(tau) else 0


def segment_spectrum(fft_len: int, substeps: int, step_s: float, corner_hz: float):
    """``(freq_hz, amp)`` of a segment: harmonics ``k / (L h)`` below ``fps / 2``, ``sum amp^2 / 2 = 1``."""
    k = np.arange(1, int(np.ceil(fft_len / (2.0 * substeps))))
    freq = k / (fft_len * step_s)
    power = von_karman(freq, corner_hz)
    return freq, (np.sqrt(2.0 * power / power.sum()) if k.size else np.zeros(0))


@functools.lru_cache(maxsize=4)
def _hop_weights(length: int) -> tuple:
    """``(cos a, sin a)`` of the nodes of a hop of ``length`` nodes (two lengths occur; float32)."""
    u = (np.arange(length) / length).astype(np.float32)
    a = np.float32(0.5 * np.pi) * np.sin(np.float32(0.5 * np.pi) * u) ** 2
    return np.cos(a), np.sin(a)


class SegmentedSeries:
    """A unit-variance, exactly ``N``-periodic series of cross-faded random-phase segments.

    Parameters
    ----------
    seed : int
        The scene's seed.
    stream : int
        0 for the along-wind ``g``, 1 for the cross-wind ``h``.
    table_len, segments, fft_len : int
        Nodes of the period ``N``, segments ``n`` and each segment's FFT length ``L``.
    amp : ndarray (K,)
        Amplitude of harmonic ``k = 1 .. K`` of ``L`` (:func:`segment_spectrum`).

    Hop ``c`` holds the nodes ``ceil(c N / n) .. ceil((c + 1) N / n) - 1``; its node ``t`` lies at
    ``u = (t - ceil(c N / n)) / length`` in ``[0, 1)`` and takes ``cos(a) s_c + sin(a) s_{c+1}``
    (segments mod ``n``), ``a = (pi / 2) sin^2(pi u / 2)``; segment ``c`` is read at ``L / 2 + d``,
    ``d`` the node's signed distance (mod ``N``) from ``ceil(c N / n)``.
    """

    CACHE = 8

    def __init__(self, seed: int, stream: int, table_len: int, segments: int, fft_len: int, amp,
                 mean: float = 0.0, scale: float = 1.0):
        self.seed, self.stream = int(seed), int(stream)
        self.n_nodes, self.segments, self.fft_len = int(table_len), int(segments), int(fft_len)
        self.amp = np.asarray(amp, np.float64)
        self.mean, self.scale = float(mean), float(scale)      # the output is (raw - mean) * scale
        self._amp32 = (0.5 * self.fft_len * self.amp).astype(np.float32)
        self._cache: dict = {}

    def hop_nodes(self, c: int) -> tuple:
        """``(first, stop)``: the nodes between segments ``c`` and ``c + 1``, ``c`` in ``[0, n)``."""
        n, N = self.segments, self.n_nodes
        return -(-c * N // n), -(-(c + 1) * N // n)

    def span(self, start: int, stop: int) -> np.ndarray:
        """The series at the consecutive nodes ``start .. stop - 1`` (any integers), float64."""
        out = np.empty(max(0, int(stop) - int(start)))
        i, N = 0, self.n_nodes
        while i < out.size:
            t = (int(start) + i) % N
            c = t * self.segments // N
            hop_lo, hop_hi = self.hop_nodes(c)
            m = min(out.size - i, hop_hi - t)
            wc, ws = _hop_weights(hop_hi - hop_lo)
            a0 = t - hop_lo
            out[i:i + m] = (wc[a0:a0 + m] * self._slice(c, t, m) + ws[a0:a0 + m] * self._slice(c + 1, t, m)
                            - self.mean) * self.scale
            i += m
        return out

    def _slice(self, c: int, t: int, m: int) -> np.ndarray:
        n, N = self.segments, self.n_nodes
        c = int(c) % n
        d = (t + (-c * N) // n + N // 2) % N - N // 2
        i0 = d + self.fft_len // 2
        return self.segment(c)[i0:i0 + m]

    def segment(self, c: int) -> np.ndarray:
        """Segment ``c`` (mod ``n``): ``L`` values of its own random-phase series (a float32 FFT, as
        the device reads float32; the cross-fade and the sums over the period are float64)."""
        c = int(c) % self.segments
        seg = self._cache.get(c)
        if seg is None:
            rng = np.random.Generator(np.random.PCG64([self.seed, self.stream, c]))
            phase = rng.uniform(0.0, 2.0 * np.pi, self.amp.size)
            spec = np.zeros(self.fft_len // 2 + 1, np.complex64)
            phase32, amp32 = phase.astype(np.float32), self._amp32
            spec.real[1:self.amp.size + 1] = amp32 * np.cos(phase32)
            spec.imag[1:self.amp.size + 1] = amp32 * np.sin(phase32)
            seg = scipy.fft.irfft(spec, self.fft_len).astype(np.float64)
            if len(self._cache) >= self.CACHE:
                self._cache.pop(next(iter(self._cache)))
            self._cache[c] = seg
        return seg

    def _read(self, c: int, t: np.ndarray) -> np.ndarray:
        n, N = self.segments, self.n_nodes
        c = int(c) % n
        d = np.mod(t + (-c * N) // n + N // 2, N) - N // 2
        return self.segment(c)[d + self.fft_len // 2]

    def __call__(self, nodes) -> np.ndarray:
        """The series at integer ``nodes`` (any shape, taken mod ``N``), float64."""
        t = np.mod(np.asarray(nodes, np.int64), self.n_nodes)
        c = t * self.segments // self.n_nodes
        out = np.empty(t.shape)
        if t.size == 0:
            return out
        flat_c, flat_t = c.ravel(), t.ravel()
        res = out.reshape(-1)
        order = np.argsort(flat_c, kind="stable")
        cs, starts = np.unique(flat_c[order], return_index=True)
        for i, cc in enumerate(cs):
            sel = order[starts[i]:(starts[i + 1] if i + 1 < cs.size else order.size)]
            lo, hi = self.hop_nodes(int(cc))
            wc, ws = _hop_weights(hi - lo)                                # the same weights as span
            tt = flat_t[sel]
            res[sel] = (wc[tt - lo] * self._read(cc, tt) + ws[tt - lo] * self._read(cc + 1, tt) - self.mean) * self.scale
        return out

    def variance(self) -> float:
        """Time variance of each segment's series (and the mean variance of the cross-fade): 1."""
        return float((self.amp ** 2).sum() / 2.0)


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
    ``segments > 0``: the segmented synthesis of ``segments`` segments of FFT length ``fft_len`` from
    ``seed``; the series' arrays then hold one segment's harmonics and no phases, and ``*_mean``,
    ``*_scale`` the affine map that gives each series zero mean and unit variance over the nodes.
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
    seed: int = 0
    segments: int = 0
    fft_len: int = 0
    g_mean: float = 0.0
    g_scale: float = 1.0
    h_mean: float = 0.0
    h_scale: float = 1.0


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
    blocked : bool
        The table has more than :func:`blocked_threshold` nodes: ``g`` and ``h`` are
        :class:`SegmentedSeries`, evaluated per window of nodes (:meth:`device_window`), and there
        are no whole tables.
    g, h : FourierSeries or SegmentedSeries
        Along-wind and cross-wind turbulence (unit variance).
    g_table, h_table : ndarray (N,) or None
        ``g`` and ``h`` at the nodes, float64 (None when blocked).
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
        self.seed = int(scene.seed)
        if self.blocked:
            self.segments, self.fft_len = segment_layout(self.table_len, self.substeps,
                                                         decay_hop(rig, self.fps, self.substeps))
            freq, amp = segment_spectrum(self.fft_len, self.substeps, self.step_s, self.corner_hz)
            self._set_segmented(freq, amp)
            self._normalise()
        else:
            self.segments = self.fft_len = 0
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
        # The mean over a period of n . |V| V is n . mean(|V| V): a delay only
        # shifts the period. That is exact for whole-step delays; a fractional
        # one smooths g slightly and leaves a tiny constant force, which is
        # still T-periodic and whose static response the lean calibration
        # absorbs (calibration.lean_offsets measures the mean deflection it sets).
        mu, mv = self._mean_drag_parts()
        self.mean_drag = self.along * mu + self.across * mv

    def _set_segmented(self, freq, amp, norm=(0.0, 1.0, 0.0, 1.0)) -> None:
        self.g_table = self.h_table = None
        self._freq = np.asarray(freq, np.float64)
        self.g = SegmentedSeries(self.seed, 0, self.table_len, self.segments, self.fft_len, amp, *norm[:2])
        self.h = SegmentedSeries(self.seed, 1, self.table_len, self.segments, self.fft_len, np.array(amp, copy=True),
                                 *norm[2:])

    def _hops(self):
        """The nodes of the period by hops of the segments: ``(g, h)`` per hop (blocked fields)."""
        for c in range(self.segments):
            lo, hi = self.g.hop_nodes(c)
            yield self.g.span(lo, hi), self.h.span(lo, hi)

    def _normalise(self) -> None:
        """Zero mean and unit variance over the nodes, exactly (float64 sums over the period)."""
        sums = np.zeros(4)
        for g, h in self._hops():
            sums += (g.sum(), (g * g).sum(), h.sum(), (h * h).sum())
        mg, mh = sums[0] / self.table_len, sums[2] / self.table_len
        for series, mean, sq in ((self.g, mg, sums[1]), (self.h, mh, sums[3])):
            series.mean = float(mean)
            series.scale = float(1.0 / np.sqrt(max(sq / self.table_len - mean * mean, 1e-300)))

    def _mean_drag_parts(self) -> tuple:
        """Means over the nodes of ``|V| u`` and ``|V| v`` (by segment hops when blocked, in float64)."""
        if not self.blocked:
            u = 1.0 + self.turbulence * self.g_table
            v = self.cross_turbulence * self.h_table
            speed = np.hypot(u, v)
            return (speed * u).mean(), (speed * v).mean()
        su = sv = 0.0
        for g, h in self._hops():
            u = 1.0 + self.turbulence * g
            v = self.cross_turbulence * h
            speed = np.hypot(u, v)
            su += float((speed * u).sum())
            sv += float((speed * v).sum())
        return su / self.table_len, sv / self.table_len

    def _set_grid(self, fps: float, loop_frames: int, substeps: int) -> None:
        self.fps = float(fps)
        self.loop_frames = int(loop_frames)
        self.substeps = int(substeps)
        self.table_len = self.loop_frames * self.substeps
        self.period_s = self.loop_frames / self.fps
        self.step_s = 1.0 / (self.fps * self.substeps)
        self.blocked = is_blocked(self.table_len)

    def coefficients(self) -> "WindCoefficients":
        """What defines this field, as plain arrays and numbers (a stored motion plan holds it)."""
        return WindCoefficients(
            fps=self.fps, loop_frames=self.loop_frames, substeps=self.substeps, speed_px_s=float(self.speed_px_s),
            turbulence=float(self.turbulence), cross_turbulence=float(self.cross_turbulence),
            corner_hz=float(self.corner_hz), freq_hz=self._freq if self.blocked else self.g.freq_hz, g_amp=self.g.amp,
            g_phase=np.zeros(0) if self.blocked else self.g.phase, h_amp=self.h.amp,
            h_phase=np.zeros(0) if self.blocked else self.h.phase, direction=self.direction, across_direction=self.across_direction,
            normal=self.normal, along=self.along, across=self.across, delay_s=self.delay_s,
            shift_index=self.shift_index, shift_weight=self.shift_weight, mean_drag=self.mean_drag,
            seed=self.seed, segments=self.segments, fft_len=self.fft_len,
            **({"g_mean": self.g.mean, "g_scale": self.g.scale, "h_mean": self.h.mean, "h_scale": self.h.scale}
               if self.blocked else {}))

    @classmethod
    def from_coefficients(cls, c: "WindCoefficients") -> "WindField":
        """The field of :meth:`coefficients`: the same tables, bit for bit (the same inverse FFTs)."""
        wf = cls.__new__(cls)
        wf._set_grid(c.fps, c.loop_frames, c.substeps)
        wf.seed, wf.segments, wf.fft_len = int(c.seed), int(c.segments), int(c.fft_len)
        wf.blocked = wf.segments > 0
        for name in ("speed_px_s", "turbulence", "cross_turbulence", "corner_hz"):
            setattr(wf, name, getattr(c, name))
        for name in ("direction", "across_direction", "normal", "along", "across", "delay_s", "shift_index",
                     "shift_weight", "mean_drag"):
            setattr(wf, name, np.asarray(getattr(c, name)))
        if wf.blocked:
            wf._set_segmented(c.freq_hz, c.g_amp, (c.g_mean, c.g_scale, c.h_mean, c.h_scale))
            return wf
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
        if self.blocked:
            g, h = self.g.span(-1, self.table_len), self.h.span(-1, self.table_len)
            return np.stack([g[:-1], g[1:], h[:-1], h[1:]], -1).astype(np.float32)
        tab = np.empty((self.table_len, 4), np.float32)
        tab[:, 0] = np.roll(self.g_table, 1)
        tab[:, 1] = self.g_table
        tab[:, 2] = np.roll(self.h_table, 1)
        tab[:, 3] = self.h_table
        return tab

    def device_window(self, first_node: int, last_node: int):
        """``(offset, table)``: the (W, 4) float32 rows every skeleton (and every padding lane, shift 0)
        reads over absolute nodes ``first_node .. last_node`` (both included), row ``i`` holding node
        ``offset + i`` (mod N) as :meth:`device_table` does; the whole table (offset 0) when that is
        not longer."""
        # signed delays in steps; 0 too: the padding lanes of a level read with shift 0
        sig = np.mod(self.shift_index + self.table_len // 2, self.table_len) - self.table_len // 2
        hi, lo = max(int(sig.max(initial=0)), 0), min(int(sig.min(initial=0)), 0)
        width = int(last_node) - int(first_node) + hi - lo + 1
        if width >= self.table_len:
            return 0, self.device_table()
        offset = (int(first_node) - hi) % self.table_len
        g, h = self.g.span(offset - 1, offset + width), self.h.span(offset - 1, offset + width)
        tab = np.empty((width, 4), np.float32)
        tab[:, 0], tab[:, 1], tab[:, 2], tab[:, 3] = g[:-1], g[1:], h[:-1], h[1:]
        return offset, tab

    def series_at(self, which: str, nodes) -> np.ndarray:
        """``g`` (``which == "g"``) or ``h`` at integer ``nodes`` (taken mod N), float64."""
        if not self.blocked:
            table = self.g_table if which == "g" else self.h_table
            return table[np.mod(np.asarray(nodes, np.int64), self.table_len)]
        return (self.g if which == "g" else self.h)(nodes)

    def sample_series(self, which: str, nodes, skeletons=None) -> np.ndarray:
        """:meth:`sample` of ``g`` or ``h`` (``which``), from the tables or the segments."""
        if not self.blocked:
            return self.sample(self.g_table if which == "g" else self.h_table, nodes, skeletons)
        sk = np.arange(self.shift_index.size) if skeletons is None else np.asarray(skeletons)
        j = np.asarray(nodes, np.int64)[:, None] - self.shift_index[sk][None, :]
        w = self.shift_weight[sk][None, :]
        return w * self.series_at(which, j - 1) + (1.0 - w) * self.series_at(which, j)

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
        u = 1.0 + self.turbulence * self.sample_series("g", nodes, sk)
        v = self.cross_turbulence * self.sample_series("h", nodes, sk)
        return np.hypot(u, v) * (u * self.along[sk] + v * self.across[sk]) - self.mean_drag[sk]

    def root_speed(self, frames) -> np.ndarray:
        """Along-wind speed ``U (1 + I g)`` at each root for absolute ``frames``: (F, S) float32."""
        loop = np.mod(np.asarray(frames, np.int64), self.loop_frames)
        g = self.sample_series("g", loop * self.substeps)
        return (self.speed_px_s * (1.0 + self.turbulence * g)).astype(np.float32)
