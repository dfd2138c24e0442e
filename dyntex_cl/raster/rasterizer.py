"""The rasterizer: deformed layer meshes composited into frames (METHOD.md sections 7 and 8).

Stage order (STYLE.md habit 7): scene -> rig -> dynamics -> pose -> skin -> **raster** -> output.

The device work is a column of stages in the shape of cudaraster, one kernel
file each, beside this module:

1. ``raster_setup.cl``  per triangle and frame: fixed-point edge functions with
   the top-left fill rule, pixel bounding box, inverse-affine map to the rest
   position in the layer texture;
2. ``raster_bin.cl``    per triangle and frame: append to the bin of every screen
   tile its box touches (fixed capacity per tile, planned from the rest pose;
   an overflow is detected, the bins re-sized from the exact counts and the
   batch binned again: nothing is dropped);
3. ``raster_tile.cl``   per tile and frame: sort the bin into drawing order
   (layer, then triangle), then for each covered pixel the bilinear sample of
   the layer texture composited "over" the pixels behind, and the pixel
   encoded for the output format as the tile is written;
4. ``resolve.cl``       the same encodings for a float frame already in memory.

Frames are batched on the second NDRange dimension of every stage, as many
per launch as ``batch_bytes`` allows. Pixels whose samples can only be
transparent are skipped, and triangles with no others left out of the
drawing list: they would composite zero (:func:`support_windows`).

Textures are stored compactly: each layer is cropped on the device to the box
of its non-transparent texels plus a one-texel transparent border. A layer whose
texels are exactly 8-bit values (an 8-bit file) stays 8-bit, uchar4 codes decoded
by a table into the very float32 texels the reader gives, before filtering
(:func:`srgb8_texels`): the same frames, bit for bit, at a quarter of the bytes.
Other layers are premultiplied linear float4 (exact: a still frame reproduces the
float64 composite to float32 rounding) while they fit ``TEXTURE_FLOAT_BUDGET_BYTES``
and a quarter of the device, else half floats, which halve memory and bandwidth
for a relative rounding error of at most 2^-11 per texel (the still-composite
tests check both, each with its tolerance).

Examples
--------
>>> rast = Rasterizer(rt, scene, textures, meshes)           # doctest: +SKIP
>>> frames = rast.render(vertices_dev, 4, "srgb8")           # doctest: +SKIP
>>> frames.shape, frames.dtype                               # doctest: +SKIP
((4, 720, 1280, 4), dtype('uint8'))
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.images import FLOAT_FORMATS, linear_to_srgb
from ..io.layered import read_layer
from ..scene.parse import split_image_ref

TEXTURE_FLOAT_BUDGET_BYTES = 1 << 30   # float4 textures up to 1 GiB (and a quarter of the device)
ENCODINGS = ("float", "half", "srgb8")
TEX_BORDER = 1                   # raster.h DT_TEX_BORDER
SUBPIXEL = 256                   # raster.h DT_SUBPIXEL
BIN_SLACK = 16                   # extra bin room per tile on top of twice the rest count
WINDOW_EPS = 1.0 / 64.0          # px of slack around a triangle's sample window (rounding of u is ~1e-4)
DEFAULT_BATCH_BYTES = 256 * 2**20


def encoding_for(path) -> str:
    """The ``render`` encoding for an output file: ``"float"`` for float formats (EXR), else ``"srgb8"``.

    Parameters
    ----------
    path : str or Path
        Output file name or pattern; only its extension matters.

    Returns
    -------
    str
    """
    return "float" if Path(str(path)).suffix.lower() in FLOAT_FORMATS else "srgb8"


def _srgb8_code(x):
    """encode_for_file's 8-bit code of straight linear colour x (float64 NumPy)."""
    return np.round(np.clip(linear_to_srgb(np.clip(x, 0, 1)), 0, 1) * 255.0)


def _alpha8_code(x):
    """encode_for_file's 8-bit code of alpha x."""
    return np.round(np.clip(x, 0.0, 1.0) * 255.0)


CODE_SHIFT = 15                                              # raster.h DT_CODE_SHIFT
CODE_BUCKETS = (int(np.float32(1.0).view(np.uint32)) >> CODE_SHIFT) + 1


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


