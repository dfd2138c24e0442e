"""Image input and output through OpenImageIO, with colour and alpha handled on purpose.

Inside dyntex-cl every image is float32 RGBA, **premultiplied, linear light**.

Reading: OpenImageIO premultiplies PNG/TIFF/PSD pixels on read unless
``oiio:UnassociatedAlpha`` is set. We always set it, so that we get the
values stored in the file, and then do the conversion ourselves in the
right order: decode sRGB on the *straight* colour, then premultiply in
linear light. Files that store associated alpha (EXR, associated TIFF) are
un-premultiplied first only when they are sRGB-encoded.

Writing: 8-bit and 16-bit integer formats get straight sRGB-encoded colour
and ``oiio:UnassociatedAlpha = 1`` (so OpenImageIO does not divide by alpha
again); float formats (EXR) get premultiplied linear values.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..color import encode_srgb8, linear_to_srgb, srgb_to_linear  # noqa: F401  (re-exported)
from ..errors import InputError

FLOAT_FORMATS = {".exr", ".hdr", ".pfm"}


def _oiio():
    import OpenImageIO as oiio

    return oiio


PATH_MAX_BYTES = 4095     # Linux PATH_MAX less its NUL; NAME_MAX is 255 bytes per component


def short_path(path, limit: int = 120) -> str:
    """``path`` for a message: a 5,000-character path would bury the message."""
    s = str(path)
    return s if len(s) <= limit else f"{s[:limit // 2]}...{s[-limit // 2:]} ({len(s):,} characters)"


def check_input_file(path, what: str = "image file") -> Path:
    """Refuse, with an InputError, a path that cannot name a readable regular file, before opening it.

    A NUL byte, an over-long path or name, a symlink loop, a missing file, a folder, and anything that
    is not a regular file: a FIFO or a device would block the reader forever, a socket cannot be read.
    """
    s = str(path)
    if "\0" in s:
        raise InputError(f"{what} path {short_path(s)!r} holds a NUL character; expected a file path")
    raw = os.fsencode(s)
    if len(raw) > PATH_MAX_BYTES or any(len(part) > 255 for part in raw.split(b"/")):
        raise InputError(f"{what} path {short_path(s)} is too long ({len(raw):,} bytes); expected at most "
                         f"{PATH_MAX_BYTES} bytes, and at most 255 per file or folder name")
    try:
        st = os.stat(s)
    except FileNotFoundError:
        raise InputError(f"{what} not found: {short_path(s)}") from None
    except OSError as exc:                      # ELOOP (a symlink loop), ENOTDIR, EACCES...
        raise InputError(f"{what} {short_path(s)}: cannot be opened: {exc.strerror}") from None
    import stat

    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"is a folder, expected an {what}: {short_path(s)}")
    if not stat.S_ISREG(st.st_mode):
        kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode)
                else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "not a regular file")
        raise InputError(f"{what} {short_path(s)} is {kind}; expected a regular file")
    if not os.access(s, os.R_OK):
        raise InputError(f"{what} is not readable: {short_path(s)}")
    return Path(s)


def _open(path: Path, subimage: str | None):
    """Open ``path`` (at ``subimage``: an index, or a layer name) with unassociated alpha kept."""
    oiio = _oiio()
    path = check_input_file(path)
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise InputError(f"cannot read image {path}: {oiio.geterror() or 'unknown format'}")
    if subimage is not None:
        index = None
        if subimage.isdigit():
            index = int(subimage)
        else:
            k = 0
            while inp.seek_subimage(k, 0):
                name = inp.spec().get_string_attribute("oiio:subimagename") or inp.spec().get_string_attribute("name")
                if name == subimage:
                    index = k
                    break
                k += 1
        if index is None or not inp.seek_subimage(index, 0):
            count = 0
            while inp.seek_subimage(count, 0):
                count += 1
            inp.close()
            raise InputError(f"image {path} has no subimage '{subimage}' (it has {count}: 0 to {count - 1})")
    return inp


def probe(path: Path, subimage: str | None = None):
    """(width, height, channels) of an image that OpenImageIO reads, from its header only.

    A layer of any layered file, OpenRaster included: :func:`dyntex_cl.io.layered.probe_layer`.
    """
    inp = _open(path, subimage)
    spec = inp.spec()
    inp.close()
    if spec.width <= 0 or spec.height <= 0:
        raise InputError(f"image {path} is {spec.width}x{spec.height}; expected at least 1x1 pixels")
    return spec.width, spec.height, spec.nchannels


def _is_srgb(spec, is_float: bool) -> bool:
    cs = (spec.get_string_attribute("oiio:ColorSpace") or "").lower()
    if "srgb" in cs or cs in ("rec709", "g22_rec709", "gamma22"):
        return True
    if "lin" in cs or "scene_linear" in cs or "acescg" in cs:
        return False
    return not is_float  # 8/16-bit files are sRGB unless they say otherwise


READ_BAND_BYTES = 32 << 20   # float32 scanlines read at once: a band, never the whole file in float64


def read_image(path, subimage: str | None = None) -> np.ndarray:
    """An image file (or one subimage) as float32 (H, W, 4) premultiplied linear RGBA, as stored.

    A scene layer (a PSD layer with its opacity, an OpenRaster layer) is read by
    :func:`dyntex_cl.io.layered.read_layer`, which calls this module and not the other way round.
    """
    return read_image_texels(path, subimage).texels


class ImageTexels:
    """What :func:`read_image_texels` reads.

    Attributes
    ----------
    texels : ndarray (H, W, 4) float32
        Premultiplied linear RGBA (for an 8-bit file decoded from ``codes`` on first use).
    box : tuple or None
        ``(x0, y0, x1, y1)`` (exclusive ends) of the texels that are not +0.0 bit for bit; None if none.
    codes : ndarray (H, W, 4) uint8 or uint16, or None
        For an 8-bit or 16-bit sRGB straight-alpha file: the straight colour codes and the alpha code of
        each texel (colour codes 0 where the alpha code is 0, so a texel is visible exactly when a code
        is not 0), such that ``texels`` is the decode of them by ``tables`` bit for bit. None for every
        other file.
    tables : U8Tables, U16Tables or None
        The decode of ``codes`` (:func:`u8_decode_tables`, :func:`u16_decode_tables`).
    """

    def __init__(self, texels, box, codes=None, tables=None):
        self._texels, self.box, self.codes, self.tables = texels, box, codes, tables

    @property
    def texels(self) -> np.ndarray:
        if self._texels is None:
            decode = decode_u16 if isinstance(self.tables, U16Tables) else decode_u8
            self._texels = decode(self.codes, self.tables, self.box)
        return self._texels

    @property
    def bits(self) -> int:
        """8 or 16 for a file read as its codes, else 0."""
        return 0 if self.codes is None else 8 * self.codes.dtype.itemsize


def decode_u8(codes: np.ndarray, tables, box) -> np.ndarray:
    """Float32 premultiplied linear RGBA of 8-bit ``codes`` by ``tables`` (:func:`u8_decode_tables`), zero
    outside ``box``."""
    out = np.zeros(codes.shape, np.float32)
    if box is not None:
        x0, y0, x1, y1 = box
        c = codes[y0:y1, x0:x1]
        key = np.left_shift(c[..., 3:], 8, dtype=np.uint16) | c[..., :3]
        out[y0:y1, x0:x1, :3] = tables.colour[key]
        out[y0:y1, x0:x1, 3] = tables.alpha[c[..., 3]]
    return out


def decode_u16(codes: np.ndarray, tables, box) -> np.ndarray:
    """Float32 premultiplied linear RGBA of 16-bit ``codes`` by ``tables`` (:func:`u16_decode_tables`):
    colour ``float32(linear[c] * alpha[a])``, alpha ``float32(alpha[a])`` (float64 products), zero outside
    ``box``."""
    out = np.zeros(codes.shape, np.float32)
    if box is not None:
        x0, y0, x1, y1 = box
        c = codes[y0:y1, x0:x1]
        a = tables.alpha[c[..., 3]]
        out[y0:y1, x0:x1, :3] = tables.linear[c[..., :3]] * a[..., None]
        out[y0:y1, x0:x1, 3] = a
    return out


def read_image_box(path, subimage: str | None = None, *, opacity_of=None) -> tuple:
    """:func:`read_image_texels` as ``(texels, box)``."""
    read = read_image_texels(path, subimage, opacity_of=opacity_of)
    return read.texels, read.box


def read_image_texels(path, subimage: str | None = None, *, opacity_of=None) -> ImageTexels:
    """Read an image as float32 (H, W, 4) premultiplied linear RGBA, its box of texels that are not +0.0,
    and, for an 8-bit sRGB file, its 8-bit codes.

    Grey, grey+alpha and RGB inputs are expanded; missing alpha means opaque.
    ``opacity_of(index)``, when given, is the opacity (0..1) to multiply into
    subimage ``index > 0``: :mod:`dyntex_cl.io.layered` passes a PSD layer's, which
    OpenImageIO does not apply.

    An 8-bit sRGB file (PNG, TIFF, ...) is read as its codes and decoded by a table
    (:func:`u8_decode_tables`) made by the very conversion every other file takes, applied to every
    pair of codes: the same float32 texels bit for bit, without a ``pow`` per texel.

    Scanline files are read in bands of ``READ_BAND_BYTES`` (a bounded peak memory): each band
    is converted on its own (every conversion is per texel, so the values are
    those of a whole-file read) and only its box of non-zero texels is stored
    into an array that starts as untouched zero pages. A huge, mostly
    transparent layer therefore costs host memory for its painted box only.
    Non-finite texels (NaN, inf in a float file) are refused.
    """
    oiio = _oiio()
    path = Path(path)
    inp = _open(path, subimage)
    index = inp.current_subimage()
    spec = inp.spec()
    if spec.width <= 0 or spec.height <= 0:
        inp.close()
        raise InputError(f"image {path} is {spec.width}x{spec.height}; expected at least 1x1 pixels")
    is_float = spec.format.basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)
    associated = not bool(spec.get_int_attribute("oiio:UnassociatedAlpha", 0))
    opacity = None
    if opacity_of is not None and index > 0:
        opacity = np.float32(opacity_of(index))
    tables = None
    if opacity is None or opacity == 1.0:
        if spec.format.basetype == oiio.UINT8:
            tables = u8_decode_tables(spec, associated)
        elif spec.format.basetype == oiio.UINT16:
            tables = u16_decode_tables(spec, associated)
    W, H, nch = spec.width, spec.height, spec.nchannels
    # np.zeros maps zero pages lazily: rows and columns never written cost no memory
    out = np.zeros((H, W, 4), np.float32) if tables is None else None
    code_type = np.uint16 if isinstance(tables, U16Tables) else np.uint8
    codes = np.zeros((H, W, 4), code_type) if tables is not None else None
    fmt = oiio.FLOAT if tables is None else oiio.UINT16 if code_type is np.uint16 else oiio.UINT8
    bad = 0
    box = None
    try:
        if spec.tile_width > 0:
            bands = [(0, H, inp.read_image(subimage=index, miplevel=0, chbegin=0, chend=nch, format=fmt))]
        else:
            rows = max(1, READ_BAND_BYTES // max(1, W * nch * 4))
            bands = ((y0, min(y0 + rows, H), None) for y0 in range(0, H, rows))
        for y0, y1, pix in bands:
            if pix is None and spec.tile_width <= 0:
                pix = inp.read_scanlines(index, 0, spec.y + y0, spec.y + y1, spec.z, 0, nch, fmt)
            if pix is None:
                why = (inp.geterror() or oiio.geterror()).strip() or "the file is truncated or corrupt"
                raise InputError(f"cannot read the pixels of {path}: {why}")
            if tables is not None:
                b = _store_codes(codes, y0, np.asarray(pix, code_type).reshape(y1 - y0, W, nch), tables)
            else:
                pix = np.asarray(pix, dtype=np.float64).reshape(y1 - y0, W, nch)
                finite = np.isfinite(pix).all(axis=-1)
                if not finite.all():
                    bad += int(finite.size - np.count_nonzero(finite))
                    continue
                band = _convert(pix, spec, is_float, associated)
                if opacity is not None:
                    band *= opacity
                b = _store_box(out, y0, band)
            if b is not None:
                box = b if box is None else (min(box[0], b[0]), min(box[1], b[1]), max(box[2], b[2]),
                                             max(box[3], b[3]))
    finally:
        inp.close()
    if bad:
        raise InputError(f"image {path} has {bad:,} texel(s) that are not finite (NaN or infinite); "
                         "expected finite colour and alpha values")
    return ImageTexels(out, box, codes, tables)


@dataclass(frozen=True)
class U8Tables:
    """The exact decode of an 8-bit file's codes (:func:`u8_decode_tables`).

    ``colour[(a << 8) + c]``: the premultiplied linear colour of colour code ``c`` under alpha code ``a``;
    ``alpha[a]``: the alpha. ``colour_ch``: the file's channels giving red, green and blue (a grey file
    repeats its one channel); ``alpha_ch``: its alpha channel, or -1 (opaque, code 255).
    """

    colour: np.ndarray
    alpha: np.ndarray
    colour_ch: tuple
    alpha_ch: int


_U8_TABLES: dict = {}


def _oiio_code_floats(dtype) -> np.ndarray:
    """The float32 OpenImageIO gives for each code of ``dtype`` (uint8 or uint16) when asked for floats
    (its own conversion, as ``read_scanlines(..., FLOAT)`` applies it)."""
    oiio = _oiio()
    n = np.iinfo(dtype).max + 1
    buf = oiio.ImageBuf(oiio.ImageSpec(n, 1, 1, oiio.UINT8 if dtype == np.uint8 else oiio.UINT16))
    buf.set_pixels(oiio.ROI(), np.arange(n, dtype=dtype).reshape(1, n, 1))
    return np.asarray(buf.get_pixels(oiio.FLOAT), np.float32).reshape(n)


def _alpha_channel(spec) -> int:
    """The alpha channel :func:`_convert` reads: the file's, else the last of 2 or 4 channels, else -1."""
    alpha_ch = spec.alpha_channel
    if alpha_ch < 0 and spec.nchannels in (2, 4):
        alpha_ch = spec.nchannels - 1
    return alpha_ch


