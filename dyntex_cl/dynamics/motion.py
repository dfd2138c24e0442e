"""Modal coordinates of every skeleton for any frame of the loop, served from a plan (METHOD.md section 4).

:class:`Motion` uploads a :class:`~dyntex_cl.dynamics.plan.MotionPlan` once and then serves any
frames without replaying the frames before them: a frame is integrated from the checkpoint at or
before it, always that one, with the same operations whatever else is asked for, so that a frame's
value never depends on which other frames are requested (any chunking gives the same bits).

Memory is ``O(S R F / K)`` for the checkpoints, ``O(F x substeps)`` for a whole wind table (loops
up to ``wind.BLOCKED_WIND_NODES`` nodes; a longer loop's wind is made per window of the nodes a
request reads) and ``O(chunk)`` for everything else: requests stream through blocks of frames. The pose is the next stage's (``pose.Poser.points_dev(motion,
frames)``); this module does not know it.

Examples
--------
>>> rt = Runtime.get()                                              # doctest: +SKIP
>>> motion = Motion.from_scene(rt, scene, build_rig(scene))         # doctest: +SKIP
>>> motion.modal(np.arange(10)).shape                               # doctest: +SKIP
(10, 120, 3)
"""

from __future__ import annotations

import numpy as np

from ..device.arrays import empty
from .oscillator import Bank
from .plan import STREAM_BYTES, MotionPlan, plan_motion
from .wind import WindField


class Motion:
    """The frame server of a planned, periodic motion.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    rig : dyntex_cl.scene.rig.Rig
    plan : MotionPlan
        From :func:`~dyntex_cl.dynamics.plan.plan_motion`, or loaded (``MotionPlan.from_arrays``).
    stream_bytes : int
        Device memory for the streamed per-block buffers of a request.

    Attributes
    ----------
    plan : MotionPlan
    notes : list of str
        Skeletons whose amplitude or lean could not be met as asked, and why, each naming the skeleton.
    timings : dict
        Seconds per planning phase when made by :meth:`from_scene` (else empty).
    loop_frames, substeps, checkpoint_frames, r_max : int
    """

    def __init__(self, runtime, rig, plan: MotionPlan, *, stream_bytes: int = STREAM_BYTES):
        if plan.s_total != rig.count:
            raise ValueError(f"the plan has {plan.s_total} skeletons; the rig has {rig.count}")
        self.rt = runtime
        self.rig = rig
        self.plan = plan
        self.notes = list(plan.notes)
        self.timings: dict = {}
        self.loop_frames, self.substeps = plan.loop_frames, plan.substeps
        self.checkpoint_frames, self.r_max = plan.checkpoint_frames, plan.r_max
        self.windfield = WindField.from_coefficients(plan.wind)
        self.bank = Bank(runtime, plan.levels, self.windfield, turbulence=self.windfield.turbulence,
                         cross_turbulence=self.windfield.cross_turbulence, r_max=plan.r_max, substeps=plan.substeps,
                         checkpoint_frames=plan.checkpoint_frames, loop_frames=plan.loop_frames,
                         vec_width=plan.vec_width, s_total=plan.s_total, stream_bytes=stream_bytes)

    @classmethod
    def from_scene(cls, runtime, scene, rig, *, stream_bytes: int = STREAM_BYTES, **options) -> "Motion":
        """``Motion(runtime, rig, plan_motion(runtime, scene, rig, **options))``, with the planning timings."""
        timings: dict = {}
        plan = plan_motion(runtime, scene, rig, stream_bytes=stream_bytes, timings=timings, **options)
        motion = cls(runtime, rig, plan, stream_bytes=stream_bytes)
        motion.timings = timings
        return motion

    def unique(self, frames):
        """``(u, inv)``: the sorted distinct loop frames of absolute ``frames`` and where each frame is in ``u``."""
        frames = np.asarray(frames, np.int64).ravel()
        u, inv = np.unique(np.mod(frames, self.loop_frames), return_inverse=True)
        return u, inv.ravel()

    def modal_dev(self, loop_frames):
        """Modal coordinates ``q`` (px) of sorted, distinct loop frames, on the device.

        Parameters
        ----------
        loop_frames : array of int
            Sorted distinct frame numbers in ``[0, F)`` (:meth:`unique` makes them).

        Returns
        -------
        pyopencl.array.Array
            ``(len(loop_frames), S, R)`` float32, 0 past a skeleton's modes; pre-filled with NaN so
            that an element no job wrote stays NaN.
        """
        K, bank = self.checkpoint_frames, self.bank
        u = np.asarray(loop_frames, np.int64).ravel()
        if u.size and (u[0] < 0 or u[-1] >= self.loop_frames or (np.diff(u) <= 0).any()):
            raise ValueError("modal_dev: expected sorted distinct loop frames in [0, loop_frames); use unique()")
        modal = empty(self.rt, (u.size, self.rig.count, self.r_max), np.float32, np.nan)
        if u.size == 0 or self.rig.count == 0:
            return modal
        blocks, starts = np.unique(u // K, return_index=True)
        ends = np.append(starts[1:], u.size)
        per_block = bank.chain_block_bytes(len(bank.levels) - 1) if bank.need_chain else 0
        for g0, g1 in bank.request_groups(blocks, per_block):
            sel = range(g0, g1)
            group = [int(blocks[i]) for i in sel]
            rows = [np.stack([u[starts[i]:ends[i]] - blocks[i] * K, np.arange(starts[i], ends[i])], -1) for i in sel]
            n_int = [int(r[-1, 0]) for r in rows]                     # step to the last frame asked for
            bank.stream(group, n_int, len(bank.levels), rows=rows, modal=modal)
        return modal

    def modal(self, frames) -> np.ndarray:
        """Modal coordinates ``q`` (px) of absolute ``frames``: (F, S, R) float32, 0 past a skeleton's modes."""
        u, inv = self.unique(frames)
        rows = self.modal_dev(u)
        return (rows.get() if rows.size else np.empty(rows.shape, np.float32))[inv]

    def wind(self, frames) -> np.ndarray:
        """Along-wind speed ``U (1 + I g)`` (px/s) at each skeleton's root: (F, S) float32."""
        return self.windfield.root_speed(frames)

    def period_closure(self) -> list:
        """Per level, ``(x0, y(T))``: the periodic start state and the state one period later.

        The two agree to float rounding when the loop closes (METHOD.md section 4);
        host float32 arrays of shape ``(2, R, s_pad)``, the wind system of each level.
        """
        return [(lv.x0, lv.y_period_end) for lv in self.plan.levels]
