"""Colour: the one sRGB codec of dyntex-cl, and the one "non-transparent texel" rule.

Inside dyntex-cl every colour is **premultiplied linear light**; files store straight sRGB (8 and 16
bit) or premultiplied linear floats. This module holds the conversions every stage shares:

- :func:`srgb_to_linear`, :func:`linear_to_srgb`: the IEC 61966-2-1 curve;
- :func:`encode_srgb8`: the exact 8-bit rule (un-premultiply by the alpha clamped to [0, 1], clamp the
  colour to [0, 1], ``round(255 srgb(c))`` and ``round(255 a)``), the host reference of the device
  encoder, with :func:`code_tables`, the tables that let the device apply the same rule exactly;
- :func:`encode_srgb8_levels`: a faster encoder through a table of 65,536 linear levels, which the demo
  painter uses (its assets were painted with it; the exact rule would move some codes by one);
- :func:`visible_texels`: which texels of a premultiplied texture can add anything to a composite.

It depends on NumPy only, so every stage may use it.

Examples
--------
>>> import numpy as np
>>> encode_srgb8(np.array([[0.5, 0.5, 0.5, 1.0]]))
array([[188, 188, 188, 255]], dtype=uint8)
"""

from __future__ import annotations

import numpy as np


def srgb_to_linear(c):
    """IEC 61966-2-1 decoding, float64 or float32 arrays in [0, 1]."""
    c = np.asarray(c)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c):
    """IEC 61966-2-1 encoding (negative values clamp to 0)."""
    c = np.clip(np.asarray(c), 0.0, None)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)


def srgb8_code(x):
    """The 8-bit sRGB code of straight linear colour ``x`` (float64), as :func:`encode_srgb8` rounds it."""
    return np.round(np.clip(linear_to_srgb(np.clip(x, 0, 1)), 0, 1) * 255.0)


def alpha8_code(x):
    """The 8-bit code of alpha ``x``."""
    return np.round(np.clip(x, 0.0, 1.0) * 255.0)


def straight_colour(rgba_premul) -> tuple:
    """``(straight colour (..., 3), alpha (..., 1))`` of premultiplied RGBA, float64, alpha clamped to [0, 1].

    Colour under a zero alpha is zero (it carries no colour of its own).
    """
    p = np.asarray(rgba_premul)
    a = np.clip(p[..., 3:4].astype(np.float64), 0.0, 1.0)
    return np.where(a > 0, p[..., :3] / np.where(a > 0, a, 1.0), 0.0), a


def encode_srgb8(rgba_premul) -> np.ndarray:
    """Premultiplied linear RGBA (..., 4) -> straight sRGB uint8 RGBA by the exact rule.

    The host reference of the device encoder (``raster.h`` ``dt_encode_srgb8``) and what 8-bit files
    and glTF textures store.
    """
    rgb, a = straight_colour(rgba_premul)
    out = np.empty(np.shape(rgba_premul), np.uint8)
    out[..., :3] = srgb8_code(rgb)
    out[..., 3:] = alpha8_code(a)
    return out


_LEVELS = 65535
_LEVEL_CODES = None


def encode_srgb8_levels(rgba_premul) -> np.ndarray:
    """Premultiplied linear RGBA (..., 4) -> straight sRGB uint8 RGBA through 65,536 linear levels.

    Several times faster than :func:`encode_srgb8` (a table look-up instead of ``pow``); the level
    step is under 0.05 of a code, so a few codes differ by one from the exact rule. The demo
    painter uses it: the demo scenes' pixels (and their hashes) were made with it.
    """
    global _LEVEL_CODES
    if _LEVEL_CODES is None:
        _LEVEL_CODES = srgb8_code(np.linspace(0.0, 1.0, _LEVELS + 1)).astype(np.uint8)
    a = np.clip(rgba_premul[..., 3], 0.0, 1.0)
    safe = np.where(a > 0, a, 1.0)[..., None]
    straight = np.clip(rgba_premul[..., :3] / safe, 0.0, 1.0)
    out = np.empty(rgba_premul.shape, np.uint8)
    out[..., :3] = _LEVEL_CODES[np.rint(straight * _LEVELS).astype(np.int32)]
    out[..., 3] = np.rint(a * 255.0).astype(np.uint8)
    return out


