"""Skinning on the device: deformed skeleton polylines -> deformed mesh vertices (METHOD.md section 7).

Stage order (STYLE.md habit 7): scene -> rig -> dynamics -> pose -> **skin** -> raster -> output.
The bindings are planned by :mod:`dyntex_cl.mesh`; ``mesh/skin.cl`` moves every
vertex of every layer for a batch of frames in one launch.

Examples
--------
>>> skinner = Skinner(rt, rig, meshes)                         # doctest: +SKIP
>>> points_dev, n = motion.points_dev(frames)                  # doctest: +SKIP
>>> vertices_dev = skinner.vertices_dev(points_dev, n)         # doctest: +SKIP
"""

from __future__ import annotations

import numpy as np

from .meshes import skeleton_geometry


class Skinner:
    """Moves the vertices of all layer meshes with the skeletons.

    Parameters
    ----------
    runtime : dyntex_cl.runtime.Runtime
    rig : dyntex_cl.rig.Rig
    meshes : list of mesh.LayerMesh
        One per layer; their vertices are concatenated in layer order
        (``vertex_offsets``), the order :class:`raster.Rasterizer` reads.
    """

    def __init__(self, runtime, rig, meshes):
        import pyopencl as cl

        self.rt = runtime
        self.ctx, self.queue = runtime.ctx, runtime.queue
        mf = cl.mem_flags
        self._mf = mf
        self.point_count = int(rig.point_count)
        self.vertex_offsets = np.zeros(len(meshes) + 1, np.int64)
        self.vertex_offsets[1:] = np.cumsum([m.vertex_count for m in meshes])
        self.vertex_count = int(self.vertex_offsets[-1])

        geom = skeleton_geometry(rig)
        rest = np.concatenate([m.rest.astype(np.float64) + np.asarray(m.offset, np.float64) for m in meshes]) \
            if meshes else np.zeros((0, 2))
        cat = lambda name, dt: np.ascontiguousarray(  # noqa: E731
            np.concatenate([getattr(m, name) for m in meshes]) if meshes else np.zeros((0, 2)), dt)

        def buf(a):
            a = np.ascontiguousarray(a)
            if a.nbytes == 0:                        # OpenCL buffers cannot be empty
                return cl.Buffer(self.ctx, mf.READ_ONLY, 16)
            return cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)

        self.vertex_rest = np.ascontiguousarray(rest, np.float32).reshape(-1, 2)
        self._bufs = dict(
            rest_points=buf(geom.points.astype(np.float32)),
            offsets=buf(geom.offsets.astype(np.int32)),
            seg_len=buf(geom.seg_len.astype(np.float32)),
            half_window=buf(geom.half_window.astype(np.float32)),
            root_fade=buf(geom.root_fade_px.astype(np.float32)),
            vertex_rest=buf(self.vertex_rest),
            bind_skel=buf(cat("skeleton", np.int32)),
            bind_seg=buf(cat("segment", np.int32)),
            bind_along=buf(cat("along_px", np.float32)),
            bind_normal=buf(cat("normal_px", np.float32)),
            bind_weight=buf(cat("weight", np.float32)),
        )
        self._dummy_points = cl.Buffer(self.ctx, mf.READ_ONLY, 16)
        self.knl = runtime.kernel("mesh/skin.cl", "skin_vertices")

    def _points_buffer(self, points_dev, nframes):
        import pyopencl as cl

        if isinstance(points_dev, np.ndarray):
            pts = np.ascontiguousarray(points_dev, np.float32)
            if pts.shape != (nframes, self.point_count, 2):
                raise ValueError(f"points have shape {pts.shape}; expected ({nframes}, {self.point_count}, 2)")
            if pts.nbytes == 0:
                return self._dummy_points
            return cl.Buffer(self.ctx, self._mf.READ_ONLY | self._mf.COPY_HOST_PTR, hostbuf=pts)
        if self.point_count and points_dev.size < nframes * self.point_count * 8:
            raise ValueError(f"points buffer holds {points_dev.size} bytes; {nframes} frames of "
                             f"{self.point_count} points need {nframes * self.point_count * 8}")
        return points_dev if self.point_count else self._dummy_points

    def vertices_dev(self, points_dev, nframes: int, out=None):
        """Deformed vertices of ``nframes`` frames, left on the device.

        Parameters
        ----------
        points_dev : pyopencl.Buffer or ndarray
            float2 (nframes, P) deformed skeleton polylines in output-frame pixels
            (``dynamics.Motion.points_dev``), or the same as a host array.
        nframes : int
        out : pyopencl.Buffer, optional
            float2 (nframes, V) to write into; allocated when not given.

        Returns
        -------
        pyopencl.Buffer
            float2 (nframes, V): all layers' vertices in layer order, output-frame pixels.
        """
        import pyopencl as cl

        nframes = int(nframes)
        pts = self._points_buffer(points_dev, nframes)
        nbytes = max(nframes * self.vertex_count * 8, 16)
        if out is None:
            out = cl.Buffer(self.ctx, self._mf.READ_WRITE, nbytes)
        elif out.size < nframes * self.vertex_count * 8:
            raise ValueError(f"out holds {out.size} bytes; {nbytes} needed")
        if self.vertex_count and nframes:
            b = self._bufs
            gsize = (-(-self.vertex_count // 64) * 64, nframes)
            self.knl(self.queue, gsize, None, b["rest_points"], pts, np.int32(self.point_count), b["offsets"],
                     b["seg_len"], b["half_window"], b["root_fade"], b["vertex_rest"], b["bind_skel"],
                     b["bind_seg"], b["bind_along"], b["bind_normal"], b["bind_weight"],
                     np.int32(self.vertex_count), out)
        return out

    def vertices(self, points_dev, nframes: int) -> np.ndarray:
        """:meth:`vertices_dev`, copied to the host: float32 (nframes, V, 2)."""
        import pyopencl as cl

        buf = self.vertices_dev(points_dev, nframes)
        host = np.empty((int(nframes), self.vertex_count, 2), np.float32)
        if host.size:
            cl.enqueue_copy(self.queue, host, buf)
        return host