def _coded_layout(spec, associated: bool):
    """``(alpha_ch, colour_ch)`` of a file whose codes can be decoded by tables, else None: sRGB,
    straight alpha (or none), one colour channel (repeated as grey) or three."""
    nch, alpha_ch = spec.nchannels, _alpha_channel(spec)
    if not _is_srgb(spec, False) or (associated and alpha_ch >= 0) or nch < 1:
        return None
    colour_ch = tuple(c for c in range(nch) if c != alpha_ch)[:3]
    if len(colour_ch) == 2:
        return None                                  # the third colour channel is a zero, not a code
    return alpha_ch, colour_ch * 3 if len(colour_ch) == 1 else colour_ch


def u8_decode_tables(spec, associated: bool) -> U8Tables | None:
    """Tables decoding the codes of an 8-bit file with ``spec`` exactly as :func:`_convert` does its floats.

    :func:`_convert` is applied, per texel, to a synthetic band holding every (colour code, alpha code)
    pair, each code as the float OpenImageIO reads it; the decode of any texel is then a look-up, equal
    bit for bit to converting that texel's floats. None when the conversion does not fit a table of
    colour codes per alpha code: a file that is not sRGB, associated sRGB alpha (colour is divided by
    alpha before decoding), more than 2 colour channels kept apart, or a texel whose colour or alpha
    is -0.0 or whose zero alpha carries colour (an empty texel must decode to +0.0 everywhere).
    """
    layout = _coded_layout(spec, associated)
    if layout is None:
        return None
    (alpha_ch, colour_ch), nch = layout, spec.nchannels
    key = (nch, alpha_ch, colour_ch)
    if key not in _U8_TABLES:
        m = _oiio_code_floats(np.uint8).astype(np.float64)
        pix = np.zeros((256, 256, nch), np.float64)     # rows: alpha code, columns: colour code
        for ch in set(colour_ch):
            pix[..., ch] = m[None, :]
        if alpha_ch >= 0:
            pix[..., alpha_ch] = m[:, None]
        conv = _convert(pix, spec, False, associated)
        colour, alpha = conv[..., 0], conv[:, 0, 3]
        ok = all(np.array_equal(colour.view(np.uint32), conv[..., k].view(np.uint32)) for k in (1, 2))
        ok = ok and bool(np.all(conv[..., 3].view(np.uint32) == alpha.view(np.uint32)[:, None]))
        ok = ok and not np.any(np.signbit(conv))
        if alpha_ch < 0:               # opaque: alpha code 255 (alpha 1) for every texel, the other rows unused
            ok = ok and bool(np.all(alpha == 1.0))
            colour, alpha = np.zeros_like(colour), np.zeros_like(alpha)
            colour[255], alpha[255] = conv[0, :, 0], 1.0
        else:
            ok = ok and bool(np.all(colour[0].view(np.uint32) == 0)) and alpha[0] == 0.0
            ok = ok and bool(np.all(alpha[1:] > 0))
        _U8_TABLES[key] = U8Tables(np.ascontiguousarray(colour.reshape(-1)), np.ascontiguousarray(alpha),
                                   colour_ch, alpha_ch) if ok else None
    return _U8_TABLES[key]


