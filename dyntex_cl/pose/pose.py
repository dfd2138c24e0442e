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

from ..dynamics.mechanics import segment_slopes


class Poser:
    """Builds the pose kernel once and poses batches of frames level by level.

    Parameters
    ----------
    runtime : dyntex_cl.runtime.Runtime
    rig : dyntex_cl.rig.Rig
    r_max : int
        Modes per skeleton in the modal buffers (the ``R`` of ``(F, S, R)``).
    """

    def __init__(self, runtime, rig, r_max: int):
        import pyopencl as cl

        self.rt = runtime
        self.rig = rig
        self.r_max = int(r_max)
        self.knl = runtime.kernel("pose/pose.cl", "pose_level", R_MAX=self.r_max)
        mf = cl.mem_flags
        ctx = runtime.ctx
        ro = mf.READ_ONLY | mf.COPY_HOST_PTR

        def buf(a):
            a = np.ascontiguousarray(a)
            return cl.Buffer(ctx, ro, hostbuf=a if a.size else np.zeros(1, a.dtype))

        self.point_count = rig.point_count
        self.rest_np = np.ascontiguousarray(rig.rest_points, np.float32)
        self.slope_np = segment_slopes(rig, self.r_max).astype(np.float32)
        attach_point = np.where(rig.parent >= 0, rig.offsets[np.maximum(rig.parent, 0)] + rig.attach_segment, -1)
        self.rest_dev = buf(self.rest_np)
        self.offsets_dev = buf(rig.offsets.astype(np.int32))
        self.slope_dev = buf(self.slope_np)
        self.parent_dev = buf(rig.parent.astype(np.int32))
        self.attach_point_dev = buf(attach_point.astype(np.int32))
        self.attach_t_dev = buf(rig.attach_t.astype(np.float32))
        self.levels = [np.asarray(lv, np.int32) for lv in rig.levels]
        self.level_devs = [buf(lv) for lv in self.levels]

    def pose_dev(self, modal_dev, frame_row):
        """Deformed points of output frames whose modal coordinates are rows of ``modal_dev``.

        Parameters
        ----------
        modal_dev : pyopencl.Buffer
            ``(rows, S, R)`` float32 modal coordinates (px).
        frame_row : array of int, shape (n,)
            Output frame ``i`` is posed from modal row ``frame_row[i]``.

        Returns
        -------
        points_dev, seg_rot_dev : pyopencl.Buffer
            ``(n, P, 2)`` float32 deformed points in output-frame pixels and
            ``(n, P, 2)`` float32 world rotation ``(sin, cos - 1)`` of the segment
            starting at each point.
        """
        import pyopencl as cl

        frame_row = np.ascontiguousarray(frame_row, np.int32)
        n = frame_row.size
        ctx, queue = self.rt.ctx, self.rt.queue
        P = self.point_count
        points_dev = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, max(n * P * 8, 8))
        rot_dev = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, max(n * P * 8, 8))
        if n == 0 or P == 0:
            return points_dev, rot_dev
        rows_dev = cl.Buffer(ctx, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=frame_row)
        for lv, lv_dev in zip(self.levels, self.level_devs):
            # one launch per level: a child reads its parent's finished points
            self.knl.set_args(np.int32(self.rig.count), np.int32(P), rows_dev, modal_dev, self.rest_dev,
                              self.offsets_dev, self.slope_dev, lv_dev, self.parent_dev, self.attach_point_dev,
                              self.attach_t_dev, points_dev, rot_dev)
            # work-groups of one on a CPU: PoCL otherwise makes one big group, one core
            cl.enqueue_nd_range_kernel(queue, self.knl, (lv.size, n), (1, 1) if self.rt.is_cpu else None)
        return points_dev, rot_dev