def code_thresholds(code) -> np.ndarray:
    """Decision thresholds of a monotone 8-bit code.

    ``thresholds[k]`` (k = 1..255) is the smallest non-negative float32 ``x`` with
    ``code(x) >= k``, found by bisection over float32 bit patterns (ordered like
    the values for x >= 0); ``thresholds[0] = 0`` and ``thresholds[256] = inf``.

    Parameters
    ----------
    code : callable
        Vectorized float64 function, monotone non-decreasing, 0 at 0 and 255 at 1.

    Returns
    -------
    ndarray (257,) float32
    """
    k = np.arange(1, 256)
    lo = np.zeros(255, np.int64)                                   # bits of 0.0: code < k (k >= 1)
    hi = np.full(255, int(np.float32(1.0).view(np.int32)), np.int64)  # bits of 1.0: code = 255 >= k
    as_float = lambda bits: bits.astype(np.int32).view(np.float32).astype(np.float64)  # noqa: E731
    if np.any(code(as_float(lo)) >= k) or np.any(code(as_float(hi)) < k):
        raise ValueError("code must map 0 to 0 and 1 to 255")
    while np.any(hi - lo > 1):
        mid = (lo + hi) // 2
        up = code(as_float(mid)) >= k
        hi = np.where(up, mid, hi)
        lo = np.where(up, lo, mid)
    out = np.zeros(257, np.float32)
    out[1:256] = hi.astype(np.int32).view(np.float32)
    out[256] = np.inf
    return out


def code_buckets(shift: int) -> int:
    """Buckets of the float32 values in [0, 1] when a value's bucket is its bits ``>> shift``."""
    return (int(np.float32(1.0).view(np.uint32)) >> int(shift)) + 1


def code_tables(shift: int):
    """The tables of an exact 8-bit encoder by bucket look-up: sRGB colour then alpha.

    For each code, ``lut[b]`` is the code of the first float of bucket ``b``
    (``bits >> shift``) and ``thr`` its thresholds (:func:`code_thresholds`);
    a bucket holds at most one threshold (checked), so ``lut[b] + (x >= thr[lut[b] + 1])``
    is the code of any float ``x`` in [0, 1].

    Parameters
    ----------
    shift : int
        Bits of a float32 dropped to find its bucket (``raster.h`` ``DT_CODE_SHIFT``).

    Returns
    -------
    lut : ndarray (2 * code_buckets(shift),) uint8
    thr : ndarray (2 * 257,) float32
    """
    buckets = code_buckets(shift)
    luts, thrs = [], []
    starts = (np.arange(buckets, dtype=np.uint32) << shift).view(np.float32)
    ends = (np.arange(1, buckets + 1, dtype=np.uint32) << shift).view(np.float32)
    for code in (srgb8_code, alpha8_code):
        thr = code_thresholds(code)
        first = np.searchsorted(thr[1:256], starts, side="right")      # thresholds <= bucket start
        inside = np.searchsorted(thr[1:256], ends, side="left") - first  # thresholds in (start, end)
        if inside.max() > 1:
            raise AssertionError(f"shift {shift} too coarse: a bucket holds two thresholds")
        luts.append(first.astype(np.uint8))
        thrs.append(thr)
    return np.concatenate(luts), np.concatenate(thrs)


def visible_texels(texture) -> np.ndarray:
    """Which texels of a premultiplied RGBA texture can add anything to a composite, (h, w) bool.

    A texel is visible when any premultiplied channel is non-zero: premultiplied colour with zero
    alpha still adds light. ``-0.0`` counts as zero here (it composites as zero). Meshes, crops and
    the rasterizer's sample windows all use this rule, so what the mesh covers is what is drawn.

    Parameters
    ----------
    texture : ndarray (h, w, C)
    """
    texture = np.asarray(texture)
    words = _texel_words(texture)
    if words is not None:
        bits, keep = words
        n = bits.shape[-1]
        mask = bits[..., 0] if n == 1 else bits[..., 0] | bits[..., 1]
        for k in range(2, n):
            mask |= bits[..., k]
        if keep is not None:
            mask = mask & keep if n == 1 else np.bitwise_and(mask, keep, out=mask)
        return mask != 0
    mask = texture[..., 0] != 0            # a channel loop beats np.any(axis=-1) about 4x
    for ch in range(1, texture.shape[-1]):
        mask |= texture[..., ch] != 0
    return mask


def _texel_words(texture):
    """The texels of a C-contiguous texture as whole 64-bit words, and the bits that make a value non-zero.

    A float is zero (``0.0`` or ``-0.0``) exactly when its bits other than the sign are all zero, an
    integer when all its bits are; NaN has non-zero bits, and ``NaN != 0`` too. So OR-ing a texel's
    words and masking off the sign bits gives the channel loop's answer with a few passes over
    8-byte words instead of one per channel. None when the layout does not allow it.
    """
    kind, size = texture.dtype.kind, texture.dtype.itemsize
    if texture.ndim < 1 or kind not in "fiub" or not texture.flags.c_contiguous or texture.shape[-1] == 0:
        return None
    row = size * texture.shape[-1]
    if row % 8 or 8 % size or texture.dtype.byteorder not in "=|" + ("<" if np.little_endian else ">"):
        return None
    bits = texture.view(np.uint64)
    if kind != "f":
        return bits, None
    item = (1 << (8 * size - 1)) - 1                     # every bit but the sign
    keep = 0
    for k in range(8 // size):
        keep |= item << (8 * size * k)
    return bits, np.uint64(keep)
