"""The motion planner: everything about a scene's motion that does not depend on the frame (METHOD.md 2-5).

:func:`plan_motion` returns a :class:`MotionPlan`, plain NumPy arrays and numbers that
:class:`dyntex_cl.dynamics.motion.Motion` serves frames from (and that a farm can store:
:meth:`MotionPlan.to_arrays`, :meth:`MotionPlan.from_arrays`). The planning steps:

1. **Coefficients** (host, float64): ``w_r``, ``c``, ``beta_r`` per skeleton (``mechanics.py``), the
   exact step recurrence of eq. 2 per oscillator, the wind (``wind.py``), packed per level of the
   parent tree (``oscillator.Level``).
2. **Pass 1** (device): every oscillator from rest over one period with the fluctuating force at
   unit gain; its end state ``x(T)``.
3. **Periodic state** (device, ``periodic.cl``): ``x0 = (I - Phi_T)^-1 x(T)`` (or the sketch's
   truncated sum of shifted responses, eq. 3).
4. **Pass 2** (device): from ``x0`` over one period, storing the state every ``checkpoint_frames``
   frames and per-block sums, at the frames, of the linearised 2-D displacement of the *posed* tip,
   ``d = sum_r q_r e_r`` (``mechanics.tip_vectors``), of its two components and of ``|d|^2``.
5. **Calibration** (host, ``calibration.py``): their float64 totals give each skeleton's gain and
   static offset ``qbar`` (the lean), exactly to first order in ``q / L``, without iterating.

Hierarchy (section 5): levels are planned in order. A child's force adds ``-base_excitation * a``,
the acceleration of its root on its parent, which the parent's already-planned solution produces
block by block (``Bank.stream``). A child is planned as two unit systems, wind and base, and a third
``alpha w + b`` whose variance gives their covariance by polarisation; its final checkpoints are
``g ck_w + ck_b``.

Examples
--------
>>> plan = plan_motion(Runtime.get(), scene, build_rig(scene))        # doctest: +SKIP
>>> arrays, fields = plan.to_arrays()                                 # doctest: +SKIP
>>> MotionPlan.from_arrays(arrays, fields).gain.shape                 # doctest: +SKIP
(120,)
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from ..device.arrays import empty, to_device
from . import calibration, mechanics
from .oscillator import (COEF_ROWS, F_WRITE_CKPT, F_WRITE_MOMENTS, F_WRITE_STATE, NCOEF, NMOM, NPAR, PAR_ROWS, Bank,
                         Level, drive_rows, geo_rows, periodic_inverse)
from .wind import WINDOW_HOST_BYTES_PER_NODE, WindCoefficients, WindField, is_blocked, skeleton_normals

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


def wind_window_nodes(scene, rig, substeps: int, checkpoint_frames: int = DEFAULT_CHECKPOINT_FRAMES,
                      stream_bytes: int = STREAM_BYTES) -> int:
    """Nodes of the wind rows on the device at once: the whole table ``F x substeps``, or for a
    blocked field (``wind.is_blocked``) the largest window a launch reads: a group of blocks
    (``Bank.block_groups``) and the spread of the skeletons' delays."""
    n = int(scene.loop_frames) * int(substeps)
    if not is_blocked(n):
        return n
    knodes = checkpoint_frames * substeps + 1
    group = max(1, stream_bytes // (knodes * (16 + WINDOW_HOST_BYTES_PER_NODE))) * knodes
    spread = 0
    if rig.count:
        theta = np.deg2rad(scene.wind.direction_deg)
        along = rig.rest_points[rig.offsets[:-1]] @ np.array([np.cos(theta), np.sin(theta)])
        span = max(float(along.max()), 0.0) - min(float(along.min()), 0.0)      # delay 0 too (padding lanes)
        spread = int(np.ceil(span / scene.wind.speed_px_s * scene.fps * substeps)) + 2
    return int(min(n, group + spread + 1))


def plan_memory_bytes(scene, *, frames_per_request: int = 64, checkpoint_frames: int = DEFAULT_CHECKPOINT_FRAMES,
                      vec_width: int = 16, rig=None) -> int:
    """Estimate of the device memory a plan of ``scene`` and its server hold (bytes).

    Counts the per-oscillator coefficients, the wind rows on the device (the whole table, or a
    blocked field's largest window: :func:`wind_window_nodes`), the checkpoints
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
    total = wind_window_nodes(scene, rig, M, checkpoint_frames) * 16      # wind table or window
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


def _mode_text(scene, rig, s: int, r: int, omega) -> str:
    sk = scene.skeletons[s] if scene.skeletons else None
    key = f"{sk.key}: " if sk is not None else ""
    return (f"skeleton '{rig.names[s]}': {key}mode {r + 1} ({omega[s, r] / (2 * math.pi):.3g} Hz, frequency "
            f"{rig.freq_hz[s]:g} Hz, damping_time {rig.damping_time_s[s]:g} s)")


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
                         "expected a frequency and damping_time within the ranges of docs/LIMITS.md")
    P32 = coef[:4].T.reshape(-1, 2, 2)
    periodic_inverse(P32, scene.loop_frames * M, kept.ravel(), lambda i: _mode_text(scene, rig, i // R, i % R, omega))


@dataclass(frozen=True)
class MotionPlan:
    """Everything :class:`~dyntex_cl.dynamics.motion.Motion` needs to serve frames: arrays and numbers only.

    Attributes
    ----------
    loop_frames, substeps, checkpoint_frames, r_max, vec_width, s_total : int
        Frames of the loop ``F``, integration steps per frame, frames between checkpoints ``K``, modes
        per skeleton ``R``, lanes per work item the levels are packed for, skeletons ``S``.
    fps : float
    levels : tuple of oscillator.Level
        Per depth of the parent tree: skeleton ids, coefficients, periodic start states, final drive
        (gains, ``qbar``) and checkpoints.
    wind : wind.WindCoefficients
        The wind field (its tables are recomputed from it, bit for bit).
    gain : ndarray (S,) float64
        Wind gain of each skeleton (normalised drag to modal force).
    qbar : ndarray (S, R) float64
        Static modal offsets (px) that set the lean.
    omega, zeta, beta : ndarray (S, R) float64
        Angular frequency (rad/s), damping ratio and participation of each mode.
    tip_vec : ndarray (S, R, 2) float64
        ``e_r``: the posed tip's linearised displacement per unit ``q_r`` (``mechanics.tip_vectors``).
    notes : tuple of str
        Skeletons whose amplitude or lean could not be met as asked, and why.
    """

    loop_frames: int
    fps: float
    substeps: int
    checkpoint_frames: int
    r_max: int
    vec_width: int
    s_total: int
    levels: tuple
    wind: WindCoefficients
    gain: np.ndarray
    qbar: np.ndarray
    omega: np.ndarray
    zeta: np.ndarray
    beta: np.ndarray
    tip_vec: np.ndarray
    notes: tuple = ()

    @property
    def step_s(self) -> float:
        return 1.0 / (self.fps * self.substeps)

    def to_arrays(self):
        """``(arrays, fields)``: every array by a flat name (``level0.ckpt``, ``wind.g_phase``...) and the
        rest as JSON-able values; :meth:`from_arrays` inverts it exactly."""
        arrays, fields = {}, {}
        _split(self, "", arrays, fields, skip=("levels", "wind"))
        fields["wind"] = {}
        _split(self.wind, "wind.", arrays, fields["wind"])
        fields["levels"] = []
        for d, lv in enumerate(self.levels):
            fields["levels"].append({})
            _split(lv, f"level{d}.", arrays, fields["levels"][d])
        return arrays, fields

    @classmethod
    def from_arrays(cls, arrays, fields) -> "MotionPlan":
        """The plan of :meth:`to_arrays` (``arrays`` may be memory-mapped)."""
        levels = tuple(_join(Level, f"level{d}.", arrays, lf) for d, lf in enumerate(fields["levels"]))
        wind = _join(WindCoefficients, "wind.", arrays, fields["wind"])
        top = {k: v for k, v in fields.items() if k not in ("levels", "wind")}
        return _join(cls, "", arrays, dict(top, levels=levels, wind=wind))


def _split(obj, prefix: str, arrays: dict, fields: dict, skip=()) -> None:
    for f in dataclasses.fields(obj):
        if f.name in skip:
            continue
        value = getattr(obj, f.name)
        if isinstance(value, np.ndarray):
            arrays[prefix + f.name] = value
        else:
            fields[f.name] = list(value) if isinstance(value, tuple) else value


def _join(cls, prefix: str, arrays, fields: dict):
    kw = {}
    for f in dataclasses.fields(cls):
        if prefix + f.name in arrays:
            kw[f.name] = arrays[prefix + f.name]
        elif f.name in fields:
            v = fields[f.name]
            kw[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**kw)


def _lane_packer(s_pad: int, count: int):
    def lanes(values, fill=0.0, dtype=np.float64):      # (S_l, ...) -> (s_pad, ...) padded
        values = np.asarray(values)
        out = np.full((s_pad,) + values.shape[1:], fill, dtype)
        out[:count] = values
        return out
    return lanes


def _link_geometry(rig, r_max: int, skel_of, slots, depth: int, s_pad: int):
    """A child level's attachment geometry ``geo`` (NGEO, s_pad) and ``link`` (2, s_pad) (base_excitation)."""
    R, G = r_max, geo_rows(r_max)
    slopes = mechanics.segment_slopes(rig, R)
    normals = skeleton_normals(rig)
    lane_of = {int(s): i for i, s in enumerate(skel_of[depth - 1])}
    geo = np.zeros((G["NGEO"], s_pad))
    link = np.full((2, s_pad), -1, np.int32)
    link[0, :] = 0
    for i, s in enumerate(skel_of[depth]):
        p = int(rig.parent[s])
        j, t = int(rig.attach_segment[s]), float(rig.attach_t[s])
        poly = rig.polyline(p)
        o = int(rig.offsets[p])
        e = np.diff(poly, axis=0)
        r90 = np.stack([-e[:, 1], e[:, 0]], -1)                  # R(+90) e_k
        c = slopes[o:o + len(poly) - 1]                           # (segments, R)
        D = c[:j].T @ r90[:j] + t * np.outer(c[j], r90[j])        # (R, 2) displacement of A per q_r
        geo[G["G_D"]:G["G_D"] + 2 * R:2, i] = D[:, 0]
        geo[G["G_D"] + 1:G["G_D"] + 2 * R:2, i] = D[:, 1]
        geo[G["G_C"]:G["G_C"] + R, i] = c[j]
        A = poly[j] + t * e[j]
        pp = int(rig.parent[p])
        if pp >= 0:                                               # the parent turns about its own A
            ppoly = rig.polyline(pp)
            pj, pt = int(rig.attach_segment[p]), float(rig.attach_t[p])
            A_p = ppoly[pj] + pt * (ppoly[pj + 1] - ppoly[pj])
            geo[G["G_LEVER_P"]:G["G_LEVER_P"] + 2, i] = A - A_p
            link[1, i] = lane_of[p]
        geo[G["G_LEVER_C"]:G["G_LEVER_C"] + 2, i] = rig.polyline(int(s))[0] - A
        geo[G["G_NORMAL"]:G["G_NORMAL"] + 2, i] = normals[s]
        link[0, i] = slots[depth - 1][lane_of[p]]
    return geo.astype(np.float32), link


def pack_levels(rig, wf: WindField, modes: dict, vec: int, describe) -> list:
    """The oscillators of every level of ``rig``, packed [r][s_pad] (:class:`oscillator.Level`).

    ``modes`` holds ``omega``, ``zeta``, ``beta``, ``kept`` (S, R) and ``tip_vec`` (S, R, 2);
    ``describe(skeleton, mode)`` names a mode for an error.
    """
    R = modes["omega"].shape[1]
    skel_of = [np.asarray(idx, np.int64) for idx in rig.levels]
    s_pads = [-(-s.size // vec) * vec for s in skel_of]
    # Parent slots: which lanes of a level write q'' for the children of the next level.
    slots = [np.full(sp, -1, np.int32) for sp in s_pads]
    for d in range(1, len(skel_of)):
        lane_of = {int(s): i for i, s in enumerate(skel_of[d - 1])}
        for k, p in enumerate(sorted({int(rig.parent[s]) for s in skel_of[d] if rig.parent[s] >= 0})):
            slots[d - 1][lane_of[p]] = k
    out = []
    for d, skel in enumerate(skel_of):
        s_pad, n = s_pads[d], R * s_pads[d]
        lanes = _lane_packer(s_pad, skel.size)
        kept = modes["kept"][skel]
        disc = mechanics.discretise(lanes(np.where(kept, modes["omega"][skel], 0.0)).T.ravel(),
                                    lanes(modes["zeta"][skel]).T.ravel(), lanes(modes["beta"][skel]).T.ravel(),
                                    wf.step_s)
        tip = {"EX": lanes(modes["tip_vec"][skel, :, 0]).T.ravel(), "EY": lanes(modes["tip_vec"][skel, :, 1]).T.ravel()}
        rows = {"P00": disc.P[:, 0, 0], "P01": disc.P[:, 0, 1], "P10": disc.P[:, 1, 0], "P11": disc.P[:, 1, 1],
                "G00": disc.g0[:, 0], "G01": disc.g0[:, 1], "G10": disc.g1[:, 0], "G11": disc.g1[:, 1],
                "M0": disc.m[:, 0], "M1": disc.m[:, 1], "A0": disc.ma[:, 0], "A1": disc.ma[:, 1], "BETA": disc.beta,
                **tip}
        coef = np.stack([rows[name] for name in COEF_ROWS]).astype(np.float32)     # (NCOEF, R * s_pad)
        # Phi_T of the float32 recurrence actually run (mechanics.period_transition)
        P32 = np.stack([coef[COEF_ROWS.index(k)] for k in ("P00", "P01", "P10", "P11")], -1).reshape(n, 2, 2)
        kept_lanes = lanes(kept, False, bool).T.ravel()                              # (R * s_pad,)
        phi_t, minv = periodic_inverse(P32, wf.table_len, kept_lanes,
                                       lambda i, skel=skel, s_pad=s_pad: describe(int(skel[i % s_pad]), i // s_pad))
        par_rows = {"WEIGHT": wf.shift_weight, "ALONG": wf.along, "ACROSS": wf.across, "MEAN": wf.mean_drag}
        bex = rig.base_excitation[skel] * (rig.parent[skel] >= 0)
        active = disc.basis != mechanics.BASIS_NONE
        geo, link = _link_geometry(rig, R, skel_of, slots, d, s_pad) if d > 0 else (None, None)
        out.append(Level(
            depth=d, skel=skel, s_pad=s_pad, coef=coef,
            par=np.stack([lanes(par_rows[name][skel]) for name in PAR_ROWS]).astype(np.float32),
            shift=lanes(wf.shift_index[skel], 0, np.int32), skel_index=lanes(skel, -1, np.int32),
            acc_slot=slots[d], n_slots=int((slots[d] >= 0).sum()),
            phi_t=phi_t.reshape(n, 4).T.astype(np.float32), minv=minv.reshape(n, 4).T.astype(np.float32),
            bex=bex, has_base=d > 0 and bool((bex > 0).any()),
            decay_max_s=float(disc.decay_time_s[active].max()) if active.any() else 0.0, geo=geo, link=link))
    return out


def plan_motion(runtime, scene, rig, *, substeps=None, checkpoint_frames: int = DEFAULT_CHECKPOINT_FRAMES,
                periodic: str = "closed", n_shifts: int = 64, vec_width=None, stream_bytes: int = STREAM_BYTES,
                timings: dict | None = None) -> MotionPlan:
    """Plan the periodic motion of every skeleton of ``scene``: the device passes and the calibration.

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
    timings : dict, optional
        Filled with the seconds per phase: ``setup``, ``build``, ``pass1``, ``periodic``, ``pass2``,
        ``gains``, ``total``.

    Returns
    -------
    MotionPlan
    """
    t_start = time.perf_counter()
    timings = {} if timings is None else timings
    if periodic not in ("closed", "truncated"):
        raise ValueError(f"periodic must be 'closed' or 'truncated', got {periodic!r}")
    fps, R = float(scene.fps), rig.max_modes
    mechanics.check_frequencies(rig.names, rig.freq_hz, fps,
                                keys=[s.key for s in scene.skeletons] if scene.skeletons else None)
    M = int(substeps) if substeps is not None else choose_substeps(rig, fps, R)
    if M < 1:
        raise ValueError(f"substeps must be >= 1, got {M}")
    vec = int(vec_width) if vec_width is not None else runtime.tunables.vec_width
    wf = WindField(scene, rig, M)
    omega, c = mechanics.modal_frequencies(rig.freq_hz, rig.damping_time_s, R)
    r = np.arange(R)
    kept = r[None, :] < rig.modes[:, None]
    # e_r, the posed tip's linearised displacement per unit q_r (S, R, 2), 0 past a skeleton's modes
    modes = {"omega": omega, "zeta": 0.5 * c[:, None] * omega, "kept": kept,
             "beta": np.where(kept, mechanics.participation(r)[None, :], 0.0),
             "tip_vec": np.where(kept[..., None], mechanics.tip_vectors(rig, R), 0.0)}
    levels = pack_levels(rig, wf, modes, vec, lambda s, mode: _mode_text(scene, rig, s, mode, omega))
    timings["setup"] = time.perf_counter() - t_start
    t0 = time.perf_counter()
    bank = Bank(runtime, levels, wf, turbulence=wf.turbulence, cross_turbulence=wf.cross_turbulence,
                r_max=R, substeps=M, checkpoint_frames=checkpoint_frames, loop_frames=scene.loop_frames,
                vec_width=vec, s_total=rig.count, stream_bytes=stream_bytes)
    timings["build"] = time.perf_counter() - t0
    planner = _Planner(runtime, bank, scene, rig, wf, modes, periodic, int(n_shifts), timings)
    planned = [planner.plan_level(lv) for lv in levels]
    timings["total"] = time.perf_counter() - t_start
    return MotionPlan(loop_frames=int(scene.loop_frames), fps=fps, substeps=M, checkpoint_frames=int(checkpoint_frames),
                      r_max=int(R), vec_width=vec, s_total=int(rig.count), levels=tuple(planned),
                      wind=wf.coefficients(), gain=planner.gain, qbar=planner.qbar, omega=modes["omega"],
                      zeta=modes["zeta"], beta=modes["beta"], tip_vec=modes["tip_vec"], notes=tuple(planner.notes))


class _Planner:
    """Plans the levels of a :class:`Bank` in order (each child level replays its parents' final systems)."""

    def __init__(self, runtime, bank: Bank, scene, rig, wf: WindField, modes: dict, periodic: str, n_shifts: int,
                 timings: dict):
        self.rt, self.bank, self.scene, self.rig, self.wf, self.modes = runtime, bank, scene, rig, wf, modes
        self.periodic, self.n_shifts, self.timings = periodic, n_shifts, timings
        self.R, self.K, self.F = bank.r_max, bank.checkpoint_frames, bank.loop_frames
        self.gain = np.zeros(rig.count)
        self.qbar = np.zeros((rig.count, self.R))
        self.notes: list = []
        for key in ("pass1", "periodic", "pass2", "gains"):
            timings[key] = 0.0

    def _state(self, fill=None):
        return empty(self.rt, (2, self.R, self._lv.s_pad), np.float32, fill)

    def _drive(self, *rows):
        return to_device(self.rt, drive_rows(self._lv, self.R, *rows))

    def plan_level(self, lv: Level) -> Level:
        """Pass 1, periodic state, pass 2 and calibration of one level; the level with its planned fields."""
        self._lv = lv
        # Unit systems: "w" the wind at gain 1; for a base-excited level also "b", the base excitation
        # alone, and (in pass 2) "s" = alpha w + b, whose variance gives their covariance by polarisation.
        systems = ["w"] + (["b"] if lv.has_base else [])
        drives = {"w": self._drive(1.0, 0.0, 1.0)}
        if lv.has_base:
            drives["b"] = self._drive(0.0, -lv.bex, 1.0)
        per_block = self.bank.chain_block_bytes(lv.depth) if lv.has_base else 0

        t0 = time.perf_counter()
        y_end = {sys: self._pass1(sys, drives[sys], per_block) for sys in systems}
        self.rt.queue.finish()
        self.timings["pass1"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        x0 = {sys: self.bank.periodic_state(lv.depth, y_end[sys], self.periodic, self.n_shifts) for sys in systems}
        self.rt.queue.finish()
        self.timings["periodic"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        sums, ck, ends = self._pass2_all(systems, drives, x0, per_block)
        self.rt.queue.finish()
        self.timings["pass2"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        planned = self._calibrate(sums, ck, x0["w"].get(), ends["w"].get())
        self.rt.queue.finish()
        self.timings["gains"] += time.perf_counter() - t0
        return planned

    def _pass1(self, sys: str, drive, per_block: int):
        """From rest over the period (from SETTLE_DECAY_TIMES decay times before its end); the end state."""
        lv, bank = self._lv, self.bank
        cur, nxt = self._state(0.0), self._state()
        # What the force did more than SETTLE_DECAY_TIMES decay times before the end has decayed away.
        settle = int(math.ceil(SETTLE_DECAY_TIMES * lv.decay_max_s * float(self.scene.fps)))
        first_block = max(0, (self.F - settle) // self.K) if settle < self.F else 0
        for group in bank.block_groups(first_block, per_block if sys == "b" else 0):
            n_int = [bank.block_frames(b) for b in group]
            base = bank.stream(group, n_int, lv.depth) if sys == "b" else None
            bank.integrate(lv.depth, has_base=sys == "b", record_accel=False,
                           jobs=[(group[0] * self.K, sum(n_int), -1, 0)], flags=F_WRITE_STATE, drive=drive, state_in=cur, state_out=nxt, base=base)
            cur, nxt = nxt, cur
        return cur

    def _pass2_all(self, systems, drives, x0, per_block: int):
        """Pass 2 of every system: the wind system goes first, its variance sets the weight alpha of "s"."""
        lv = self._lv
        ck = {sys: empty(self.rt, (self.bank.n_blocks, 2, self.R, lv.s_pad), np.float32) for sys in systems}
        sums, ends = self._pass2(["w"], drives, x0, ck, 0)
        if lv.has_base:
            amp = self.rig.amplitude_px[lv.skel] * self.scene.wind.strength
            self._alpha = calibration.sum_weight(sums["w"], amp, self.F)
            drives["s"] = self._drive(self._alpha, -lv.bex, 1.0)
            a, b = x0["w"].get(), x0["b"].get()
            al = np.ones(lv.s_pad)
            al[:lv.count] = self._alpha
            x0["s"] = to_device(self.rt, (al * a.astype(np.float64) + b).astype(np.float32))   # linearity
            res, more = self._pass2(["b", "s"], drives, x0, ck, per_block)
            sums.update(res)
            ends.update(more)
        return sums, ck, ends

    def _pass2(self, runs, drives, x0, ck, per_block: int):
        """Integrate systems ``runs`` over the period from ``x0``, block group by group.

        Writes the checkpoints of the systems in ``ck``; returns per system the float64 sums over the
        frames of the posed tip's linearised displacement ``d`` (x, y) and of ``|d|^2``, (NMOM, count),
        and the state reached at the end of the period.
        """
        lv, bank = self._lv, self.bank
        sums = {sys: np.zeros((NMOM, lv.count)) for sys in runs}
        cur = {sys: x0[sys].copy() for sys in runs}           # ping-pong buffers of their own: x0 stays as it is
        nxt = {sys: self._state() for sys in runs}
        based = [sys for sys in runs if sys != "w"]
        for group in bank.block_groups(0, per_block + NMOM * lv.s_pad * 4 * len(runs)):
            n_int = [bank.block_frames(b) for b in group]
            base = bank.stream(group, n_int, lv.depth) if based else None
            for sys in runs:
                mom_dev = empty(self.rt, (len(group), NMOM, lv.s_pad), np.float32, np.nan)
                bank.integrate(lv.depth, has_base=sys in based, record_accel=False,
                               jobs=[(group[0] * self.K, sum(n_int), -1, 0)],
                               flags=F_WRITE_STATE | F_WRITE_MOMENTS | (F_WRITE_CKPT if sys in ck else 0),
                               drive=drives[sys], state_in=cur[sys], state_out=nxt[sys], ckpt=ck.get(sys),
                               base=base if sys in based else None, moments=mom_dev)
                cur[sys], nxt[sys] = nxt[sys], cur[sys]
                sums[sys] += mom_dev.get()[:, :, :lv.count].astype(np.float64).sum(0)
        return sums, cur

    def _calibrate(self, sums, ck, x0_w, y_end_w) -> Level:
        """Gains and lean (calibration.py), the final drive and checkpoints; the planned level."""
        lv, rig, skel, m = self._lv, self.rig, self._lv.skel, self.modes
        names = [rig.names[s] for s in skel]
        amp = rig.amplitude_px[skel] * self.scene.wind.strength
        if lv.has_base:
            g, mean_dyn = calibration.base_gains(sums["w"], sums["b"], sums["s"], self._alpha, amp, self.F, names,
                                                 self.notes)
        else:
            g, mean_dyn = calibration.wind_gains(sums["w"], amp, self.F, names, self.notes)
        qbar = calibration.lean_offsets(rig.lean_px[skel] * self.scene.wind.strength, m["kept"][skel], m["beta"][skel],
                                        m["omega"][skel], m["tip_vec"][skel], self.wf.direction, self.wf.along[skel],
                                        mean_dyn, names, self.notes)
        self.gain[skel] = g
        self.qbar[skel] = qbar
        if lv.has_base:
            drive = drive_rows(lv, self.R, g, -lv.bex, 1.0, qbar)
            ckpt = _combine(ck["w"].get(), ck["b"].get(), g, lv.count)
            ckpt_dev = to_device(self.rt, ckpt)
        else:
            drive = drive_rows(lv, self.R, 1.0, 0.0, g, qbar)
            ckpt_dev = ck["w"]
            ckpt = ckpt_dev.get()
        self.bank.set_final(lv.depth, to_device(self.rt, drive), ckpt_dev)
        return dataclasses.replace(lv, drive=drive, ckpt=ckpt, x0=x0_w, y_period_end=y_end_w)


def _combine(ck_w: np.ndarray, ck_b: np.ndarray, g: np.ndarray, count: int) -> np.ndarray:
    """Final checkpoints ``g ck_w + ck_b`` (n_blocks, 2, R, s_pad), in float64 a few checkpoints at a time."""
    gl = np.zeros(ck_w.shape[-1])
    gl[:count] = g
    out = np.empty_like(ck_w)
    step = max(1, (8 << 20) // max(ck_w[0].nbytes, 1))
    for c0 in range(0, ck_w.shape[0], step):
        out[c0:c0 + step] = (gl * ck_w[c0:c0 + step].astype(np.float64) + ck_b[c0:c0 + step]).astype(np.float32)
    return out
