"""16-bit layers kept as 16-bit texels on the device (ushort4 codes and two float64 tables, raster/raster.h
dt_texel16, decoded in double precision): every code pair decodes to the host reader's float32 texel bit for
bit, and frames are bit-identical to float4 texels of the reader's floats, in both work layouts and both
tile algorithms, at half the bytes."""

from __future__ import annotations

import numpy as np
import pytest

from dyntex_cl.device.arrays import data, empty, to_device
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.io.images import _convert, u16_decode_tables, u16_linear_alpha
from dyntex_cl.raster.atlas import build_atlas, decode_srgb16, texel_report
from dyntex_cl.raster.params import LUT16_ALPHA, raster_defines
from dyntex_cl.raster.rasterizer import Rasterizer

from test_raster import blob_texture, grid_mesh, make_rasterizer, make_scene, plain_mesh, png16_layer, upload
from test_raster_texels8 import png_layer

cl = pytest.importorskip("pyopencl")


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


class _Spec:
    """The parts of an OpenImageIO ImageSpec that ``_convert`` and ``u16_decode_tables`` read."""

    def __init__(self, nchannels, alpha_channel):
        self.nchannels, self.alpha_channel = nchannels, alpha_channel

    def get_string_attribute(self, name):
        return "srgb_rec709_scene" if name == "oiio:ColorSpace" else ""


def code_pairs(seed=3):
    """(colour codes, alpha codes): every colour code under 64 alpha codes (the ends, the halves, random),
    every alpha code under 16 colour codes, and 2^21 random pairs."""
    rng = np.random.default_rng(seed)
    every = np.arange(65536)
    alphas = np.unique(np.r_[0, 1, 2, 255, 256, 32767, 32768, 65534, 65535, rng.integers(0, 65536, 55)])
    colours = np.unique(np.r_[0, 1, 65535, rng.integers(0, 65536, 13)])
    c = np.concatenate([np.tile(every, len(alphas)), np.repeat(colours, 65536), rng.integers(0, 65536, 1 << 21)])
    a = np.concatenate([np.repeat(alphas, 65536), np.tile(every, len(colours)), rng.integers(0, 65536, 1 << 21)])
    c = np.where(a == 0, 0, c)                      # the reader stores colour code 0 under alpha code 0
    return c.astype(np.uint16), a.astype(np.uint16)


def convert_floats(c, a):
    """What ``_convert`` (the conversion every file takes) gives for 16-bit codes, float32 (n, 4)."""
    from dyntex_cl.io.images import _oiio_code_floats

    m = _oiio_code_floats(np.uint16).astype(np.float64)
    out = []
    for k in range(0, len(c), 1 << 20):
        pix = np.stack([m[c[k:k + (1 << 20)]]] * 3 + [m[a[k:k + (1 << 20)]]], axis=-1)[None]
        out.append(_convert(pix, _Spec(4, 3), False, False)[0])
    return np.concatenate(out)


def test_16bit_tables_against_convert_on_every_checked_pair():
    """Colour is separable: float32(linear[c] * alpha[a]) is ``_convert``'s texel for each pair checked."""
    c, a = code_pairs()
    linear, alpha = u16_linear_alpha()
    lut16 = np.concatenate([linear, alpha])
    host = decode_srgb16(np.stack([c, c, c, a], axis=-1), lut16)
    assert np.array_equal(host.view(np.uint32), convert_floats(c, a).view(np.uint32))
    assert u16_decode_tables(_Spec(4, 3), False) is not None
    assert u16_decode_tables(_Spec(3, -1), False) is not None               # opaque RGB: alpha code 65535
    assert u16_decode_tables(_Spec(2, 1), False) is not None                # grey + alpha
    assert u16_decode_tables(_Spec(4, 3), True) is None                     # associated alpha: floats


