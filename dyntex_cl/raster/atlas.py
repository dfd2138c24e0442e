"""The texture atlas: every layer's texels, cropped and packed as the rasterizer samples them.

A plain data object of NumPy arrays and fields (no OpenCL objects): :func:`build_atlas` makes it
from the layer textures and meshes once, :meth:`TextureAtlas.to_arrays` / ``from_arrays`` store and
load it (arrays may be memory-mapped), and the rasterizer uploads it to the device.

Each layer is cropped to the box of its non-transparent texels plus a ``TEX_BORDER``-texel
transparent border (raster.h). A layer whose texels are exactly 8-bit values (an 8-bit file) stays
8-bit: uchar4 codes decoded by a shared table into the very float32 texels the reader gives, before
filtering (:func:`srgb8_texels`): the same frames, bit for bit, at a quarter of the bytes. The other
layers are premultiplied linear float4 (exact: a still frame reproduces the float64 composite to
float32 rounding) while they fit ``TEXTURE_FLOAT_BUDGET_BYTES`` and a quarter of the device, else
half floats, which halve memory and bandwidth for a relative rounding error of at most 2^-11 per
texel (the still-composite tests check both, each with its tolerance).

The atlas also holds the drawing list: every layer's triangles in one global order (layer, then
triangle), less those that can only sample transparent texels, each with the window of rest
positions where its samples can be non-zero (:func:`support_windows`).

Examples
--------
>>> atlas = build_atlas(scene, textures, meshes)              # doctest: +SKIP
>>> arrays, fields = atlas.to_arrays()                        # doctest: +SKIP
>>> TextureAtlas.from_arrays(arrays, fields).precision        # doctest: +SKIP
'float'
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields as dataclass_fields, replace as dataclasses_replace

import numpy as np

from ..color import srgb8_code, visible_texels
from .params import LUT8_ALPHA, LUT16_ALPHA, TEX_BORDER

TEXTURE_FLOAT_BUDGET_BYTES = 1 << 30   # float4 textures up to 1 GiB (and a quarter of the device)
WINDOW_EPS = 1.0 / 64.0          # px of slack around a triangle's sample window (rounding of u is ~1e-4)
PRECISIONS = ("auto", "float", "half")


def support_box(texture: np.ndarray):
    """Box of the non-transparent texels of a premultiplied RGBA texture.

    Non-transparent: :func:`dyntex_cl.color.visible_texels` (any premultiplied channel non-zero).

    Parameters
    ----------
    texture : ndarray (H, W, 4)

    Returns
    -------
    tuple or None
        ``(x0, y0, x1, y1)`` with exclusive ends, or None when every texel is zero.
    """
    mask = visible_texels(texture)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1




def new_lut8() -> tuple[np.ndarray, np.ndarray]:
    """An empty decode table of 8-bit texels (raster.h dt_texel8) and its filled-entry mask.

    Code 0 is set to zero from the start: the transparent border of a crop is all zeros, so a
    texture whose alpha-0 texels carry light (premultiplied colour) cannot be stored 8-bit.
    """
    lut, filled = np.zeros(LUT8_ALPHA + 256, np.float32), np.zeros(LUT8_ALPHA + 256, bool)
    filled[[0, LUT8_ALPHA]] = True
    return lut, filled


def srgb8_texels(texture: np.ndarray, lut: np.ndarray, filled: np.ndarray) -> np.ndarray | None:
    """The texture as 8-bit texels decoded exactly by ``lut``, or None when it is not 8-bit.

    An 8-bit sRGB layer file read by ``images.read_image`` gives, for alpha code ``a`` and
    colour code ``c``, one float32 alpha per ``a`` and one premultiplied linear colour per
    ``(a, c)``. The codes are recovered from the floats (``a = round(255 alpha)``, ``c`` the sRGB
    code of the straight colour) and the table entries ``lut[256 a + c]`` and
    ``lut[LUT8_ALPHA + a]`` set to the floats; the texture is 8-bit when every texel's floats are
    the table's, bit for bit, also against entries other layers filled (one table for all). So the
    decoded texels, and every frame sampled from them, are those of float4 texels exactly; a layer
    that fails (a float or 16-bit file, a PSD layer's opacity) is left to float texels.

    Parameters
    ----------
    texture : ndarray (h, w, 4) float32
        Premultiplied linear RGBA.
    lut, filled : ndarray (LUT8_ALPHA + 256,)
        The shared table and which entries are set (:func:`new_lut8`); updated only on success.

    Returns
    -------
    ndarray (h, w, 4) uint8 or None
        ``(c_r, c_g, c_b, a)`` per texel.
    """
    tex = np.asarray(texture)
    if tex.dtype != np.float32 or tex.ndim != 3 or tex.shape[-1] != 4:
        return None
    alpha = tex[..., 3].astype(np.float64)
    if not np.all((alpha >= 0) & (alpha <= 1)):
        return None
    a = np.round(alpha * 255.0).astype(np.intp)
    safe = np.where(a > 0, alpha, 1.0)[..., None]
    straight = np.where(a[..., None] > 0, tex[..., :3] / safe, 0.0)
    c = srgb8_code(straight).astype(np.intp)
    c[a == 0] = 0
    keys = np.concatenate([(a[..., None] << 8) + c, LUT8_ALPHA + a[..., None]], axis=-1).ravel()
    vals = tex.reshape(-1).view(np.uint32)
    # Every key must have one value, and agree with the table: scatter one value per key, then every
    # texel must find its own value there (a key with two values fails; linear, where a sort was not).
    candidate = np.zeros(lut.size, np.uint32)
    candidate[keys] = vals
    if np.any(candidate[keys] != vals):
        return None
    used = np.zeros(lut.size, bool)
    used[keys] = True
    uk = np.flatnonzero(used)
    uv = candidate[uk]
    known = filled[uk]
    if np.any(lut.view(np.uint32)[uk[known]] != uv[known]):
        return None
    lut.view(np.uint32)[uk] = uv
    filled[uk] = True
    return np.concatenate([c, a[..., None]], axis=-1).astype(np.uint8)


TEXEL_LABELS = {"srgb8": "srgb8 (uchar4, exact)", "srgb16": "srgb16 (ushort4, exact)",
                "float": "float (float4, exact)", "half": "half (half4)", "empty": "empty"}


def texel_report(textures, fp64: bool = True) -> str:
    """How :func:`build_atlas` (precision "auto") stores each layer, for ``dyntex check``.

    ``textures``: per layer an ``io.images.ImageTexels`` (what the reader read: 8-bit and 16-bit codes
    are seen as such) or an array of float texels. 8-bit layers as uchar4 ("srgb8"), 16-bit sRGB
    straight-alpha layers as ushort4 ("srgb16", on a device with ``fp64``); the others as float4
    ("float") while they fit ``TEXTURE_FLOAT_BUDGET_BYTES`` (a device with less than 4x that memory may
    still pick "half").
    """
    lut, filled = new_lut8()
    kinds, other = [], 0
    for tex in textures:
        read = tex if hasattr(tex, "codes") else None
        box = support_box(tex) if read is None else read.box
        if box is None:
            kinds.append("empty")
            continue
        x0, y0, x1, y1 = box
        if read is not None and read.bits == 16 and fp64:
            kinds.append("srgb16")
            continue
        if read is not None and read.bits == 8 and reader_codes(read.codes, read.tables, lut, filled) is not None:
            kinds.append("srgb8")
            continue
        floats = np.asarray(tex if read is None else read.texels)
        if srgb8_texels(floats[y0:y1, x0:x1], lut, filled) is not None:
            kinds.append("srgb8")
        else:
            kinds.append(None)
            other += (x1 - x0 + 2 * TEX_BORDER) * (y1 - y0 + 2 * TEX_BORDER)
    rest = "float" if 16 * other <= TEXTURE_FLOAT_BUDGET_BYTES else "half"
    kinds = [TEXEL_LABELS[k or rest] for k in kinds]
    groups = {}
    for i, k in enumerate(kinds):
        groups.setdefault(k, []).append(i)
    return "; ".join(f"{k}: {_index_ranges(v)}" for k, v in groups.items()) or "no layers"


def _index_ranges(idx) -> str:
    """[0, 1, 2, 5] -> '[0-2, 5]'."""
    runs, start = [], None
    for a, b in zip(idx, list(idx[1:]) + [None]):
        start = a if start is None else start
        if b != a + 1:
            runs.append(f"{start}" if start == a else f"{start}-{a}")
            start = None
    return "[" + ", ".join(runs) + "]"


def _row_scans(mask: np.ndarray) -> tuple:
    """``(first_after(y, x), last_before(y, x))``: per row ``y`` of ``mask``, the first True column at or
    after ``x`` (a value past ``x``'s row end when there is none) and the last at or before ``x`` (-1
    when none), for arrays of in-range ``y`` and ``x``.

    The scans cover only the box of the True entries (outside it every row is empty), in int32 with a
    sentinel row and column for the queries that fall outside: the meadow layers of the 20,000-skeleton
    demo are mostly transparent, and full-layer int64 scans were most of the drawing list's time.
    """
    h, w = mask.shape
    rows = np.flatnonzero(mask.any(axis=1))
    cols_any = np.flatnonzero(mask.any(axis=0))
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols_any[0]), int(cols_any[-1]) + 1
    sub = mask[y0:y1, x0:x1]
    sw = x1 - x0
    none_after = np.int32(w)
    cols = np.arange(x0, x1, dtype=np.int32)
    nxt = np.full((y1 - y0 + 1, sw + 1), none_after, np.int32)        # last row and column: none
    nxt[:-1, :-1] = np.minimum.accumulate(np.where(sub, cols, none_after)[:, ::-1], axis=1)[:, ::-1]
    prv = np.full((y1 - y0 + 1, sw + 1), -1, np.int32)               # last row and first column: none
    prv[:-1, 1:] = np.maximum.accumulate(np.where(sub, cols, np.int32(-1)), axis=1)

    def row_index(y):
        yy = y - y0
        return np.where((yy >= 0) & (yy < y1 - y0), yy, y1 - y0)

    def first_after(y, x):
        return nxt[row_index(y), np.clip(x - x0, 0, sw)].astype(np.int64)

    def last_before(y, x):
        return prv[row_index(y), np.clip(x - x0 + 1, 0, sw)].astype(np.int64)

    return first_after, last_before


CELLS = 8                        # a triangle's sample window is cut into CELLS x CELLS cells (one bit each)
CELL_EPS = 1.0 / 64.0            # px of slack around each cell (the kernel's cell index is rounded, ~1e-5)


def support_cells(window: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle, which cells of its sample window can give a non-zero sample (``tile.cl``).

    The window ``(u_x0, u_y0, u_x1, u_y1)`` (rest positions, layer pixels; :func:`support_windows`
    widened) is cut into ``CELLS`` x ``CELLS`` cells of ``1 / scale`` px: a rest position ``u`` falls in
    cell ``(clamp(int((u_x - u_x0) * scale_x), 0, CELLS - 1), ...)``, which the kernel computes in
    float32 from the ``scale`` given here. Bit ``CELLS * cy + cx`` is set when some ``u`` of the cell,
    widened by ``CELL_EPS`` px on every side (the kernel's index is rounded), has a bilinear tap on a
    visible texel: its taps are the texels ``floor(u - 1/2)`` and ``+ 1`` on each axis. A sample in a
    cell whose bit is clear reads four transparent texels and is exactly zero, so the rasterizer drops
    it (a thin slanted blade's window box is mostly empty: about 60% of the zero samples the window
    lets through in the 20,000-skeleton demo). Positions outside the window sample zero anyway, so the
    clamped first and last cells need not cover them.

    Parameters
    ----------
    window : ndarray (T, 4) float32
        The triangles' sample windows, as stored.
    mask : ndarray (h, w) bool
        The layer's visible texels (:func:`dyntex_cl.color.visible_texels`).

    Returns
    -------
    cells : ndarray (T,) uint64
        Bit ``CELLS * cy + cx`` per cell that can be non-zero.
    scale : ndarray (T, 2) float32
        Cells per pixel along x and y, ``CELLS / (u_x1 - u_x0)`` rounded to float32 (0 for an empty
        extent: every position then falls in the first cell).
    """
    w64 = np.asarray(window, np.float32).astype(np.float64).reshape(-1, 4)
    T = len(w64)
    h, w = mask.shape
    extent = w64[:, 2:] - w64[:, :2]
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(extent > 0, CELLS / np.where(extent > 0, extent, 1.0), 0.0).astype(np.float32)
    if T == 0:
        return np.zeros(0, np.uint64), scale
    sat = np.zeros((h + 1, w + 1), np.int32)                       # visible texels in [0, y) x [0, x)
    np.cumsum(np.cumsum(mask, axis=0, dtype=np.int32), axis=1, out=sat[1:, 1:])
    k = np.arange(CELLS, dtype=np.float64)

    def tap_ranges(axis, size):
        """Per triangle and cell along ``axis``, the half-open texel range its taps can read, (T, CELLS)."""
        lo, hi = w64[:, axis], w64[:, axis + 2]
        step = np.where(scale[:, axis] > 0, 1.0 / np.where(scale[:, axis] > 0, scale[:, axis], 1.0), 0.0)
        a = np.maximum(lo[:, None] + k * step[:, None] - CELL_EPS, lo[:, None])
        b = np.minimum(lo[:, None] + (k + 1) * step[:, None] + CELL_EPS, hi[:, None])
        b = np.where(k == CELLS - 1, hi[:, None], b)            # the last cell takes the rest
        a0 = np.clip(np.floor(a - 0.5), 0, size).astype(np.int64)
        b1 = np.clip(np.floor(b - 0.5) + 2, 0, size).astype(np.int64)
        return a0, np.maximum(b1, a0)

    x0, x1 = tap_ranges(0, w)
    y0, y1 = tap_ranges(1, h)
    stride = w + 1
    flat = sat.ravel()
    nonzero = np.empty((T, CELLS, CELLS), bool)
    for j in range(CELLS):                                        # one cell row at a time: (T, CELLS)
        r0, r1 = (y0[:, j] * stride)[:, None], (y1[:, j] * stride)[:, None]
        lo, hi = flat[r1 + x0] - flat[r0 + x0], flat[r1 + x1] - flat[r0 + x1]
        np.greater(hi, lo, out=nonzero[:, j])                     # visible texels in the cell's taps
    # Bit CELLS * cy + cx: little-endian bytes of the 64 flags.
    cells = np.packbits(nonzero.reshape(T, CELLS * CELLS), axis=1, bitorder="little").view("<u8").ravel()
    return cells.astype(np.uint64), scale


def support_windows(rest, triangles, texture, mask=None) -> np.ndarray:
    """Per triangle, the box of the non-zero texels its pixels can sample.

    A covered pixel samples the rest position ``u`` inside its triangle, whose bilinear taps are
    the texels ``floor(u - 1/2)`` and ``+ 1`` on each axis: within ``[x0 - 1, x1]`` for a rest box
    ``[x0, x1]``. The returned box is the tight box of the non-zero texels in that footprint; a
    sample can only be non-zero for ``u`` in ``(sx0 - 1/2, sx1 + 3/2) x (sy0 - 1/2, sy1 + 3/2)``,
    however the mesh deforms (the map still sends the triangle's pixels into its rest triangle).
    The rasterizer skips the pixels outside that window (they would composite zero, a no-op) and
    the triangles without any (the outer ring of the mesh margin): about 40% of the samples of a
    meadow of thin blades.

    Parameters
    ----------
    rest : ndarray (V, 2)
        Rest vertex positions, layer pixels.
    triangles : ndarray (T, 3) int
    texture : ndarray (h, w, 4)
        Premultiplied RGBA (non-zero texels: :func:`dyntex_cl.color.visible_texels`).
    mask : ndarray (h, w) bool, optional
        ``visible_texels(texture)``, when the caller has it.

    Returns
    -------
    ndarray (T, 4) int64
        ``(sx0, sy0, sx1, sy1)`` inclusive texel indices, or ``-1`` everywhere for a triangle
        that samples only transparent texels.
    """
    triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
    T = len(triangles)
    out = np.full((T, 4), -1, np.int64)
    mask = visible_texels(texture) if mask is None else mask
    h, w = mask.shape
    if T == 0 or not mask.any():
        return out
    first_after, last_before = _row_scans(mask)
    r = np.asarray(rest, np.float64)[triangles]                   # (T, 3, 2)
    bx0 = np.floor(r[..., 0].min(axis=1)).astype(np.int64) - 1
    by0 = np.floor(r[..., 1].min(axis=1)).astype(np.int64) - 1
    bx1 = np.floor(r[..., 0].max(axis=1)).astype(np.int64)
    by1 = np.floor(r[..., 1].max(axis=1)).astype(np.int64)
    bx0, by0 = np.maximum(bx0, 0), np.maximum(by0, 0)
    bx1, by1 = np.minimum(bx1, w - 1), np.minimum(by1, h - 1)
    valid = (bx0 <= bx1) & (by0 <= by1)
    big = np.iinfo(np.int64).max
    sx0 = np.full(T, big)
    sy0 = np.full(T, big)
    sx1 = np.full(T, -1)
    sy1 = np.full(T, -1)
    heights = np.where(valid, by1 - by0 + 1, 0)
    for k in range(int(heights.max(initial=0))):
        sel = np.flatnonzero(heights > k)
        y = by0[sel] + k
        left, right = first_after(y, bx0[sel]), last_before(y, bx1[sel])
        has = left <= bx1[sel]
        hit = sel[has]
        sx0[hit] = np.minimum(sx0[hit], left[has])
        sx1[hit] = np.maximum(sx1[hit], right[has])
        sy0[hit] = np.minimum(sy0[hit], y[has])
        sy1[hit] = np.maximum(sy1[hit], y[has])
    found = sx1 >= 0
    out[found] = np.column_stack([sx0, sy0, sx1, sy1])[found]
    return out




@dataclass
class TextureAtlas:
    """The packed layer textures and the drawing list of one scene, as host arrays (see the module).

    Attributes
    ----------
    layer_offset : ndarray (L, 2) float64
        Each layer's offset in the output frame, pixels.
    tex_info : ndarray (max(L, 1), 8) int32
        Per layer ``(base texel, crop x0, crop y0, crop width, crop height, codes, 0, 0)`` (raster.h):
        ``codes`` 0 for float / half texels, 1 for 8-bit (base indexes ``texels8``), 2 for 16-bit
        (base indexes ``texels16``).
    texels : ndarray (N, 4) float32 or float16
        The packed crops of the layers not kept 8-bit, premultiplied linear RGBA, in ``precision``.
    texels8 : ndarray (M, 4) uint8
        The packed crops of the 8-bit layers, decoded by ``lut8``.
    lut8 : ndarray (LUT8_ALPHA + 256,) float32
        The exact decode table of the 8-bit texels (:func:`srgb8_texels`).
    texels16 : ndarray (K, 4) uint16
        The packed crops of the 16-bit layers: straight colour codes and the alpha code.
    lut16 : ndarray (2 * LUT16_ALPHA,) float64, or empty without 16-bit layers
        Their exact decode: ``lut16[c]`` the linear colour of colour code ``c``, ``lut16[LUT16_ALPHA + a]``
        the alpha of alpha code ``a``; a texel is ``float32(lut16[c] * lut16[LUT16_ALPHA + a])`` (colour)
        and ``float32(lut16[LUT16_ALPHA + a])`` (alpha), the reader's float32 texels bit for bit
        (``io.images.u16_decode_tables``). The kernel computes it in double precision (``cl_khr_fp64``).
    triangles : ndarray (T, 4) int32
        The drawing list: ``(i0, i1, i2, layer)``, global vertex indices (layers' vertices
        concatenated in layer order), in drawing order.
    tri_window : ndarray (T, 4) float32
        Per drawn triangle, the rest positions ``(u_x0, u_y0, u_x1, u_y1)`` outside which its
        samples are zero.
    tri_cells : ndarray (T, 4) uint32
        Per drawn triangle, which cells of its window can sample non-zero texels
        (:func:`support_cells`): the 64 cell bits as low and high words, then the bits of the
        float32 cell scales along x and y. Empty (0 rows) in an atlas made without them: the
        rasterizer then uses no cells.
    precision : str
        ``"float"`` or ``"half"``: the texels of the layers not kept 8-bit.
    layer_texels : list of str
        Per layer ``"srgb8"``, ``"srgb16"``, ``"float"``, ``"half"`` or ``"empty"``.
    """

    layer_offset: np.ndarray
    tex_info: np.ndarray
    texels: np.ndarray
    texels8: np.ndarray
    lut8: np.ndarray
    triangles: np.ndarray
    tri_window: np.ndarray
    precision: str
    layer_texels: list
    texels16: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.uint16))
    lut16: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    tri_cells: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.uint32))

    _FIELDS = ("precision", "layer_texels")

    @property
    def layer_count(self) -> int:
        return len(self.layer_offset)

    @property
    def texel_count(self) -> int:
        return len(self.texels) + len(self.texels8) + len(self.texels16)

    @property
    def texture_bytes(self) -> int:
        return int(self.texels.nbytes + self.texels8.nbytes + self.texels16.nbytes)

    def without_srgb16(self) -> "TextureAtlas":
        """This atlas with its 16-bit layers decoded into its float / half texels (the same values: the
        decode is exact), for a device without double precision; itself when it has none."""
        if "srgb16" not in self.layer_texels:
            return self
        tex_info = np.array(self.tex_info, copy=True)
        parts, base = [np.asarray(self.texels)], len(self.texels)
        for i, kind in enumerate(self.layer_texels):
            if kind == "srgb16":
                b, w, h = (int(v) for v in tex_info[i, [0, 3, 4]])
                parts.append(decode_srgb16(self.texels16[b:b + w * h], self.lut16).astype(self.texels.dtype))
                tex_info[i, 0], tex_info[i, 5] = base, 0
                base += w * h
        kinds = [self.precision if k == "srgb16" else k for k in self.layer_texels]
        return dataclasses_replace(self, tex_info=tex_info, texels=np.concatenate(parts), layer_texels=kinds,
                                   texels16=np.zeros((0, 4), np.uint16), lut16=np.zeros(0, np.float64))

    def to_arrays(self) -> tuple[dict, dict]:
        """``(arrays, fields)``: every array by name, and the plain fields (JSON-friendly)."""
        arrays = {f.name: getattr(self, f.name) for f in dataclass_fields(self) if f.name not in self._FIELDS}
        return arrays, {"precision": self.precision, "layer_texels": list(self.layer_texels)}

    @classmethod
    def from_arrays(cls, arrays: dict, fields: dict) -> "TextureAtlas":
        """The atlas of :meth:`to_arrays`' output; arrays are used as given (memory-mapped ones stay so)."""
        if fields["precision"] not in ("float", "half"):
            raise ValueError(f"atlas precision {fields['precision']!r}; expected 'float' or 'half'")
        return cls(precision=fields["precision"], layer_texels=list(fields["layer_texels"]),
                   **{k: arrays[k] for k in arrays})


