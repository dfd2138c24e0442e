"""The oscillator bank: the modes of every skeleton packed per level of the parent tree, and the
launches of ``oscillator.cl`` and ``periodic.cl`` on it (docs/METHOD.md sections 4 and 5).

A :class:`Level` is the host layout of one depth of the parent tree (plain NumPy arrays: what a
stored plan holds); a :class:`Bank` uploads the levels once and runs the kernels on them: the
integration of one system of a level (:meth:`Bank.integrate`), the replay of the final systems
from their checkpoints with the base excitation they feed to the next level (:meth:`Bank.stream`),
and the periodic initial state (:meth:`Bank.periodic_state`).

Every constant the kernels share with this module (the order of the coefficient, parameter and
drive rows, ``NMOM``, the ``F_*`` flags, the geometry rows) is defined here once and passed with
``-D`` (:func:`kernel_defines`); ``dynamics.h`` refuses to build without them. Launch constants
travel as one struct per kernel, declared in ``dynamics.h`` and as a NumPy dtype here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..device.arrays import empty, to_device
from ..device.kernels import F32, I32, KernelArgs
from . import mechanics
from .wind import WINDOW_HOST_BYTES_PER_NODE

# Rows of the coefficient buffer coef[NCOEF][R_MAX][s_pad]: the step matrix P, the force inputs g0 and g1
# (component, node), the readouts m (q) and ma (q''), beta, and e_r (the posed tip's displacement per q_r).
COEF_ROWS = ("P00", "P01", "P10", "P11", "G00", "G01", "G10", "G11", "M0", "M1", "A0", "A1", "BETA", "EX", "EY")
NCOEF = len(COEF_ROWS)
# Rows of par[NPAR][s_pad]: interpolation weight of the delay, n.d, n.d_perp, mean drag.
PAR_ROWS = ("WEIGHT", "ALONG", "ACROSS", "MEAN")
NPAR = len(PAR_ROWS)
# Rows of drive[3 + R_MAX][s_pad]: wind gain, base gain, output gain, then R_MAX rows of qbar (px).
DRIVE_ROWS = ("GW", "GB", "OUT", "QBAR")
NMOM = 3         # moments per block and lane: sums of d_x, d_y, |d|^2
F_WRITE_CKPT, F_WRITE_MOMENTS, F_RECORD_MODAL, F_WRITE_STATE = 1, 2, 4, 8

_I4, _F4 = np.int32, np.float32
# The launch-constant structs of dynamics.h, field for field (tests check sizeof and every offset).
INTEGRATE_PARAMS = np.dtype([("s_pad", _I4), ("table_len", _I4), ("turb", _F4), ("turb_v", _F4), ("flags", _I4),
                             ("s_total", _I4), ("n_slots", _I4), ("tab_off", _I4)])
BASE_PARAMS = np.dtype([("s_pad", _I4), ("n_child", _I4), ("n_slots", _I4), ("s_pad_prev", _I4),
                        ("write_frame", _I4)])
PERIODIC_PARAMS = np.dtype([("n", _I4), ("n_shifts", _I4)])
STRUCTS = {"dt_integrate_params": INTEGRATE_PARAMS, "dt_base_params": BASE_PARAMS,
           "dt_periodic_params": PERIODIC_PARAMS}

# A periodic state x0 = (I - Phi_T)^-1 x(T) amplified more than this is float32 noise, not
# motion: the loop leaves the mode unchanged (undamped at a harmonic of 1 / period, or so slow a
# creep that its decay over the loop rounds away). 1.7e5 is what a lightly damped harmonic gives.
MAX_PERIODIC_GAIN = 1.0e7


def shared_defines() -> dict:
    """The ``-D`` constants of ``dynamics.h``: row orders, ``NMOM`` and the flags."""
    out = {"NCOEF": NCOEF, "NPAR": NPAR, "NMOM": NMOM, "F_WRITE_CKPT": F_WRITE_CKPT,
           "F_WRITE_MOMENTS": F_WRITE_MOMENTS, "F_RECORD_MODAL": F_RECORD_MODAL, "F_WRITE_STATE": F_WRITE_STATE}
    out.update({f"C_{name}": i for i, name in enumerate(COEF_ROWS)})
    out.update({f"P_{name}": i for i, name in enumerate(PAR_ROWS)})
    out.update({f"D_{name}": i for i, name in enumerate(DRIVE_ROWS)})
    return out


def geo_rows(r_max: int) -> dict:
    """First row of each part of a child level's geometry buffer ``geo[NGEO][s_pad]`` (base_excitation).

    ``G_D``: ``2 r_max`` rows, the displacement of the attachment point per ``q_r`` of the parent (x, y
    interleaved); ``G_C``: ``r_max`` rows, the parent's segment slope there; ``G_LEVER_P``, ``G_LEVER_C``,
    ``G_NORMAL``: two rows each (x, y).
    """
    R = int(r_max)
    return {"G_D": 0, "G_C": 2 * R, "G_LEVER_P": 3 * R, "G_LEVER_C": 3 * R + 2, "G_NORMAL": 3 * R + 4,
            "NGEO": 3 * R + 6}


def kernel_defines(r_max: int, substeps: int, checkpoint_frames: int, has_base: bool = False,
                   record_accel: bool = False, vec_width: int | None = None) -> dict:
    """Every ``-D`` of ``oscillator.cl`` (``vec_width`` overrides the device's ``DT_VEC_WIDTH``)."""
    d = dict(shared_defines(), **geo_rows(r_max), R_MAX=int(r_max), SUBSTEPS=int(substeps),
             CKPT_FRAMES=int(checkpoint_frames), HAS_BASE=int(has_base), RECORD_ACCEL=int(record_accel))
    if vec_width is not None:
        d["DT_VEC_WIDTH"] = int(vec_width)
    return d


def pack(dtype: np.dtype, **fields) -> np.ndarray:
    """A launch-constant struct: a NumPy structured scalar of ``dtype`` with every field given."""
    missing = set(dtype.names) - set(fields)
    if missing or set(fields) - set(dtype.names):
        raise ValueError(f"struct fields: missing {sorted(missing)}, unknown {sorted(set(fields) - set(dtype.names))}")
    out = np.zeros((), dtype)
    for name, value in fields.items():
        out[name] = value
    return out


INTEGRATE = KernelArgs(
    "dynamics/oscillator.cl", "integrate", p=INTEGRATE_PARAMS, coef=F32, par=F32, shift=I32, drive=F32,
    wind_tab=F32, jobs=I32, state_in=F32, state_out=F32, ckpt=F32, base=F32, moments=F32, rec_off=I32,
    rec_list=I32, modal=F32, skel_index=I32, acc=F32, acc_slot=I32)
BASE_EXCITATION = KernelArgs(
    "dynamics/oscillator.cl", "base_excitation", p=BASE_PARAMS, acc=F32, frame_prev=F32, geo=F32, link=I32,
    frame_out=F32, base_out=F32)
PERIODIC = {method: KernelArgs("dynamics/periodic.cl", f"periodic_{method}", p=PERIODIC_PARAMS,
                               **{"minv" if method == "closed" else "phi_t": F32}, y_end=F32, y0=F32)
            for method in ("closed", "truncated")}


def integrate_kernel(runtime, **defines):
    """The ``integrate`` kernel of ``oscillator.cl`` (:data:`INTEGRATE`)."""
    return runtime.kernel(INTEGRATE, **defines)


def base_kernel(runtime, **defines):
    """The ``base_excitation`` kernel of ``oscillator.cl`` (:data:`BASE_EXCITATION`)."""
    return runtime.kernel(BASE_EXCITATION, **defines)


def periodic_kernel(runtime, method: str):
    """``periodic_closed`` or ``periodic_truncated`` of ``periodic.cl`` (``method`` "closed" or "truncated")."""
    return runtime.kernel(PERIODIC[method], **shared_defines())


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


@dataclass(frozen=True)
class Level:
    """The packed oscillators of one depth of the parent tree (host arrays, in the kernels' layouts).

    ``s_pad`` is the level's skeleton count rounded up to the lanes per work item; lane ``i < count``
    is skeleton ``skel[i]``, the others are padding with all coefficients 0. Oscillator ``r * s_pad +
    i`` is mode ``r`` of lane ``i``. The planned fields (``drive`` to ``y_period_end``) are None until
    the planner has run the level (``dataclasses.replace``).

    Attributes
    ----------
    depth : int
        Depth in the parent tree (0: root skeletons).
    skel : ndarray (count,) int64
        Scene skeleton of each lane.
    s_pad : int
    coef : ndarray (NCOEF, R * s_pad) float32
        Rows :data:`COEF_ROWS` of the exact step recurrence (``mechanics.discretise``), px and s.
    par : ndarray (NPAR, s_pad) float32
        Rows :data:`PAR_ROWS`: the skeleton's view of the wind (``wind.WindField``).
    shift : ndarray (s_pad,) int32
        Delay of the wind in whole integration steps.
    skel_index : ndarray (s_pad,) int32
        ``skel`` padded with -1: where a lane's modal coordinates go.
    acc_slot : ndarray (s_pad,) int32
        Slot of the lane's ``q''`` in the acc buffer when it is the parent of a base-excited child, else -1.
    n_slots : int
        Lanes with a slot.
    phi_t, minv : ndarray (4, R * s_pad) float32
        ``Phi_T`` of the float32 recurrence over one period and ``(I - Phi_T)^-1``, row-major 2x2.
    bex : ndarray (count,) float64
        Base-excitation factor of each lane (0 for a root skeleton).
    has_base : bool
        The level is base-excited (a child level with some ``bex > 0``).
    decay_max_s : float
        Slowest decay time of its oscillators (s).
    geo : ndarray (NGEO, s_pad) float32 or None
        A child level's attachment geometry (:func:`geo_rows`); None at depth 0.
    link : ndarray (2, s_pad) int32 or None
        Parent slot and parent lane (-1: the parent is a root) of each lane; None at depth 0.
    drive : ndarray (3 + R, s_pad) float32 or None
        Final drive rows :data:`DRIVE_ROWS`: gains and ``qbar`` (px).
    ckpt : ndarray (n_blocks, 2, R, s_pad) float32 or None
        Final state at every ``checkpoint_frames``-th frame (px).
    x0, y_period_end : ndarray (2, R, s_pad) float32 or None
        Periodic start state of the unit wind system and its state one period later (they agree when
        the loop closes).
    """

    depth: int
    skel: np.ndarray
    s_pad: int
    coef: np.ndarray
    par: np.ndarray
    shift: np.ndarray
    skel_index: np.ndarray
    acc_slot: np.ndarray
    n_slots: int
    phi_t: np.ndarray
    minv: np.ndarray
    bex: np.ndarray
    has_base: bool
    decay_max_s: float
    geo: np.ndarray | None = None
    link: np.ndarray | None = None
    drive: np.ndarray | None = None
    ckpt: np.ndarray | None = None
    x0: np.ndarray | None = None
    y_period_end: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.skel.size)