def code_tables():
    """The tables of ``dt_code8`` (raster.h): sRGB colour then alpha.

    For each code, ``lut[b]`` is the code of the first float of bucket ``b``
    (``bits >> CODE_SHIFT``) and ``thr`` its thresholds (:func:`code_thresholds`);
    a bucket holds at most one threshold (checked), so ``lut[b] + (x >= thr[lut[b] + 1])``
    is the code of any float ``x`` in [0, 1].

    Returns
    -------
    lut : ndarray (2 * CODE_BUCKETS,) uint8
    thr : ndarray (2 * 257,) float32
    """
    luts, thrs = [], []
    starts = (np.arange(CODE_BUCKETS, dtype=np.uint32) << CODE_SHIFT).view(np.float32)
    ends = (np.arange(1, CODE_BUCKETS + 1, dtype=np.uint32) << CODE_SHIFT).view(np.float32)
    for code in (_srgb8_code, _alpha8_code):
        thr = code_thresholds(code)
        first = np.searchsorted(thr[1:256], starts, side="right")      # thresholds <= bucket start
        inside = np.searchsorted(thr[1:256], ends, side="left") - first  # thresholds in (start, end)
        if inside.max() > 1:
            raise AssertionError("CODE_SHIFT too coarse: a bucket holds two thresholds")
        luts.append(first.astype(np.uint8))
        thrs.append(thr)
    return np.concatenate(luts), np.concatenate(thrs)


def support_box(texture: np.ndarray):
    """Box of the non-transparent texels of a premultiplied RGBA texture.

    A texel is non-transparent when any premultiplied channel is non-zero
    (premultiplied colour with zero alpha still adds light).

    Parameters
    ----------
    texture : ndarray (H, W, 4)

    Returns
    -------
    tuple or None
        ``(x0, y0, x1, y1)`` with exclusive ends, or None when every texel is zero.
    """
    mask = np.any(texture != 0, axis=-1)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


LUT8_ALPHA = 65536                # raster.h DT_LUT8_ALPHA


def new_lut8() -> tuple[np.ndarray, np.ndarray]:
    """An empty decode table of 8-bit texels (kernels/raster.h) and its filled-entry mask.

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
    a = np.round(alpha * 255.0).astype(np.int64)
    safe = np.where(a > 0, alpha, 1.0)[..., None]
    straight = np.where(a[..., None] > 0, tex[..., :3] / safe, 0.0)
    c = np.round(np.clip(linear_to_srgb(np.clip(straight, 0.0, 1.0)), 0.0, 1.0) * 255.0).astype(np.int64)
    c[a == 0] = 0
    keys = np.concatenate([(a[..., None] << 8) + c, LUT8_ALPHA + a[..., None]], axis=-1).ravel()
    vals = tex.reshape(-1).view(np.uint32)
    # Every key must have one value: sort by key, compare neighbours, and agree with the table.
    order = np.argsort(keys, kind="stable")
    ks, vs = keys[order], vals[order]
    same = ks[1:] == ks[:-1]
    if np.any(vs[1:][same] != vs[:-1][same]):
        return None
    first = np.concatenate([[True], ~same])
    uk, uv = ks[first], vs[first]
    known = filled[uk]
    if np.any(lut.view(np.uint32)[uk[known]] != uv[known]):
        return None
    lut.view(np.uint32)[uk] = uv
    filled[uk] = True
    return np.concatenate([c, a[..., None]], axis=-1).astype(np.uint8)


def texel_report(textures) -> str:
    """How ``Rasterizer`` (texture_precision "auto") stores each layer, for ``dyntex check``.

    8-bit layers (:func:`srgb8_texels`) as uchar4; the others as float4 while they fit
    ``TEXTURE_FLOAT_BUDGET_BYTES`` (a device with less than 4x that memory may still pick half4).
    """
    lut, filled = new_lut8()
    kinds, other = [], 0
    for tex in textures:
        box = support_box(tex)
        if box is None:
            kinds.append("empty")
            continue
        x0, y0, x1, y1 = box
        if srgb8_texels(np.asarray(tex)[y0:y1, x0:x1], lut, filled) is not None:
            kinds.append("8-bit sRGB (uchar4, exact)")
        else:
            kinds.append(None)
            other += (x1 - x0 + 2 * TEX_BORDER) * (y1 - y0 + 2 * TEX_BORDER)
    rest = "float4 (exact)" if 16 * other <= TEXTURE_FLOAT_BUDGET_BYTES else "half4"
    kinds = [k or rest for k in kinds]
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


def support_windows(rest, triangles, texture) -> np.ndarray:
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
        Premultiplied RGBA; non-zero means any channel non-zero.

    Returns
    -------
    ndarray (T, 4) int64
        ``(sx0, sy0, sx1, sy1)`` inclusive texel indices, or ``-1`` everywhere for a triangle
        that samples only transparent texels.
    """
    triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
    T = len(triangles)
    out = np.full((T, 4), -1, np.int64)
    mask = np.any(np.asarray(texture) != 0, axis=-1)
    h, w = mask.shape
    if T == 0 or not mask.any():
        return out
    cols = np.arange(w)
    # Per row: the first non-zero column at or after x, and the last at or before x.
    nxt = np.minimum.accumulate(np.where(mask, cols, w)[:, ::-1], axis=1)[:, ::-1]
    prv = np.maximum.accumulate(np.where(mask, cols, -1), axis=1)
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
        left, right = nxt[y, bx0[sel]], prv[y, bx1[sel]]
        has = left <= bx1[sel]
        hit = sel[has]
        sx0[hit] = np.minimum(sx0[hit], left[has])
        sx1[hit] = np.maximum(sx1[hit], right[has])
        sy0[hit] = np.minimum(sy0[hit], y[has])
        sy1[hit] = np.maximum(sy1[hit], y[has])
    found = sx1 >= 0
    out[found] = np.column_stack([sx0, sy0, sx1, sy1])[found]
    return out


