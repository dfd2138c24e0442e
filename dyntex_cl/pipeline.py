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
from .dynamics.subframe import modal_at, shutter_offsets
from .io.exr_passes import pass_frame
from .io.layered import load_background, read_layer_texels
from .mesh.meshes import LayerMesh, build_meshes
from .mesh.skin import Skinner
from .pose.pose import Poser
from .raster.atlas import TextureAtlas, build_atlas
from .raster.passes import PassRaster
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
        self.passes: tuple = ()            # set_output: passes in the EXR and true motion blur
        self.shutter, self.motion_samples = 0.0, 1
        self._pass_raster = None

    def update(self, prepared: PreparedRig, *, geometry: bool = True, textures: bool = True) -> None:
        """Make ``prepared`` (an edit of this renderer's scene, on the same device) the rendered rig, in place.

        The dynamics, pose and skinning stages are always made again (new parameters re-plan the
        motion). ``geometry``: the meshes and the drawing list differ, so the rasterizer is made for
        them; ``textures``: the layers' textures, the background or the output size differ too, so it
        is made afresh. Otherwise the rasterizer's textures, background and kernels stay on the
        device (:meth:`Rasterizer.with_geometry`), or the whole rasterizer when neither is asked.
        Every new part is made before any is swapped in: a failure leaves the renderer as it was.
        The frames are those of ``Renderer(runtime, prepared)``.
        """
        rt, meshes = self.runtime, list(prepared.meshes)
        parts = {"motion": Motion(rt, prepared.rig, prepared.plan), "poser": Poser(rt, prepared.rig, prepared.plan.r_max),
                 "skinner": Skinner(rt, prepared.rig, meshes)}
        if textures:
            parts["raster"] = Rasterizer(rt, prepared.scene, prepared.atlas, meshes, prepared.background)
        elif geometry:
            parts["raster"] = self.raster.with_geometry(prepared.atlas, meshes)
        for name, value in parts.items():
            setattr(self, name, value)
        self.prepared, self.scene, self.rig, self.meshes, self.plan = (prepared, prepared.scene, prepared.rig,
                                                                      meshes, prepared.plan)
        self._pass_raster = None

    def set_output(self, passes=(), shutter: float = 0.0, samples: int = 1) -> None:
        """Ask :meth:`render` for ``passes`` (of ``io.exr_passes.PASSES``: it then returns one
        ``io.exr_passes.PassFrame`` per frame) and for true motion blur: the box-filtered average of
        ``samples`` sharp renders stratified over a shutter open ``shutter`` frames (0: none) centred
        on each frame's time (``dynamics.subframe``)."""
        self.passes = tuple(passes)
        self.shutter, self.motion_samples = float(shutter), int(samples) if shutter > 0 else 1

    def vertices_at(self, frames, offset: float = 0.0):
        """Deformed vertices (F, V, 2) on the device of absolute ``frames`` at ``frame + offset``
        (``offset`` in [-1/2, 1/2]: the periodic motion between frames, ``dynamics.subframe``)."""
        frames = np.asarray(frames, np.int64)
        if offset == 0.0:
            points = self.poser.points_dev(self.motion, frames)
        else:
            points, _ = self.poser.pose(modal_at(self.motion, frames, offset), np.arange(len(frames)))
        return self.skinner.vertices_dev(points)

    def pass_raster(self):
        """The :class:`~.raster.passes.PassRaster` of this renderer (built on first use)."""
        if self._pass_raster is None:
            self._pass_raster = PassRaster(self.raster, self.meshes, [l.name for l in self.scene.layers],
                                           list(self.rig.names))
        return self._pass_raster

    def render(self, frames, encoding: str = "float") -> list:
        """Render absolute ``frames``; return one array per frame.

        ``encoding``: ``"float"`` / ``"half"`` (float32 / float16 premultiplied linear RGBA, for EXR) or
        ``"srgb8"`` (uint8 straight sRGB RGBA, for 8-bit formats). After :meth:`set_output` with
        passes, one ``io.exr_passes.PassFrame`` per frame; with a shutter, the motion-blurred frames.
        """
        frames = np.asarray(frames, dtype=np.int64)
        if self.passes or self.shutter > 0.0:         # passes and motion blur (set_output)
            return render_special(self, frames, encoding)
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