def _crop(tex: np.ndarray, cx0: int, cy0: int, cw: int, ch: int) -> np.ndarray:
    """The window ``[cx0, cx0 + cw) x [cy0, cy0 + ch)`` of ``tex`` as float32 texels, zero outside it."""
    out = np.zeros((ch, cw, 4), np.float32)
    h, w = tex.shape[:2]
    xa, ya, xb, yb = max(cx0, 0), max(cy0, 0), min(cx0 + cw, w), min(cy0 + ch, h)
    if xa < xb and ya < yb:
        out[ya - cy0:yb - cy0, xa - cx0:xb - cx0] = tex[ya:yb, xa:xb]
    return out


def reader_codes(codes: np.ndarray, tables, lut: np.ndarray, filled: np.ndarray) -> np.ndarray | None:
    """An 8-bit layer as the reader decoded it: its codes, with the table entries of its alpha codes
    taken from the reader's decode (``io.images.u8_decode_tables``, the floats the reader gives for
    those codes, bit for bit), so nothing is recovered from floats. None when an entry another layer
    filled disagrees (every 8-bit sRGB file agrees: one conversion).

    Parameters
    ----------
    codes : ndarray (h, w, 4) uint8
        Colour codes and alpha code per texel (``io.images.ImageTexels.codes``).
    tables : io.images.U8Tables
        ``colour[(a << 8) + c]`` and ``alpha[a]``.
    lut, filled : ndarray (LUT8_ALPHA + 256,)
        As :func:`srgb8_texels`; updated only on success.
    """
    c = np.asarray(codes)
    # The entries of every alpha code the file can hold: all of them, or 255 alone for a file without
    # alpha (its table's other rows are unused zeros). No count of the codes used: the table is exact.
    used_a = np.arange(256) if tables.alpha_ch >= 0 else np.array([255])
    used_c = ((used_a[:, None] << 8) + np.arange(256)).reshape(-1)
    keys = np.concatenate([used_c, LUT8_ALPHA + used_a])
    vals = np.concatenate([tables.colour[used_c], tables.alpha[used_a]]).astype(np.float32).view(np.uint32)
    known = filled[keys]
    if np.any(lut.view(np.uint32)[keys[known]] != vals[known]):
        return None
    lut.view(np.uint32)[keys] = vals
    filled[keys] = True
    return c