def drive_rows(level: Level, r_max: int, gw, gb, out, qbar=None) -> np.ndarray:
    """(3 + R, s_pad) float32 rows gw, gb, out_gain, qbar of a level."""
    d = np.zeros((3 + r_max, level.s_pad), np.float32)
    d[0, :level.count] = gw
    d[1, :level.count] = gb
    d[2, :level.count] = out
    if qbar is not None:
        d[3:, :level.count] = np.asarray(qbar).T
    return d


class Bank:
    """The levels of a plan on the device, and the launches of the dynamics kernels on them.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    levels : sequence of Level
    wind : dyntex_cl.dynamics.wind.WindField
        Its whole ``device_table()`` is uploaded once; a blocked field is uploaded per launch, the
        window of nodes the launch's jobs read (``WindField.device_window``).
    turbulence, cross_turbulence : float
    r_max, substeps, checkpoint_frames, loop_frames, vec_width, s_total : int
    stream_bytes : int
        Device memory for the streamed per-block buffers of one launch group.
    """

    def __init__(self, runtime, levels, wind, *, turbulence: float, cross_turbulence: float, r_max: int,
                 substeps: int, checkpoint_frames: int, loop_frames: int, vec_width: int, s_total: int,
                 stream_bytes: int):
        self.rt = runtime
        self.levels = list(levels)
        self.r_max, self.substeps, self.checkpoint_frames = int(r_max), int(substeps), int(checkpoint_frames)
        self.loop_frames, self.vec, self.s_total = int(loop_frames), int(vec_width), int(s_total)
        self.stream_bytes = int(stream_bytes)
        self.n_blocks = -(-self.loop_frames // self.checkpoint_frames)
        self.knodes = self.checkpoint_frames * self.substeps + 1
        self.table_len = int(wind.table_len)
        self.turbulence, self.cross_turbulence = float(turbulence), float(cross_turbulence)
        self.wind = wind if wind.blocked else None
        self._window = None                                     # (first node, last node, offset, buffer)
        self.wind_tab_dev = None if wind.blocked else to_device(runtime, wind.device_table(), np.float32)
        # Streamed bytes per block of a windowed wind (the device rows and their host synthesis).
        self.wind_block_bytes = self.knodes * (16 + WINDOW_HOST_BYTES_PER_NODE) if wind.blocked else 0
        self._none = empty(runtime, (0,), np.float32)          # an absent buffer (data() gives a placeholder)
        # A base-excited level needs the parent chain's accelerations at every node.
        self.need_chain = any(lv.has_base for lv in self.levels)
        self.dev = [self._upload(lv) for lv in self.levels]
        self._knl = {}
        for lv in self.levels:                                  # built once (PoCL caches the binaries on disk)
            self._integrate_kernel(False, False)                # wind systems
            if lv.has_base:
                self._integrate_kernel(True, False)             # base and sum systems, final replays
            if self.need_chain and lv.n_slots:
                self._integrate_kernel(lv.has_base, True)       # replays that feed children
        self._base_knl = base_kernel(runtime, **self._defines(False, False)) if self.need_chain else None

    def _defines(self, has_base: bool, record_accel: bool) -> dict:
        vec = None if self.vec == self.rt.tunables.vec_width else self.vec
        return kernel_defines(self.r_max, self.substeps, self.checkpoint_frames, has_base, record_accel, vec)

    def _upload(self, lv: Level) -> dict:
        rt = self.rt
        out = {"coef": to_device(rt, lv.coef), "par": to_device(rt, lv.par), "shift": to_device(rt, lv.shift),
               "skel_index": to_device(rt, lv.skel_index), "acc_slot": to_device(rt, lv.acc_slot)}
        for name in ("geo", "link", "drive", "ckpt"):
            value = getattr(lv, name)
            out[name] = to_device(rt, value) if value is not None else None
        return out

    def _integrate_kernel(self, has_base: bool, record_accel: bool):
        key = (bool(has_base), bool(record_accel))
        knl = self._knl.get(key)
        if knl is None:
            knl = self._knl[key] = integrate_kernel(self.rt, **self._defines(has_base, record_accel))
        return knl

    def _buf(self, arr):
        return arr if arr is not None else self._none

    def set_final(self, depth: int, drive_dev, ckpt_dev) -> None:
        """Make the planned final drive and checkpoints of level ``depth`` the ones :meth:`stream` replays."""
        self.dev[depth]["drive"], self.dev[depth]["ckpt"] = drive_dev, ckpt_dev

    def integrate(self, depth: int, *, has_base, record_accel, jobs, flags, drive, state_in=None, state_out=None,
                  ckpt=None, base=None, moments=None, rec_off=None, rec_list=None, modal=None, acc=None) -> None:
        """One launch of ``integrate`` on level ``depth`` (the buffers as ``oscillator.cl`` documents them)."""
        lv, dev = self.levels[depth], self.dev[depth]
        jobs = np.ascontiguousarray(jobs, np.int32).reshape(-1, 4)
        if rec_off is None:
            rec_off = np.zeros(len(jobs) + 1, np.int32)
            rec_list = np.zeros((1, 2), np.int32)
        tab_off, wind_tab = self._wind_for(jobs)
        params = pack(INTEGRATE_PARAMS, s_pad=lv.s_pad, table_len=self.table_len, turb=self.turbulence,
                      turb_v=self.cross_turbulence, flags=flags, s_total=self.s_total, n_slots=max(lv.n_slots, 1),
                      tab_off=tab_off)
        b = self._buf
        self._integrate_kernel(has_base, record_accel)(
            self.rt.queue, (lv.s_pad // self.vec, len(jobs)), self.rt.local_size(2), p=params,
            coef=dev["coef"], par=dev["par"], shift=dev["shift"], drive=drive, wind_tab=wind_tab,
            jobs=to_device(self.rt, jobs), state_in=b(state_in), state_out=b(state_out), ckpt=b(ckpt),
            base=b(base), moments=b(moments), rec_off=to_device(self.rt, rec_off, np.int32),
            rec_list=to_device(self.rt, rec_list, np.int32), modal=b(modal), skel_index=dev["skel_index"],
            acc=b(acc), acc_slot=dev["acc_slot"])

    def _wind_for(self, jobs):
        """``(offset, buffer)`` of the wind rows the ``jobs`` read: the whole table, or a window of a
        blocked field (kept while the next launch reads the same nodes)."""
        if self.wind is None:
            return 0, self.wind_tab_dev
        M = self.substeps
        first, last = int(jobs[:, 0].min()) * M, int((jobs[:, 0] + jobs[:, 1]).max()) * M
        if self._window is None or self._window[:2] != (first, last):
            self._window = None                                 # the old rows go before the new ones come
            offset, tab = self.wind.device_window(first, last)
            self._window = (first, last, offset, to_device(self.rt, tab, np.float32))
        return self._window[2], self._window[3]

    def periodic_state(self, depth: int, y_end, method: str, n_shifts: int):
        """``x0`` of level ``depth`` from its end state ``y_end`` (periodic.cl: ``closed`` or ``truncated``)."""
        lv = self.levels[depth]
        n = self.r_max * lv.s_pad
        x0 = empty(self.rt, (2, self.r_max, lv.s_pad), np.float32)
        params = pack(PERIODIC_PARAMS, n=n, n_shifts=n_shifts)
        matrix = lv.minv if method == "closed" else lv.phi_t
        matrix_arg = "minv" if method == "closed" else "phi_t"
        periodic_kernel(self.rt, method)(self.rt.queue, (n,), self.rt.local_size(1), p=params,
                                         **{matrix_arg: to_device(self.rt, matrix)}, y_end=y_end, y0=x0)
        return x0

    def block_frames(self, b: int) -> int:
        """Frames of checkpoint block ``b`` (the last one may be short)."""
        K = self.checkpoint_frames
        return min(K, self.loop_frames - b * K)

    def block_groups(self, first_block: int, per_block_bytes: int):
        """Consecutive runs of blocks whose streamed buffers (and wind window) fit ``stream_bytes``."""
        nb = max(1, self.stream_bytes // max(per_block_bytes + self.wind_block_bytes, 1))
        for b0 in range(first_block, self.n_blocks, nb):
            yield list(range(b0, min(b0 + nb, self.n_blocks)))

    def request_groups(self, blocks, per_block_bytes: int):
        """Index ranges ``(i0, i1)`` of sorted distinct ``blocks`` served by one :meth:`stream` each:
        at most what fits ``stream_bytes``, and for a windowed wind at most that many blocks apart."""
        nb = max(1, self.stream_bytes // max(per_block_bytes + self.wind_block_bytes, 1))
        i0 = 0
        for i in range(1, len(blocks) + 1):
            if i == len(blocks) or i - i0 >= nb or (self.wind is not None and blocks[i] - blocks[i0] >= nb):
                yield i0, i
                i0 = i

    def chain_block_bytes(self, upto: int) -> int:
        """Streamed bytes per block to replay levels below ``upto`` and feed level ``upto``."""
        total = 0
        for d in range(upto + 1):
            lv = self.levels[d]
            if d < upto:
                total += self.knodes * max(lv.n_slots, 1) * self.r_max * 4
            if d > 0:
                total += self.knodes * lv.s_pad * 4 * (4 if d < upto else 1)
        return total

    def stream(self, blocks, n_int, upto: int, *, rows=None, modal=None):
        """Run the final systems of levels ``0 .. upto - 1`` over ``blocks`` from their checkpoints.

        Each block is one job of ``n_int[i]`` frames from its own checkpoint. With ``rows`` (per block,
        a list of (frame in block, output row)) the modal coordinates are recorded into ``modal``. When
        level ``upto`` exists and is base-excited, returns its base acceleration ``[block][node][s_pad]``
        (computed for ``upto`` levels up); else None.
        """
        K, R, nb = self.checkpoint_frames, self.r_max, len(blocks)
        jobs = np.array([(b * K, n_int[i], b, i) for i, b in enumerate(blocks)], np.int32)
        rec_off = rec_list = None
        if rows is not None:
            rec_off = np.zeros(nb + 1, np.int32)
            rec_off[1:] = np.cumsum([len(r) for r in rows])
            rec_list = np.concatenate([np.asarray(r, np.int32).reshape(-1, 2) for r in rows]) if rec_off[-1] \
                else np.zeros((1, 2), np.int32)
        base = frame = None
        feed = upto < len(self.levels) and self.need_chain
        for d in range(min(upto, len(self.levels))):
            lv, dev = self.levels[d], self.dev[d]
            accel = self.need_chain and lv.n_slots > 0 and (d + 1 < upto or (d + 1 == upto and feed))
            acc = empty(self.rt, (nb, self.knodes, lv.n_slots, R), np.float32, 0.0) if accel else None
            self.integrate(d, has_base=lv.has_base, record_accel=accel, jobs=jobs,
                           flags=F_RECORD_MODAL if rows is not None else 0, drive=dev["drive"], ckpt=dev["ckpt"],
                           base=base, rec_off=rec_off, rec_list=rec_list, modal=modal, acc=acc)
            if not accel:
                base = frame = None
                continue
            child, child_dev = self.levels[d + 1], self.dev[d + 1]
            write_frame = d + 2 < len(self.levels) and (d + 2 < upto or (d + 2 == upto and feed))
            new_base = empty(self.rt, (nb, self.knodes, child.s_pad), np.float32)
            new_frame = empty(self.rt, (nb, self.knodes, 3, child.s_pad), np.float32) if write_frame else None
            params = pack(BASE_PARAMS, s_pad=child.s_pad, n_child=child.count, n_slots=max(lv.n_slots, 1),
                          s_pad_prev=lv.s_pad, write_frame=int(write_frame))
            self._base_knl(self.rt.queue, (child.s_pad, self.knodes, nb), self.rt.local_size(3), p=params,
                           acc=acc, frame_prev=self._buf(frame), geo=child_dev["geo"], link=child_dev["link"],
                           frame_out=self._buf(new_frame), base_out=new_base)
            base, frame = new_base, new_frame
        return base if feed else None