def load_background(scene) -> np.ndarray | None:
    """The background image of ``scene`` as float32 (H, W, 4), or None for a colour background.

    Raises
    ------
    InputError
        When the image is not ``scene.width`` x ``scene.height`` (no resizing is done).
    """
    bg = scene.background
    if not isinstance(bg, Path):
        return None
    base, sub = split_image_ref(str(bg))
    img = read_layer(base, sub)
    if img.shape[:2] != (scene.height, scene.width):
        raise InputError(f"{scene.path}: scene.background: image {bg} is {img.shape[1]}x{img.shape[0]} pixels; "
                         f"expected the output size {scene.width}x{scene.height} (backgrounds are not resized)")
    return img


def composite_reference(scene, textures, background=None) -> np.ndarray:
    """The still composite of ``scene``'s layers at rest, in float64 NumPy.

    The host reference of the rasterizer's rest pose: each output pixel centre
    ``p`` samples layer ``l`` bilinearly at ``p - offset_l`` (texel centres at
    ``i + 0.5``, transparent outside the image), and layers are composited
    back to front with premultiplied "over" onto the background.

    Parameters
    ----------
    scene : Scene
    textures : list of ndarray (h, w, 4)
        Premultiplied linear RGBA per layer (``images.read_image``).
    background : ndarray (H, W, 4), optional
        Overrides the scene's background image (a colour background is used as given).

    Returns
    -------
    ndarray (H, W, 4) float64
    """
    H, W = scene.height, scene.width
    if background is None:
        background = load_background(scene)
    if background is None:
        out = np.broadcast_to(np.asarray(scene.background, np.float64), (H, W, 4)).copy()
    else:
        out = np.asarray(background, np.float64).copy()
    px = np.arange(W) + 0.5
    py = np.arange(H) + 0.5
    for layer, tex in zip(scene.layers, textures):
        tex = np.asarray(tex, np.float64)
        h, w = tex.shape[:2]
        fx = px - layer.offset[0] - 0.5          # texel-centre coordinates
        fy = py - layer.offset[1] - 0.5
        x0 = np.floor(fx).astype(np.int64)
        y0 = np.floor(fy).astype(np.int64)
        wx = (fx - x0)[None, :, None]
        wy = (fy - y0)[:, None, None]

        def tap(yy, xx):
            ok = ((yy >= 0) & (yy < h))[:, None] & ((xx >= 0) & (xx < w))[None, :]
            v = tex[np.clip(yy, 0, h - 1)][:, np.clip(xx, 0, w - 1)]
            return np.where(ok[..., None], v, 0.0)

        src = ((1 - wy) * ((1 - wx) * tap(y0, x0) + wx * tap(y0, x0 + 1))
               + wy * ((1 - wx) * tap(y0 + 1, x0) + wx * tap(y0 + 1, x0 + 1)))
        out = src + (1.0 - src[..., 3:4]) * out
    return out


@dataclass
class RasterBatch:
    """Device buffers of one batch of frames (see ``raster.h`` for the layouts)."""

    frames: int                  # frames this batch holds room for
    tri_edge: object             # int8 (F, T)
    tri_c: object                # long4 (F, T)
    tri_map: object              # float8 (F, T)
    tri_bbox: object             # int4 (F, T)
    bin_count: object            # int (F, tiles)
    bins: object                 # int (F, bin_total)
    bins_total: int              # bin_total the bins buffer was sized for
    overflow: object             # int (1)
    frame: object                # (F, H, W) encoded pixels, room for float4

    def release(self):
        """Free the device buffers now rather than at garbage collection."""
        for buf in (self.tri_edge, self.tri_c, self.tri_map, self.tri_bbox, self.bin_count, self.bins,
                    self.overflow, self.frame):
            buf.release()


