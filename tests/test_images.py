"""Image I/O through OpenImageIO (dyntex_cl.io.images): colour and alpha handled on purpose.

Inside dyntex-cl an image is float32 premultiplied linear RGBA. The reference
below is plain float64 NumPy: decode the *straight* sRGB colour (IEC 61966-2-1),
then premultiply by alpha. Tolerances: OpenImageIO converts integers to float32
(relative error ~6e-8) and read_image returns float32, so 2e-6 absolute on
values in [0, 1] leaves a margin of ~10x.
"""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest

from dyntex_cl.errors import InputError
from dyntex_cl.io.images import encode_for_file, probe, read_image
from dyntex_cl.io.writer import write_image

TOL = 2e-6


def srgb_decode_ref(code):
    """IEC 61966-2-1 sRGB decoding, float64, written out independently of dyntex_cl.io.images."""
    c = np.asarray(code, np.float64)
    out = np.empty_like(c)
    low = c <= 0.04045
    out[low] = c[low] / 12.92
    out[~low] = ((c[~low] + 0.055) / 1.055) ** 2.4
    return out


def srgb_encode_ref(lin):
    lin = np.asarray(lin, np.float64)
    return np.where(lin <= 0.0031308, lin * 12.92, 1.055 * np.maximum(lin, 0) ** (1 / 2.4) - 0.055)


def premultiplied_ref(straight_srgb, alpha):
    """Reference of read_image for straight sRGB files: decode, then premultiply, in float64."""
    out = np.empty(straight_srgb.shape[:-1] + (4,))
    out[..., :3] = srgb_decode_ref(straight_srgb) * alpha[..., None]
    out[..., 3] = alpha
    return out


def _assert_close(got, ref, tol=TOL, what=""):
    assert got.shape == ref.shape, (got.shape, ref.shape)
    assert not np.isnan(got).any(), f"{what}: NaN in the result"
    err = float(np.max(np.abs(got.astype(np.float64) - ref)))
    assert err <= tol, f"{what}: max abs error {err:.3g} > tolerance {tol:.3g} (ratio {err / tol:.2f})"


def _raw(path, *, hint: bool, fmt=oiio.UINT8):
    """The pixels OpenImageIO hands over, with or without the oiio:UnassociatedAlpha hint."""
    config = oiio.ImageSpec()
    if hint:
        config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    pix = inp.read_image(format=fmt)
    inp.close()
    return np.asarray(pix).reshape(spec.height, spec.width, spec.nchannels), spec


@pytest.fixture
def rgba8():
    """Straight sRGB uint8 RGBA with every alpha edge case: 0, 1, mid values and 255."""
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, (6, 9, 4), dtype=np.uint8)
    img[0, :, 3] = [0, 1, 2, 64, 127, 128, 200, 254, 255]
    img[1, 0] = (10, 20, 30, 0)                  # transparent with colour: must come back (0, 0, 0, 0)
    img[1, 1] = (255, 255, 255, 1)
    return img


# --------------------------------------------------------------------------
# straight sRGB files: PNG and TIFF, 8 and 16 bit

@pytest.mark.parametrize("ext", ["png", "tif"])
def test_8bit_straight_srgb_round_trip(tmp_path, rgba8, ext):
    path = tmp_path / f"a.{ext}"
    write_image(path, rgba8, unassociated=True)
    stored, _ = _raw(path, hint=True)
    assert np.array_equal(stored, rgba8), "the file must hold exactly the bytes given"
    got = read_image(path)
    assert got.dtype == np.float32 and got.shape == (6, 9, 4)
    ref = premultiplied_ref(rgba8[..., :3] / 255.0, rgba8[..., 3] / 255.0)
    _assert_close(got, ref, what=f"8-bit {ext}")
    assert np.all(got[rgba8[..., 3] == 0] == 0.0)   # no colour where nothing is covered


@pytest.mark.parametrize("ext", ["png", "tif"])
def test_16bit_straight_srgb_round_trip(tmp_path, ext):
    rng = np.random.default_rng(11)
    img = rng.integers(0, 65536, (5, 7, 4), dtype=np.uint16)
    img[0, :, 3] = [0, 1, 257, 32768, 40000, 65534, 65535]
    path = tmp_path / f"a16.{ext}"
    write_image(path, img, unassociated=True)
    stored, spec = _raw(path, hint=True, fmt=oiio.UINT16)
    assert spec.format.basetype == oiio.UINT16
    assert np.array_equal(stored, img)
    got = read_image(path)
    ref = premultiplied_ref(img[..., :3] / 65535.0, img[..., 3] / 65535.0)
    _assert_close(got, ref, what=f"16-bit {ext}")