def render_special(renderer: Renderer, frames, encoding: str) -> list:
    """:meth:`Renderer.render` with passes and / or motion blur (``Renderer.set_output``).

    Without blur the beauty is the sharp render's, bit for bit, and the passes come from the same
    set-up triangles. With blur the beauty and the layers are the means of ``motion_samples`` float
    renders at the shutter's times, encoded after averaging; Cryptomatte coverages are averaged per
    ID on the device (``PassRaster.crypto_accumulator``; ``raster.passes.merge_crypto`` is its host
    reference); motion vectors are those of the frame's centre. Blurred passes go a frame at a time
    (their sums are large). Returns a list of arrays (no passes) or of ``io.exr_passes.PassFrame``.
    """
    r, n = renderer, len(frames)
    if r.shutter > 0.0 and n > 1 and set(r.passes) & {"layers", "cryptomatte"}:
        return [img for f in frames for img in render_special(r, np.asarray([f], np.int64), encoding)]
    t0 = time.perf_counter()
    pr = r.pass_raster()
    want = set(r.passes)
    out = {}
    if r.shutter <= 0.0:
        verts = r.vertices_at(frames)
        prev_next = (r.vertices_at(frames - 1), r.vertices_at(frames + 1)) if "motion" in want else (None, None)
        # layers stored as half where the file is (no Cryptomatte's float32, io.exr_passes.PassFrame.planes)
        out = pr.render(verts, n, want, encoding, v_prev=prev_next[0], v_next=prev_next[1],
                        layers_half=encoding == "half" and "cryptomatte" not in want)
    else:
        offsets = shutter_offsets(r.shutter, r.motion_samples)
        sample_want = want - {"motion"}
        beauty = layers = None
        acc = pr.crypto_accumulator(n) if "cryptomatte" in want else None
        for i, off in enumerate(offsets):
            res = pr.render(r.vertices_at(frames, float(off)), n, sample_want, "float", crypto_acc=acc, first=i == 0)
            beauty = res["beauty"].astype(np.float64) if beauty is None else beauty + res["beauty"]
            if "layers" in res:
                layers = res["layers"].astype(np.float64) if layers is None else layers + res["layers"]
        out["beauty"] = _encode(r, (beauty / len(offsets)).astype(np.float32), encoding)
        if layers is not None:
            out["layers"] = (layers / len(offsets)).astype(np.float32)
        if acc is not None:
            out["cryptomatte"] = pr.crypto_finish(acc, n, len(offsets))
        if "motion" in want:
            out["motion"] = pr.render(r.vertices_at(frames), n, {"motion"}, v_prev=r.vertices_at(frames - 1),
                                      v_next=r.vertices_at(frames + 1), beauty=False)["motion"]
    r.timings["raster_s"] += time.perf_counter() - t0
    if not want:
        return list(out["beauty"])
    names = dict(layer_names=[l.name for l in r.scene.layers], skeleton_names=list(r.rig.names))
    return [pass_frame(out["beauty"][i], layers=out["layers"][i] if "layers" in out else None,
                       crypto=out["cryptomatte"][i] if "cryptomatte" in out else None,
                       motion=out["motion"][i] if "motion" in out else None, **names) for i in range(n)]


def _encode(renderer: Renderer, frames: np.ndarray, encoding: str) -> np.ndarray:
    """Float premultiplied frames (n, H, W, 4) encoded as ``encoding`` by the rasterizer's device encoder."""
    if encoding == "float" or frames.size == 0:
        return frames
    from .device.arrays import to_device

    src = to_device(renderer.runtime, frames.reshape(-1, 4), np.float32)
    dst = renderer.raster.encoder.encode(src, src.shape[0], encoding)
    return dst.get().reshape(frames.shape)
