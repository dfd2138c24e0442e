"""Renderer.update: an edited rig made the rendered one in place gives the frames of a fresh renderer."""

from __future__ import annotations

import numpy as np

from conftest import write_tiny_scene
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.pipeline import Renderer, prepare
from dyntex_cl.scene.parse import load_scene

FRAMES = [0, 5, 11]


def edited(folder, old: str, new: str, **kwargs):
    """The tiny scene written with ``kwargs``, ``old`` replaced by ``new`` in its text, loaded."""
    path = write_tiny_scene(folder, **kwargs)
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))
    return load_scene(path)


def same(a, b) -> bool:
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_update_in_place_gives_the_frames_of_a_fresh_renderer(tmp_path):
    rt = Runtime.get()
    renderer = Renderer(rt, load_scene(write_tiny_scene(tmp_path / "a")))
    first = renderer.render(FRAMES, "srgb8")
    raster, textures = renderer.raster, renderer.raster.textures

    # new parameters only: the rasterizer stays
    params = prepare(edited(tmp_path / "b", "frequency = 1.2", "frequency = 1.7", amplitude=5.0), rt)
    renderer.update(params, geometry=False, textures=False)
    assert renderer.raster is raster and renderer.prepared is params and renderer.scene is params.scene
    frames = renderer.render(FRAMES, "srgb8")
    assert same(frames, Renderer(rt, params).render(FRAMES, "srgb8")) and not same(frames, first)

    # moved points: new meshes and drawing list over the textures already on the device
    moved = prepare(edited(tmp_path / "c", "[20.5, 20], [20.5, 8]", "[22, 20], [25, 9]"), rt)
    renderer.update(moved, textures=False)
    assert renderer.raster is not raster and renderer.raster.textures is textures
    assert renderer.raster.tri_count == Renderer(rt, moved).raster.tri_count
    moved_frames = renderer.render(FRAMES, "srgb8")
    assert same(moved_frames, Renderer(rt, moved).render(FRAMES, "srgb8")) and not same(moved_frames, frames)
    assert same(renderer.render(FRAMES, "float"), Renderer(rt, moved).render(FRAMES, "float"))

    # new textures (another background): every stage afresh
    repainted = prepare(edited(tmp_path / "d", "background = [0.2, 0.3, 0.5, 1.0]",
                               "background = [0.6, 0.1, 0.1, 1.0]"), rt)
    renderer.update(repainted)
    assert renderer.raster.textures is not textures
    assert same(renderer.render(FRAMES, "srgb8"), Renderer(rt, repainted).render(FRAMES, "srgb8"))