class Rasterizer:
    """Renders deformed layer meshes of one scene into frames on the device.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    scene : Scene
        Output size, layer offsets and background.
    textures : list of ndarray (h, w, 4) float32
        Premultiplied linear RGBA per layer, as ``images.read_image`` returns them.
    meshes : list of mesh.LayerMesh
        One per layer (``mesh.build_meshes``); their vertices, concatenated in layer
        order, are the vertices that :meth:`render` reads.
    batch_bytes : int, optional
        Device memory one batch of frames may use; sets the frames per launch.
    item_px : int, optional
        Side of the pixel block one work item of the tile stage owns (divides the tile side). By
        default the whole tile on a CPU (one item walks each triangle's box once; measured 2x
        faster on PoCL than a row per item and 6x faster than a pixel per item) and one pixel on
        a GPU.

    Raises
    ------
    InputError
        When the background image does not have the output size.
    """

    def __init__(self, runtime, scene, textures, meshes, *, batch_bytes: int = DEFAULT_BATCH_BYTES,
                 item_px: int | None = None, texture_precision: str = "auto"):
        import pyopencl as cl

        self.rt = runtime
        self.ctx = runtime.ctx
        self.queue = runtime.queue
        self.width, self.height = int(scene.width), int(scene.height)
        if len(textures) != len(scene.layers) or len(meshes) != len(scene.layers):
            raise ValueError(f"need one texture and one mesh per layer: {len(scene.layers)} layers, "
                             f"{len(textures)} textures, {len(meshes)} meshes")
        self.layer_count = len(scene.layers)
        self.layer_offset = np.array([layer.offset for layer in scene.layers], np.float64).reshape(-1, 2)

        tile_log2 = runtime.tunables.tile_log2
        self.tile_size = 1 << tile_log2
        self.tiles_x = -(-self.width // self.tile_size)
        self.tiles_y = -(-self.height // self.tile_size)
        self.tile_count = self.tiles_x * self.tiles_y

        # Geometry: every layer's triangles in one global drawing order (layer, then triangle),
        # less those that cannot draw anything, each with the window of rest positions where its
        # samples can be non-zero (see support_windows).
        vcounts = [len(m.rest) for m in meshes]
        self.vertex_offsets = np.zeros(self.layer_count + 1, np.int64)
        self.vertex_offsets[1:] = np.cumsum(vcounts)
        self.vertex_count = int(self.vertex_offsets[-1])
        tris, windows = [], []
        for i, (m, tex) in enumerate(zip(meshes, textures)):
            box = support_windows(m.rest, m.triangles, tex)
            keep = box[:, 0] >= 0
            tris.append(np.column_stack([m.triangles[keep].astype(np.int64) + self.vertex_offsets[i],
                                         np.full(int(keep.sum()), i, np.int64)]).reshape(-1, 4))
            # The rest-position window in which a sample can be non-zero, widened by 1/64 px so
            # float rounding of u can never cut off a pixel that samples a non-zero texel.
            b = box[keep].astype(np.float64)
            windows.append(np.column_stack([b[:, :2] - 0.5, b[:, 2:] + 1.5]) + [-WINDOW_EPS, -WINDOW_EPS,
                                                                                 WINDOW_EPS, WINDOW_EPS])
        self.triangles = np.ascontiguousarray(np.concatenate(tris) if tris else np.zeros((0, 4)), np.int32)
        self.tri_window = np.ascontiguousarray(np.concatenate(windows) if windows else np.zeros((0, 4)),
                                               np.float32).reshape(-1, 4)
        self.tri_count = len(self.triangles)
        self.rest = np.ascontiguousarray(
            np.concatenate([m.rest for m in meshes]) if meshes else np.zeros((0, 2)), np.float32).reshape(-1, 2)

        mf = cl.mem_flags
        self._mf = mf
        self.triangles_dev = self._const_buffer(self.triangles)
        self.tri_window_dev = self._const_buffer(self.tri_window)
        self.rest_dev = self._const_buffer(self.rest)

        # Compact textures, packed on the device. "auto": layers whose texels are exactly 8-bit
        # values stay 8-bit (uchar4, decoded exactly by a table: the same frames at a quarter of
        # the bytes); the others are float4 (exact) while they fit the budget, else half4
        # (relative rounding 2^-11). "float" / "half": every layer so.
        if texture_precision not in ("auto", "float", "half"):
            raise ValueError(f"texture_precision must be 'auto', 'float' or 'half', not {texture_precision!r}")
        self.tex_info = np.zeros((max(self.layer_count, 1), 8), np.int32)
        self.lut8, filled = new_lut8()
        crops, texels8 = [], []
        self.layer_texels = []                  # per layer: "srgb8", "float", "half" or "empty"
        base = base8 = 0
        for i, tex in enumerate(textures):
            box = support_box(tex)
            if box is None:
                crops.append(None)
                self.layer_texels.append("empty")
                self.tex_info[i] = (base, 0, 0, 0, 0, 0, 0, 0)
                continue
            x0, y0, x1, y1 = box
            cx0, cy0 = x0 - TEX_BORDER, y0 - TEX_BORDER
            cw, ch = x1 - x0 + 2 * TEX_BORDER, y1 - y0 + 2 * TEX_BORDER
            codes = (srgb8_texels(np.asarray(tex)[y0:y1, x0:x1], self.lut8, filled)
                     if texture_precision == "auto" else None)
            if codes is not None:
                crop = np.zeros((ch, cw, 4), np.uint8)           # the border decodes to zero (lut8[0] = 0)
                crop[TEX_BORDER:TEX_BORDER + y1 - y0, TEX_BORDER:TEX_BORDER + x1 - x0] = codes
                texels8.append(crop.reshape(-1, 4))
                crops.append(None)
                self.layer_texels.append("srgb8")
                self.tex_info[i] = (base8, cx0, cy0, cw, ch, 1, 0, 0)
                base8 += cw * ch
                continue
            crops.append((cx0, cy0, cw, ch))
            self.layer_texels.append(None)
            self.tex_info[i] = (base, cx0, cy0, cw, ch, 0, 0, 0)
            base += cw * ch
        self.texel_count = base + base8
        self.texel8_count = base8
        if texture_precision == "auto":
            budget = min(runtime.memory_bytes() // 4, TEXTURE_FLOAT_BUDGET_BYTES)
            texture_precision = "float" if 16 * base <= budget else "half"
        self.texture_precision = texture_precision            # of the layers not kept 8-bit
        self.layer_texels = [t or texture_precision for t in self.layer_texels]
        self._tex_defs = dict(DT_TEX_FLOAT=int(texture_precision == "float"))
        texel_bytes = 16 if texture_precision == "float" else 8
        self.texture_bytes = texel_bytes * base + 4 * base8
        self.tex_dev = cl.Buffer(self.ctx, mf.READ_WRITE, texel_bytes * max(base, 1))
        self.tex8_dev = self._const_buffer(np.concatenate(texels8) if texels8 else np.zeros((1, 4), np.uint8))
        self.lut8_dev = self._const_buffer(self.lut8)
        self.tex_info_dev = self._const_buffer(self.tex_info)
        self.layer_offset_dev = self._const_buffer(self.layer_offset.astype(np.float32).reshape(-1, 2)
                                                   if self.layer_count else np.zeros((1, 2), np.float32))
        pack = runtime.kernel("raster/raster_setup.cl", "pack_layer", **self._tex_defs)
        for i, (tex, crop) in enumerate(zip(textures, crops)):
            if crop is None:
                continue
            img = np.ascontiguousarray(tex, np.float32)
            img_dev = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=img)
            cx0, cy0, cw, ch = crop
            pack(self.queue, (cw, ch), None, img_dev, np.int32(img.shape[1]), np.int32(img.shape[0]),
                 np.int32(cx0), np.int32(cy0), np.int32(cw), np.int32(ch), self.tex_dev,
                 np.int32(self.tex_info[i, 0]))
            self.queue.finish()          # before img_dev is released
            img_dev.release()

        # Background: a colour, or an image of the output size.
        bg_img = load_background(scene)
        self.bg_is_image = bg_img is not None
        if self.bg_is_image:
            self.bg_colour = np.zeros(4, np.float32)
            self.bg_dev = self._const_buffer(np.ascontiguousarray(bg_img, np.float32))
        else:
            self.bg_colour = np.asarray(scene.background, np.float32).reshape(4)
            self.bg_dev = self._const_buffer(np.zeros(4, np.float32))

        # Kernels, fetched once.
        if item_px is None:
            item_px = self.tile_size if runtime.is_cpu else 1
        if item_px < 1 or self.tile_size % item_px:
            raise ValueError(f"item_px {item_px} must divide the tile side {self.tile_size}")
        self.item_w = self.item_h = int(item_px)
        self.items_per_tile = (self.tile_size // self.item_w) * (self.tile_size // self.item_h)
        self.k_setup = runtime.kernel("raster/raster_setup.cl", "setup_triangles", **self._tex_defs)
        self.k_bin = runtime.kernel("raster/raster_bin.cl", "bin_triangles", **self._tex_defs)
        self._tile_defs = dict(DT_RASTER_ITEM_W=self.item_w, DT_RASTER_ITEM_H=self.item_h,
                               DT_BG_IMAGE=int(self.bg_is_image), **self._tex_defs)
        self._k_tile = {}                       # encoding -> raster_tiles, built on first use
        self.k_bare = runtime.kernel("raster/raster_tile.cl", "composite_bare", DT_OUTPUT=0, **self._tile_defs)
        self.k_srgb8 = runtime.kernel("raster/resolve.cl", "resolve_srgb8", **self._tex_defs)
        self.k_half = runtime.kernel("raster/resolve.cl", "resolve_half", **self._tex_defs)
        lut, thr = code_tables()
        self.code_lut_dev = self._const_buffer(lut)
        self.code_thr_dev = self._const_buffer(thr)

        # Bin capacity per tile, from the rest pose.
        self.bin_capacity = 2 * self.rest_tile_counts() + BIN_SLACK
        self.bin_offset = np.zeros(self.tile_count + 1, np.int32)
        self._set_bin_offsets()
        self.retries = 0             # times a batch was binned again after an overflow

        per_frame = (self.tri_count * 112 + self.width * self.height * 16
                     + int(self.bin_offset[-1]) * 4 * 2 + self.tile_count * 4)
        self.batch_frames = int(max(1, min(16, batch_bytes // max(per_frame, 1))))
        self._batch: RasterBatch | None = None

    # ------------------------------------------------------------------ helpers

    def _const_buffer(self, array: np.ndarray):
        import pyopencl as cl

        array = np.ascontiguousarray(array)
        if array.nbytes == 0:                     # OpenCL buffers cannot be empty
            return cl.Buffer(self.ctx, self._mf.READ_ONLY, 16)
        return cl.Buffer(self.ctx, self._mf.READ_ONLY | self._mf.COPY_HOST_PTR, hostbuf=array)

    def _set_bin_offsets(self):
        import pyopencl as cl

        self.bin_offset[1:] = np.cumsum(self.bin_capacity)
        self.bin_total = int(self.bin_offset[-1])
        self.bin_offset_dev = cl.Buffer(self.ctx, self._mf.READ_ONLY | self._mf.COPY_HOST_PTR, hostbuf=self.bin_offset)

    def rest_vertices(self) -> np.ndarray:
        """Rest positions of all vertices in output-frame pixels, (V, 2) float32: the undeformed pose."""
        out = np.empty((self.vertex_count, 2), np.float32)
        for i in range(self.layer_count):
            a, b = self.vertex_offsets[i], self.vertex_offsets[i + 1]
            out[a:b] = self.rest[a:b].astype(np.float64) + self.layer_offset[i]
        return out

    def rest_tile_counts(self) -> np.ndarray:
        """Triangles per screen tile at rest, (tiles,) int64, from their pixel boxes (as binning counts them)."""
        counts = np.zeros((self.tiles_y + 1, self.tiles_x + 1), np.int64)
        if self.tri_count == 0:
            return counts[:-1, :-1].ravel()
        v = self.rest_vertices().astype(np.float64)
        q = np.rint(v[self.triangles[:, :3]] * SUBPIXEL).astype(np.int64)       # (T, 3, 2) subpixels
        lo, hi = q.min(axis=1), q.max(axis=1)
        x0 = np.maximum(-((-(lo[:, 0] - SUBPIXEL // 2)) // SUBPIXEL), 0)
        y0 = np.maximum(-((-(lo[:, 1] - SUBPIXEL // 2)) // SUBPIXEL), 0)
        x1 = np.minimum((hi[:, 0] - SUBPIXEL // 2) // SUBPIXEL, self.width - 1)
        y1 = np.minimum((hi[:, 1] - SUBPIXEL // 2) // SUBPIXEL, self.height - 1)
        ok = (x0 <= x1) & (y0 <= y1)
        s = self.tile_size
        tx0, tx1, ty0, ty1 = x0[ok] // s, x1[ok] // s, y0[ok] // s, y1[ok] // s
        # Count every tile of each box with a 2D difference array.
        np.add.at(counts, (ty0, tx0), 1)
        np.add.at(counts, (ty0, tx1 + 1), -1)
        np.add.at(counts, (ty1 + 1, tx0), -1)
        np.add.at(counts, (ty1 + 1, tx1 + 1), 1)
        counts = counts.cumsum(axis=0).cumsum(axis=1)
        return counts[:-1, :-1].ravel()

    # ------------------------------------------------------------------ stages

    def new_batch(self, frames: int) -> RasterBatch:
        """Allocate the device buffers of a batch of ``frames`` frames."""
        import pyopencl as cl

        mf = self._mf
        T = max(self.tri_count, 1)
        F = int(frames)
        return RasterBatch(
            frames=F,
            tri_edge=cl.Buffer(self.ctx, mf.READ_WRITE, 32 * T * F),
            tri_c=cl.Buffer(self.ctx, mf.READ_WRITE, 32 * T * F),
            tri_map=cl.Buffer(self.ctx, mf.READ_WRITE, 32 * T * F),
            tri_bbox=cl.Buffer(self.ctx, mf.READ_WRITE, 16 * T * F),
            bin_count=cl.Buffer(self.ctx, mf.READ_WRITE, 4 * self.tile_count * F),
            bins=cl.Buffer(self.ctx, mf.READ_WRITE, 4 * max(self.bin_total, 1) * F),
            bins_total=self.bin_total,
            overflow=cl.Buffer(self.ctx, mf.READ_WRITE, 4),
            frame=cl.Buffer(self.ctx, mf.READ_WRITE, 16 * self.width * self.height * F),
        )

    def setup(self, batch: RasterBatch, vertices_dev, frame0: int, frames: int):
        """Triangle setup of ``frames`` frames of ``vertices_dev`` (float2 (F, V)) from frame ``frame0``."""
        if self.tri_count == 0:
            return
        self.k_setup(self.queue, (_round_up(self.tri_count, 64), frames), None,
                     vertices_dev, np.int32(self.vertex_count), np.int32(frame0),
                     self.triangles_dev, np.int32(self.tri_count), self.rest_dev,
                     np.int32(self.width), np.int32(self.height),
                     batch.tri_edge, batch.tri_c, batch.tri_map, batch.tri_bbox)

    def bin(self, batch: RasterBatch, frames: int):
        """Bin the set-up triangles into tiles; on overflow re-size the bins and bin again."""
        import pyopencl as cl

        while True:
            if batch.bins_total != self.bin_total:
                batch.bins.release()
                batch.bins = cl.Buffer(self.ctx, self._mf.READ_WRITE, 4 * max(self.bin_total, 1) * batch.frames)
                batch.bins_total = self.bin_total
            cl.enqueue_fill_buffer(self.queue, batch.bin_count, np.int32(0), 0, 4 * self.tile_count * frames)
            if self.tri_count == 0:
                return
            cl.enqueue_fill_buffer(self.queue, batch.overflow, np.int32(0), 0, 4)
            self.k_bin(self.queue, (_round_up(self.tri_count, 64), frames), None,
                       batch.tri_bbox, np.int32(self.tri_count), np.int32(self.tiles_x), np.int32(self.tile_count),
                       self.bin_offset_dev, np.int32(self.bin_total), batch.bin_count, batch.bins, batch.overflow)
            flag = np.zeros(1, np.int32)
            cl.enqueue_copy(self.queue, flag, batch.overflow)
            if not flag[0]:
                return
            # The counts kept growing past the capacity: they are exactly the room needed.
            counts = np.empty((frames, self.tile_count), np.int32)
            cl.enqueue_copy(self.queue, counts, batch.bin_count)
            need = counts.max(axis=0).astype(np.int64)
            self.bin_capacity = np.maximum(self.bin_capacity, need + need // 4 + BIN_SLACK)
            self._set_bin_offsets()
            self.retries += 1

    def tile_kernel(self, encoding: str):
        """``raster_tiles`` specialised for ``encoding`` (built once, kept)."""
        knl = self._k_tile.get(encoding)
        if knl is None:
            knl = self.rt.kernel("raster/raster_tile.cl", "raster_tiles", DT_OUTPUT=_OUTPUT_CODE[encoding], **self._tile_defs)
            self._k_tile[encoding] = knl
        return knl

    def tile(self, batch: RasterBatch, frames: int, encoding: str = "float"):
        """Tile raster of a binned batch into ``batch.frame``, encoded as ``encoding``."""
        knl = self.tile_kernel(_check_encoding(encoding))
        knl(self.queue, (self.tile_count * self.items_per_tile, frames), (self.items_per_tile, 1),
            batch.tri_edge, batch.tri_c, batch.tri_map, batch.tri_bbox, self.tri_window_dev,
            np.int32(self.tri_count), batch.bins, self.bin_offset_dev, np.int32(batch.bins_total), batch.bin_count,
            np.int32(self.tiles_x), np.int32(self.tile_count), self.tex_dev, self.tex_info_dev,
            self.tex8_dev, self.lut8_dev, self.bg_colour, self.bg_dev, np.int32(self.width), np.int32(self.height),
            self.code_lut_dev, self.code_thr_dev, batch.frame)

    def download(self, frame_dev, frames: int, encoding: str, out=None) -> np.ndarray:
        """Copy ``frames`` frames of encoded pixels from the device into ``out`` (frames, H, W, 4)."""
        import pyopencl as cl

        if out is None:
            out = np.empty((frames, self.height, self.width, 4), _DTYPES[_check_encoding(encoding)])
        if out.size:
            cl.enqueue_copy(self.queue, out, frame_dev)
        return out

    def encode(self, src_dev, count: int, encoding: str, dst_dev=None):
        """Encode ``count`` float4 premultiplied linear pixels of ``src_dev`` with ``resolve.cl``.

        Returns the destination buffer (``dst_dev`` or a new one); ``"float"`` needs no
        work and returns ``src_dev``.
        """
        import pyopencl as cl

        if _check_encoding(encoding) == "float":
            return src_dev
        if dst_dev is None:
            dst_dev = cl.Buffer(self.ctx, self._mf.READ_WRITE, max(16, count * 4 * _DTYPES[encoding]().itemsize))
        gsize = (_round_up(count, 256),)
        if encoding == "srgb8":
            self.k_srgb8(self.queue, gsize, None, src_dev, dst_dev, np.int32(count), self.code_lut_dev,
                         self.code_thr_dev)
        else:
            self.k_half(self.queue, gsize, None, src_dev, dst_dev, np.int32(count))
        return dst_dev

    def render(self, vertices_dev, nframes: int, encoding: str = "float") -> np.ndarray:
        """Render ``nframes`` frames of deformed vertices.

        Parameters
        ----------
        vertices_dev : pyopencl.Buffer
            float2 (nframes, V) vertex positions in output-frame pixels, all layers'
            vertices concatenated in layer order (``skin.Skinner.vertices_dev``).
        nframes : int
        encoding : {"float", "half", "srgb8"}
            float32 / float16 premultiplied linear RGBA (EXR), or uint8 straight sRGB
            RGBA (8-bit formats); see :func:`encoding_for`. Encoded on the device.

        Returns
        -------
        ndarray (nframes, H, W, 4)
            One image per frame, float32, float16 or uint8.
        """
        _check_encoding(encoding)
        nframes = int(nframes)
        if self._batch is None or self._batch.frames < min(nframes, self.batch_frames):
            if self._batch is not None:
                self._batch.release()
            self._batch = self.new_batch(min(max(nframes, 1), self.batch_frames))
        batch = self._batch
        out = np.empty((nframes, self.height, self.width, 4), _DTYPES[encoding])
        for f0 in range(0, nframes, batch.frames):
            nb = min(batch.frames, nframes - f0)
            self.setup(batch, vertices_dev, f0, nb)
            self.bin(batch, nb)
            self.tile(batch, nb, encoding)
            self.download(batch.frame, nb, encoding, out[f0:f0 + nb])
        return out

    def render_bare(self, encoding: str = "float") -> np.ndarray:
        """The layers at rest without any mesh (``composite_bare``), (H, W, 4) encoded as ``encoding``.

        The floor of the rasterizer's cost on this device (bench/bench_raster.py)
        and a second device path for the still composite.
        """
        import pyopencl as cl

        frame = cl.Buffer(self.ctx, self._mf.READ_WRITE, 16 * self.width * self.height)
        self.bare(frame)
        enc = self.encode(frame, self.width * self.height, encoding)
        out = self.download(enc, 1, encoding)[0]
        frame.release()
        if enc is not frame:
            enc.release()
        return out

    def bare(self, frame_dev):
        """Enqueue ``composite_bare`` into ``frame_dev`` (float4 (H, W))."""
        self.k_bare(self.queue, (_round_up(self.width, 16), self.height), None,
                    self.tex_dev, self.tex_info_dev, self.tex8_dev, self.lut8_dev, self.layer_offset_dev,
                    np.int32(self.layer_count),
                    self.bg_colour, self.bg_dev, np.int32(self.width), np.int32(self.height), frame_dev)


_OUTPUT_CODE = {"float": 0, "srgb8": 1, "half": 2}             # raster_tile.cl DT_OUTPUT
_DTYPES = {"float": np.float32, "srgb8": np.uint8, "half": np.float16}


def _check_encoding(encoding: str) -> str:
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding {encoding!r}; expected one of {ENCODINGS}")
    return encoding


def _round_up(n: int, m: int) -> int:
    return max(m, -(-int(n) // m) * m)
