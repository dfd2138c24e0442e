"""8-bit layers kept as 8-bit texels on the device (uchar4 + an exact decode table, raster/raster.h):
the frames must be bit-identical to float4 texels, in both work layouts."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest

from dyntex_cl.io.images import read_image
from dyntex_cl.io.writer import write_image
from dyntex_cl.raster.atlas import new_lut8, srgb8_texels
from dyntex_cl.raster.params import LUT8_ALPHA
from dyntex_cl.device.runtime import Runtime

from test_raster import blob_texture, grid_mesh, make_rasterizer, make_scene, plain_mesh, upload


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


def png_layer(tmp_path, rng, h, w, name="l.png"):
    """An 8-bit straight sRGB PNG with soft edges, read back as the renderer reads layers."""
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    d = np.hypot((xx - w / 2) / (0.4 * w), (yy - h / 2) / (0.4 * h))
    img = np.zeros((h, w, 4), np.uint8)
    img[..., :3] = rng.integers(0, 256, (h, w, 3))
    img[..., 3] = np.round(np.clip((1.0 - d) * 6.0, 0.0, 1.0) * 255)
    img[img[..., 3] == 0] = 0
    write_image(tmp_path / name, img, unassociated=True)
    return read_image(tmp_path / name)


def test_an_8bit_layer_round_trips_exactly_and_others_are_refused(tmp_path):
    rng = np.random.default_rng(5)
    tex = png_layer(tmp_path, rng, 24, 30)
    lut, filled = new_lut8()
    codes = srgb8_texels(tex, lut, filled)
    assert codes is not None and codes.dtype == np.uint8
    a = codes[..., 3].astype(np.int64)
    decoded = np.concatenate([lut[(a[..., None] << 8) + codes[..., :3]], lut[LUT8_ALPHA + a][..., None]], -1)
    assert np.array_equal(decoded.view(np.uint32), tex.view(np.uint32))        # bit for bit
    # One texel one ulp off a value other texels of the same codes have: two floats for one code.
    opaque = np.argwhere(tex[..., 3] == 1.0)
    reds = tex[opaque[:, 0], opaque[:, 1], 0]
    vals, counts = np.unique(reds, return_counts=True)
    i, j = opaque[np.flatnonzero(reds == vals[np.argmax(counts)])[0]]
    assert counts.max() > 1
    nudged = tex.copy()
    nudged[i, j, 0] = np.nextafter(nudged[i, j, 0], np.float32(1))
    assert srgb8_texels(nudged, *new_lut8()) is None
    glow = tex.copy()
    glow[0, 0] = (0.1, 0, 0, 0)                                               # light at alpha 0
    assert srgb8_texels(glow, *new_lut8()) is None
    assert srgb8_texels(blob_texture(rng, 16, 16), *new_lut8()) is None        # float values


@pytest.mark.parametrize("item_px", [None, 1])
def test_8bit_texels_render_the_same_bits_as_float_texels(rt, tmp_path, item_px):
    rng = np.random.default_rng(7)
    scene = make_scene(64, 48, [(4, 3), (10, 6), (0, 0)], background=(0.1, 0.2, 0.3, 1.0))
    textures = [png_layer(tmp_path, rng, 36, 40, "a.png"), blob_texture(rng, 30, 44),
                png_layer(tmp_path, rng, 40, 50, "c.png")]
    meshes, verts = [], []
    for i, tex in enumerate(textures):
        rest, tris = grid_mesh(-1, -1, tex.shape[1] // 6 + 1, tex.shape[0] // 6 + 1, 6)
        meshes.append(plain_mesh(i, rest, tris))
        moved = rest + scene.layers[i].offset + rng.normal(0, 0.8, rest.shape)
        verts.append(moved)
    vd = upload(rt, np.concatenate(verts)[None])
    auto = make_rasterizer(rt, scene, textures, meshes, item_px=item_px)
    ref = make_rasterizer(rt, scene, textures, meshes, item_px=item_px, texture_precision="float")
    assert auto.atlas.layer_texels == ["srgb8", "float", "srgb8"]
    assert ref.atlas.layer_texels == ["float"] * 3
    assert auto.atlas.texture_bytes < ref.atlas.texture_bytes
    for enc in ("float", "srgb8"):
        a, b = auto.render(vd, 1, enc), ref.render(vd, 1, enc)
        assert np.array_equal(a.view(np.uint8), b.view(np.uint8)), enc
    assert np.array_equal(auto.render_bare("float").view(np.uint32), ref.render_bare("float").view(np.uint32))
    assert (auto.render(vd, 1, "float")[..., 3] > 0).all()                    # something was drawn