def _store_codes(codes: np.ndarray, y0: int, pix: np.ndarray, tables):
    """Store a band of 8-bit or 16-bit texels (rows, W, C) as RGBA codes; return its box of non-empty texels.

    A texel is empty (+0.0 in every channel once decoded, :func:`u8_decode_tables` and
    :func:`u16_decode_tables` make sure) exactly when its alpha code is 0; its colour codes are stored
    as 0. A file without alpha gets the opaque code (255 or 65535).
    """
    if tables.alpha_ch >= 0:
        b = _box(pix[..., tables.alpha_ch] != 0, y0)
    else:
        b = (0, y0, pix.shape[1], y0 + pix.shape[0])
    if b is None:
        return None
    x0, ya, x1, yb = b
    sub = pix[ya - y0:yb - y0, x0:x1]
    dst = codes[ya:yb, x0:x1]
    dst[..., 3] = np.iinfo(codes.dtype).max if tables.alpha_ch < 0 else sub[..., tables.alpha_ch]
    visible = dst[..., 3:] != 0
    for k, ch in enumerate(tables.colour_ch):
        np.multiply(sub[..., ch], visible[..., 0], out=dst[..., k])
    return b


@dataclass(frozen=True)
class U16Tables:
    """The exact decode of a 16-bit sRGB straight-alpha file's codes (:func:`u16_decode_tables`).

    Colour is separable: colour code ``c`` under alpha code ``a`` decodes to ``float32(linear[c] *
    alpha[a])`` (a float64 product rounded once), alpha to ``float32(alpha[a])``. ``linear`` (65,536,)
    float64 is the sRGB decode of each code's float, ``alpha`` (65,536,) float64 each code's float
    clipped to [0, 1]; ``colour_ch`` / ``alpha_ch`` as :class:`U8Tables` (opaque: alpha code 65535).
    """

    linear: np.ndarray
    alpha: np.ndarray
    colour_ch: tuple
    alpha_ch: int


