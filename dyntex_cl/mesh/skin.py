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

from ..device.arrays import check_shape, data, empty, to_device
from .meshes import skeleton_geometry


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
        self._bindings = [      # in the kernel's argument order, after the points
            to_device(runtime, geom.offsets, np.int32),
            to_device(runtime, geom.seg_len, np.float32),
            to_device(runtime, geom.half_window, np.float32),
            to_device(runtime, geom.root_fade_px, np.float32),
            to_device(runtime, self.vertex_rest),
            cat("skeleton", np.int32), cat("segment", np.int32),
            cat("along_px", np.float32), cat("normal_px", np.float32), cat("weight", np.float32),
        ]
        self._rest_points = to_device(runtime, geom.points, np.float32)
        i32 = np.int32
        self.knl = runtime.kernel("mesh/skin.cl", "skin_vertices",
                                  arg_dtypes=[None, None, i32] + [None] * 10 + [i32, None])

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
            self.knl(self.rt.queue, gsize, None, data(self._rest_points), data(points), self.point_count,
                     *[data(b) for b in self._bindings], self.vertex_count, data(out))
        return out

    def vertices(self, points) -> np.ndarray:
        """:meth:`vertices_dev`, copied to the host: float32 (F, V, 2)."""
        return self.vertices_dev(points).get()
