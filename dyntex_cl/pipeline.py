"""The pipeline: the stages in order, scene -> rig -> dynamics -> pose -> skin -> raster.

:class:`Renderer` builds every stage of one scene on one device once, then turns absolute frame
numbers into pixels. No argument parsing and no files written here: the commands in ``app/`` do that.

Examples
--------
>>> from dyntex_cl import Renderer, Runtime, load_scene       # doctest: +SKIP
>>> renderer = Renderer(Runtime.get(), load_scene("scene.toml"))   # doctest: +SKIP
>>> frames = renderer.render([0, 1, 2], "srgb8")              # doctest: +SKIP
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .budget import FRAME_BYTES_PER_PIXEL
from .device.arrays import data
from .dynamics.motion import Motion
from .io.images import read_image
from .mesh.meshes import LayerMesh, build_meshes
from .mesh.skin import Skinner
from .raster.rasterizer import Rasterizer
from .scene.parse import Scene
from .scene.rig import Rig, build_rig


@dataclass(frozen=True)
class PreparedRig:
    """Everything a render derives from the scene that does not depend on the frame (issue 11).

    A plain value: frozen dataclasses, NumPy arrays and plain fields, no OpenCL object, so that
    ``io/prepared.py`` can store it and a later process can load it (memory-mapped) instead of parsing
    the scene, reading the layers and building the meshes again.

    Attributes
    ----------
    scene : Scene
        The validated scene.
    rig : Rig
        Every skeleton packed flat.
    textures : tuple of ndarray
        Per layer, (h, w, 4) float32 premultiplied linear RGBA as ``io.images.read_image`` returns.
    meshes : tuple of LayerMesh
        Per layer, the triangle mesh and its skinning bindings.
    """

    scene: Scene
    rig: Rig
    textures: tuple
    meshes: tuple

    #: the dataclasses a stored prepared rig may hold (``io.prepared.unflatten``)
    @staticmethod
    def classes() -> dict:
        from .scene.parse import Layer, Skeleton, Wind

        return {c.__name__: c for c in (PreparedRig, Scene, Layer, Skeleton, Wind, Rig, LayerMesh)}


def prepare(scene: Scene) -> PreparedRig:
    """Parse-independent preparation of ``scene``: rig, layer textures, meshes and bindings."""
    rig = build_rig(scene)
    textures = tuple(read_image(layer.image, layer.subimage) for layer in scene.layers)
    meshes = tuple(build_meshes(scene, rig, list(textures)))
    return PreparedRig(scene=scene, rig=rig, textures=textures, meshes=meshes)


class Renderer:
    """Every stage of one scene on one device; renders batches of frames.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    scene : Scene or PreparedRig
        A scene is prepared here; a prepared rig (e.g. from the store) is used as it is.
    """

    def __init__(self, runtime, scene):
        self.runtime = runtime
        t0 = time.perf_counter()
        prepared = scene if isinstance(scene, PreparedRig) else prepare(scene)
        t1 = time.perf_counter()
        self.prepared = prepared
        self.scene = prepared.scene
        self.rig = prepared.rig
        self.textures = list(prepared.textures)
        self.meshes = list(prepared.meshes)
        self.motion = Motion(runtime, self.scene, self.rig)
        t2 = time.perf_counter()
        self.skinner = Skinner(runtime, self.rig, self.meshes)
        self.raster = Rasterizer(runtime, self.scene, self.textures, self.meshes)
        t3 = time.perf_counter()
        self.timings = {"prepare_s": t1 - t0, "plan_dynamics_s": t2 - t1, "device_setup_s": t3 - t2,
                        "dynamics_s": 0.0, "skin_s": 0.0, "raster_s": 0.0}

    def render(self, frames, encoding: str = "float") -> list:
        """Render absolute ``frames``; return one array per frame.

        ``encoding``: ``"float"`` / ``"half"`` (float32 / float16 premultiplied linear RGBA, for EXR) or
        ``"srgb8"`` (uint8 straight sRGB RGBA, for 8-bit formats).
        """
        frames = np.asarray(frames, dtype=np.int64)
        t0 = time.perf_counter()
        points = self.motion.points_dev(frames)
        t1 = time.perf_counter()
        vertices = self.skinner.vertices_dev(points)
        t2 = time.perf_counter()
        out = self.raster.render(data(vertices), len(frames), encoding)
        t3 = time.perf_counter()
        self.timings["dynamics_s"] += t1 - t0
        self.timings["skin_s"] += t2 - t1
        self.timings["raster_s"] += t3 - t2
        return out

    def batch_size(self, requested: int = 0) -> int:
        if requested > 0:
            return requested
        per_frame = self.scene.width * self.scene.height * FRAME_BYTES_PER_PIXEL
        budget = min(self.runtime.memory_bytes() // 8, 512 * 2**20)
        return int(max(1, min(16, budget // max(per_frame, 1))))