def decode_srgb16(codes: np.ndarray, lut16: np.ndarray) -> np.ndarray:
    """Float32 texels of 16-bit ``codes`` (n, 4) by ``lut16`` (raster.h dt_texel16, on the host)."""
    c = np.asarray(codes, np.intp)
    a = np.asarray(lut16, np.float64)[LUT16_ALPHA + c[:, 3]]
    out = np.empty(c.shape, np.float32)
    out[:, :3] = lut16[c[:, :3]] * a[:, None]
    out[:, 3] = a
    return out


def _srgb16_tables(read, lut16):
    """The ``lut16`` of a 16-bit read (its tables, which every 16-bit sRGB file shares), or None when it
    differs from the one already in use."""
    mine = np.concatenate([read.tables.linear, read.tables.alpha]).astype(np.float64)
    if lut16 is not None and not np.array_equal(lut16.view(np.uint64), mine.view(np.uint64)):
        return None
    return mine


def _pack_layers(textures, precision: str, float_budget: int, eight_bit=None, fp64: bool = False):
    """Crop and pack every layer; return ``(tex_info, texels, texels8, lut8, precision, layer_texels,
    texels16, lut16)``."""
    tex_info = np.zeros((max(len(textures), 1), 8), np.int32)
    lut8, filled = new_lut8()
    lut16 = None
    crops, texels8, texels16, kinds = [], [], [], []
    base = base8 = base16 = 0
    eight_bit = list(eight_bit) if eight_bit is not None else [None] * len(textures)
    for i, tex in enumerate(textures):
        read = eight_bit[i]
        box = support_box(tex) if read is None else read.box    # the reader's box: its visible texels
        if box is None:
            kinds.append("empty")
            tex_info[i] = (base, 0, 0, 0, 0, 0, 0, 0)
            continue
        x0, y0, x1, y1 = box
        cx0, cy0 = x0 - TEX_BORDER, y0 - TEX_BORDER
        cw, ch = x1 - x0 + 2 * TEX_BORDER, y1 - y0 + 2 * TEX_BORDER
        floats = tex if read is None else None
        found = None
        if precision == "auto" and read is not None and read.bits == 16:
            table = _srgb16_tables(read, lut16) if fp64 else None
            if table is not None:
                lut16 = table
                crop = np.zeros((ch, cw, 4), np.uint16)          # the border decodes to zero (alpha code 0)
                crop[TEX_BORDER:TEX_BORDER + y1 - y0, TEX_BORDER:TEX_BORDER + x1 - x0] = read.codes[y0:y1, x0:x1]
                texels16.append(crop.reshape(-1, 4))
                kinds.append("srgb16")
                tex_info[i] = (base16, cx0, cy0, cw, ch, 2, 0, 0)
                base16 += cw * ch
                continue
        elif precision == "auto" and read is not None:
            found = reader_codes(read.codes[y0:y1, x0:x1], read.tables, lut8, filled)
        if precision == "auto" and found is None:
            floats = np.asarray(tex if read is None else read.texels)
            found = srgb8_texels(floats[y0:y1, x0:x1], lut8, filled)
        if found is not None:
            crop = np.zeros((ch, cw, 4), np.uint8)           # the border decodes to zero (lut8[0] = 0)
            crop[TEX_BORDER:TEX_BORDER + y1 - y0, TEX_BORDER:TEX_BORDER + x1 - x0] = found
            texels8.append(crop.reshape(-1, 4))
            kinds.append("srgb8")
            tex_info[i] = (base8, cx0, cy0, cw, ch, 1, 0, 0)
            base8 += cw * ch
            continue
        floats = np.asarray(read.texels if floats is None else floats, np.float32)
        crops.append(_crop(floats, cx0, cy0, cw, ch).reshape(-1, 4))
        kinds.append(None)
        tex_info[i] = (base, cx0, cy0, cw, ch, 0, 0, 0)
        base += cw * ch
    if precision == "auto":
        precision = "float" if 16 * base <= float_budget else "half"
    texels = np.concatenate(crops) if crops else np.zeros((0, 4), np.float32)
    if precision == "half":
        texels = texels.astype(np.float16)     # round to nearest even, as vstore_half4_rte
    texels8 = np.concatenate(texels8) if texels8 else np.zeros((0, 4), np.uint8)
    texels16 = np.concatenate(texels16) if texels16 else np.zeros((0, 4), np.uint16)
    lut16 = lut16 if lut16 is not None else np.zeros(0, np.float64)
    return tex_info, texels, texels8, lut8, precision, [k or precision for k in kinds], texels16, lut16