_U16_TABLES: dict = {}
U16_CHECK_ALPHAS = (0, 1, 257, 32768, 65534, 65535)   # a few: tests/test_raster_texels16.py checks 64


def u16_linear_alpha() -> tuple:
    """``(linear, alpha)`` float64 (65,536,) each: per 16-bit code, the sRGB decode of its OpenImageIO
    float (clipped to [0, 1]) and that float clipped to [0, 1], the very operations of :func:`_convert`."""
    if "linear" not in _U16_TABLES:
        m = _oiio_code_floats(np.uint16).astype(np.float64)
        alpha = np.clip(m, 0.0, 1.0)
        _U16_TABLES["linear"] = (np.ascontiguousarray(srgb_to_linear(np.clip(m, 0.0, 1.0)), np.float64), alpha)
    return _U16_TABLES["linear"]


def u16_decode_tables(spec, associated: bool, check_alphas=U16_CHECK_ALPHAS) -> U16Tables | None:
    """Tables decoding the codes of a 16-bit file with ``spec`` exactly as :func:`_convert` does its floats.

    Four billion code pairs do not fit a table of colours per alpha as the 8-bit one does; colour is
    separable instead (``_convert`` multiplies the float64 sRGB decode of the colour by the float64
    alpha, then rounds to float32 once), so two tables of 65,536 float64 values decode any texel with
    one product. That is checked here against :func:`_convert` itself on synthetic bands: every colour
    code under each alpha code of ``check_alphas``, and every alpha code under a spread of colour codes
    (tests/test_images.py checks more). None when the file is not sRGB, has associated alpha, keeps 2
    colour channels apart, or when any check fails (then the file is read as floats).
    """
    layout = _coded_layout(spec, associated)
    if layout is None:
        return None
    (alpha_ch, colour_ch), nch = layout, spec.nchannels
    key = (nch, alpha_ch, colour_ch, tuple(check_alphas))
    if key not in _U16_TABLES:
        linear, alpha = u16_linear_alpha()
        tables = U16Tables(linear, alpha, colour_ch, alpha_ch)
        ok = alpha[65535] == 1.0 and alpha[0] == 0.0 and bool(np.all(alpha[1:] > 0))
        ok = ok and bool(np.all(np.isfinite(linear))) and not np.any(np.signbit(linear))
        m = _oiio_code_floats(np.uint16).astype(np.float64)
        every = np.arange(65536)
        spread = np.unique(np.r_[0, 1, 65534, 65535, every[::16411]])
        a_codes = np.asarray(check_alphas if alpha_ch >= 0 else [65535])
        for a_set, c_set in ((a_codes, every), (every if alpha_ch >= 0 else a_codes, spread)):
            if not ok:
                break
            pix = np.zeros((len(a_set), len(c_set), nch), np.float64)   # rows: alpha code, columns: colour
            for ch in set(colour_ch):
                pix[..., ch] = m[c_set][None, :]
            if alpha_ch >= 0:
                pix[..., alpha_ch] = m[a_set][:, None]
            codes = np.zeros(pix.shape[:2] + (4,), np.uint16)
            codes[..., :3] = c_set[None, :, None]
            codes[..., 3] = a_set[:, None]
            codes[..., :3] *= (codes[..., 3:] != 0)
            want = _convert(pix, spec, False, associated)
            got = decode_u16(codes, tables, (0, 0, len(c_set), len(a_set)))
            ok = np.array_equal(want.view(np.uint32), got.view(np.uint32))
        _U16_TABLES[key] = tables if ok else None
    return _U16_TABLES[key]