def test_the_kernel_decodes_every_checked_pair_as_the_host(rt):
    """dt_texel16 (double precision on the device) against the host decode, bit for bit, on
    ``code_pairs``: 4.2M colour codes under 64 alpha codes, 1M alpha codes, 2M random pairs."""
    if not rt.has_fp64:
        pytest.skip("the device has no double precision: 16-bit layers are stored as floats")
    from dyntex_cl.device.runtime import DEVICE_DIR, KERNEL_DIR

    c, a = code_pairs()
    rng = np.random.default_rng(4)
    # Three colour channels per texel: the pair's code, and two others under the same alpha code.
    others = np.where(a[:, None] == 0, 0, rng.integers(0, 65536, (len(c), 2))).astype(np.uint16)
    codes = np.ascontiguousarray(np.column_stack([c, others, a]), np.uint16)
    linear, alpha = u16_linear_alpha()
    lut16 = np.concatenate([linear, alpha])
    src = ('#include "raster.h"\n'
           "__kernel void decode(__global const ushort4 *tex16, __global const double *lut16,\n"
           "                     __global float4 *out, int n) {\n"
           "    const int i = get_global_id(0);\n"
           "    if (i < n) out[i] = dt_texel16(tex16, lut16, i);\n}\n")
    defs = dict(rt.tunables.defines())
    defs.update(raster_defines(DT_TEX_FLOAT=1, DT_TEX16=1))
    opts = [f"-I{DEVICE_DIR}", f"-I{KERNEL_DIR / 'raster'}"] + [f"-D{k}={v}" for k, v in defs.items()]
    prg = cl.Program(rt.ctx, src).build(options=opts)
    out = empty(rt, (len(codes), 4), np.float32, fill=np.nan)
    n = len(codes)
    prg.decode(rt.queue, (-(-n // 256) * 256,), None, data(to_device(rt, codes, np.uint16)),
               data(to_device(rt, lut16, np.float64)), data(out), np.int32(n))
    got = out.get()
    want = decode_srgb16(codes, lut16)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    assert LUT16_ALPHA == 65536


@pytest.mark.parametrize("item_px", [None, 1])
@pytest.mark.parametrize("tile_algo", ["fragments", "spans"])
def test_16bit_texels_render_the_same_bits_as_float_texels(rt, tmp_path, item_px, tile_algo):
    """Deformed 16-bit layers (RGBA and opaque RGB) beside an 8-bit and a float one: float and 8-bit output
    and composite_bare bit-identical to float4 texels; a device without double precision (simulated)
    stores them as floats, the same frames again."""
    rng = np.random.default_rng(9)
    scene = make_scene(64, 48, [(4, 3), (10, 6), (0, 0), (20, 14)], background=(0.1, 0.2, 0.3, 1.0))
    r16 = png16_layer(tmp_path, rng, 36, 40, "a.png", hole=True)
    rgb16 = png16_layer(tmp_path, rng, 14, 18, "d.png", channels=3)
    textures = [r16.texels, blob_texture(rng, 30, 44), png_layer(tmp_path, rng, 40, 50, "c.png"), rgb16.texels]
    coded = [r16, None, None, rgb16]
    meshes, verts = [], []
    for i, tex in enumerate(textures):
        rest, tris = grid_mesh(-1, -1, tex.shape[1] // 6 + 1, tex.shape[0] // 6 + 1, 6)
        meshes.append(plain_mesh(i, rest, tris))
        verts.append(rest + scene.layers[i].offset + rng.normal(0, 0.8, rest.shape))
    vd = upload(rt, np.concatenate(verts)[None])
    kw = dict(item_px=item_px, tile_algo=tile_algo)
    auto = make_rasterizer(rt, scene, textures, meshes, coded=coded, **kw)
    ref = make_rasterizer(rt, scene, textures, meshes, texture_precision="float", **kw)
    assert auto.atlas.layer_texels == (["srgb16", "float", "srgb8", "srgb16"] if rt.has_fp64
                                       else ["float", "float", "srgb8", "float"])
    assert ref.atlas.layer_texels == ["float"] * 4
    no_fp64 = build_atlas(scene, textures, meshes, coded=coded, fp64=False)
    assert no_fp64.layer_texels == ["float", "float", "srgb8", "float"]
    converted = auto.atlas.without_srgb16()
    assert converted.layer_texels == no_fp64.layer_texels
    for i in range(4):                                   # the same texels per layer (packed in another order)
        (b1, w1, h1), (b2, w2, h2) = converted.tex_info[i, [0, 3, 4]], no_fp64.tex_info[i, [0, 3, 4]]
        if converted.layer_texels[i] == "float":
            assert np.array_equal(converted.texels[b1:b1 + w1 * h1].view(np.uint32),
                                  no_fp64.texels[b2:b2 + w2 * h2].view(np.uint32))
    others = [make_rasterizer(rt, scene, textures, meshes, coded=coded, **kw), Rasterizer(rt, scene, no_fp64, meshes, **kw)]
    for enc in ("float", "srgb8"):
        want = ref.render(vd, 1, enc)
        for ra in [auto] + others:
            assert np.array_equal(ra.render(vd, 1, enc).view(np.uint8), want.view(np.uint8)), enc
    assert np.array_equal(auto.render_bare("float").view(np.uint32), ref.render_bare("float").view(np.uint32))
    assert (auto.render(vd, 1, "float")[..., 3] > 0).any()


def test_16bit_layer_memory_and_report(rt, tmp_path):
    """8 bytes a 16-bit texel instead of float4's 16, and ``dyntex check``'s report says which layer is which."""
    rng = np.random.default_rng(2)
    r16 = png16_layer(tmp_path, rng, 120, 160, "a.png")
    scene = make_scene(160, 120, [(0, 0), (0, 0)])
    rest, tris = grid_mesh(-1, -1, 28, 22, 6)
    meshes = [plain_mesh(0, rest, tris), plain_mesh(1, rest, tris)]
    empty_tex = np.zeros((10, 10, 4), np.float32)
    textures = [r16.codes, empty_tex]
    a16 = build_atlas(scene, textures, meshes, coded=[r16, None], fp64=True)
    af = build_atlas(scene, [r16.texels, empty_tex], meshes, precision="float")
    assert a16.layer_texels == ["srgb16", "empty"] and af.layer_texels == ["float", "empty"]
    assert a16.texture_bytes * 2 == af.texture_bytes == 16 * af.texel_count
    assert a16.lut16.dtype == np.float64 and a16.lut16.shape == (2 * LUT16_ALPHA,)
    assert texel_report([r16, empty_tex]) == "srgb16 (ushort4, exact): [0]; empty: [1]"
    assert texel_report([r16, empty_tex], fp64=False) == "float (float4, exact): [0]; empty: [1]"
    assert texel_report([r16.texels, blob_texture(rng, 8, 8)]) == "float (float4, exact): [0-1]"
