"""The renderer behind ``dyntex preview``: one scene on the device, updated part by part as it is edited.

A :class:`~dyntex_cl.pipeline.Renderer` holds the stages of the scene. An edit replaces only what it
touches: new wind or skeleton parameters re-plan the dynamics (rig, plan, motion, poser, skinner);
moved points (or a new parent) rebuild the meshes of the layers holding them, then their part of the
drawing list (:func:`~dyntex_cl.raster.atlas.drawing_list` per layer), and the rasterizer's geometry;
the layer textures are read once, and their packed form and the background stay on the device
(:meth:`~dyntex_cl.pipeline.Renderer.update`, :class:`~dyntex_cl.raster.rasterizer.RasterTextures`). Every part is
what :func:`~dyntex_cl.pipeline.prepare` makes of the edited scene, so the frames are those
``dyntex render`` gives for the saved scene.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np

from ..dynamics.plan import plan_motion
from ..io.images import encode_image
from ..io.layered import load_background, read_layer_texels
from ..io.writer import format_options
from ..mesh.meshes import build_layer_mesh, build_meshes, skeleton_geometry
from ..pipeline import PreparedRig, Renderer
from ..raster.atlas import build_atlas, drawing_list
from ..scene.rig import build_rig

MAX_MOTION_FRAMES = 8192     # frames of the tip-sway plot (the loop's first ones when longer)


def _layer_geometry(scene) -> list:
    """Per layer, what its mesh depends on: the offset and each skeleton's name, points and rootness."""
    return [(layer.offset, tuple((s.name, s.points, bool(s.parent)) for s in layer.skeletons))
            for layer in scene.layers]


def _frame_level(scene) -> tuple:
    """What the rasterizer and textures depend on besides the meshes."""
    return (scene.width, scene.height, scene.background,
            tuple((lay.image, lay.subimage, lay.width, lay.height) for lay in scene.layers))


def _joined(drawing, meshes) -> tuple:
    """The atlas's drawing list (triangles, windows, cells) joined from the layers' own lists: each layer's
    triangles moved past the vertices of the layers before it and given its layer index."""
    base = np.concatenate([[0], np.cumsum([len(m.rest) for m in meshes], dtype=np.int64)])
    tris = []
    for li, (tri, _, _) in enumerate(drawing):
        t = np.array(tri, np.int64)
        t[:, :3] += base[li]
        t[:, 3] = li
        tris.append(t)
    triangles = np.ascontiguousarray(np.concatenate(tris) if tris else np.zeros((0, 4)), np.int32)
    window = np.ascontiguousarray(np.concatenate([d[1] for d in drawing]), np.float32).reshape(-1, 4)
    cells = np.ascontiguousarray(np.concatenate([d[2] for d in drawing]))
    return triangles, window, cells


