"""Modal coordinates of every skeleton for any frame of the loop (METHOD.md sections 2 to 5).

:class:`Motion` plans once and then serves any frames without replaying the
frames before them:

1. **Coefficients** (host, float64): ``w_r``, ``c``, ``beta_r`` per skeleton
   (``mechanics.py``), the exact step recurrence of eq. 2 per oscillator, the
   wind tables (``wind.py``).
2. **Pass 1** (device): every oscillator from rest over one period with the
   fluctuating force at unit gain; its end state ``x(T)``.
3. **Periodic state** (device, ``periodic.cl``): ``x0 = (I - Phi_T)^-1 x(T)``
   (or the sketch's truncated sum of shifted responses, eq. 3).
4. **Pass 2** (device): from ``x0`` over one period, storing the state every
   ``checkpoint_frames`` frames and per-block sums, at the frames, of the
   linearised 2-D displacement of the *posed* tip, ``d = sum_r q_r e_r``
   (``mechanics.tip_vectors``: the pose turns each segment about its own
   direction, so on a curved skeleton ``e_r`` is not ``V_r(1) n``), of its
   two components and of ``|d|^2``. Their float64 totals give each
   skeleton's gain: the system is linear, so one unit-gain solution rescaled
   makes the RMS of the posed tip about its mean ``amplitude * strength``, and
   a static offset ``qbar_r ~ beta_r / w_r^2`` puts the mean tip
   ``lean * strength`` along the wind, exactly to first order in ``q / L``,
   without iterating.
5. **Serving** a frame: from the checkpoint at or before it, always that one,
   so that a frame's value never depends on which other frames are asked for.

Hierarchy (section 5): levels of the parent tree are planned in order. A
child's force adds ``-base_excitation * a``, the acceleration of its root on
its parent projected on its normal, which the parent's already-planned
solution produces block by block (``oscillator.cl``, ``base_excitation``).
A child is planned as two unit systems, wind and base, integrated alike; its
gain solves ``Var(g y_w + y_b) = A^2`` exactly (a quadratic in ``g``; ``y`` the
2-D tip displacement in the child's own frame, ``Var`` summed over its two
components), with ``Cov(y_w, y_b)`` from a third run of ``alpha y_w + y_b`` by
polarisation, and its final checkpoints are ``g ck_w + ck_b``.

Memory is ``O(S R F / K)`` for the checkpoints and ``O(chunk)`` for everything
else: passes and requests stream through blocks of frames.

Examples
--------
>>> rt = Runtime.get()                                      # doctest: +SKIP
>>> motion = Motion(rt, scene, build_rig(scene))            # doctest: +SKIP
>>> motion.modal(np.arange(10)).shape                       # doctest: +SKIP
(10, 120, 3)
"""

from __future__ import annotations

import math
import time

import numpy as np

from . import mechanics
from ..pose.pose import Poser
from .wind import WindField, skeleton_normals

DEFAULT_CHECKPOINT_FRAMES = 64
MIN_SUBSTEPS = 4
MAX_SUBSTEPS = 16
# Force samples per period of the fastest resonant mode kept; with the force
# linear between samples this keeps its interpolation error under 3%.
SAMPLES_PER_PERIOD = 8
# A mode with damping ratio above 1/sqrt(2) has no resonance peak: its
# response to the force is a plain low-pass and needs no finer sampling.
RESONANT_ZETA = 1.0 / math.sqrt(2.0)
# Pass 1 may start this many decay times before the end of the period: what
# the force did earlier has fallen below e^-20 (2e-9), under float32 rounding.
SETTLE_DECAY_TIMES = 20.0
# Device memory for the streamed per-block buffers of a pass or a request.
STREAM_BYTES = 32 << 20
NCOEF = 15
NPAR = 4
NMOM = 3         # moments per block and lane: sums of d_x, d_y, |d|^2 (oscillator.cl)
# Below this |cos| between the wind and the static tip deflection, meeting
# ``lean`` along the wind would take a static deflection over 1 / LEAN_MIN_COS
# times the lean, far outside the linear range the calibration is exact in,
# and its direction flips with a small change of shape: such a skeleton (one
# lying nearly along the wind) keeps the lean along its own deflection instead.
LEAN_MIN_COS = 0.2
F_WRITE_CKPT, F_WRITE_MOMENTS, F_RECORD_MODAL, F_WRITE_STATE = 1, 2, 4, 8


def choose_substeps(rig, fps: float, r_max: int) -> int:
    """Integration steps per frame: enough for the wind and for the fastest resonant mode kept.

    The wind has harmonics up to ``fps / 2``; ``MIN_SUBSTEPS = 4`` samples it 8
    times per period of its fastest harmonic. Each mode with a resonance peak
    (damping ratio below ``1/sqrt(2)``) gets ``SAMPLES_PER_PERIOD`` samples per
    period, so that the force a child receives from a parent's mode is
    resolved too. Capped at ``MAX_SUBSTEPS``: the recurrence is exact and
    stable for any step, so a faster mode only sees its force less finely.

    Parameters
    ----------
    rig : dyntex_cl.scene.rig.Rig
    fps : float
    r_max : int

    Returns
    -------
    int
    """
    if rig.count == 0:
        return MIN_SUBSTEPS
    omega, c = mechanics.modal_frequencies(rig.freq_hz, rig.damping_time_s, r_max)
    zeta = 0.5 * c[:, None] * omega
    kept = np.arange(r_max)[None, :] < rig.modes[:, None]
    resonant = kept & (zeta < RESONANT_ZETA)
    if not resonant.any():
        return MIN_SUBSTEPS
    f_hi = float((omega[resonant] / (2.0 * np.pi)).max())
    return int(min(MAX_SUBSTEPS, max(MIN_SUBSTEPS, math.ceil(SAMPLES_PER_PERIOD * f_hi / fps))))