def test_grey_and_rgb_without_alpha_are_opaque(tmp_path, rgba8):
    grey, rgb = rgba8[..., :1], rgba8[..., :3]
    write_image(tmp_path / "g.png", grey, unassociated=True)
    write_image(tmp_path / "rgb.png", rgb, unassociated=True)
    write_image(tmp_path / "rgb.tif", rgb, unassociated=True)
    one = np.ones(grey.shape[:2])
    _assert_close(read_image(tmp_path / "g.png"), premultiplied_ref(np.repeat(grey / 255.0, 3, axis=-1), one),
                  what="grey")
    for name in ("rgb.png", "rgb.tif"):
        _assert_close(read_image(tmp_path / name), premultiplied_ref(rgb / 255.0, one), what=name)


def test_grey_with_alpha(tmp_path, rgba8):
    ga = rgba8[..., [0, 3]]
    write_image(tmp_path / "ga.png", ga, unassociated=True)
    ref = premultiplied_ref(np.repeat(ga[..., :1] / 255.0, 3, axis=-1), ga[..., 1] / 255.0)
    _assert_close(read_image(tmp_path / "ga.png"), ref, what="grey+alpha")


def test_probe_reads_the_header(tmp_path, rgba8):
    write_image(tmp_path / "a.png", rgba8, unassociated=True)
    assert probe(tmp_path / "a.png") == (9, 6, 4)


# --------------------------------------------------------------------------
# float EXR: premultiplied linear, exact

def test_float_exr_premultiplied_linear_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(3)
    img = rng.random((8, 5, 4), dtype=np.float32)
    img[..., :3] *= img[..., 3:] * 3.0            # premultiplied, with HDR colour up to 3
    img[0, 0] = (0.25, 0.5, 1.5, 0.0)             # additive light: colour over zero alpha is kept
    img[0, 1] = (0.0, 0.0, 0.0, 0.0)
    path = tmp_path / "a.exr"
    write_image(path, img, unassociated=False)
    got = read_image(path)
    assert got.dtype == np.float32
    assert np.array_equal(got, img), f"max difference {np.max(np.abs(got - img)):.3g}; expected an exact round trip"


def test_half_exr_round_trip_is_exact_in_half(tmp_path):
    img = (np.random.default_rng(5).random((4, 6, 4)) * [2, 2, 2, 1]).astype(np.float16)
    img[..., :3] *= img[..., 3:]
    write_image(tmp_path / "h.exr", img, unassociated=False)
    assert np.array_equal(read_image(tmp_path / "h.exr"), img.astype(np.float32))


def test_encode_for_float_formats_passes_premultiplied_through():
    img = np.random.default_rng(9).random((3, 4, 4)).astype(np.float32)
    out, unassociated = encode_for_file(img, "frame.0001.exr")
    assert out.dtype == np.float32 and unassociated is False and np.array_equal(out, img)


# --------------------------------------------------------------------------
# encode_for_file is the inverse of read_image for 8-bit files

@pytest.mark.parametrize("ext", ["png", "tif", "jpg"])
def test_encode_for_file_inverts_read_for_8bit(tmp_path, rgba8, ext):
    path = tmp_path / "a.png"
    write_image(path, rgba8, unassociated=True)
    premul = read_image(path)
    out, unassociated = encode_for_file(premul, f"out.{ext}")
    assert out.dtype == np.uint8 and unassociated is True
    a = rgba8[..., 3]
    assert np.array_equal(out[..., 3], a)
    # Before rounding, the colour is within 0.5/255 of the original code: float64 reference
    # of the encoder applied to read_image's float32 output.
    premul64 = premul.astype(np.float64)
    alpha = premul64[..., 3:]
    straight = np.where(alpha > 0, premul64[..., :3] / np.where(alpha > 0, alpha, 1), 0)
    code = srgb_encode_ref(np.clip(straight, 0, 1)) * 255.0
    seen = a > 0
    err = float(np.max(np.abs(code[seen] - rgba8[..., :3][seen])))
    assert err < 0.5, f"sRGB error {err:.4f} codes; tolerance 0.5 (ratio {err / 0.5:.3f})"
    assert np.array_equal(out[seen][:, :3], rgba8[seen][:, :3])
    assert np.all(out[~seen] == 0)                 # nothing covered: colour is not kept