def drawing_list(meshes, textures):
    """Every layer's triangles that can draw something, in drawing order, with their sample windows.

    ``meshes`` and ``textures``: per layer, its mesh and its texels or codes (what
    :func:`build_atlas` takes). Returns ``(triangles, tri_window, tri_cells)`` as the atlas holds
    them; a caller that re-meshes some layers (the preview) may call it per layer and join the lists.
    """
    offsets = np.concatenate([[0], np.cumsum([len(m.rest) for m in meshes], dtype=np.int64)])

    def layer(i):
        m, tex = meshes[i], textures[i]
        mask = visible_texels(tex)
        box = support_windows(m.rest, m.triangles, tex, mask)
        keep = box[:, 0] >= 0
        tri = np.column_stack([np.asarray(m.triangles)[keep].astype(np.int64) + offsets[i],
                               np.full(int(keep.sum()), i, np.int64)]).reshape(-1, 4)
        # The rest-position window in which a sample can be non-zero, widened by 1/64 px so
        # float rounding of u can never cut off a pixel that samples a non-zero texel.
        b = box[keep].astype(np.float64)
        win = (np.column_stack([b[:, :2] - 0.5, b[:, 2:] + 1.5])
               + [-WINDOW_EPS, -WINDOW_EPS, WINDOW_EPS, WINDOW_EPS]).astype(np.float32).reshape(-1, 4)
        return (tri, win) + support_cells(win, mask)

    # NumPy releases the GIL in these array passes: two threads take ~0.6 of one's time (20k demo).
    if len(meshes) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="dyntex-atlas") as pool:
            parts = list(pool.map(layer, range(len(meshes))))
    else:
        parts = [layer(i) for i in range(len(meshes))]
    tris, windows, cells, scales = (list(p) for p in zip(*parts)) if parts else ([], [], [], [])
    triangles = np.ascontiguousarray(np.concatenate(tris) if tris else np.zeros((0, 4)), np.int32)
    window = np.ascontiguousarray(np.concatenate(windows) if windows else np.zeros((0, 4)), np.float32)
    cells = np.concatenate(cells) if cells else np.zeros(0, np.uint64)
    scale = np.concatenate(scales) if scales else np.zeros((0, 2), np.float32)
    return triangles, window.reshape(-1, 4), _cell_records(cells, scale)