def plan_memory_bytes(scene, *, frames_per_request: int = 64, checkpoint_frames: int = DEFAULT_CHECKPOINT_FRAMES,
                      vec_width: int = 16, rig=None) -> int:
    """Estimate of the device memory a :class:`Motion` of ``scene`` holds (bytes).

    Counts the per-oscillator coefficients, the wind table, the checkpoints
    (twice over for children while they are planned), the streamed block
    buffers and one request of ``frames_per_request`` frames (modal
    coordinates, points and segment rotations).

    Parameters
    ----------
    scene : dyntex_cl.scene.parse.Scene
    frames_per_request : int
        Frames asked for at once (the CLI's chunk).
    checkpoint_frames : int
    vec_width : int
        Skeletons per work item (lanes); levels are padded to a multiple.

    Returns
    -------
    int
    """
    from ..scene.rig import build_rig

    rig = build_rig(scene) if rig is None else rig
    R = rig.max_modes
    F = scene.loop_frames
    M = choose_substeps(rig, scene.fps, R)
    n_blocks = -(-F // checkpoint_frames)
    total = F * M * 16                                    # wind table
    for d, lv in enumerate(rig.levels):
        s_pad = -(-len(lv) // vec_width) * vec_width
        osc = R * s_pad
        total += (NCOEF * osc + NPAR * s_pad + (3 + R) * s_pad * 3 + 2 * s_pad) * 4   # coef, par, drives, ints
        total += 8 * osc * 4 * 3                          # states, y(T), x0, Minv / Phi_T
        copies = 3 if d > 0 else 1                        # wind, base and final checkpoints of a child level
        total += copies * n_blocks * 2 * osc * 4
    total += 2 * STREAM_BYTES                             # streamed block buffers (bounded per launch)
    total += frames_per_request * rig.count * R * 4      # modal rows
    total += frames_per_request * rig.point_count * 16   # points + segment rotations
    return int(total)


# Issue 9: a periodic state x0 = (I - Phi_T)^-1 x(T) amplified more than this is float32 noise, not
# motion: the loop leaves the mode unchanged (undamped at a harmonic of 1 / period, or so slow a
# creep that its decay over the loop rounds away). 1.7e5 is what a lightly damped harmonic gives.
MAX_PERIODIC_GAIN = 1.0e7


def _mode_text(scene, rig, s: int, r: int, omega) -> str:
    sk = scene.skeletons[s] if scene.skeletons else None
    key = f"{sk.key}: " if sk is not None else ""
    return (f"skeleton '{rig.names[s]}': {key}mode {r + 1} ({omega[s, r] / (2 * math.pi):.3g} Hz, frequency "
            f"{rig.freq_hz[s]:g} Hz, damping_time {rig.damping_time_s[s]:g} s)")


def periodic_inverse(P32, steps: int, kept, describe):
    """``Phi_T = P^steps`` and ``(I - Phi_T)^-1`` of each oscillator; an InputError where a kept mode has none.

    ``describe(i)`` names oscillator ``i`` for the message.
    """
    from ..errors import InputError

    phi_t = mechanics.period_transition(P32, steps)
    a = np.eye(2)[None] - phi_t
    with np.errstate(all="ignore"):
        det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
        singular = ~(np.abs(det) > 0) & np.asarray(kept, bool)
        if not singular.any():
            minv = np.linalg.inv(a) if not (~(np.abs(det) > 0)).any() else \
                np.linalg.inv(np.where((np.abs(det) > 0)[:, None, None], a, np.eye(2)[None]))
            gain = np.abs(minv).max(axis=(1, 2))
            bad = ~(gain <= MAX_PERIODIC_GAIN) & np.asarray(kept, bool)
        else:
            bad = singular
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{describe(i)}: has no periodic motion over the loop of {steps:,} integration steps: "
                         "the loop leaves it unchanged to float32 precision (undamped at a harmonic of 1 / "
                         "period, or damped so hard it barely moves); expected a shorter damping_time, a "
                         "frequency that is not a multiple of 1 / period, or a longer period")
    return phi_t, minv


def check_plan(scene, rig=None) -> None:
    """The host half of planning, without a device: every kept mode's coefficients are finite and its
    periodic state exists (``dyntex check``, and the fuzzer's proof that no scene gets further and fails)."""
    from ..errors import InputError
    from ..scene.rig import build_rig

    rig = build_rig(scene) if rig is None else rig
    if rig.count == 0:
        return
    R = rig.max_modes
    fps = float(scene.fps)
    M = choose_substeps(rig, fps, R)
    omega, c = mechanics.modal_frequencies(rig.freq_hz, rig.damping_time_s, R)
    zeta = 0.5 * c[:, None] * omega
    r = np.arange(R)
    kept = r[None, :] < rig.modes[:, None]
    beta = np.where(kept, mechanics.participation(r)[None, :], 0.0)
    om = np.where(kept, omega, 0.0)
    with np.errstate(all="ignore"):
        disc = mechanics.discretise(om.ravel(), zeta.ravel(), beta.ravel(), 1.0 / (fps * M))
        coef = np.stack([disc.P[:, 0, 0], disc.P[:, 0, 1], disc.P[:, 1, 0], disc.P[:, 1, 1], disc.g0[:, 0],
                         disc.g0[:, 1], disc.g1[:, 0], disc.g1[:, 1], disc.m[:, 0], disc.m[:, 1], disc.ma[:, 0],
                         disc.ma[:, 1]]).astype(np.float32)
    finite = np.isfinite(coef).all(axis=0) | ~kept.ravel()
    if not finite.all():
        i = int(np.flatnonzero(~finite)[0])
        raise InputError(f"{_mode_text(scene, rig, i // R, i % R, omega)}: its step coefficients overflow float32; "
                         "expected a frequency and damping_time within the ranges of the README")
    P32 = coef[:4].T.reshape(-1, 2, 2)
    periodic_inverse(P32, scene.loop_frames * M, kept.ravel(), lambda i: _mode_text(scene, rig, i // R, i % R, omega))


class _Level:
    """Packed oscillators of one depth of the parent tree, and their device buffers."""


class Motion:
    """Planned, periodic motion of every skeleton of a scene.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    scene : dyntex_cl.scene.parse.Scene
    rig : dyntex_cl.scene.rig.Rig
    substeps : int, optional
        Integration steps per frame; by default :func:`choose_substeps`.
    checkpoint_frames : int
        Frames between stored states ``K``; a requested frame is integrated
        from the checkpoint at or before it (at most ``K - 1`` frames).
    periodic : {"closed", "truncated"}
        Periodic initial state by the closed form or by the truncated sum of
        ``n_shifts`` shifted responses (eq. 3, the sketch's method).
    n_shifts : int
        Terms of the truncated sum.
    vec_width : int, optional
        Override of the lanes per work item (``DT_VEC_WIDTH``), for benchmarks.
    stream_bytes : int
        Device memory for streamed per-block buffers.

    Attributes
    ----------
    timings : dict
        Seconds per planning phase: ``setup``, ``build``, ``pass1``,
        ``periodic``, ``pass2``, ``gains``, ``total``.
    notes : list of str
        Skeletons whose amplitude or lean could not be met as asked, and why,
        each naming the skeleton.
    gain : ndarray (S,)
        Wind gain of each skeleton (normalised drag to modal force).
    qbar : ndarray (S, R)
        Static modal offsets (px) that set the lean.
    tip_vec : ndarray (S, R, 2)
        ``e_r``: the posed tip's linearised displacement per unit ``q_r``
        (``mechanics.tip_vectors``), the readout the gains calibrate.
    substeps, checkpoint_frames, loop_frames, r_max : int
    """

    def __init__(self, runtime, scene, rig, *, substeps=None, checkpoint_frames: int = DEFAULT_CHECKPOINT_FRAMES,
                 periodic: str = "closed", n_shifts: int = 64, vec_width=None, stream_bytes: int = STREAM_BYTES):
        import pyopencl as cl

        t_start = time.perf_counter()
        if periodic not in ("closed", "truncated"):
            raise ValueError(f"periodic must be 'closed' or 'truncated', got {periodic!r}")
        self.rt = runtime
        self.scene = scene
        self.rig = rig
        self.timings = {}
        self.notes = []
        self.loop_frames = scene.loop_frames
        self.fps = float(scene.fps)
        self.r_max = rig.max_modes
        mechanics.check_frequencies(rig.names, rig.freq_hz, self.fps,
                                    keys=[s.key for s in scene.skeletons] if scene.skeletons else None)
        self.substeps = int(substeps) if substeps is not None else choose_substeps(rig, self.fps, self.r_max)
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        self.checkpoint_frames = int(checkpoint_frames)
        self.n_blocks = -(-self.loop_frames // self.checkpoint_frames)
        self.vec = int(vec_width) if vec_width is not None else runtime.tunables.vec_width
        self.periodic = periodic
        self.n_shifts = int(n_shifts)
        self.stream_bytes = int(stream_bytes)
        self.knodes = self.checkpoint_frames * self.substeps + 1
        self.step_s = 1.0 / (self.fps * self.substeps)
        self.table_len = self.loop_frames * self.substeps
        self._mf = cl.mem_flags

        # ---- coefficients and wind (host, float64)
        self.windfield = WindField(scene, rig, self.substeps)
        self.omega, self.c = mechanics.modal_frequencies(rig.freq_hz, rig.damping_time_s, self.r_max)
        self.zeta = 0.5 * self.c[:, None] * self.omega
        r = np.arange(self.r_max)
        self.kept = r[None, :] < rig.modes[:, None]
        self.beta = np.where(self.kept, mechanics.participation(r)[None, :], 0.0)
        # e_r, the posed tip's linearised displacement per unit q_r (S, R, 2), 0 past a skeleton's modes
        self.tip_vec = np.where(self.kept[..., None], mechanics.tip_vectors(rig, self.r_max), 0.0)
        self.wind_tab_dev = self._ro(self.windfield.device_table())
        self._dummy = cl.Buffer(runtime.ctx, self._mf.READ_WRITE, 64)
        self.gain = np.zeros(rig.count)
        self.qbar = np.zeros((rig.count, self.r_max))
        self.levels = [self._setup_level(d, np.asarray(idx, np.int64)) for d, idx in enumerate(rig.levels)]
        self._link_children()
        # A base-excited level needs the parent chain's accelerations at every node.
        self.need_chain = any(lv.has_base for lv in self.levels)
        self.poser = None
        self.timings["setup"] = time.perf_counter() - t_start

        # ---- kernels, built once (PoCL caches the binaries on disk)
        t0 = time.perf_counter()
        self._knl = {}
        for lv in self.levels:
            self._integrate_kernel(False, False)              # wind systems
            if lv.has_base:
                self._integrate_kernel(True, False)           # base and sum systems, final replays
            if self.need_chain and lv.n_slots:
                self._integrate_kernel(lv.has_base, True)     # replays that feed children
        if self.need_chain:
            self._base_knl = self.rt.kernel("dynamics/oscillator.cl", "base_excitation", **self._defines(False, False))
        name = "periodic_closed" if periodic == "closed" else "periodic_truncated"
        self._periodic_knl = self.rt.kernel("dynamics/periodic.cl", name)
        self.poser = Poser(runtime, rig, self.r_max)
        self.timings["build"] = time.perf_counter() - t0

        for key in ("pass1", "periodic", "pass2", "gains"):
            self.timings[key] = 0.0
        for lv in self.levels:
            self._plan_level(lv)
        self.timings["total"] = time.perf_counter() - t_start

    # ------------------------------------------------------------------ setup

    def _ro(self, a):
        import pyopencl as cl

        a = np.ascontiguousarray(a)
        if a.size == 0:
            a = np.zeros(1, a.dtype)
        return cl.Buffer(self.rt.ctx, self._mf.READ_ONLY | self._mf.COPY_HOST_PTR, hostbuf=a)

    def _rw(self, nbytes: int, fill=None):
        import pyopencl as cl

        buf = cl.Buffer(self.rt.ctx, self._mf.READ_WRITE, max(int(nbytes), 4))
        if fill is not None:
            cl.enqueue_fill_buffer(self.rt.queue, buf, np.float32(fill), 0, max(int(nbytes), 4) // 4 * 4)
        return buf

    def _defines(self, has_base: bool, record_accel: bool) -> dict:
        d = dict(R_MAX=self.r_max, SUBSTEPS=self.substeps, CKPT_FRAMES=self.checkpoint_frames,
                 HAS_BASE=int(has_base), RECORD_ACCEL=int(record_accel))
        if self.vec != self.rt.tunables.vec_width:
            d["DT_VEC_WIDTH"] = self.vec
        return d

    def _local(self, dims: int):
        """Work-group shape: one work item per group on a CPU, the driver's choice elsewhere.

        Left to itself PoCL put all 625 work items of a 10^4-skeleton launch in
        one work-group, which runs on one core; each of our work items is
        already DT_VEC_WIDTH lanes wide, so groups of one spread over the cores.
        """
        return (1,) * dims if self.rt.is_cpu else None

    def _integrate_kernel(self, has_base: bool, record_accel: bool):
        key = (bool(has_base), bool(record_accel))
        knl = self._knl.get(key)
        if knl is None:
            knl = self.rt.kernel("dynamics/oscillator.cl", "integrate", **self._defines(has_base, record_accel))
            self._knl[key] = knl
        return knl

    def _setup_level(self, depth: int, skel: np.ndarray) -> _Level:
        """Pack the oscillators of one level, [r][s_pad] order, and upload their coefficients."""
        rig, wf, R = self.rig, self.windfield, self.r_max
        lv = _Level()
        lv.depth = depth
        lv.skel = skel
        lv.count = skel.size
        lv.s_pad = -(-skel.size // self.vec) * self.vec
        lv.groups = lv.s_pad // self.vec
        n = R * lv.s_pad

        def lanes(values, fill=0.0, dtype=np.float64):      # (S_l, ...) -> (s_pad, ...) padded
            values = np.asarray(values)
            out = np.full((lv.s_pad,) + values.shape[1:], fill, dtype)
            out[:skel.size] = values
            return out

        omega = lanes(np.where(self.kept[skel], self.omega[skel], 0.0)).T      # (R, s_pad)
        zeta = lanes(self.zeta[skel]).T
        beta = lanes(self.beta[skel]).T
        tip_x = lanes(self.tip_vec[skel, :, 0]).T
        tip_y = lanes(self.tip_vec[skel, :, 1]).T
        disc = mechanics.discretise(omega.ravel(), zeta.ravel(), beta.ravel(), self.step_s)
        rows = [disc.P[:, 0, 0], disc.P[:, 0, 1], disc.P[:, 1, 0], disc.P[:, 1, 1],
                disc.g0[:, 0], disc.g0[:, 1], disc.g1[:, 0], disc.g1[:, 1],
                disc.m[:, 0], disc.m[:, 1], disc.ma[:, 0], disc.ma[:, 1], disc.beta,
                tip_x.ravel(), tip_y.ravel()]
        coef = np.stack(rows).astype(np.float32)                               # (NCOEF, R * s_pad)
        lv.coef_np = coef
        lv.coef_dev = self._ro(coef)
        # Phi_T of the float32 recurrence actually run (mechanics.period_transition)
        P32 = np.stack([coef[0], coef[1], coef[2], coef[3]], -1).reshape(n, 2, 2)
        kept = lanes(self.kept[skel], False, bool).T.ravel()                   # (R * s_pad,)
        phi_t, minv = periodic_inverse(P32, self.table_len, kept, lambda i: self._osc_text(skel, lv.s_pad, i))
        lv.phi_t_dev = self._ro(phi_t.reshape(n, 4).T.astype(np.float32))
        lv.minv_dev = self._ro(minv.reshape(n, 4).T.astype(np.float32))
        par = np.stack([lanes(wf.shift_weight[skel]), lanes(wf.along[skel]), lanes(wf.across[skel]),
                        lanes(wf.mean_drag[skel])]).astype(np.float32)
        lv.par_dev = self._ro(par)
        lv.shift_dev = self._ro(lanes(wf.shift_index[skel], 0, np.int32))
        lv.skel_index_dev = self._ro(lanes(skel, -1, np.int32))
        lv.bex = rig.base_excitation[skel] * (rig.parent[skel] >= 0)
        lv.has_base = depth > 0 and bool((lv.bex > 0).any())
        active = disc.basis != mechanics.BASIS_NONE
        lv.decay_max_s = float(disc.decay_time_s[active].max()) if active.any() else 0.0
        lv.slot = np.full(lv.s_pad, -1, np.int32)                            # filled by _link_children
        lv.n_slots = 0
        return lv

    def _osc_text(self, skel, s_pad: int, i: int) -> str:
        r, lane = divmod(int(i), s_pad)
        return _mode_text(self.scene, self.rig, int(skel[lane]), r, self.omega)

    def _link_children(self):
        """Parent slots (which lanes write q'') and the children's attachment geometry."""
        rig, R = self.rig, self.r_max
        slopes = mechanics.segment_slopes(rig, R)
        normals = skeleton_normals(rig)
        where = {}                                         # global skeleton -> (level, lane)
        for lv in self.levels:
            for i, s in enumerate(lv.skel):
                where[int(s)] = (lv.depth, i)
        for lv in self.levels:
            parents = sorted({int(rig.parent[s]) for s in lv.skel if rig.parent[s] >= 0})
            if lv.depth == 0:
                continue
            prev = self.levels[lv.depth - 1]
            for k, p in enumerate(parents):
                prev.slot[where[p][1]] = k
            prev.n_slots = len(parents)
        for lv in self.levels:
            lv.acc_slot_dev = self._ro(lv.slot)
            if lv.depth == 0:
                continue
            prev = self.levels[lv.depth - 1]
            geo = np.zeros((3 * R + 6, lv.s_pad))
            link = np.full((2, lv.s_pad), -1, np.int32)
            link[0, :] = 0
            for i, s in enumerate(lv.skel):
                p = int(rig.parent[s])
                j, t = int(rig.attach_segment[s]), float(rig.attach_t[s])
                poly = rig.polyline(p)
                o = int(rig.offsets[p])
                e = np.diff(poly, axis=0)
                r90 = np.stack([-e[:, 1], e[:, 0]], -1)                  # R(+90) e_k
                c = slopes[o:o + len(poly) - 1]                           # (segments, R)
                D = c[:j].T @ r90[:j] + t * np.outer(c[j], r90[j])        # (R, 2) displacement of A per q_r
                geo[0:2 * R:2, i] = D[:, 0]
                geo[1:2 * R:2, i] = D[:, 1]
                geo[2 * R:3 * R, i] = c[j]
                A = poly[j] + t * e[j]
                pp = int(rig.parent[p])
                if pp >= 0:                                               # the parent turns about its own A
                    ppoly = rig.polyline(pp)
                    pj, pt = int(rig.attach_segment[p]), float(rig.attach_t[p])
                    A_p = ppoly[pj] + pt * (ppoly[pj + 1] - ppoly[pj])
                    geo[3 * R:3 * R + 2, i] = A - A_p
                    link[1, i] = where[p][1]
                geo[3 * R + 2:3 * R + 4, i] = rig.polyline(int(s))[0] - A
                geo[3 * R + 4:3 * R + 6, i] = normals[s]
                link[0, i] = prev.slot[where[p][1]]
            lv.geo_dev = self._ro(geo.astype(np.float32))
            lv.link_dev = self._ro(link)

    def _drive(self, lv, gw, gb, out, qbar=None):
        """(3 + R, s_pad) float32 rows gw, gb, out_gain, qbar of a level, as a device buffer."""
        R = self.r_max
        d = np.zeros((3 + R, lv.s_pad), np.float32)
        d[0, :lv.count] = gw
        d[1, :lv.count] = gb
        d[2, :lv.count] = out
        if qbar is not None:
            d[3:, :lv.count] = np.asarray(qbar).T
        return self._ro(d)

    # ------------------------------------------------------------------ launches

    def _run(self, lv, *, has_base, record_accel, jobs, flags, drive, state_in=None, state_out=None, ckpt=None,
             base=None, moments=None, rec_off=None, rec_list=None, modal=None, acc=None):
        import pyopencl as cl

        jobs = np.ascontiguousarray(jobs, np.int32).reshape(-1, 4)
        if rec_off is None:
            rec_off = np.zeros(len(jobs) + 1, np.int32)
            rec_list = np.zeros((1, 2), np.int32)
        knl = self._integrate_kernel(has_base, record_accel)
        dummy = self._dummy
        # The small argument buffers must outlive the enqueue: OpenCL retains a
        # buffer only once the command holding it is enqueued.
        jobs_dev = self._ro(jobs)
        rec_off_dev = self._ro(np.asarray(rec_off, np.int32))
        rec_list_dev = self._ro(np.asarray(rec_list, np.int32))
        knl.set_args(np.int32(lv.s_pad), np.int32(self.table_len), np.float32(self.windfield.turbulence),
                     np.float32(self.windfield.cross_turbulence), np.int32(flags),
                     lv.coef_dev, lv.par_dev, lv.shift_dev, drive, self.wind_tab_dev,
                     jobs_dev, state_in or dummy, state_out or dummy, ckpt or dummy, base or dummy,
                     moments or dummy, rec_off_dev, rec_list_dev,
                     modal or dummy, lv.skel_index_dev, np.int32(self.rig.count), acc or dummy, lv.acc_slot_dev,
                     np.int32(max(lv.n_slots, 1)))
        cl.enqueue_nd_range_kernel(self.rt.queue, knl, (lv.groups, len(jobs)), self._local(2))

    def _block_frames(self, b: int) -> int:
        K = self.checkpoint_frames
        return min(K, self.loop_frames - b * K)

    def _block_groups(self, first_block: int, per_block_bytes: int):
        """Consecutive runs of blocks whose streamed buffers fit ``stream_bytes``."""
        nb = max(1, self.stream_bytes // max(per_block_bytes, 1))
        for b0 in range(first_block, self.n_blocks, nb):
            yield list(range(b0, min(b0 + nb, self.n_blocks)))

    def _chain_block_bytes(self, upto: int) -> int:
        """Streamed bytes per block to replay levels below ``upto`` and feed level ``upto``."""
        total = 0
        for d in range(upto + 1):
            lv = self.levels[d]
            if d < upto:
                total += self.knodes * max(lv.n_slots, 1) * self.r_max * 4
            if d > 0:
                total += self.knodes * lv.s_pad * 4 * (4 if d < upto else 1)
        return total

    def _stream(self, blocks, n_int, upto: int, *, rows=None, modal=None):
        """Run the final systems of levels ``0 .. upto - 1`` over ``blocks`` from their checkpoints.

        Each block is one job of ``n_int[i]`` frames from its own checkpoint.
        With ``rows`` (per block, a list of (frame in block, output row)) the
        modal coordinates are recorded into ``modal``. When level ``upto``
        exists and is base-excited, returns its base acceleration buffer
        ``[block][node][s_pad]`` (computed for ``upto`` levels up); else None.
        """
        import pyopencl as cl

        K = self.checkpoint_frames
        nb = len(blocks)
        jobs = np.array([(b * K, n_int[i], b, i) for i, b in enumerate(blocks)], np.int32)
        if rows is not None:
            rec_off = np.zeros(nb + 1, np.int32)
            rec_off[1:] = np.cumsum([len(r) for r in rows])
            rec_list = np.concatenate([np.asarray(r, np.int32).reshape(-1, 2) for r in rows]) if rec_off[-1] \
                else np.zeros((1, 2), np.int32)
        else:
            rec_off = rec_list = None
        base = frame = None
        feed = upto < len(self.levels) and self.need_chain
        for d in range(min(upto, len(self.levels))):
            lv = self.levels[d]
            accel = self.need_chain and lv.n_slots > 0 and (d + 1 < upto or (d + 1 == upto and feed))
            acc = self._rw(nb * self.knodes * lv.n_slots * self.r_max * 4, 0.0) if accel else None
            self._run(lv, has_base=lv.has_base, record_accel=accel, jobs=jobs,
                      flags=F_RECORD_MODAL if rows is not None else 0, drive=lv.final_drive, ckpt=lv.final_ckpt,
                      base=base, rec_off=rec_off, rec_list=rec_list, modal=modal, acc=acc)
            if not accel:
                base = frame = None
                continue
            child = self.levels[d + 1]
            write_frame = d + 2 < len(self.levels) and (d + 2 < upto or (d + 2 == upto and feed))
            new_base = self._rw(nb * self.knodes * child.s_pad * 4)
            new_frame = self._rw(nb * self.knodes * 3 * child.s_pad * 4) if write_frame else None
            self._base_knl.set_args(np.int32(child.s_pad), np.int32(child.count), acc, np.int32(max(lv.n_slots, 1)),
                                    frame or self._dummy, np.int32(lv.s_pad), child.geo_dev, child.link_dev,
                                    np.int32(write_frame), new_frame or self._dummy, new_base)
            cl.enqueue_nd_range_kernel(self.rt.queue, self._base_knl, (child.s_pad, self.knodes, nb), self._local(3))
            base, frame = new_base, new_frame
        return base if feed else None

    # ------------------------------------------------------------------ planning

    def _plan_level(self, lv):
        import pyopencl as cl

        rig, R, K, F = self.rig, self.r_max, self.checkpoint_frames, self.loop_frames
        queue = self.rt.queue
        state_bytes = 2 * R * lv.s_pad * 4
        # Unit systems: "w" the wind at gain 1; for a base-excited level also "b",
        # the base excitation alone, and (in pass 2) "s" = alpha w + b, whose variance
        # gives their covariance by polarisation (see _gains).
        systems = ["w"] + (["b"] if lv.has_base else [])
        drives = {"w": self._drive(lv, 1.0, 0.0, 1.0)}
        if lv.has_base:
            drives["b"] = self._drive(lv, 0.0, -lv.bex, 1.0)
        per_block = self._chain_block_bytes(lv.depth) if lv.has_base else 0

        # ---- pass 1: from rest; may start SETTLE_DECAY_TIMES decay times before T
        t0 = time.perf_counter()
        settle = int(math.ceil(SETTLE_DECAY_TIMES * lv.decay_max_s * self.fps))
        first_block = max(0, (F - settle) // K) if settle < F else 0
        y_end = {}
        for sys in systems:
            cur = self._rw(state_bytes, 0.0)
            nxt = self._rw(state_bytes)
            for group in self._block_groups(first_block, per_block if sys == "b" else 0):
                n_int = [self._block_frames(b) for b in group]
                base = self._stream(group, n_int, lv.depth) if sys == "b" else None
                self._run(lv, has_base=sys == "b", record_accel=False,
                          jobs=[(group[0] * K, sum(n_int), -1, 0)], flags=F_WRITE_STATE,
                          drive=drives[sys], state_in=cur, state_out=nxt, base=base)
                cur, nxt = nxt, cur
            y_end[sys] = cur
        queue.finish()
        self.timings["pass1"] += time.perf_counter() - t0

        # ---- periodic initial state (periodic.cl)
        t0 = time.perf_counter()
        n = R * lv.s_pad
        x0 = {}
        for sys in systems:
            x0[sys] = self._rw(state_bytes)
            if self.periodic == "closed":
                self._periodic_knl.set_args(np.int32(n), lv.minv_dev, y_end[sys], x0[sys])
            else:
                self._periodic_knl.set_args(np.int32(n), np.int32(self.n_shifts), lv.phi_t_dev, y_end[sys], x0[sys])
            cl.enqueue_nd_range_kernel(queue, self._periodic_knl, (n,), self._local(1))
        queue.finish()
        lv.x0 = x0
        self.timings["periodic"] += time.perf_counter() - t0

        # ---- pass 2: from x0 over the period; checkpoints, and per-block moments of the
        # posed tip's linearised displacement at the frames, summed in float64 on the
        # host. The wind system goes first: its variance sets the weight alpha of the
        # sum system.
        t0 = time.perf_counter()
        ck = {sys: self._rw(self.n_blocks * state_bytes) for sys in systems}
        sums = {}
        lv.y_period_end = {}                 # state one period after x0 (closes the loop)
        res, ends = self._pass2(lv, ["w"], drives, x0, ck, 0)
        sums.update(res)
        lv.y_period_end.update(ends)
        if lv.has_base:
            amp = rig.amplitude_px[lv.skel] * self.scene.wind.strength
            var_w = sums["w"][2] / F - ((sums["w"][:2] / F) ** 2).sum(0)
            # alpha: the wind gain the skeleton would get alone, which brings the
            # two parts of s to the size of the sway; the polarisation then
            # loses no more than float rounding. 1 where that is undefined.
            alpha = np.where((var_w > 0) & (amp > 0), amp / np.sqrt(np.maximum(var_w, 1e-300)), 1.0)
            lv.alpha = alpha
            drives["s"] = self._drive(lv, alpha, -lv.bex, 1.0)
            a = np.empty((2, R, lv.s_pad), np.float32)
            b = np.empty_like(a)
            cl.enqueue_copy(queue, a, x0["w"])
            cl.enqueue_copy(queue, b, x0["b"])
            al = np.ones(lv.s_pad)
            al[:lv.count] = alpha
            x0["s"] = self._ro((al * a.astype(np.float64) + b).astype(np.float32))   # linearity
            res, ends = self._pass2(lv, ["b", "s"], drives, x0, ck, per_block)
            sums.update(res)
            lv.y_period_end.update(ends)
        queue.finish()
        self.timings["pass2"] += time.perf_counter() - t0

        # ---- gains (host), final drive and checkpoints
        t0 = time.perf_counter()
        g, mean_dyn = self._gains(lv, sums)
        skel = lv.skel
        self.gain[skel] = g
        qbar = self._lean(lv, mean_dyn)
        self.qbar[skel] = qbar
        if lv.has_base:
            lv.final_drive = self._drive(lv, g, -lv.bex, 1.0, qbar)
            lv.final_ckpt = self._combine(lv, ck["w"], ck["b"], g)
        else:
            lv.final_drive = self._drive(lv, 1.0, 0.0, g, qbar)
            lv.final_ckpt = ck["w"]
        queue.finish()
        self.timings["gains"] += time.perf_counter() - t0

    def _pass2(self, lv, runs, drives, x0, ck, per_block: int):
        """Integrate systems ``runs`` of a level over the period from ``x0``, block group by group.

        Writes the checkpoints of the systems in ``ck``; returns per system the
        float64 sums over the frames of the posed tip's linearised displacement
        ``d`` (its x and y components) and of ``|d|^2``, (NMOM, count), and the
        state reached at the end of the period.
        """
        import pyopencl as cl

        K, queue = self.checkpoint_frames, self.rt.queue
        state_bytes = 2 * self.r_max * lv.s_pad * 4
        sums = {sys: np.zeros((NMOM, lv.count)) for sys in runs}
        cur, nxt = {}, {}
        for sys in runs:                     # ping-pong buffers of their own: x0 stays as it is
            cur[sys], nxt[sys] = self._rw(state_bytes), self._rw(state_bytes)
            cl.enqueue_copy(queue, cur[sys], x0[sys])
        based = [sys for sys in runs if sys != "w"]
        for group in self._block_groups(0, per_block + NMOM * lv.s_pad * 4 * len(runs)):
            n_int = [self._block_frames(b) for b in group]
            base = self._stream(group, n_int, lv.depth) if based else None
            for sys in runs:
                mom_dev = self._rw(len(group) * NMOM * lv.s_pad * 4, np.nan)
                self._run(lv, has_base=sys in based, record_accel=False,
                          jobs=[(group[0] * K, sum(n_int), -1, 0)],
                          flags=F_WRITE_STATE | F_WRITE_MOMENTS | (F_WRITE_CKPT if sys in ck else 0),
                          drive=drives[sys], state_in=cur[sys], state_out=nxt[sys], ckpt=ck.get(sys),
                          base=base if sys in based else None, moments=mom_dev)
                cur[sys], nxt[sys] = nxt[sys], cur[sys]
                host = np.empty((len(group), NMOM, lv.s_pad), np.float32)
                cl.enqueue_copy(queue, host, mom_dev)
                sums[sys] += host[:, :, :lv.count].astype(np.float64).sum(0)
        return sums, cur

    def _gains(self, lv, sums):
        """Wind gain per skeleton so that the RMS posed-tip sway about the mean is amplitude * strength.

        ``sums[sys]`` holds, per skeleton, the float64 sums over the F frames of
        the unit-gain linearised tip displacement ``d`` (x, y) and of ``|d|^2``.
        The sway is the RMS of the 2-D tip point about its mean,
        ``sqrt(mean |d - mean d|^2) = sqrt(Var d_x + Var d_y)``, what a reader of
        the motion cache's ``points`` measures; every variance below is that sum
        of the two components' variances, and so is linear algebra's
        ``Var(g w + b) = g^2 Var w + 2 g Cov(w, b) + Var b``.

        Returns
        -------
        g : ndarray (count,)
        mean_dyn : ndarray (count, 2)
            Mean over the frames of the dynamic tip displacement at gain ``g`` (px).
        """
        rig, F = self.rig, float(self.loop_frames)
        names = [rig.names[s] for s in lv.skel]
        amp = rig.amplitude_px[lv.skel] * self.scene.wind.strength

        def mean_var(sys):
            m = sums[sys][:2].T / F                                        # (count, 2)
            return m, np.maximum(sums[sys][2] / F - (m * m).sum(1), 0.0)

        mw, vw = mean_var("w")
        g = np.zeros(lv.count)
        if not lv.has_base:
            ok = vw > 0
            g[ok] = amp[ok] / np.sqrt(vw[ok])
            for i in np.flatnonzero(~ok & (amp > 0)):
                self.notes.append(f"skeleton '{names[i]}': the wind exerts no fluctuating force on it "
                                  "(turbulence 0, a loop too short for a gust, or no cross-wind on a skeleton "
                                  "that lies along the wind), so it cannot sway; amplitude ignored")
            return g, g[:, None] * mw
        mb, vb = mean_var("b")
        _, vs = mean_var("s")
        alpha = lv.alpha
        cwb = (vs - alpha ** 2 * vw - vb) / (2.0 * alpha)     # Var(a w + b) = a^2 Vw + 2 a C + Vb
        # Var(g y_w + y_b) = g^2 vw + 2 g cwb + vb = amp^2: its non-negative root.
        for i in range(lv.count):
            if vw[i] <= 0:
                if amp[i] > 0 and abs(math.sqrt(vb[i]) - amp[i]) > 1e-6 * amp[i]:
                    self.notes.append(f"skeleton '{names[i]}': the wind exerts no fluctuating force on it; its sway "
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
                self.notes.append(f"skeleton '{names[i]}': its parent alone shakes it by more than its amplitude "
                                  f"({rms:.3g} px RMS with the least wind; amplitude {amp[i]:.3g} px)")
        return g, g[:, None] * mw + mb

    def _lean(self, lv, mean_dyn):
        """Static offsets ``qbar`` (count, R) that put the mean posed tip ``lean * strength`` along the wind.

        ``qbar_r = k beta_r / w_r^2``, the shape of the static response to a
        uniform mean load (eq. 2 with ``q'' = q' = 0``), moves the tip by
        ``k E`` to first order, ``E = sum_r (beta_r / w_r^2) e_r``. ``k`` solves
        ``(k E + mean_dyn) . d_wind = lean * strength``. Where ``|E . d_wind| <
        LEAN_MIN_COS |E|`` (a skeleton lying nearly along the wind) the lean is
        instead measured along ``E`` itself, on the side the mean drag pushes
        (the sign of ``n . d_wind``), which for a straight skeleton is the
        scalar tip deflection ``sum_r V_r(1) qbar_r`` of before; a note says so.
        """
        rig, skel = self.rig, lv.skel
        kept = self.kept[skel]
        target = rig.lean_px[skel] * self.scene.wind.strength
        shape = np.where(kept, self.beta[skel] / np.where(kept, self.omega[skel], 1.0) ** 2, 0.0)   # (count, R)
        E = np.einsum("sr,srk->sk", shape, self.tip_vec[skel])                                      # (count, 2)
        E_len = np.hypot(E[:, 0], E[:, 1])
        d_wind = self.windfield.direction
        E_wind = E @ d_wind
        k = np.zeros(lv.count)
        along_wind = np.abs(E_wind) >= LEAN_MIN_COS * E_len
        ok = along_wind & (E_len > 0)
        k[ok] = (target[ok] - mean_dyn[ok] @ d_wind) / E_wind[ok]
        side = np.where(self.windfield.along[skel] < 0, -1.0, 1.0)       # downwind side of the chord normal
        for i in np.flatnonzero(~ok):
            name = rig.names[skel[i]]
            if E_len[i] == 0.0:
                if target[i] != 0.0:
                    self.notes.append(f"skeleton '{name}': its modes move its tip by nothing to first order "
                                      f"(a polyline that closes on itself?), so it cannot lean; lean "
                                      f"{target[i]:.3g} px ignored")
                continue
            u = side[i] * E[i] / E_len[i]
            k[i] = side[i] * (target[i] - mean_dyn[i] @ u) / E_len[i]
            if target[i] != 0.0:
                cos = abs(E_wind[i]) / E_len[i]
                self.notes.append(f"skeleton '{name}': it lies nearly along the wind (its tip deflects at "
                                  f"{math.degrees(math.acos(min(cos, 1.0))):.0f} degrees to the wind), so its "
                                  f"lean of {target[i]:.3g} px is set along its own deflection instead of "
                                  "along the wind")
        return shape * k[:, None]

    def _combine(self, lv, ck_w, ck_b, g):
        """Final checkpoints ``g ck_w + ck_b`` (host, float64, a few checkpoints at a time)."""
        import pyopencl as cl

        queue = self.rt.queue
        R = self.r_max
        per = 2 * R * lv.s_pad
        gl = np.zeros(lv.s_pad)
        gl[:lv.count] = g
        out = self._rw(self.n_blocks * per * 4)
        step = max(1, (8 << 20) // (per * 4))
        for c0 in range(0, self.n_blocks, step):
            c1 = min(c0 + step, self.n_blocks)
            a = np.empty((c1 - c0, 2, R, lv.s_pad), np.float32)
            b = np.empty_like(a)
            cl.enqueue_copy(queue, a, ck_w, src_offset=c0 * per * 4)
            cl.enqueue_copy(queue, b, ck_b, src_offset=c0 * per * 4)
            y = (gl * a.astype(np.float64) + b).astype(np.float32)
            cl.enqueue_copy(queue, out, y, dst_offset=c0 * per * 4)
        return out

    # ------------------------------------------------------------------ serving

    def _unique(self, frames):
        frames = np.asarray(frames, np.int64).ravel()
        loop = np.mod(frames, self.loop_frames)
        u, inv = np.unique(loop, return_inverse=True)
        return u, inv.ravel()

    def modal_rows_dev(self, loop_frames):
        """Modal coordinates of sorted, distinct loop frames, on the device.

        Parameters
        ----------
        loop_frames : array of int
            Sorted distinct frame numbers in ``[0, F)``.

        Returns
        -------
        pyopencl.Buffer
            ``(len(loop_frames), S, R)`` float32, pre-filled with NaN so that an
            element no job wrote stays NaN.
        """
        K = self.checkpoint_frames
        u = np.asarray(loop_frames, np.int64)
        modal = self._rw(u.size * self.rig.count * self.r_max * 4, np.nan)
        if u.size == 0 or self.rig.count == 0:
            return modal
        blocks, starts = np.unique(u // K, return_index=True)
        ends = np.append(starts[1:], u.size)
        per_block = self._chain_block_bytes(len(self.levels) - 1) if self.need_chain else 0
        nb = max(1, self.stream_bytes // max(per_block, 1))
        for g0 in range(0, blocks.size, nb):
            sel = range(g0, min(g0 + nb, blocks.size))
            group = [int(blocks[i]) for i in sel]
            rows = [np.stack([u[starts[i]:ends[i]] - blocks[i] * K, np.arange(starts[i], ends[i])], -1) for i in sel]
            n_int = [int(r[-1, 0]) for r in rows]                     # step to the last frame asked for
            self._stream(group, n_int, len(self.levels), rows=rows, modal=modal)
        return modal

    def modal(self, frames) -> np.ndarray:
        """Modal coordinates ``q`` (px) of absolute ``frames``: (F, S, R) float32, 0 past a skeleton's modes."""
        import pyopencl as cl

        u, inv = self._unique(frames)
        rows = np.empty((u.size, self.rig.count, self.r_max), np.float32)
        if rows.size:
            cl.enqueue_copy(self.rt.queue, rows, self.modal_rows_dev(u))
        return rows[inv]

    def wind(self, frames) -> np.ndarray:
        """Along-wind speed ``U (1 + I g)`` (px/s) at each skeleton's root: (F, S) float32."""
        return self.windfield.root_speed(frames)

    def points_dev(self, frames):
        """Deformed polylines of absolute ``frames`` left on the device.

        Returns
        -------
        pyopencl.array.Array
            ``(F, P, 2)`` float32 output-frame pixels, ``F = len(frames)``.
        """
        import pyopencl.array as cl_array

        u, inv = self._unique(frames)
        modal = cl_array.Array(self.rt.queue, (u.size, self.rig.count, self.r_max), np.float32,
                               data=self.modal_rows_dev(u))
        points, _ = self.poser.pose(modal, inv)
        return points

    def points(self, frames) -> np.ndarray:
        """Deformed polylines of absolute ``frames``: (F, P, 2) float32 output-frame pixels."""
        return self.points_dev(frames).get()

    def period_closure(self) -> list:
        """Per level, ``(x0, y(T))``: the periodic start state and the state one period later.

        The two agree to float rounding when the loop closes (METHOD.md section 4);
        host float32 arrays of shape ``(2, R, s_pad)``, the wind system of each level.
        """
        import pyopencl as cl

        out = []
        for lv in self.levels:
            a = np.empty((2, self.r_max, lv.s_pad), np.float32)
            b = np.empty_like(a)
            cl.enqueue_copy(self.rt.queue, a, lv.x0["w"])
            cl.enqueue_copy(self.rt.queue, b, lv.y_period_end["w"])
            out.append((a, b))
        return out