def _box(nz: np.ndarray, y0: int):
    """(x0, y0, x1, y1) of the True entries of ``nz`` (rows from ``y0``), or None."""
    if not nz.any():
        return None
    r = np.flatnonzero(nz.any(axis=1))
    c = np.flatnonzero(nz.any(axis=0))
    return int(c[0]), y0 + int(r[0]), int(c[-1]) + 1, y0 + int(r[-1]) + 1


def _store_box(out: np.ndarray, y0: int, band: np.ndarray):
    """Copy the box of ``band``'s texels that are not bit-for-bit +0.0 into ``out`` at row ``y0``; return it.

    Not :func:`dyntex_cl.color.visible_texels`: this box is about storage, not drawing. ``out`` starts
    as +0.0, so a texel outside the box must be +0.0 bit for bit for the stored texture to equal a
    whole-file read; a -0.0 texel draws nothing but is kept.
    """
    b = _box(np.any(band.view(np.uint32) != 0, axis=-1), y0)            # -0.0 is kept as it is
    if b is not None:
        x0, ya, x1, yb = b
        out[ya:yb, x0:x1] = band[ya - y0:yb - y0, x0:x1]
    return b


def _convert(pix: np.ndarray, spec, is_float: bool, associated: bool) -> np.ndarray:
    """Texels of ``pix`` (rows, W, C) float64 as stored -> float32 (rows, W, 4) premultiplied linear RGBA."""
    nch = spec.nchannels
    alpha_ch = _alpha_channel(spec)
    colour = [c for c in range(nch) if c != alpha_ch][:3]
    rgb = pix[..., colour]
    if rgb.shape[-1] == 1:
        rgb = np.repeat(rgb, 3, axis=-1)
    elif rgb.shape[-1] == 2:
        rgb = np.concatenate([rgb, np.zeros_like(rgb[..., :1])], axis=-1)
    alpha = pix[..., alpha_ch] if alpha_ch >= 0 else np.ones(pix.shape[:2])
    alpha = np.clip(alpha, 0.0, 1.0)
    srgb = _is_srgb(spec, is_float)
    if srgb:
        if associated and alpha_ch >= 0:
            # sRGB-encoded associated alpha (rare): un-premultiply before decoding.
            safe = np.where(alpha > 0, alpha, 1.0)[..., None]
            rgb = np.where(alpha[..., None] > 0, rgb / safe, 0.0)
        rgb = srgb_to_linear(np.clip(rgb, 0.0, 1.0))
        rgb = rgb * alpha[..., None]
    elif not associated and alpha_ch >= 0:
        rgb = rgb * alpha[..., None]
    out = np.empty(pix.shape[:2] + (4,), np.float32)
    out[..., :3] = rgb
    out[..., 3] = alpha
    return out


def format_of(path) -> str:
    return Path(path).suffix.lower()


def encode_for_file(rgba_premul: np.ndarray, path) -> tuple:
    """Turn premultiplied linear float RGBA into what ``path``'s format stores.

    Returns ``(array, unassociated)``: float32 premultiplied linear for float formats,
    uint8 straight sRGB otherwise. This is the host reference of the device resolve
    stage and is used where no device resolve is available.
    """
    ext = format_of(path)
    if ext in FLOAT_FORMATS:
        return np.ascontiguousarray(rgba_premul, dtype=np.float32), False
    out = encode_srgb8(rgba_premul)
    return out, True