def _cell_records(cells: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``tri_cells`` rows (T, 4) uint32: the cell bits' low and high words, then the two scales' bits."""
    out = np.empty((len(cells), 4), np.uint32)
    out[:, 0] = (cells & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    out[:, 1] = (cells >> np.uint64(32)).astype(np.uint32)
    out[:, 2:] = np.ascontiguousarray(scale, np.float32).reshape(-1, 2).view(np.uint32)
    return np.ascontiguousarray(out)


def build_atlas(scene, textures, meshes, *, precision: str = "auto", memory_bytes: int | None = None,
                eight_bit=None, coded=None, fp64: bool = False) -> TextureAtlas:
    """The texture atlas of ``scene``'s layers.

    Parameters
    ----------
    scene : Scene
        Layer offsets.
    textures : list of ndarray (h, w, 4) float32
        Premultiplied linear RGBA per layer, as ``images.read_image`` returns them.
    meshes : list of mesh.LayerMesh
        One per layer (``mesh.build_meshes``).
    precision : {"auto", "float", "half"}
        "auto": layers whose texels are exactly 8-bit values stay 8-bit (uchar4 and an exact decode
        table); the others are float4 (exact) while they fit the budget, else half4. "float" /
        "half": every layer so.
    memory_bytes : int, optional
        The device's memory: "auto" keeps float4 textures within a quarter of it, too.
    coded : list of (io.images.ImageTexels or None), optional
        Per layer, what the reader read of an 8-bit or 16-bit file (its codes and their decode), else
        None. Such a layer's entry in ``textures`` may be those codes instead of floats (colour codes 0
        where the alpha code is, so only its visible texels are non-zero, which is all the drawing list
        reads); it is stored from its codes (8-bit: :func:`reader_codes`; 16-bit: as they are, with
        ``fp64``), its floats decoded only if needed. ``eight_bit`` is the same argument's older name.
    fp64 : bool
        Whether the device computes in double precision (``cl_khr_fp64``): 16-bit layers are stored
        16-bit only then (their decode is a float64 product), else as float / half texels.

    Returns
    -------
    TextureAtlas
    """
    if precision not in PRECISIONS:
        raise ValueError(f"texture_precision must be 'auto', 'float' or 'half', not {precision!r}")
    if len(textures) != len(scene.layers) or len(meshes) != len(scene.layers):
        raise ValueError(f"need one texture and one mesh per layer: {len(scene.layers)} layers, "
                         f"{len(textures)} textures, {len(meshes)} meshes")
    budget = TEXTURE_FLOAT_BUDGET_BYTES if memory_bytes is None else min(memory_bytes // 4, TEXTURE_FLOAT_BUDGET_BYTES)
    coded = coded if coded is not None else eight_bit
    tex_info, texels, texels8, lut8, precision, kinds, texels16, lut16 = _pack_layers(
        textures, precision, budget, coded, fp64)
    triangles, tri_window, tri_cells = drawing_list(meshes, textures)
    return TextureAtlas(
        layer_offset=np.array([layer.offset for layer in scene.layers], np.float64).reshape(-1, 2),
        tex_info=tex_info, texels=texels, texels8=texels8, lut8=lut8, triangles=triangles,
        tri_window=tri_window, precision=precision, layer_texels=kinds, texels16=texels16, lut16=lut16,
        tri_cells=tri_cells)
