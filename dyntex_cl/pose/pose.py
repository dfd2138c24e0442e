"""Modal coordinates to deformed polylines, on the device (METHOD.md section 6).

Each segment of a rest polyline turns by ``atan`` of the deflection slope and
the segments are chained from the root, so lengths never change; children
then turn and move with their parent's attachment point (``pose/pose.cl``
has the equations). Stage order: scene -> rig -> dynamics -> **pose**; this
module knows the rig and the modal coordinates only.

Sign convention: a positive ``q`` deflects towards the normal, the rest
tangent rotated by +90 degrees, ``(x, y) -> (-y, x)`` in output pixels (for a
stem drawn upwards, towards +x). ``wind.skeleton_normals`` uses the same.
"""

from __future__ import annotations

import numpy as np

from ..device.arrays import empty, to_device
from ..device.kernels import F32, I32, KernelArgs
from ..dynamics.mechanics import segment_slopes

POSE_LEVEL = KernelArgs(
    "pose/pose.cl", "pose_level", s_total=np.int32, n_points=np.int32, frame_row=I32, modal=F32, rest=F32,
    offsets=I32, slope_coef=F32, level_skels=I32, parent=I32, attach_point=I32, attach_t=F32, points=F32,
    seg_rot=F32)


class Poser:
    """Builds the pose kernel once and poses batches of frames level by level.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    rig : dyntex_cl.scene.rig.Rig
    r_max : int
        Modes per skeleton in the modal arrays (the ``R`` of ``(rows, S, R)``).
    """

    def __init__(self, runtime, rig, r_max: int):
        self.rt = runtime
        self.rig = rig
        self.r_max = int(r_max)
        self.knl = runtime.kernel(POSE_LEVEL, R_MAX=self.r_max)
        self.point_count = rig.point_count
        self.rest_np = np.ascontiguousarray(rig.rest_points, np.float32)
        self.slope_np = segment_slopes(rig, self.r_max).astype(np.float32)
        attach_point = np.where(rig.parent >= 0, rig.offsets[np.maximum(rig.parent, 0)] + rig.attach_segment, -1)
        self.rest_dev = to_device(runtime, self.rest_np)
        self.offsets_dev = to_device(runtime, rig.offsets, np.int32)
        self.slope_dev = to_device(runtime, self.slope_np)
        self.parent_dev = to_device(runtime, rig.parent, np.int32)
        self.attach_point_dev = to_device(runtime, attach_point, np.int32)
        self.attach_t_dev = to_device(runtime, rig.attach_t, np.float32)
        self.level_devs = [to_device(runtime, lv, np.int32) for lv in rig.levels]

    def points_dev(self, motion, frames):
        """Deformed polylines of absolute ``frames`` of ``motion``, left on the device.

        Each distinct loop frame is computed once (``motion.unique``, ``motion.modal_dev``) and posed
        for every frame that shows it.

        Parameters
        ----------
        motion : dyntex_cl.dynamics.motion.Motion
        frames : array of int

        Returns
        -------
        pyopencl.array.Array
            ``(F, P, 2)`` float32 output-frame pixels, ``F = len(frames)``.
        """
        u, inv = motion.unique(frames)
        points, _ = self.pose(motion.modal_dev(u), inv)
        return points

    def points(self, motion, frames) -> np.ndarray:
        """Deformed polylines of absolute ``frames`` of ``motion``: (F, P, 2) float32 output-frame pixels."""
        return self.points_dev(motion, frames).get()

    def pose(self, modal, frame_row, *, fill=None):
        """Deformed points of output frames whose modal coordinates are rows of ``modal``.

        Parameters
        ----------
        modal : pyopencl.array.Array
            ``(rows, S, R)`` float32 modal coordinates (px).
        frame_row : array of int, shape (n,)
            Output frame ``i`` is posed from modal row ``frame_row[i]``.
        fill : float, optional
            Pre-fill the outputs (tests pass NaN, so that an unwritten point fails).

        Returns
        -------
        points, seg_rot : pyopencl.array.Array
            ``(n, P, 2)`` float32 deformed points in output-frame pixels and
            ``(n, P, 2)`` float32 world rotation ``(sin, cos - 1)`` of the segment
            starting at each point.
        """
        frame_row = np.ascontiguousarray(frame_row, np.int32)
        n, P, S = frame_row.size, self.point_count, self.rig.count
        if modal.ndim != 3 or modal.shape[1:] != (S, self.r_max) or modal.dtype != np.float32:
            raise ValueError(f"modal is {modal.dtype}{modal.shape}; expected float32(rows, {S}, {self.r_max})")
        points = empty(self.rt, (n, P, 2), np.float32, fill)
        seg_rot = empty(self.rt, (n, P, 2), np.float32, fill)
        if n == 0 or P == 0:
            return points, seg_rot
        rows = to_device(self.rt, frame_row)
        for lv in self.level_devs:
            # one launch per level: a child reads its parent's finished points
            self.knl(self.rt.queue, (lv.size, n), self.rt.local_size(2), s_total=S, n_points=P, frame_row=rows,
                     modal=modal, rest=self.rest_dev, offsets=self.offsets_dev, slope_coef=self.slope_dev,
                     level_skels=lv, parent=self.parent_dev, attach_point=self.attach_point_dev,
                     attach_t=self.attach_t_dev, points=points, seg_rot=seg_rot)
        return points, seg_rot
