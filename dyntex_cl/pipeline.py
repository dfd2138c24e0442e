"""The pipeline: the stages in order, scene -> rig -> dynamics -> pose -> skin -> raster.

:class:`Renderer` builds every stage of one scene on one device once, then turns absolute frame
numbers into pixels. No argument parsing and no files written here: the commands (``cli.py``, ``commands/`` and the rooms beside it) do that.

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

from .dynamics.motion import Motion
from .dynamics.plan import MotionPlan, plan_motion
from .io.layered import load_background, read_layer_texels
from .mesh.meshes import LayerMesh, build_meshes
from .mesh.skin import Skinner
from .pose.pose import Poser
from .raster.atlas import TextureAtlas, build_atlas
from .raster.rasterizer import Rasterizer
from .scene.parse import Scene
from .scene.rig import Rig, build_rig


@dataclass(frozen=True)
class PreparedRig:
    """Everything a render derives from the scene that does not depend on the frame.

    A plain value: frozen dataclasses, NumPy arrays and plain fields, no OpenCL object, so that
    ``io/prepared.py`` can store it and a later process can load it (memory-mapped) instead of parsing
    the scene, reading the layers and building the meshes again.

    Attributes
    ----------
    scene : Scene
        The validated scene.
    rig : Rig
        Every skeleton packed flat.
    meshes : tuple of LayerMesh
        Per layer, the triangle mesh and its skinning bindings.
    atlas : TextureAtlas
        The layer textures cropped and packed as the rasterizer reads them, and the drawing list.
    background : ndarray or None
        (H, W, 4) float32 premultiplied linear background image; None for a colour (in the scene).
    plan : MotionPlan
        The dynamics plan: discretised oscillators, periodic states, gains, lean, checkpoints and the
        wind's coefficients (computed on the device, so the store keys it by device).
    """

    scene: Scene
    rig: Rig
    meshes: tuple
    atlas: TextureAtlas
    background: np.ndarray | None
    plan: MotionPlan

    #: the dataclasses a stored prepared rig may hold (``io.prepared.unflatten``)
    @staticmethod
    def classes() -> dict:
        from .dynamics.oscillator import Level
        from .dynamics.wind import WindCoefficients
        from .scene.parse import Layer, Skeleton, Wind

        return {c.__name__: c for c in (PreparedRig, Scene, Layer, Skeleton, Wind, Rig, LayerMesh, TextureAtlas,
                                        MotionPlan, Level, WindCoefficients)}


def prepare(scene: Scene, runtime) -> PreparedRig:
    """Everything frame-independent of ``scene``: rig, meshes and bindings, texture atlas, background
    and the dynamics plan (planned on ``runtime``'s device, whose memory also decides whether float
    textures fit as float or as half)."""
    rig = build_rig(scene)
    reads = [read_layer_texels(layer.image, layer.subimage) for layer in scene.layers]
    # An 8-bit or 16-bit layer stays its codes (visible where a code is not 0): meshes and the drawing list read
    # visibility only, and the atlas stores the codes, so its floats are never decoded.
    coded = [r if r.codes is not None else None for r in reads]
    textures = [r.codes if r.codes is not None else r.texels for r in reads]
    meshes = tuple(build_meshes(scene, rig, textures))
    atlas = build_atlas(scene, textures, list(meshes), memory_bytes=runtime.memory_bytes(), coded=coded,
                        fp64=runtime.has_fp64)
    return PreparedRig(scene=scene, rig=rig, meshes=meshes, atlas=atlas, background=load_background(scene),
                       plan=plan_motion(runtime, scene, rig))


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
        prepared = scene if isinstance(scene, PreparedRig) else prepare(scene, runtime)
        t1 = time.perf_counter()
        self.prepared = prepared
        self.scene = prepared.scene
        self.rig = prepared.rig
        self.meshes = list(prepared.meshes)
        self.plan = prepared.plan
        self.motion = Motion(runtime, self.rig, self.plan)
        self.poser = Poser(runtime, self.rig, self.plan.r_max)
        t2 = time.perf_counter()
        self.skinner = Skinner(runtime, self.rig, self.meshes)
        self.raster = Rasterizer(runtime, self.scene, prepared.atlas, self.meshes, prepared.background)
        t3 = time.perf_counter()
        self.timings = {"prepare_s": t1 - t0, "dynamics_setup_s": t2 - t1, "device_setup_s": t3 - t2,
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
        out = self.raster.render(vertices, len(frames), encoding)
        t3 = time.perf_counter()
        self.timings["dynamics_s"] += t1 - t0
        self.timings["skin_s"] += t2 - t1
        self.timings["raster_s"] += t3 - t2
        return out

    def batch_size(self, requested: int = 0) -> int:
        """Frames per :meth:`render` call: ``requested``, or what an eighth of the device (at most
        512 MiB) holds by the rasterizer's per-frame figure (``Rasterizer.batch_frames_for``)."""
        if requested > 0:
            return requested
        return self.raster.batch_frames_for(min(self.runtime.memory_bytes() // 8, 512 * 2**20))