def date_time_attribute() -> str:
    """The ``DateTime`` written into TIFF and EXR headers: none, or ``SOURCE_DATE_EPOCH``'s.

    OpenImageIO stamps TIFF (DateTime and XMP CreateDate) and EXR (capDate) with the
    clock unless ``DateTime`` is set; an empty one writes no date at all, so the same
    frame gives the same bytes in any run. ``SOURCE_DATE_EPOCH`` (the
    reproducible-builds convention) asks for a fixed date instead.
    """
    import time

    sde = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    if not sde:
        return ""
    try:
        stamp = time.gmtime(int(sde))
    except (ValueError, OverflowError, OSError):
        raise InputError(f"SOURCE_DATE_EPOCH: got {sde!r}; expected a whole number of seconds since "
                         "1970-01-01 UTC") from None
    return time.strftime("%Y:%m:%d %H:%M:%S", stamp)


_scratch_lock = __import__("threading").Lock()
_scratch_seq = [0]


_scratch_swept: set = set()


def _sweep_scratch(folder: str) -> None:
    """Remove scratch files of processes that died mid-encode (kill -9), once per process and folder."""
    import glob
    import re

    for name in glob.glob(os.path.join(glob.escape(folder), "dyntex-encode-*")):
        m = re.match(r"dyntex-encode-(\d+)-", os.path.basename(name))
        if m is None or int(m.group(1)) == os.getpid():
            continue
        try:
            os.kill(int(m.group(1)), 0)
        except ProcessLookupError:
            try:
                os.unlink(name)
            except OSError:
                pass
        except (OSError, OverflowError):
            pass


def _scratch_dir(need: int) -> str:
    """A folder to encode into, memory-backed where possible, with ``need`` bytes free.

    Encoders are never run against a full disk: OpenImageIO's JPEG writer crashed the
    process (SIGSEGV) there and its PNG writer reported success for truncated files. The
    encoded bytes are then copied to the destination with every write checked.
    """
    import errno
    import tempfile

    from ..env import raw as env_raw

    candidates = [env_raw("DYNTEX_SCRATCH"), "/dev/shm", tempfile.gettempdir()]
    for folder in candidates:
        if not folder or not os.path.isdir(folder) or not os.access(folder, os.W_OK | os.X_OK):
            continue
        try:
            st = os.statvfs(folder)
        except OSError:
            continue
        if st.f_bavail * st.f_frsize >= need:
            if folder not in _scratch_swept:
                _scratch_swept.add(folder)
                _sweep_scratch(folder)
            return folder
    raise OSError(errno.ENOSPC, f"No space left on device (no scratch folder with {need} bytes free to encode "
                  f"into; tried {', '.join(c for c in candidates if c)}; set DYNTEX_SCRATCH)")


def _image_spec(oiio, pixels: np.ndarray, unassociated: bool, options: dict | None):
    h, w, c = pixels.shape
    if pixels.dtype == np.uint8:
        fmt = oiio.UINT8
    elif pixels.dtype == np.uint16:
        fmt = oiio.UINT16
    elif pixels.dtype == np.float16:
        fmt = oiio.HALF
    else:
        fmt = oiio.FLOAT
    spec = oiio.ImageSpec(w, h, c, fmt)
    if c == 4:
        spec.alpha_channel = 3
    if unassociated:
        spec.attribute("oiio:UnassociatedAlpha", 1)
        spec.attribute("oiio:ColorSpace", "srgb_rec709_scene")
    else:
        spec.attribute("oiio:ColorSpace", "lin_rec709_scene")
    spec.attribute("DateTime", date_time_attribute())
    for k, v in (options or {}).items():
        spec.attribute(k, v)
    return spec


def check_image_file(path, width: int | None = None, height: int | None = None) -> None:
    """Open ``path``'s header and raise ``OSError`` unless it decodes (at ``width`` x ``height``)."""
    import errno

    oiio = _oiio()
    oiio.geterror()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(errno.EIO, f"the written file does not decode: {oiio.geterror() or 'unknown format'}")
    try:
        spec = inp.spec()
        if (width is not None and spec.width != width) or (height is not None and spec.height != height):
            raise OSError(errno.EIO, f"the written file reads back as {spec.width}x{spec.height}; "
                          f"expected {width}x{height}")
    finally:
        inp.close()


PNG_LEVEL_OPTION = "png:compressionLevel"
PNG_FALLBACK_LEVEL = 3      # OpenImageIO's zlib level where the fast encoder does not apply


def _fpng():
    """The ``fpng`` module, or None where it is not installed (a broken install: it is required)."""
    try:
        import fpng
    except ImportError:
        return None
    return fpng


def png_fast_applies(pixels: np.ndarray, unassociated: bool, options: dict | None = None) -> bool:
    """True when a PNG of ``pixels`` is written by fpng: 8-bit RGB, or 8-bit straight-alpha RGBA, no
    zlib level asked for (``png:compressionLevel`` in ``options``), and fpng importable."""
    if PNG_LEVEL_OPTION in (options or {}):
        return False
    if pixels.ndim != 3 or pixels.dtype != np.uint8 or pixels.shape[-1] not in (3, 4):
        return False
    if pixels.shape[-1] == 4 and not unassociated:
        return False        # PNG stores straight alpha: associated input needs OpenImageIO's division
    return _fpng() is not None