class Engine:
    """The preview's renderer; every method may be called from any thread (one lock).

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    scene : Scene
    """

    def __init__(self, runtime, scene):
        self.runtime = runtime
        self.lock = threading.RLock()
        self.counts = {"full": 0, "plan": 0, "meshes": 0, "layers_meshed": 0}
        self.revision = 0
        self.renderer: Renderer | None = None
        self._full(scene)

    def _full(self, scene) -> None:
        rt = self.runtime
        reads = [read_layer_texels(layer.image, layer.subimage) for layer in scene.layers]
        self.coded = [r if r.codes is not None else None for r in reads]
        self.textures = [r.codes if r.codes is not None else r.texels for r in reads]
        rig = build_rig(scene)
        meshes = tuple(build_meshes(scene, rig, self.textures))
        atlas = build_atlas(scene, self.textures, list(meshes), memory_bytes=rt.memory_bytes(), coded=self.coded,
                            fp64=rt.has_fp64)
        self.background = load_background(scene)
        self.drawing = [drawing_list([m], [t]) for m, t in zip(meshes, self.textures)]
        if not all(np.array_equal(a, b) for a, b in zip(_joined(self.drawing, meshes),
                                                         (atlas.triangles, atlas.tri_window, atlas.tri_cells))):
            self.drawing = None                # every edit of points redraws the whole list then
        prepared = PreparedRig(scene=scene, rig=rig, meshes=meshes, atlas=atlas, background=self.background,
                               plan=plan_motion(rt, scene, rig))
        if self.renderer is None:
            self.renderer = Renderer(rt, prepared)
        else:
            self.renderer.update(prepared)        # new textures: every stage made again, in place
        self.counts["full"] += 1

    def update(self, scene, revision: int, rig=None) -> dict:
        """Make ``scene`` (edit ``revision``; ``rig``: its rig, when built already) the rendered one,
        recomputing only what differs; returns what was rebuilt, and ``wait_s``: the seconds it waited
        for a render under way to finish."""
        t0 = time.perf_counter()
        with self.lock:
            waited = round(time.perf_counter() - t0, 4)
            old = self.renderer.prepared
            if _frame_level(scene) != _frame_level(old.scene) or len(scene.layers) != len(old.scene.layers):
                self._full(scene)
                self.revision = revision
                return {"rebuilt": "all", "wait_s": waited}
            rt = self.runtime
            rig = build_rig(scene) if rig is None else rig
            meshes, atlas = list(old.meshes), old.atlas
            drawing = list(self.drawing) if self.drawing is not None else None
            before, after = _layer_geometry(old.scene), _layer_geometry(scene)
            changed = [li for li in range(len(scene.layers)) if before[li] != after[li]]
            same_ids = rig.names == old.rig.names
            if changed and not same_ids:
                meshes = build_meshes(scene, rig, self.textures)
                changed = list(range(len(scene.layers)))
            elif changed:
                geom = skeleton_geometry(rig) if rig.count else None
                layer_of = np.asarray(rig.layer[:rig.count])
                for li in changed:
                    ids = np.flatnonzero(layer_of == li).tolist()
                    pts = [np.asarray(scene.skeletons[k].points, np.float64) for k in ids]
                    meshes[li] = build_layer_mesh(li, self.textures[li], scene.layers[li].offset, ids, pts, geom)
            if changed:
                if drawing is not None:
                    for li in changed:
                        drawing[li] = drawing_list([meshes[li]], [self.textures[li]])
                    triangles, window, cells = _joined(drawing, meshes)
                else:
                    triangles, window, cells = drawing_list(meshes, self.textures)
                atlas = dataclasses.replace(atlas, triangles=triangles, tri_window=window, tri_cells=cells)
                self.counts["meshes"] += 1
                self.counts["layers_meshed"] += len(changed)
            plan = plan_motion(rt, scene, rig)
            self.counts["plan"] += 1
            prepared = PreparedRig(scene=scene, rig=rig, meshes=tuple(meshes), atlas=atlas,
                                   background=self.background, plan=plan)
            # every new part made before any is swapped in: a failure leaves the renderer as it was
            self.renderer.update(prepared, geometry=bool(changed), textures=False)
            self.drawing, self.revision = drawing, revision
            return {"rebuilt": "plan" + (f", meshes of layers {changed}" if changed else ""), "wait_s": waited}

    # ------------------------------------------------------------------ frames

    def render_at(self, frames, revision: int) -> tuple:
        """(sRGB 8-bit straight RGBA frames, posed points (F, P, 2)) of absolute ``frames`` of edit
        ``revision``; :class:`StaleRevision` when the scene is another revision by now."""
        from .frames import StaleRevision

        with self.lock:
            if revision != self.revision:
                raise StaleRevision(revision)
            r = self.renderer
            images = r.render(frames, "srgb8")
            return images, self.render_points(frames)

    def render_points(self, frames) -> np.ndarray:
        """The posed skeletons (F, P, 2) of absolute ``frames``, output-frame pixels."""
        with self.lock:
            r = self.renderer
            return r.poser.points(r.motion, np.asarray(frames, np.int64))

    def png(self, frame: int) -> bytes:
        """Frame ``frame`` as ``dyntex render -o frame.png`` writes it."""
        with self.lock:
            images = self.renderer.render([frame], "srgb8")
        return encode_image(images[0], ".png", unassociated=True, options=format_options(".png"))

    def motion(self, index: int) -> dict:
        """Tip sway of skeleton ``index`` over the loop (along the wind), its amplitude spectrum and the
        spectrum's resonance peak."""
        with self.lock:
            r = self.renderer
            scene, rig = r.scene, r.rig
            F = min(scene.loop_frames, MAX_MOTION_FRAMES)
            tip = int(rig.offsets[index + 1]) - 1
            pts = r.poser.points(r.motion, np.arange(F, dtype=np.int64))[:, tip].astype(np.float64)
        th = np.deg2rad(scene.wind.direction_deg)
        along = (pts - pts.mean(axis=0)) @ np.array([np.cos(th), np.sin(th)])
        across = (pts - pts.mean(axis=0)) @ np.array([-np.sin(th), np.cos(th)])
        spec = np.abs(np.fft.rfft(along)) * (2.0 / max(F, 1))
        freqs = np.arange(len(spec)) * scene.fps / max(F, 1)
        # the resonance: the largest amplitude between half and twice the skeleton's frequency (below
        # that, the gusts' own slow content, which the stem follows quasi-statically)
        f0 = float(rig.freq_hz[index])
        band = np.flatnonzero((freqs >= 0.5 * f0) & (freqs <= 2.0 * f0))
        peak = float(freqs[band[np.argmax(spec[band])]]) if len(band) else 0.0
        return {"name": rig.names[index], "frames": F, "fps": scene.fps, "frequency": float(rig.freq_hz[index]),
                "sway": np.round(along, 4).tolist(), "across": np.round(across, 4).tolist(),
                "freqs": np.round(freqs, 5).tolist(), "spectrum": np.round(spec, 5).tolist(), "peak": peak}