def test_encode_for_file_clips_out_of_range_values():
    img = np.array([[[2.0, -0.5, 0.5, 1.0], [0.9, 0.9, 0.9, 0.5], [0.1, 0.1, 0.1, 1.5]]], np.float32)
    out, _ = encode_for_file(img, "x.png")
    assert out[0, 0].tolist() == [255, 0, round(srgb_encode_ref(0.5) * 255), 255]
    assert out[0, 1].tolist() == [255, 255, 255, 128]       # straight colour 1.8 clips to white
    assert out[0, 2, 3] == 255


# --------------------------------------------------------------------------
# associated alpha: what OpenImageIO does, checked on purpose

def test_oiio_premultiplies_png_on_read_without_the_hint(tmp_path, rgba8):
    """Why read_image sets oiio:UnassociatedAlpha: without it OIIO premultiplies the sRGB codes."""
    write_image(tmp_path / "a.png", rgba8, unassociated=True)
    plain, _ = _raw(tmp_path / "a.png", hint=False, fmt=oiio.FLOAT)
    hinted, spec = _raw(tmp_path / "a.png", hint=True, fmt=oiio.FLOAT)
    assert spec.get_int_attribute("oiio:UnassociatedAlpha", 0) == 1
    # OIIO premultiplies the 8-bit codes and rounds to a code, even when asked for floats:
    # colour at low alpha keeps only a few levels (one more reason to do it ourselves).
    ref = rgba8[..., :3] / 255.0 * (rgba8[..., 3:] / 255.0)
    _assert_close(plain[..., :3], ref, tol=0.5 / 255 + 1e-6, what="OIIO's own premultiplication")
    assert np.allclose(plain * 255.0, np.round(plain * 255.0), atol=1e-3), "OIIO no longer rounds to 8-bit codes"
    _assert_close(hinted, rgba8 / 255.0, tol=1e-6, what="hinted raw read")
    # Premultiplying the codes and then decoding is not the same as decoding then premultiplying:
    # the difference is why the order is ours to choose.
    wrong = srgb_decode_ref(plain[..., :3])
    right = read_image(tmp_path / "a.png")[..., :3]
    half = rgba8[..., 3] == 128
    assert np.max(np.abs(wrong[half] - right[half])) > 0.02


def test_oiio_unpremultiplies_png_on_write_unless_told_unassociated(tmp_path, rgba8):
    """write_image(unassociated=False) on straight 8-bit data lets OIIO divide by alpha."""
    write_image(tmp_path / "assoc.png", rgba8, unassociated=False)
    stored, _ = _raw(tmp_path / "assoc.png", hint=True)
    a = rgba8[..., 3:].astype(np.float64) / 255.0
    expect = np.where(a > 0, np.clip(np.round(rgba8[..., :3] / np.where(a > 0, a, 1)), 0, 255), rgba8[..., :3])
    diff = np.abs(stored[..., :3].astype(int) - expect)
    assert diff.max() <= 1, f"OIIO's un-premultiply on write differs by {diff.max()} codes"
    assert np.array_equal(stored[..., 3], rgba8[..., 3])


def test_associated_srgb_tiff_is_unpremultiplied_before_decoding(tmp_path, rgba8):
    """An 8-bit TIFF that stores associated alpha (as painting tools write it) with sRGB codes."""
    a = rgba8[..., 3:].astype(np.float64) / 255.0
    straight = rgba8[..., :3] / 255.0
    assoc = rgba8.copy()
    assoc[..., :3] = np.round(straight * a * 255.0)
    path = tmp_path / "assoc.tif"
    spec = oiio.ImageSpec(assoc.shape[1], assoc.shape[0], 4, oiio.UINT8)
    spec.alpha_channel = 3                          # no UnassociatedAlpha: TIFF ExtraSamples = associated
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec) and out.write_image(assoc)
    out.close()
    stored, rspec = _raw(path, hint=True)
    assert np.array_equal(stored, assoc) and rspec.get_int_attribute("oiio:UnassociatedAlpha", 0) == 0
    got = read_image(path)
    codes = assoc[..., :3] / 255.0
    un = np.where(a > 0, np.clip(codes / np.where(a > 0, a, 1), 0, 1), 0)
    ref = premultiplied_ref(un, a[..., 0])
    _assert_close(got, ref, what="associated sRGB TIFF")