def check_png_bytes(data: bytes, width: int, height: int, channels: int) -> None:
    """Raise ``OSError`` unless ``data`` is a whole 8-bit PNG of ``width`` x ``height`` x ``channels``.

    Checked in memory, before a byte is written: the signature, an IHDR of the expected size,
    bit depth 8, colour type RGB or RGBA and no interlace, every chunk's CRC-32, at least one
    IDAT, and IEND closing the data exactly. The pixels themselves are fpng's, tested to decode
    through OpenImageIO to the input (tests/test_output.py).
    """
    import errno
    import struct
    import zlib

    def bad(why):
        return OSError(errno.EIO, f"the encoded PNG is not whole: {why}")

    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise bad("no PNG signature")
    pos, kinds = 8, []
    while pos + 12 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 12 + length
        if end > len(data):
            raise bad(f"chunk {kind!r} runs past the end")
        body = data[pos + 8:end - 4]
        if zlib.crc32(kind + body) != struct.unpack(">I", data[end - 4:end])[0]:
            raise bad(f"chunk {kind!r} fails its CRC")
        if not kinds:
            if kind != b"IHDR" or length != 13:
                raise bad("the first chunk is not IHDR")
            w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", body)
            want = (width, height, 8, 6 if channels == 4 else 2, 0)
            if (w, h, depth, colour, interlace) != want:
                raise bad(f"IHDR reads {w}x{h}, depth {depth}, colour type {colour}, interlace {interlace}; "
                          f"expected {width}x{height}, depth 8, colour type {want[3]}, interlace 0")
        kinds.append(kind)
        pos = end
        if kind == b"IEND":
            break
    if not kinds or kinds[-1] != b"IEND" or pos != len(data):
        raise bad("no IEND at the end of the data")
    if b"IDAT" not in kinds:
        raise bad("no IDAT chunk")


def encode_png_fast(pixels: np.ndarray) -> bytes:
    """8-bit RGB or straight-alpha RGBA ``pixels`` (H, W, C) as PNG bytes from fpng, checked.

    fpng compresses about 10x faster than zlib at level 3 for files about 10% larger; its output
    is a function of the pixels alone (no clock, no options), so the same frame gives the same
    bytes in any run. Encoded in memory: no scratch file, and :func:`check_png_bytes` checks the
    bytes before anything is written.
    """
    pixels = np.ascontiguousarray(pixels)
    h, w, c = pixels.shape
    data = bytes(_fpng().from_ndarray(pixels))
    check_png_bytes(data, w, h, c)
    return data


TIFF_ROWS_PER_STRIP = 32      # OpenImageIO's choice for uncompressed strips


def tiff_fast_applies(pixels: np.ndarray, ext: str, unassociated: bool, options: dict | None = None) -> bool:
    """True when a TIFF of ``pixels`` is written by :func:`encode_tiff_fast`: uncompressed
    (``compression`` "none"), 8-bit RGB or straight-alpha RGBA, C-contiguous rows."""
    if ext.lower() not in (".tif", ".tiff") or (options or {}).get("compression") != "none":
        return False
    if set(options) - {"compression"}:
        return False
    if pixels.ndim != 3 or pixels.dtype != np.uint8 or pixels.shape[-1] not in (3, 4):
        return False
    return unassociated or pixels.shape[-1] == 3


