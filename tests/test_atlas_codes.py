"""Issue 11: 8-bit layers go from the reader's codes straight into the texture atlas (no floats decoded,
no codes recovered from floats), and give the very atlas texels the float path gives."""

from __future__ import annotations

import numpy as np
import pytest

from dyntex_cl.io.images import read_image_texels
from dyntex_cl.io.writer import write_image
from dyntex_cl.mesh.meshes import build_meshes
from dyntex_cl.raster.atlas import build_atlas, decode_srgb16
from dyntex_cl.scene.parse import load_scene
from dyntex_cl.scene.rig import build_rig


def decoded(atlas) -> list:
    """Per layer, the float32 texels the kernel reads (raster.h dt_texel8 / DT_TEX_LOAD), as uint32 bits."""
    out = []
    for info in atlas.tex_info:
        base, _, _, w, h, is8 = (int(v) for v in info[:6])
        if is8 == 2:
            f = decode_srgb16(atlas.texels16[base:base + w * h], atlas.lut16)
        elif is8:
            t = np.asarray(atlas.texels8[base:base + w * h], np.intp)
            row = t[:, 3] << 8
            f = np.stack([atlas.lut8[row + t[:, 0]], atlas.lut8[row + t[:, 1]], atlas.lut8[row + t[:, 2]],
                          atlas.lut8[65536 + t[:, 3]]], axis=-1)
        else:
            f = np.asarray(atlas.texels[base:base + w * h], np.float32)
        out.append((tuple(int(v) for v in info[1:5]), f.astype(np.float32).view(np.uint32)))
    return out


@pytest.mark.parametrize("precision", ["auto", "float", "half"])
def test_atlas_from_codes_equals_atlas_from_floats(tmp_path, precision):
    from conftest import write_tiny_scene

    scene_path = write_tiny_scene(tmp_path / "s")
    scene = load_scene(scene_path)
    rig = build_rig(scene)
    reads = [read_image_texels(layer.image, layer.subimage) for layer in scene.layers]
    assert all(r.codes is not None for r in reads)
    floats = [r.texels for r in reads]
    codes = [r.codes for r in reads]
    m_floats = build_meshes(scene, rig, floats)
    m_codes = build_meshes(scene, rig, codes)             # meshes read visibility only
    for a, b in zip(m_floats, m_codes):
        assert np.array_equal(a.rest, b.rest) and np.array_equal(a.triangles, b.triangles)
    old = build_atlas(scene, floats, m_floats, precision=precision)
    new = build_atlas(scene, codes, m_codes, precision=precision, eight_bit=reads)
    assert old.layer_texels == new.layer_texels
    assert (precision == "auto") == all(k == "srgb8" for k in new.layer_texels)
    for (box_a, a), (box_b, b) in zip(decoded(old), decoded(new)):
        assert box_a == box_b and np.array_equal(a, b)
    assert np.array_equal(old.triangles, new.triangles) and np.array_equal(old.tri_window, new.tri_window)


def test_a_layer_whose_table_entries_disagree_falls_back_to_floats(tmp_path):
    """Entries filled by another layer that disagree with the reader's decode (a hand-made table here)
    send the layer through the float check; it ends 8-bit or float, never wrong."""
    from dyntex_cl.raster.atlas import new_lut8, reader_codes

    px = np.zeros((4, 6, 4), np.uint8)
    px[1:3, 1:5] = (200, 100, 50, 128)
    write_image(tmp_path / "a.png", px, unassociated=True)
    read = read_image_texels(tmp_path / "a.png")
    lut, filled = new_lut8()
    got = reader_codes(read.codes, read.tables, lut, filled)
    assert got is not None and filled.sum() > 2
    key = (128 << 8) + 200
    assert lut[key] == read.texels[1, 1, 0]
    lut2, filled2 = new_lut8()
    lut2[key], filled2[key] = np.float32(0.5), True
    assert reader_codes(read.codes, read.tables, lut2, filled2) is None
    assert not filled2[(128 << 8) + 100]                   # nothing filled on failure


def test_16bit_atlas_from_codes_equals_atlas_from_floats(tmp_path):
    """16-bit layers stored from the reader's codes ("srgb16", with fp64) decode to the float atlas's
    texels bit for bit, with the same crops and drawing list; without fp64 they are float texels."""
    from test_raster import png16_layer

    rng = np.random.default_rng(6)
    reads = [png16_layer(tmp_path, rng, 20, 26, "a.png", hole=True), png16_layer(tmp_path, rng, 12, 9, "b.png")]
    from conftest import scene_of
    from test_raster import grid_mesh, plain_mesh

    scene = scene_of(40, 30, [((0, 0), []), ((3, 2), [])])
    meshes = [plain_mesh(i, *grid_mesh(-1, -1, 6, 5, 6)) for i in range(2)]
    old = build_atlas(scene, [r.texels for r in reads], meshes, precision="float")
    new = build_atlas(scene, [r.codes for r in reads], meshes, coded=reads, fp64=True)
    assert new.layer_texels == ["srgb16", "srgb16"] and old.layer_texels == ["float", "float"]
    for (box_a, a), (box_b, b) in zip(decoded(old), decoded(new)):
        assert box_a == box_b and np.array_equal(a, b)
    assert np.array_equal(old.triangles, new.triangles) and np.array_equal(old.tri_window, new.tri_window)
    assert build_atlas(scene, [r.codes for r in reads], meshes, eight_bit=reads).layer_texels == ["float", "float"]
