"""Exactly transparent and exactly opaque bilinear samples, found before they are taken (``tile.cl``
``DT_SKIP``).

A bilinear sample reads the 2x2 texels ``i00, i00 + 1, i00 + w, i00 + w + 1`` of its layer. When all
four are exactly zero the sample is exactly ``+0`` (``t00 + (t10 - t00) * wx`` of zeros with a weight in
[0, 1]), and compositing it, ``0 + (1 - 0) * dst``, gives ``dst`` back bit for bit. When all four have
alpha exactly 1 the sample's alpha is exactly 1 (``1 + (1 - 1) * wx``), and ``src + (1 - 1) * dst`` is
``src`` bit for bit: whatever lies behind it on that pixel does not show. So the tile raster can drop the
first kind and start each pixel's compositing at its last sample of the second kind, and the frame is
the same, bit for bit, **provided every value compositing meets is finite and none is -0**: ``0 * inf``
is NaN, and ``0 + -0`` is ``+0``. :func:`skip_is_exact` checks that on the host once per rasterizer
(the background, the decode table of the 8-bit texels, every float or half texel, and a bound that
keeps the running "over" finite); the rasterizer builds the skipping kernel only then.

:func:`tap_classes` gives each texel index, as a possible ``i00``, its class (:data:`ZERO`,
:data:`OPAQUE` or 0), two bits a texel, one map per texel buffer (the 8-bit ``tex8`` and the float
``tex``): the kernel reads two bits instead of the four texels to decide.
"""

from __future__ import annotations

import numpy as np

from .params import LUT8_ALPHA

ZERO, OPAQUE = 1, 2              # two-bit classes of a tap set; 0: neither
_BOUND = 2.0 ** 100              # |acc| <= |bg| + n * max|texel| must stay far below FLT_MAX (2^128)


def _finite_nonnegative(values) -> bool:
    """Every value finite and without a sign bit (so >= +0 and never -0)."""
    v = np.asarray(values)
    if v.size == 0:
        return True
    return bool(np.isfinite(v).all() and not np.signbit(v).any())


def skip_is_exact(atlas, bg_colour, bg_image, tri_count: int) -> bool:
    """Whether dropping transparent samples and occluded ones leaves every frame bit-identical.

    True when the background (colour or image), the 8-bit decode table and every float / half texel
    are finite and >= +0 (no -0), alpha lies in [0, 1], and ``(T + 2) * max`` stays below 2^100, so
    that the running "over" of a pixel stays finite and never -0 (see the module); and, where there
    are 8-bit layers, when their decode gives exactly +0 in every channel for alpha code 0
    (:func:`tap_classes` relies on it; alpha 1 it reads from the table itself).
    """
    if len(getattr(atlas, "texels16", ())):
        return False                   # no tap classes for 16-bit texels: they are never skipped
    lut = np.asarray(atlas.lut8, np.float32)
    if len(atlas.texels8) and (lut[:256].view(np.uint32).any() or lut[LUT8_ALPHA:LUT8_ALPHA + 1].view(np.uint32).any()):
        return False
    bg = np.asarray(bg_image if bg_image is not None else bg_colour, np.float32)
    tex = np.asarray(atlas.texels)
    if not (_finite_nonnegative(lut) and _finite_nonnegative(bg) and _finite_nonnegative(tex)):
        return False
    if tex.size and float(tex[:, 3].max()) > 1.0:
        return False
    top = max(float(bg.max(initial=0.0)), float(lut.max(initial=0.0)),
              float(tex.max(initial=0.0)) if tex.size else 0.0)
    return (int(tri_count) + 2) * top < _BOUND


def _pack2(classes: np.ndarray) -> np.ndarray:
    """Two bits a texel, texel ``i`` in bits ``2 (i % 4)`` of byte ``i // 4``."""
    c = np.zeros(-(-len(classes) // 4) * 4 + 4, np.uint8)      # one spare byte: never empty
    c[:len(classes)] = classes
    c = c.reshape(-1, 4)
    return (c[:, 0] | (c[:, 1] << 2) | (c[:, 2] << 4) | (c[:, 3] << 6)).astype(np.uint8)


def _layer_classes(zero: np.ndarray, opaque: np.ndarray) -> np.ndarray:
    """Classes of every ``i00`` of one layer (h, w) from per-texel masks: the 2x2 set starting there."""
    h, w = zero.shape
    out = np.zeros((h, w), np.uint8)
    if h >= 2 and w >= 2:
        z = zero[:-1, :-1] & zero[:-1, 1:] & zero[1:, :-1] & zero[1:, 1:]
        o = opaque[:-1, :-1] & opaque[:-1, 1:] & opaque[1:, :-1] & opaque[1:, 1:]
        out[:-1, :-1] = np.where(z, ZERO, np.where(o, OPAQUE, 0))
    return out.ravel()


def tap_classes(atlas) -> tuple[np.ndarray, np.ndarray]:
    """``(class8, classf)``: the two-bit tap-set classes of the 8-bit and of the float / half texels.

    Entry ``i00`` (two bits, see :func:`_pack2`) is :data:`ZERO` when the texels ``i00, i00 + 1,
    i00 + w, i00 + w + 1`` of its layer (``w`` its crop width) all decode to exactly +0 in every
    channel, :data:`OPAQUE` when they all have alpha exactly 1, else 0; positions a sample never
    starts at (the last row and column of a crop) are 0.
    """
    n8, nf = len(atlas.texels8), len(atlas.texels)
    c8, cf = np.zeros(n8, np.uint8), np.zeros(nf, np.uint8)
    lut = np.asarray(atlas.lut8, np.float32)
    alpha_is_1 = lut[LUT8_ALPHA:LUT8_ALPHA + 256] == np.float32(1.0)
    for info, kind in zip(np.asarray(atlas.tex_info), atlas.layer_texels):
        base, w, h, is8 = int(info[0]), int(info[3]), int(info[4]), int(info[5])
        if kind == "empty" or w * h == 0:
            continue
        if is8:
            t = np.asarray(atlas.texels8[base:base + w * h]).reshape(h, w, 4)
            # Alpha code 0 decodes to +0 in every channel (skip_is_exact checks the table).
            c8[base:base + w * h] = _layer_classes(t[..., 3] == 0, alpha_is_1[t[..., 3]])
        else:
            t = np.asarray(atlas.texels[base:base + w * h]).reshape(h, w, 4)
            cf[base:base + w * h] = _layer_classes((t == 0).all(axis=-1), t[..., 3] == 1)
    return _pack2(c8), _pack2(cf)
