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

import numpy as np

from .budget import FRAME_BYTES_PER_PIXEL
from .device.arrays import data
from .dynamics.motion import Motion
from .dynamics.plan import plan_motion
from .io.images import read_image
from .mesh.meshes import build_meshes
from .mesh.skin import Skinner
from .pose.pose import Poser
from .raster.rasterizer import Rasterizer
from .scene.parse import Scene
from .scene.rig import build_rig


class Renderer:
    """Every stage of one scene on one device; renders batches of frames.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    scene : Scene
    """

    def __init__(self, runtime, scene: Scene):
        self.runtime = runtime
        self.scene = scene
        self.timings: dict = {}
        t0 = time.perf_counter()
        self.rig = build_rig(scene)
        self.textures = [read_image(layer.image, layer.subimage) for layer in scene.layers]
        t1 = time.perf_counter()
        self.plan = plan_motion(runtime, scene, self.rig)
        self.motion = Motion(runtime, self.rig, self.plan)
        self.poser = Poser(runtime, self.rig, self.plan.r_max)
        t2 = time.perf_counter()
        self.meshes = build_meshes(scene, self.rig, self.textures)
        self.skinner = Skinner(runtime, self.rig, self.meshes)
        self.raster = Rasterizer(runtime, scene, self.textures, self.meshes)
        t3 = time.perf_counter()
        self.timings = {"load_s": t1 - t0, "plan_dynamics_s": t2 - t1, "build_meshes_s": t3 - t2,
                        "dynamics_s": 0.0, "skin_s": 0.0, "raster_s": 0.0}

    def render(self, frames, encoding: str = "float") -> list:
        """Render absolute ``frames``; return one array per frame.

        ``encoding``: ``"float"`` / ``"half"`` (float32 / float16 premultiplied linear RGBA, for EXR) or
        ``"srgb8"`` (uint8 straight sRGB RGBA, for 8-bit formats).
        """
        frames = np.asarray(frames, dtype=np.int64)
        t0 = time.perf_counter()
        points = self.poser.points_dev(self.motion, frames)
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