def encode_tiff_fast(pixels: np.ndarray, unassociated: bool = True) -> list:
    """An uncompressed baseline TIFF of 8-bit RGB / straight-alpha RGBA ``pixels`` (H, W, C) as two
    buffers: the header (byte order, IFD, its arrays, an EXIF IFD saying sRGB) and the pixels
    themselves, not copied (strips of ``TIFF_ROWS_PER_STRIP`` rows, one after the other).

    The tags are those OpenImageIO writes for the same frame (sizes, 8 bits per sample, no
    compression, RGB, contiguous planes, orientation 1, ExtraSamples 2 = unassociated alpha for
    RGBA, SampleFormat uint, DateTime from :func:`date_time_attribute`, EXIF ColorSpace 1 = sRGB),
    so it reads back through OpenImageIO as the same image with the same colour space
    (tests/test_images.py); no clock and no library version in the bytes.
    """
    import struct

    pixels = np.ascontiguousarray(pixels)
    h, w, c = pixels.shape
    rows = TIFF_ROWS_PER_STRIP
    strips = -(-h // rows)
    line = w * c
    date = date_time_attribute().encode("ascii") + b"\0"
    entries = [(256, 4, 1, w), (257, 4, 1, h), (258, 3, c, [8] * c), (259, 3, 1, 1), (262, 3, 1, 2),
               (273, 4, strips, None), (274, 3, 1, 1), (277, 3, 1, c), (278, 4, 1, rows),
               (279, 4, strips, [min(rows, h - s * rows) * line for s in range(strips)]), (284, 3, 1, 1),
               (306, 2, len(date), date)]
    if c == 4:
        entries.append((338, 3, 1, 2 if unassociated else 1))
    entries += [(339, 3, c, [1] * c), (34665, 13, 1, None)]
    ifd_at = 8
    ifd_len = 2 + 12 * len(entries) + 4
    exif_len = 2 + 12 + 4
    extra = bytearray()                      # out-of-line values, after the IFD and the EXIF IFD
    extra_at = ifd_at + ifd_len + exif_len
    size_of = {2: 1, 3: 2, 4: 4, 13: 4}
    code = {3: "H", 4: "I", 13: "I"}

    def packed(typ, cnt, value):
        if typ == 2:
            return bytes(value)
        return struct.pack(f"<{cnt}{code[typ]}", *(value if isinstance(value, list) else [value]))

    data_at = None
    body = []
    offsets_at = None
    for tag, typ, cnt, value in entries:
        if tag == 273:
            offsets_at = len(body)
        body.append([tag, typ, cnt, value])
    # where the out-of-line arrays go, then where the pixels start (4-byte aligned)
    layout = {}
    pos = extra_at
    for i, (tag, typ, cnt, value) in enumerate(body):
        if size_of[typ] * cnt > 4:
            layout[i] = pos
            pos += (size_of[typ] * cnt + 1) & ~1
    data_at = (pos + 3) & ~3
    body[offsets_at][3] = [data_at + s * rows * line for s in range(strips)] if strips > 1 else data_at
    for e in body:
        if e[0] == 34665:
            e[3] = ifd_at + ifd_len
    head = bytearray(b"II*\0" + struct.pack("<I", ifd_at))
    head += struct.pack("<H", len(body))
    for i, (tag, typ, cnt, value) in enumerate(body):
        raw = packed(typ, cnt, value)
        if i in layout:
            head += struct.pack("<HHII", tag, typ, cnt, layout[i])
            extra += raw + b"\0" * (len(raw) & 1)
        else:
            head += struct.pack("<HHI", tag, typ, cnt) + raw.ljust(4, b"\0")
    head += struct.pack("<I", 0)
    head += struct.pack("<H", 1) + struct.pack("<HHI", 40961, 3, 1) + struct.pack("<HH", 1, 0) + struct.pack("<I", 0)
    head += extra
    head += b"\0" * (data_at - len(head))
    return [bytes(head), memoryview(pixels).cast("B")]


def encode_image(pixels: np.ndarray, ext: str, *, unassociated: bool, options: dict | None = None) -> bytes:
    """Encode ``pixels`` (H, W, C) as a file of format ``ext`` (".png", ...) and return its bytes.

    PNG: by default (no ``png:compressionLevel`` in ``options``) 8-bit RGB and straight-alpha RGBA
    are encoded by fpng in memory (:func:`encode_png_fast`, :func:`png_fast_applies`); with a
    level, or for other pixels, by OpenImageIO's zlib (level ``PNG_FALLBACK_LEVEL`` unless given).

    OpenImageIO: written exactly as given (no conversions by OpenImageIO), into a private scratch
    file, with OpenImageIO's error state checked after open, write and close (they can
    return True while an error is set), and the header read back before the bytes are used.
    """
    ext = ext.lower()
    if ext == ".png":
        if png_fast_applies(pixels, unassociated, options):
            return encode_png_fast(pixels)
        options = {PNG_LEVEL_OPTION: PNG_FALLBACK_LEVEL, **(options or {})}
    oiio = _oiio()
    pixels = np.ascontiguousarray(pixels)
    h, w, c = pixels.shape
    spec = _image_spec(oiio, pixels, unassociated, options)
    return encode_with_oiio(oiio, spec, pixels, ext)


def encode_with_oiio(oiio, spec, pixels: np.ndarray, ext: str, *, what: str = "it", prefix: str = "dyntex-encode") -> bytes:
    """``pixels`` as a file of ``spec`` through OpenImageIO: written to a private scratch file (its
    writers take a path), checked (every call's status, the error state, the header read back) and
    returned as bytes; the scratch file is removed either way. ``what`` names the image in the error."""
    import errno
    import tempfile

    h, w = pixels.shape[:2]
    # An upper bound on any of our formats' size (stored, uncompressed, plus headers).
    need = int(pixels.nbytes * 1.05) + (1 << 20)
    folder = _scratch_dir(need)
    with _scratch_lock:
        _scratch_seq[0] += 1
        seq = _scratch_seq[0]
    fd, scratch = tempfile.mkstemp(prefix=f"{prefix}-{os.getpid()}-{seq}-", suffix=ext, dir=folder)
    os.close(fd)
    try:
        oiio.geterror()           # clear this thread's stale message, so what follows is ours
        out = oiio.ImageOutput.create(scratch)
        if out is None:
            raise InputError(f"cannot write a '{ext}' file: no image format for it ({oiio.geterror()})")
        ok = out.open(scratch, spec)
        ok = ok and out.write_image(pixels) and not out.has_error
        closed = out.close()
        err = out.geterror() or oiio.geterror()
        if not (ok and closed) or err:
            raise OSError(errno.EIO, f"OpenImageIO could not encode {what}: {err or 'unknown error'}")
        check_image_file(scratch, w, h)
        with open(scratch, "rb") as f:
            return f.read()
    finally:
        try:
            os.unlink(scratch)
        except OSError:
            pass