def test_exr_is_associated_whatever_the_hint(tmp_path):
    img = np.array([[[0.3, 0.2, 0.1, 0.5], [0.6, 0.0, 0.0, 0.0]]], np.float32)
    write_image(tmp_path / "a.exr", img, unassociated=False)
    hinted, spec = _raw(tmp_path / "a.exr", hint=True, fmt=oiio.FLOAT)
    assert spec.get_int_attribute("oiio:UnassociatedAlpha", 0) == 0
    assert np.array_equal(hinted, img)


# --------------------------------------------------------------------------
# subimages and bad files

def test_subimage_by_index(tmp_path):
    path = tmp_path / "multi.tif"
    specs = [oiio.ImageSpec(4, 2, 4, oiio.UINT8), oiio.ImageSpec(3, 5, 4, oiio.UINT8)]
    for s in specs:
        s.alpha_channel = 3
        s.attribute("oiio:UnassociatedAlpha", 1)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), specs)
    out.write_image(np.full((2, 4, 4), 100, np.uint8))
    assert out.open(str(path), specs[1], "AppendSubimage")
    out.write_image(np.full((5, 3, 4), 200, np.uint8))
    out.close()
    assert read_image(path).shape == (2, 4, 4) and read_image(path, "0").shape == (2, 4, 4)
    second = read_image(path, "1")
    assert second.shape == (5, 3, 4)
    _assert_close(second, premultiplied_ref(np.full((5, 3, 3), 200 / 255.0), np.full((5, 3), 200 / 255.0)))
    assert probe(path, "1") == (3, 5, 4)
    with pytest.raises(InputError, match=r"has no subimage '2' \(it has 2: 0 to 1\)"):
        read_image(path, "2")
    with pytest.raises(InputError, match="has no subimage 'leaves'"):
        probe(path, "leaves")


@pytest.mark.parametrize("make, fragment", [
    (lambda p: None, "image file not found"),
    (lambda p: p.mkdir(), "is a folder"),
    (lambda p: p.write_text("plain text"), "cannot read image"),
    (lambda p: p.write_bytes(b""), "cannot read image"),
])
def test_bad_files_are_input_errors(tmp_path, make, fragment):
    path = tmp_path / "bad.png"
    make(path)
    for fn in (probe, read_image):
        with pytest.raises(InputError, match=fragment):
            fn(path)


def test_write_to_an_unknown_format_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="no image format"):
        write_image(tmp_path / "a.nosuchformat", np.zeros((2, 2, 4), np.uint8), unassociated=True)


def _every_code_pair(channels: int) -> np.ndarray:
    """A 256 x 257 image holding every (colour code, alpha code) pair, odd width (SIMD tails)."""
    c, a = np.meshgrid(np.arange(257) % 256, np.arange(256))
    if channels == 1:
        return c[..., None].astype(np.uint8)
    if channels == 2:
        return np.stack([c, a], axis=-1).astype(np.uint8)
    rgb = np.stack([c, (c * 7 + 3) % 256, 255 - c], axis=-1)
    return (rgb if channels == 3 else np.concatenate([rgb, a[..., None]], axis=-1)).astype(np.uint8)


def _coded_equals_float_path(images, monkeypatch, path, table_maker: str, channels: int, px, top: float):
    """Read ``path`` by its codes and again with ``table_maker`` refusing (the float path): the same texels
    bit for bit, the same box, codes 0 exactly where a texel is empty, and (RGBA) the float64 reference
    within the reader's float32 rounding. Returns the coded read."""
    fast = images.read_image_texels(path)
    assert fast.codes is not None
    with monkeypatch.context() as m:
        m.setattr(images, table_maker, lambda spec, associated: None)
        slow = images.read_image_texels(path)
    assert slow.codes is None
    assert fast.box == slow.box
    assert np.array_equal(fast.texels.view(np.uint32), slow.texels.view(np.uint32))
    assert np.array_equal((fast.codes != 0).any(axis=-1), (slow.texels != 0).any(axis=-1))
    if channels == 4:
        ref = premultiplied_ref(px[..., :3] / top, px[..., 3] / top)
        np.testing.assert_allclose(fast.texels, ref, atol=TOL)
    return fast


@pytest.mark.parametrize("ext,channels", [(".png", 4), (".png", 2), (".png", 3), (".png", 1), (".tif", 4),
                                          (".tga", 4)])
