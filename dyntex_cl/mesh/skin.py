"""Skinning on the device: deformed skeleton polylines -> deformed mesh vertices (METHOD.md section 7).

Stage order (docs/DESIGN.md): scene -> rig -> dynamics -> pose -> **skin** -> raster -> output.
The bindings are planned by :mod:`dyntex_cl.mesh.meshes`; ``mesh/skin.cl`` moves every
vertex of every layer for a batch of frames in one launch.

Examples
--------
>>> skinner = Skinner(rt, rig, meshes)                    # doctest: +SKIP
>>> vertices = skinner.vertices_dev(poser.points_dev(motion, frames))  # doctest: +SKIP
"""

from __future__ import annotations

import numpy as np

from ..device.arrays import check_shape, empty, to_device
from ..device.kernels import F32, I32, KernelArgs
from .meshes import skeleton_geometry

SKIN_VERTICES = KernelArgs(
    "mesh/skin.cl", "skin_vertices", rest_points=F32, points=F32, point_count=np.int32, offsets=I32, seg_len=F32,
    half_window=F32, root_fade=F32, vertex_rest=F32, bind_skel=I32, bind_seg=I32, bind_along=F32,
    bind_normal=F32, bind_weight=F32, vertex_count=np.int32, out=F32)


class Skinner:
    """Moves the vertices of all layer meshes with the skeletons.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    rig : dyntex_cl.scene.rig.Rig
    meshes : list of mesh.meshes.LayerMesh
        One per layer; their vertices are concatenated in layer order
        (``vertex_offsets``), the order the rasterizer reads.
    """

    def __init__(self, runtime, rig, meshes):
        self.rt = runtime
        self.point_count = int(rig.point_count)
        self.vertex_offsets = np.zeros(len(meshes) + 1, np.int64)
        self.vertex_offsets[1:] = np.cumsum([m.vertex_count for m in meshes])
        self.vertex_count = int(self.vertex_offsets[-1])

        geom = skeleton_geometry(rig)
        rest = np.concatenate([m.rest.astype(np.float64) + np.asarray(m.offset, np.float64) for m in meshes]) \
            if meshes else np.zeros((0, 2))

        def cat(name, dtype):
            parts = [getattr(m, name) for m in meshes]
            return to_device(runtime, np.concatenate(parts) if parts else np.zeros((0, 2)), dtype)

        self.vertex_rest = np.ascontiguousarray(rest, np.float32).reshape(-1, 2)
        self._bindings = dict(  # the kernel's arguments that stay from frame to frame
            offsets=to_device(runtime, geom.offsets, np.int32),
            seg_len=to_device(runtime, geom.seg_len, np.float32),
            half_window=to_device(runtime, geom.half_window, np.float32),
            root_fade=to_device(runtime, geom.root_fade_px, np.float32),
            vertex_rest=to_device(runtime, self.vertex_rest),
            bind_skel=cat("skeleton", np.int32), bind_seg=cat("segment", np.int32),
            bind_along=cat("along_px", np.float32), bind_normal=cat("normal_px", np.float32),
            bind_weight=cat("weight", np.float32))
        self._rest_points = to_device(runtime, geom.points, np.float32)
        self.knl = runtime.kernel(SKIN_VERTICES)

    def vertices_dev(self, points, out=None):
        """Deformed vertices of the frames of ``points``, left on the device.

        Parameters
        ----------
        points : pyopencl.array.Array or ndarray
            float32 (F, P, 2) deformed skeleton polylines in output-frame pixels
            (``pose.Poser.points_dev``), or the same as a host array.
        out : pyopencl.array.Array, optional
            float32 (F, V, 2) to write into; allocated when not given.

        Returns
        -------
        pyopencl.array.Array
            float32 (F, V, 2): all layers' vertices in layer order, output-frame pixels.
        """
        if isinstance(points, np.ndarray):
            points = to_device(self.rt, points, np.float32)
        nframes = points.shape[0] if points.ndim == 3 else 0
        check_shape("points", points, (nframes, self.point_count, 2), np.float32)
        if out is None:
            out = empty(self.rt, (nframes, self.vertex_count, 2), np.float32)
        check_shape("out", out, (nframes, self.vertex_count, 2), np.float32)
        if self.vertex_count and nframes:
            gsize = (-(-self.vertex_count // 64) * 64, nframes)
            self.knl(self.rt.queue, gsize, None, rest_points=self._rest_points, points=points,
                     point_count=self.point_count, **self._bindings, vertex_count=self.vertex_count, out=out)
        return out

    def vertices(self, points) -> np.ndarray:
        """:meth:`vertices_dev`, copied to the host: float32 (F, V, 2)."""
        return self.vertices_dev(points).get()