def test_8bit_files_decode_by_table_exactly_as_the_float_path(tmp_path, monkeypatch, ext, channels):
    """Issue 11: an 8-bit sRGB file is read as codes and decoded by a table made by the float path's own
    conversion; every (colour, alpha) code pair gives the float path's texel bit for bit, the same box,
    and codes that are 0 exactly where the texel is empty (colour codes zeroed under alpha 0)."""
    from dyntex_cl.io import images

    px = _every_code_pair(channels)
    rng = np.random.default_rng(channels)
    px = np.concatenate([px, rng.integers(0, 256, (37,) + px.shape[1:], dtype=np.uint8)], axis=0)
    path = tmp_path / f"all{ext}"
    write_image(path, px, unassociated=True)
    fast = _coded_equals_float_path(images, monkeypatch, path, "u8_decode_tables", channels, px, 255.0)
    assert fast.tables is not None


def test_8bit_table_is_not_used_where_it_cannot_be_exact(tmp_path):
    """Associated-alpha sRGB TIFF (colour divided by alpha before decoding) keeps the float path: no codes;
    a 16-bit file is read as 16-bit codes, never through the 8-bit table."""
    from dyntex_cl.io import images

    px16 = (np.arange(4 * 5 * 4).reshape(4, 5, 4) * 997 % 65536).astype(np.uint16)
    write_image(tmp_path / "a.png", px16, unassociated=True)
    read16 = images.read_image_texels(tmp_path / "a.png")
    assert read16.codes.dtype == np.uint16 and isinstance(read16.tables, images.U16Tables)
    spec = oiio.ImageSpec(8, 8, 4, oiio.UINT8)
    spec.attribute("oiio:ColorSpace", "sRGB")
    assert images.u8_decode_tables(spec, associated=True) is None
    assert images.u8_decode_tables(spec, associated=False) is not None


def _every_16bit_code(channels: int) -> np.ndarray:
    """A 256 x 256 x 5 image (five bands, stacked) holding every 16-bit colour code under alpha codes
    0, 1, 257, 40000 and 65535, the other channels' codes random; then random pairs."""
    rng = np.random.default_rng(channels)
    c = np.arange(65536).reshape(256, 256)
    bands = []
    for a in (0, 1, 257, 40000, 65535):
        rgb = np.stack([c, rng.integers(0, 65536, c.shape), rng.integers(0, 65536, c.shape)], axis=-1)
        bands.append(np.concatenate([rgb, np.full(c.shape + (1,), a)], axis=-1))
    bands.append(rng.integers(0, 65536, (64, 256, 4)))
    px = np.concatenate(bands).astype(np.uint16)
    return np.ascontiguousarray({1: px[..., :1], 2: px[..., [0, 3]], 3: px[..., :3], 4: px}[channels])


@pytest.mark.parametrize("ext,channels", [(".png", 4), (".png", 2), (".png", 3), (".png", 1), (".tif", 4)])
def test_16bit_files_decode_by_tables_exactly_as_the_float_path(tmp_path, monkeypatch, ext, channels):
    """A 16-bit sRGB straight-alpha file is read as its 16-bit codes and decoded by two float64 tables
    (float32(linear[c] * alpha[a])); every colour code under several alpha codes, and random pairs, give
    the float path's texel bit for bit, the same box, and codes 0 exactly where the texel is empty."""
    from dyntex_cl.io import images

    px = _every_16bit_code(channels)
    path = tmp_path / f"all{ext}"
    write_image(path, px, unassociated=True)
    fast = _coded_equals_float_path(images, monkeypatch, path, "u16_decode_tables", channels, px, 65535.0)
    assert fast.bits == 16 and isinstance(fast.tables, images.U16Tables)
    assert fast.codes.nbytes == 8 * px.shape[0] * px.shape[1]           # half float32 texels' bytes


def test_16bit_tables_refuse_what_they_cannot_decode_exactly(tmp_path):
    """Associated alpha (an associated TIFF), a linear colour space: floats, no codes."""
    from dyntex_cl.io import images

    spec = oiio.ImageSpec(8, 8, 4, oiio.UINT16)
    spec.attribute("oiio:ColorSpace", "sRGB")
    assert images.u16_decode_tables(spec, associated=True) is None
    assert images.u16_decode_tables(spec, associated=False) is not None
    spec.attribute("oiio:ColorSpace", "lin_rec709_scene")
    assert images.u16_decode_tables(spec, associated=False) is None
