"""The procedural demo scene: a meadow with bamboo and a tree, painted with NumPy.

:func:`write_demo` paints layer images and writes a ``scene.toml`` in the
CONTRACT.md format, so that every stage can be tried without a painting. Past
:data:`SKELETON_FILE_ABOVE` skeletons each layer's skeletons go to a skeleton
file (``<layer>.skeletons.npz``) that the layer's table names.

What is painted (back to front)
-------------------------------
* ``background.png``: sky to ground gradient with clouds and two ranges of
  hills. It is the scene's ``[scene].background`` image rather than a layer:
  it never moves, so it needs no mesh and no skeleton, and keeping it out of
  the layers keeps the rule that every sprite of a layer owns skeletons.
* ``meadow-far-NN``: grass blades rooted behind the tree and the bamboo.
* ``tree``: one sprite, a trunk skeleton with branch skeletons whose
  ``parent`` is the trunk; foliage clumps hang on the branches.
* ``bamboo-NN``: segmented stems with darker nodes and narrow leaves that
  start on the stem, so each stem and its leaves form one sprite.
* ``meadow-near-NN``: grass blades (some with a flower) in front.

Sprites that overlap go to different layers, and sprites of one layer never
touch (each keeps a transparent gap of ``_GAP_PX``), so every connected
component of a layer's alpha holds exactly the skeletons drawn on it. A
sprite in front of another it overlaps goes to a later layer while the layer
budget allows (``_place``); in very dense meadows a few crossings are allowed
out of order rather than adding layers without end.

Coordinates: pixel ``(i, j)`` of a layer covers ``[i, i+1) x [j, j+1)``, so
its centre is ``(i + 0.5, j + 0.5)``. Skeleton polylines are the painted
shapes' axes, root first, in layer pixels. Shapes are drawn as unions of
tapered capsules and disks whose coverage is the clipped signed distance of
each pixel centre (``clip(r - d + 0.5, 0, 1)``): an antialiased edge one
pixel wide.

Examples
--------
>>> from dyntex_cl.demo.painter import write_demo
>>> path = write_demo("/tmp/dyntex-demo")                      # doctest: +SKIP
>>> from dyntex_cl.scene.parse import load_scene
>>> len(load_scene(path).skeletons)                            # doctest: +SKIP
120
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from types import SimpleNamespace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..color import encode_srgb8_levels, srgb_to_linear
from ..io.writer import write_image

DEMO_DEFAULT_SKELETONS = 120
# A scene of more skeletons keeps them in one skeleton file per layer (<layer>.skeletons.npz): a
# 20,000-skeleton scene is 4 MB of TOML tables that take a cold start longer to decode than its arrays.
SKELETON_FILE_ABOVE = 2000
DEMO_DEFAULT_SIZE = (1280, 720)
MIN_SKELETONS, MAX_SKELETONS = 10, 20000
MIN_SIDE_PX, MAX_SIDE_PX = 64, 8192

FPS = 30
PERIOD_S = 8.0
# Highest modal frequency any skeleton may have, as a fraction of fps / 2:
# modes are dropped until the r-th mode (w_r = w_1 (b_r / b_1)^2) lies below it.
_MODE_LIMIT_OF_NYQUIST = 0.6
_MODE_RATIOS = (1.0, 6.2669, 17.5475, 34.3861)   # (b_r / b_1)^2, METHOD.md section 2

_GAP_PX = 1.5           # transparent distance kept between two sprites of one layer
# Distance fields are computed this far beyond a shape's edge, enough for the gap mask.
_FIELD_REACH_PX = _GAP_PX + 1.5
_LAYER_MARGIN_PX = 4    # transparent border around a layer's sprites (room for the mesh margin)
_MIN_RADIUS_PX = 1.2    # thinnest root: the root pixel stays opaque
_TIP_RADIUS_PX = 0.6    # thinnest tip: a thin line stays 8-connected
_MEADOW_DEPTH = 3.0     # mean number of blades over a meadow pixel; denser N makes blades smaller
_BLADE_LENGTH = 0.15    # front blade length, as a fraction of 720 "unit" px
_BLADE_RADIUS = 0.0045  # front blade half-width at the root, likewise
_MIN_BLADE_PX = 6.0     # shortest blade
_MIN_BLADE_SCALE = 0.3  # blades shrink at most to this fraction before N is refused for the size
_MAX_FOOTPRINT_DEPTH = 7.0  # at the cap: mean number of blades, with their gaps, over a meadow pixel
_MEAN_DEPTH01 = 1.0 / 2.6   # mean of v**1.6 for v uniform: where the mean blade stands
_SHIFT_TRIES = 8        # new positions tried for a blade that fits no layer in depth order


def _lin(rgb):
    """sRGB colour, components 0..1 -> linear float64 (3,)."""
    return srgb_to_linear(np.asarray(rgb, np.float64))


def _encode_srgb8(rgba_premul) -> np.ndarray:
    """Premultiplied linear RGBA (..., 4) -> straight sRGB uint8 RGBA, as PNG stores it.

    Through 65,536 linear levels (:func:`dyntex_cl.color.encode_srgb8_levels`), several times faster
    than the exact rule; the demo scenes' pixels were painted with it.
    """
    return encode_srgb8_levels(rgba_premul)


# --------------------------------------------------------------------------
# painting: antialiased tapered capsules and disks on a premultiplied canvas


def _capsule_field(px, py, axis, radius):
    """Signed distance to a union of tapered capsules, for a batch of polylines.

    ``px`` (B or 1, 1, w) and ``py`` (B or 1, h, 1) are pixel-centre
    coordinates, ``axis`` (B, M, 2) polylines and ``radius`` (B, M) their
    radii; the result has their dtype. Returns ``(field, arc, lat)``, each
    (B, h, w): ``radius - distance`` (px, positive inside) of the nearest
    capsule, the arc fraction 0..1 along the polyline there, and the lateral
    position -1 (left of travel) .. +1 (right). Pixels farther than
    ``_FIELD_REACH_PX`` outside every capsule keep a field of -1e9.
    """
    dtype = np.result_type(px, py)
    axis = np.asarray(axis, dtype)
    radius = np.asarray(radius, dtype)
    shape = (axis.shape[0], py.shape[1], px.shape[2])
    best = np.full(shape, -1e9, dtype)
    arc = np.zeros(shape, dtype)
    lat = np.zeros(shape, dtype)
    seg = np.diff(axis, axis=1)
    seg_len = np.hypot(seg[..., 0], seg[..., 1])                  # (B, M-1)
    cum = np.concatenate([np.zeros(seg_len.shape[:1] + (1,)), np.cumsum(seg_len, axis=1)], axis=1)
    total = np.maximum(cum[:, -1], 1e-9)
    e = (slice(None), None, None)                                   # (B,) -> (B, 1, 1)
    h, w = shape[1], shape[2]
    ox, oy = px[:, 0, 0] - 0.5, py[:, 0, 0] - 0.5                   # each box's top-left
    for k in range(seg.shape[1]):
        # A segment only reaches the pixels near it: the rows and columns that its own
        # box covers in any box of the batch.
        reach = np.maximum(radius[:, k], radius[:, k + 1]) + _FIELD_REACH_PX
        xa, xb, ya, yb = axis[:, k, 0], axis[:, k + 1, 0], axis[:, k, 1], axis[:, k + 1, 1]
        i0 = max(int(np.floor((np.minimum(xa, xb) - reach - ox).min())), 0)
        i1 = min(int(np.ceil((np.maximum(xa, xb) + reach - ox).max())) + 1, w)
        j0 = max(int(np.floor((np.minimum(ya, yb) - reach - oy).min())), 0)
        j1 = min(int(np.ceil((np.maximum(ya, yb) + reach - oy).max())) + 1, h)
        if i0 >= i1 or j0 >= j1:
            continue
        win = (slice(None), slice(j0, j1), slice(i0, i1))
        sx, sy, sl = seg[:, k, 0][e], seg[:, k, 1][e], seg_len[:, k][e]
        dx0, dy0 = px[:, :, i0:i1] - axis[:, k, 0][e], py[:, j0:j1] - axis[:, k, 1][e]
        t = np.clip((dx0 * sx + dy0 * sy) / np.maximum(sl * sl, 1e-12), 0.0, 1.0)
        dx, dy = dx0 - t * sx, dy0 - t * sy
        r = radius[:, k][e] + t * (radius[:, k + 1] - radius[:, k])[e]
        m = r - np.hypot(dx, dy)
        better = m > best[win]
        np.copyto(best[win], m, where=better)
        np.copyto(arc[win], (cum[:, k][e] + t * sl) / total[e], where=better)
        side = (sx * dy - sy * dx) / np.maximum(sl, 1e-9)
        np.copyto(lat[win], np.clip(side / np.maximum(r, 1e-6), -1.0, 1.0), where=better)
    return best, arc, lat


def _shaded(arc, lat, root_rgb, tip_rgb, shade, light):
    """Colour (..., 3): root to tip along ``arc``, darker off the lit side as on a cylinder."""
    rgb = root_rgb * (1.0 - arc[..., None]) + tip_rgb * arc[..., None]
    if shade:
        rgb = rgb * (1.0 - shade * ((lat - light) / (1.0 + abs(light))) ** 2)[..., None]
    return rgb


class _Canvas:
    """A premultiplied linear RGBA patch at integer ``(x0, y0)`` of a larger frame.

    ``field`` keeps the largest signed distance (px, positive inside) of all
    shapes painted, so that a sprite's gap mask comes for free.
    """

    def __init__(self, x0: int, y0: int, w: int, h: int):
        self.x0, self.y0 = int(x0), int(y0)
        self.rgba = np.zeros((h, w, 4), np.float64)
        self.field = np.full((h, w), -1e9)

    @classmethod
    def around(cls, boxes, pad: float):
        """A canvas covering every ``(xmin, ymin, xmax, ymax)`` box grown by ``pad``."""
        b = np.asarray(boxes, np.float64).reshape(-1, 4)
        x0 = math.floor(b[:, 0].min() - pad)
        y0 = math.floor(b[:, 1].min() - pad)
        x1 = math.ceil(b[:, 2].max() + pad)
        y1 = math.ceil(b[:, 3].max() + pad)
        return cls(x0, y0, x1 - x0, y1 - y0)

    def _window(self, xmin, ymin, xmax, ymax):
        h, w = self.field.shape
        i0 = max(math.floor(xmin) - self.x0, 0)
        j0 = max(math.floor(ymin) - self.y0, 0)
        i1 = min(math.ceil(xmax) - self.x0 + 1, w)
        j1 = min(math.ceil(ymax) - self.y0 + 1, h)
        if i0 >= i1 or j0 >= j1:
            return None
        px = (self.x0 + i0 + 0.5 + np.arange(i1 - i0, dtype=np.float64))[None, :]
        py = (self.y0 + j0 + 0.5 + np.arange(j1 - j0, dtype=np.float64))[:, None]
        return (slice(j0, j1), slice(i0, i1)), px, py

    def _over(self, win, cov, rgb, opacity=1.0):
        cov = cov * opacity
        sl = self.rgba[win]
        sl[..., :3] = rgb * cov[..., None] + sl[..., :3] * (1.0 - cov[..., None])
        sl[..., 3] = cov + sl[..., 3] * (1.0 - cov)

    def stroke(self, axis, radius, root_rgb, tip_rgb=None, *, shade=0.0, opacity=1.0, light=-0.35):
        """Paint a union of tapered capsules along ``axis`` (M, 2) with radii ``radius`` (M,).

        Colour goes from ``root_rgb`` to ``tip_rgb`` (linear) along the arc;
        ``shade`` darkens towards the edges as on a cylinder lit from the side
        ``light`` (-1 left ... +1 right of the direction of travel).
        """
        axis = np.asarray(axis, np.float64)
        radius = np.broadcast_to(np.asarray(radius, np.float64), axis.shape[:1])
        tip_rgb = root_rgb if tip_rgb is None else tip_rgb
        reach = float(radius.max()) + _FIELD_REACH_PX
        win = self._window(axis[:, 0].min() - reach, axis[:, 1].min() - reach,
                           axis[:, 0].max() + reach, axis[:, 1].max() + reach)
        if win is None:
            return
        sl, px, py = win
        best, arc, lat = (f[0] for f in _capsule_field(px[None], py[None], axis[None], np.array(radius)[None]))
        cov = np.clip(best + 0.5, 0.0, 1.0)
        rgb = _shaded(arc, lat, np.asarray(root_rgb), np.asarray(tip_rgb), shade, light)
        self._over(sl, cov, rgb, opacity)
        self.field[sl] = np.maximum(self.field[sl], best)

    def disk(self, centre, r, rgb, *, opacity=1.0):
        """Paint an antialiased disk of radius ``r`` px at ``centre``."""
        cx, cy = centre
        reach = r + _FIELD_REACH_PX
        win = self._window(cx - reach, cy - reach, cx + reach, cy + reach)
        if win is None:
            return
        sl, px, py = win
        m = r - np.hypot(px - cx, py - cy)
        self._over(sl, np.clip(m + 0.5, 0.0, 1.0), np.asarray(rgb)[None, None, :], opacity)
        self.field[sl] = np.maximum(self.field[sl], m)


# --------------------------------------------------------------------------
# sprites, skeletons and their assignment to layers


@dataclass
class _Skeleton:
    name: str
    points: np.ndarray          # (M, 2) frame pixels (shifted with the sprite), root first
    freq_hz: float
    amplitude_px: float
    damping_time_s: float
    lean_px: float
    modes: int
    parent: str = ""


@dataclass
class _Sprite:
    x0: int                     # top-left in frame pixels
    y0: int
    pixels: np.ndarray          # (h, w, 4) uint8 straight sRGB
    mask: np.ndarray            # (h, w) bool, alpha > 0
    gap: np.ndarray             # (h, w) bool, within _GAP_PX of the mask
    skeletons: list
    depth: float                # larger = nearer the viewer
    dx: int = 0                 # horizontal shift given by the placement

    @classmethod
    def from_canvas(cls, canvas: _Canvas, skeletons, depth):
        pixels = _encode_srgb8(canvas.rgba)
        # The alpha code of straight 8-bit pixels: alpha 0 reads back as all-zero premultiplied
        # texels, so this is color.visible_texels' rule on what the layer file will hold.
        mask = pixels[..., 3] > 0
        return cls(canvas.x0, canvas.y0, pixels, mask, canvas.field > -0.5 - _GAP_PX, list(skeletons), depth)


def _place(sprites, budget: int, shift_range=None, rng=None):
    """Assign sprites to layers: sprites of one layer never touch; nearer sprites go later.

    Sprites are taken back to front (``depth``). A sprite goes to the first
    layer at or after every layer holding a sprite it overlaps (so it is drawn
    in front of them) where it touches nothing. If none has room, a new layer
    is opened while there are fewer than ``budget``; past the budget the
    sprite is moved sideways within ``shift_range`` (frame x of its root, up to
    ``_SHIFT_TRIES`` places), then put on the highest earlier layer with room
    (out of depth order) at one of those places, and only then on a new layer.

    Returns ``(layers, out_of_order)``: lists of sprites, and a count.
    """
    sprites = sorted(sprites, key=lambda s: s.depth)
    gx0 = min(s.x0 for s in sprites)
    gy0 = min(s.y0 for s in sprites)
    gx1 = max(s.x0 + s.mask.shape[1] for s in sprites)
    gy1 = max(s.y0 + s.mask.shape[0] for s in sprites)
    shape = (gy1 - gy0, gx1 - gx0)
    occupied = []                                  # per layer, bool map of opaque pixels
    top = np.full(shape, -1, np.int32)             # highest layer with an opaque pixel there
    layers = []
    out_of_order = 0

    def window(s, dx):
        i0 = s.x0 + dx - gx0
        j0 = s.y0 - gy0
        return slice(j0, j0 + s.mask.shape[0]), slice(i0, i0 + s.mask.shape[1])

    def fits(layer, s, win):
        return not np.any(occupied[layer][win] & s.gap)

    def put(layer, s, win, dx):
        if layer == len(layers):
            layers.append([])
            occupied.append(np.zeros(shape, bool))
        occupied[layer][win] |= s.mask
        top[win] = np.where(s.mask, np.maximum(top[win], layer), top[win])
        s.dx = dx
        layers[layer].append(s)

    def try_layers(s, dx, ordered):
        if dx and (s.x0 + dx < gx0 or s.x0 + dx + s.mask.shape[1] > gx1):
            return False
        win = window(s, dx)
        lowest = int(top[win][s.mask].max(initial=-1)) + 1
        candidates = range(lowest, len(layers)) if ordered else range(lowest - 1, -1, -1)
        for layer in candidates:
            if fits(layer, s, win):
                put(layer, s, win, dx)
                return True
        if ordered and len(layers) < budget:
            put(len(layers), s, win, dx)
            return True
        return False

    for s in sprites:
        root_x = s.skeletons[0].points[0, 0]
        shifts = [0]
        if shift_range is not None:
            shifts += [int(round(rng.uniform(*shift_range) - root_x)) for _ in range(_SHIFT_TRIES)]
        if any(try_layers(s, dx, True) for dx in shifts):
            continue
        if any(try_layers(s, dx, False) for dx in shifts):
            out_of_order += 1
            continue
        put(len(layers), s, window(s, 0), 0)
    return layers, out_of_order


def _modes_for(freq_hz: float, lo: int, hi: int) -> int:
    """Most modes in ``lo..hi`` whose highest frequency stays below the display limit."""
    limit = _MODE_LIMIT_OF_NYQUIST * FPS / 2.0
    modes = lo
    for r in range(lo, hi + 1):
        if freq_hz * _MODE_RATIOS[r - 1] <= limit:
            modes = r
    return modes


def _integrate_curve(root, length, angle0, bend, n, *, power=2.0):
    """Points of a curve from ``root`` whose angle from straight up grows as ``angle0 + bend * s**power``.

    Angles in radians, positive towards +x; ``n`` segments of equal arc length.
    Works on arrays of curves: ``root`` (..., 2), the others (...).
    """
    s = np.linspace(0.0, 1.0, n + 1)
    mid = (s[:-1] + s[1:]) / 2.0
    ang = np.asarray(angle0)[..., None] + np.asarray(bend)[..., None] * mid ** power
    step = np.asarray(length)[..., None] / n
    dx = np.concatenate([np.zeros(ang.shape[:-1] + (1,)), np.cumsum(np.sin(ang) * step, axis=-1)], axis=-1)
    dy = np.concatenate([np.zeros(ang.shape[:-1] + (1,)), np.cumsum(-np.cos(ang) * step, axis=-1)], axis=-1)
    root = np.asarray(root, np.float64)
    return np.stack([root[..., 0:1] + dx, root[..., 1:2] + dy], axis=-1)


def _point_at(poly, s):
    """The point at arc fraction ``s`` of polyline ``poly`` and the unit tangent there."""
    seg = np.diff(poly, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    target = s * cum[-1]
    k = int(np.clip(np.searchsorted(cum, target, side="right") - 1, 0, len(seg) - 1))
    t = (target - cum[k]) / seg_len[k]
    return poly[k] + t * seg[k], seg[k] / seg_len[k]


# --------------------------------------------------------------------------
# the parts of the scene


@dataclass
class _Layout:
    width: int
    height: int
    unit: float                 # px per "720p pixel": sizes scale with the frame
    horizon_y: float
    tree_x: float
    tree_root_y: float
    bamboo_x: tuple
    skeletons: int
    n_branches: int
    n_bamboo: int
    n_grass: int = field(init=False)

    def __post_init__(self):
        self.n_grass = self.skeletons - 1 - self.n_branches - self.n_bamboo


def _layout(width, height, skeletons) -> _Layout:
    # Sizes follow the height, but a narrow frame shrinks them so the tree still fits across.
    unit = min(height / 720.0, 1.8 * width / 1280.0)
    small = skeletons < 40
    return _Layout(width=width, height=height, unit=unit, horizon_y=0.56 * height, tree_x=0.27 * width,
                   tree_root_y=0.74 * height, bamboo_x=(0.64 * width, 0.95 * width), skeletons=skeletons,
                   n_branches=3 if small else 6, n_bamboo=3 if small else 7)


def _paint_background(lay: _Layout, rng, shadows=()) -> np.ndarray:
    """Sky to ground gradient, clouds, hills and soft ground ``shadows``: (H, W, 3) uint8 sRGB.

    ``shadows`` are ``(x, y, rx, ry, darkness)`` ellipses under the plants'
    roots. Painted in bands of rows, so that large frames stay small in memory.
    """
    W, H = lay.width, lay.height
    hz = lay.horizon_y
    zenith, horizon_sky = _lin((0.24, 0.46, 0.80)), _lin((0.80, 0.88, 0.95))
    far_hill, near_hill = _lin((0.52, 0.64, 0.74)), _lin((0.42, 0.58, 0.40))
    ground_top, ground_bottom = _lin((0.55, 0.66, 0.33)), _lin((0.24, 0.36, 0.13))
    x = np.arange(W, dtype=np.float64) + 0.5

    def ridge(base, amp, waves):
        y = np.full(W, base)
        for _ in range(waves):
            wl = rng.uniform(0.15, 0.7) * W
            y += amp * rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * x / wl + rng.uniform(0, 2 * np.pi))
        return y

    far = ridge(hz - 0.07 * H, 0.025 * H, 4)
    near = ridge(hz - 0.025 * H, 0.015 * H, 4)
    clouds = []
    for _ in range(int(rng.integers(4, 8))):
        cx, cy = rng.uniform(0, W), rng.uniform(0.06, 0.36) * H
        size = rng.uniform(0.05, 0.11) * min(H, W * 0.6)
        puffs = [(cx + rng.normal(0, 1.1) * size, cy + rng.normal(0, 0.18) * size, size * rng.uniform(0.4, 0.8))
                 for _ in range(int(rng.integers(5, 10)))]
        clouds.append(puffs)
    sun = (0.56 * W, 0.22 * H, 0.35 * min(W, H))
    ground_noise = [(rng.uniform(0.05, 0.3) * W, rng.uniform(0, 2 * np.pi), rng.uniform(0.04, 0.09)) for _ in range(5)]

    out = np.empty((H, W, 3), np.uint8)
    band = 256
    for y0 in range(0, H, band):
        y = (np.arange(y0, min(y0 + band, H), dtype=np.float64) + 0.5)[:, None]
        s = np.clip(y / hz, 0.0, 1.0) ** 1.6
        rgb = zenith * (1 - s[..., None]) + horizon_sky * s[..., None]
        rgb = np.broadcast_to(rgb, (len(y), W, 3)).copy()
        glow = np.exp(-((x[None] - sun[0]) ** 2 + (y - sun[1]) ** 2) / (2 * sun[2] ** 2))
        rgb += _lin((1.0, 0.93, 0.75)) * 0.35 * glow[..., None]
        for puffs in clouds:
            # Beyond 4 radii ten puffs add up to < 0.003, far below the 0.23 where the cloud
            # starts (opacity 1.5 * density - 0.35), so only the window around the puffs is painted.
            j0 = np.searchsorted(y[:, 0], min(py - 4 * r / 1.8 for _, py, r in puffs))
            j1 = np.searchsorted(y[:, 0], max(py + 4 * r / 1.8 for _, py, r in puffs))
            i0 = np.searchsorted(x, min(px - 4 * r for px, _, r in puffs))
            i1 = np.searchsorted(x, max(px + 4 * r for px, _, r in puffs))
            if j0 >= j1 or i0 >= i1:
                continue
            yy, xx = y[j0:j1], x[None, i0:i1]
            dens = np.zeros((j1 - j0, i1 - i0))
            for px, py, r in puffs:
                dens += np.exp(-((xx - px) ** 2 + ((yy - py) * 1.8) ** 2) / (2 * r * r))
            a = np.clip(1.5 * dens - 0.35, 0.0, 0.9)[..., None]
            shade = np.clip((yy - min(p[1] for p in puffs)) / (0.5 * puffs[0][2] + 1e-9), 0, 1)
            cloud = _lin((0.99, 0.99, 1.0)) * (1 - 0.25 * shade[..., None])
            rgb[j0:j1, i0:i1] = rgb[j0:j1, i0:i1] * (1 - a) + cloud * a
        for ridge_y, colour, haze in ((far, far_hill, 0.35), (near, near_hill, 0.15)):
            cov = np.clip(y - ridge_y[None] + 0.5, 0.0, 1.0)
            depth = np.clip((y - ridge_y[None]) / (0.08 * H), 0, 1)
            hill = colour * (1 - haze) + horizon_sky * haze
            hill = hill * (1.0 - 0.2 * depth[..., None])
            rgb = rgb * (1 - cov[..., None]) + hill * cov[..., None]
        g = np.clip((y - hz) / (H - hz), 0.0, 1.0)
        mottle = np.ones((len(y), W))
        for wl, ph, amp in ground_noise:
            mottle += amp * np.sin(2 * np.pi * x[None] / wl + ph + 3.0 * g) * g
        for cx, cy, rx, ry, dark in shadows:
            mottle *= 1.0 - dark * np.exp(-((x[None] - cx) / rx) ** 2 - ((y - cy) / ry) ** 2)
        ground = (ground_top * (1 - g[..., None]) + ground_bottom * g[..., None]) * mottle[..., None]
        cov = np.clip(y - hz + 0.5, 0.0, 1.0) * np.ones((1, W))
        rgb = rgb * (1 - cov[..., None]) + ground * cov[..., None]
        rgba = np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,))], axis=-1)
        out[y0:y0 + len(y)] = _encode_srgb8(rgba)[..., :3]
    return out


def _tree(lay: _Layout, rng) -> _Sprite:
    """A trunk with branch skeletons (children of the trunk) and foliage on them, as one sprite."""
    trunk = _trunk(lay, rng)                       # the random stream is drawn in this order
    branches = _tree_branches(lay, trunk, rng)
    twigs, clumps = _foliage(lay, trunk, branches, rng)
    return _paint_tree(lay, trunk, branches, twigs, clumps, rng)


def _trunk(lay: _Layout, rng) -> SimpleNamespace:
    """The trunk: its curved axis, radius, buttress roots and skeleton."""
    u = lay.unit
    length = 0.55 * 720 * u
    root = np.array([lay.tree_x, lay.tree_root_y])
    axis = _integrate_curve(root, length, math.radians(rng.uniform(-3, 3)), math.radians(rng.uniform(4, 9)), 12)
    # a gentle S: a sideways wobble that vanishes at the root
    s = np.linspace(0, 1, 13)
    axis[:, 0] += 0.03 * length * np.sin(np.pi * 1.3 * s + rng.uniform(0, 1)) * s
    r_base, r_top = max(0.021 * 720 * u, 1.5), max(0.008 * 720 * u, _MIN_RADIUS_PX)
    radius = r_top + (r_base - r_top) * (1 - s) ** 1.2 + r_base * 0.2 * np.exp(-s / 0.04)    # root flare
    # The drawn trunk starts above the root so that its round cap ends just below it.
    drawn, drawn_r = axis.copy(), radius
    drawn[0] = axis[0] + (axis[1] - axis[0]) * min(0.7 * r_base / np.hypot(*(axis[1] - axis[0])), 0.5)
    # buttress roots spreading into the ground on both sides of the foot
    roots = []
    for side in (-1, 1):
        start, _ = _point_at(axis, 0.05)
        end = root + [side * 2.0 * r_base, 0.55 * r_base]
        mid = (start + end) / 2 + [side * 0.2 * r_base, 0.15 * r_base]
        roots.append((np.array([start, mid, end]), np.array([0.55, 0.35, 0.15]) * r_base))
    trunk_pts = axis[::2]
    trunk_f = round(rng.uniform(0.32, 0.42), 3)
    trunk = _Skeleton("tree-trunk", trunk_pts, freq_hz=trunk_f, amplitude_px=0.012 * length,
                      damping_time_s=rng.uniform(2.5, 3.0), lean_px=0.008 * length, modes=_modes_for(trunk_f, 2, 3))
    return SimpleNamespace(length=length, axis=axis, radius=radius, r_base=r_base, r_top=r_top, drawn=drawn,
                           drawn_r=drawn_r, roots=roots, pts=trunk_pts, skeleton=trunk)


def _tree_branches(lay: _Layout, t: SimpleNamespace, rng) -> list:
    """Branch skeletons, children of the trunk, alternating sides up the trunk."""
    length, r_base, r_top, trunk_pts, trunk = t.length, t.r_base, t.r_top, t.pts, t.skeleton
    branches = []
    heights = np.linspace(0.38, 0.9, lay.n_branches) + rng.uniform(-0.03, 0.03, lay.n_branches)
    first_side = 1 if rng.random() < 0.5 else -1
    for b, h in enumerate(heights):
        side = first_side * (1 if b % 2 == 0 else -1)
        broot, tangent = _point_at(trunk_pts, float(h))
        trunk_angle = math.atan2(tangent[0], -tangent[1])
        blen = length * (0.5 - 0.25 * (h - 0.38) / 0.52) * rng.uniform(0.85, 1.1)
        a0 = trunk_angle + side * math.radians(rng.uniform(48, 68) - 18 * (h - 0.38))
        bend = -side * math.radians(rng.uniform(12, 25))          # branches curve back upwards
        baxis = _integrate_curve(broot, blen, a0, bend, 8, power=1.0)
        r_trunk_here = r_top + (r_base - r_top) * (1 - h) ** 1.2
        br = np.maximum(np.linspace(0.55 * r_trunk_here, 0.22 * r_trunk_here, 9), _TIP_RADIUS_PX)
        br[0] = max(br[0], _MIN_RADIUS_PX)
        f = float(np.clip(0.85 - 0.35 * (blen / (0.5 * length)) + rng.normal(0, 0.03), 0.5, 0.8))
        sk = _Skeleton(f"tree-branch-{b + 1}", baxis[::2], freq_hz=round(f, 3),
                       amplitude_px=rng.uniform(0.03, 0.05) * blen, damping_time_s=rng.uniform(1.2, 2.0),
                       lean_px=rng.uniform(0.01, 0.02) * blen, modes=_modes_for(f, 2, 3), parent=trunk.name)
        branches.append((sk, baxis, br, side))
    return branches


def _foliage(lay: _Layout, t: SimpleNamespace, branches: list, rng) -> tuple:
    """Twigs and leaf clumps: ``(twigs, clumps)``; every clump disk covers its anchor on the wood."""
    u, trunk_pts = lay.unit, t.pts
    # Foliage anchors: points on the branches' outer halves, on twigs, and the crown top.
    twigs = []
    anchors = []
    for sk, baxis, br, side in branches:
        for st in (0.5, 0.75):
            p, tg = _point_at(baxis, st)
            ang = math.atan2(tg[0], -tg[1]) - side * math.radians(rng.uniform(25, 50))
            tl = rng.uniform(0.25, 0.4) * _arc_length(baxis)
            taxis = _integrate_curve(p, tl, ang, 0.0, 3)
            twigs.append((taxis, np.maximum(np.linspace(0.5 * br[4], 0.3 * br[4], 4), _TIP_RADIUS_PX)))
            anchors.append((taxis[-1], 1.0))
        for st in (0.6, 0.85, 1.0):
            anchors.append((_point_at(baxis, st)[0], 1.15))
    for st in (0.93, 1.0):
        anchors.append((_point_at(trunk_pts, st)[0], 1.3))

    leaf_r = 0.036 * 720 * u
    clumps = []
    for anchor, size in anchors:
        rc = leaf_r * size * rng.uniform(0.8, 1.2)
        disks = []
        for tier, (n, rscale, lift) in enumerate(((6, 0.75, 0.0), (5, 0.6, 0.18), (4, 0.38, 0.34))):
            for _ in range(n):
                r = max(rc * rscale * rng.uniform(0.75, 1.1), 1.5)
                off = rng.normal(0, 0.45, 2) * rc + np.array([-0.6, -1.0]) * lift * rc
                # every disk covers its anchor point on the wood, so the sprite stays connected
                lim = 0.9 * (r - 1.0)
                norm = float(np.hypot(*off))
                if norm > lim:
                    off *= lim / max(norm, 1e-9)
                disks.append((anchor + off, r, tier))
        clumps.append(disks)
    return twigs, clumps


def _paint_tree(lay: _Layout, wood: SimpleNamespace, branches: list, twigs: list, clumps: list, rng) -> _Sprite:
    """Paint wood then foliage, dark undersides first, into one sprite."""
    drawn, drawn_r, roots, axis, radius = wood.drawn, wood.drawn_r, wood.roots, wood.axis, wood.radius

    def box(points, r):
        return (points[:, 0].min() - r, points[:, 1].min() - r, points[:, 0].max() + r, points[:, 1].max() + r)

    boxes = [box(drawn, float(drawn_r.max()))] + [box(raxis, float(rr.max())) for raxis, rr in roots]
    boxes += [box(baxis, float(br.max())) for _, baxis, br, _ in branches]
    boxes += [box(taxis, float(tr.max())) for taxis, tr in twigs]
    boxes += [box(c[None], r) for disks in clumps for c, r, _ in disks]
    cv = _Canvas.around(boxes, _FIELD_REACH_PX + 1)

    bark, bark_light, bark_dark = _lin((0.36, 0.27, 0.20)), _lin((0.50, 0.40, 0.30)), _lin((0.20, 0.14, 0.10))
    for raxis, rr in roots:
        cv.stroke(raxis, np.maximum(rr, _TIP_RADIUS_PX), bark, shade=0.4)
    cv.stroke(drawn, drawn_r, bark, bark_light, shade=0.55)
    for off in (-0.55, -0.15, 0.3, 0.65):                       # bark furrows along the trunk
        n = np.stack([-np.gradient(axis[:, 1]), np.gradient(axis[:, 0])], axis=1)
        n /= np.hypot(n[:, 0], n[:, 1])[:, None]
        furrow = axis + (n.T * (off * radius)).T
        cv.stroke(furrow[:-1], np.maximum(0.12 * radius[:-1], 0.45), bark_dark, opacity=0.55)
    for _, baxis, br, _ in branches:
        cv.stroke(baxis, br, bark, bark_light, shade=0.45)
    for taxis, tr in twigs:
        cv.stroke(taxis, tr, bark, bark_light, shade=0.3)
    greens = [(_lin((0.11, 0.25, 0.08)), _lin((0.15, 0.31, 0.10))),
              (_lin((0.20, 0.40, 0.12)), _lin((0.27, 0.47, 0.15))),
              (_lin((0.38, 0.58, 0.20)), _lin((0.50, 0.68, 0.28)))]
    for tier in range(3):                                      # dark undersides first, sunlit tops last
        for disks in clumps:
            for c, r, t in disks:
                if t == tier:
                    lo, hi = greens[tier]
                    cv.disk(c, r, lo + (hi - lo) * rng.random())
    return _Sprite.from_canvas(cv, [wood.skeleton] + [b[0] for b in branches], depth=lay.tree_root_y)


def _arc_length(poly) -> float:
    """Arc length of a polyline (M, 2) in px."""
    return float(np.hypot(*np.diff(np.asarray(poly), axis=0).T).sum())


def _bamboo(lay: _Layout, rng) -> list:
    """Segmented bamboo stems, each with its leaves, one sprite per stem."""
    u = lay.unit
    H = lay.height
    sprites = []
    xs = np.linspace(*lay.bamboo_x, lay.n_bamboo) + rng.uniform(-0.3, 0.3, lay.n_bamboo) * (
        (lay.bamboo_x[1] - lay.bamboo_x[0]) / max(lay.n_bamboo, 1))
    stem_green = [(_lin((0.40, 0.52, 0.18)), _lin((0.58, 0.68, 0.28))),
                  (_lin((0.34, 0.48, 0.20)), _lin((0.50, 0.62, 0.26)))]
    node_dark, node_light = _lin((0.22, 0.28, 0.10)), _lin((0.78, 0.82, 0.58))
    leaf_dark, leaf_light = _lin((0.13, 0.30, 0.08)), _lin((0.36, 0.56, 0.17))
    for i, x in enumerate(xs):
        root = np.array([x, lay.tree_root_y + rng.uniform(0.015, 0.07) * H])
        length = min(rng.uniform(0.6, 0.75) * 720 * u, root[1] - 0.03 * H)
        axis = _integrate_curve(root, length, math.radians(rng.uniform(-4, 2)), math.radians(rng.uniform(2, 10)), 16)
        s = np.linspace(0, 1, 17)
        r0 = max(rng.uniform(0.009, 0.012) * 720 * u, _MIN_RADIUS_PX)
        radius = np.maximum(r0 * (1 - 0.45 * s), _TIP_RADIUS_PX + 0.2)
        f = float(np.clip(0.55 - 0.2 * (length / (0.75 * 720 * u)) + rng.normal(0, 0.02), 0.3, 0.6))
        sk = _Skeleton(f"bamboo-{i + 1}", axis[::2], freq_hz=round(f, 3),
                       amplitude_px=rng.uniform(0.03, 0.045) * length, damping_time_s=rng.uniform(1.5, 3.0),
                       lean_px=rng.uniform(0.015, 0.025) * length, modes=_modes_for(f, 2, 3))
        # nodes: rings every 6-12 % of the height, closer near the ground as on real culms
        node_s = []
        pos = rng.uniform(0.05, 0.08)
        while pos < 0.96:
            node_s.append(pos)
            pos += rng.uniform(0.075, 0.1) * (0.8 + 0.4 * pos)
        leaves = []
        for ns in node_s:
            if ns < 0.42 or rng.random() < 0.25:
                continue
            p, tg = _point_at(axis, ns)
            stem_angle = math.atan2(tg[0], -tg[1])
            for _ in range(int(rng.integers(1, 4))):
                side = 1 if rng.random() < 0.5 else -1
                ll = rng.uniform(0.05, 0.085) * 720 * u * (1.1 - 0.3 * ns)
                a0 = stem_angle + side * math.radians(rng.uniform(55, 110))
                laxis = _integrate_curve(p, ll, a0, side * math.radians(rng.uniform(15, 45)), 8, power=1.5)
                ls = np.linspace(0, 1, 9)
                wmax = max(rng.uniform(0.005, 0.0075) * 720 * u, 1.0)
                lr = _TIP_RADIUS_PX + (wmax - _TIP_RADIUS_PX) * np.sin(np.pi * ls ** 0.6)
                leaves.append((laxis, lr))
        reach = r0 + 1.5                             # node rings stand out a little
        boxes = [(axis[:, 0].min() - reach, axis[:, 1].min() - reach, axis[:, 0].max() + reach,
                  axis[:, 1].max() + reach + 0.3 * r0)]
        boxes += [(la[:, 0].min() - lr.max(), la[:, 1].min() - lr.max(), la[:, 0].max() + lr.max(),
                   la[:, 1].max() + lr.max()) for la, lr in leaves]
        cv = _Canvas.around(boxes, _FIELD_REACH_PX + 1)
        lo, hi = stem_green[i % 2]
        drawn = np.vstack([axis[0] + [0, 0.3 * r0], axis])
        cv.stroke(drawn, np.concatenate([[radius[0]], radius]), lo, hi, shade=0.6)
        for ns in node_s:
            rr = float(np.interp(ns, s, radius))
            p, tg = _point_at(axis, ns)
            nrm = np.array([-tg[1], tg[0]])
            # a flat ring across the stem, a little wider than it, and a pale band under it
            # (thinner on thin stems, so that a small frame is not all rings)
            ring = float(np.clip(0.3 * rr, 0.3, 0.85))
            cv.stroke(np.array([p - nrm * (rr + 0.4), p + nrm * (rr + 0.4)]), ring, node_dark, opacity=0.9)
            q = p - tg * 2.6 * ring
            cv.stroke(np.array([q - nrm * (rr - 0.5), q + nrm * (rr - 0.5)]), ring, node_light, opacity=0.3)
        for la, lr in leaves:
            cv.stroke(la, lr, leaf_dark, leaf_light, shade=0.35, light=0.0)
        sprites.append(_Sprite.from_canvas(cv, [sk], depth=root[1]))
    return sprites


def _grass(lay: _Layout, rng) -> tuple:
    """Grass blades (a few with a flower), one sprite each; returns (far, near) sprite lists."""
    shapes = _grass_shapes(lay, rng)
    colours = _grass_colours(shapes, rng)          # the random streams are drawn in this order
    kinematics = _grass_kinematics(shapes, rng)
    sprites = _paint_grass(shapes, colours, kinematics)
    far = [sp for sp, y in zip(sprites, shapes.root_y) if y < lay.tree_root_y]
    near = [sp for sp, y in zip(sprites, shapes.root_y) if y >= lay.tree_root_y]
    return far, near


def _grass_shapes(lay: _Layout, rng) -> SimpleNamespace:
    """Where each blade stands and how it is drawn: roots, lengths, radii, tufts, curves."""
    n = lay.n_grass
    W, H = lay.width, lay.height
    u = lay.unit
    hz = lay.horizon_y
    # Roots: jittered cells on the ground plane (fewer clumps than uniform noise, so fewer
    # layers), which the perspective v**1.6 crowds towards the horizon in the image.
    nx = max(1, math.ceil(math.sqrt(n * W / max(H - hz, 1.0))))
    ny = math.ceil(n / nx)
    cells = np.sort(rng.choice(nx * ny, size=n, replace=False))
    gx = (cells % nx + rng.uniform(0.0, 1.0, n)) / nx
    gv = (cells // nx + rng.uniform(0.0, 1.0, n)) / ny
    order = rng.permutation(n)                       # blade numbers do not follow the grid
    gx, gv = gx[order], gv[order]
    depth01 = gv ** 1.6
    root_y = hz + 0.01 * H + (H - 3 - hz - 0.01 * H) * depth01
    root_x = gx * W
    persp = 0.4 + 0.6 * depth01                         # size with distance
    length = _BLADE_LENGTH * 720 * u * persp * rng.uniform(0.55, 1.45, n)
    r0 = _BLADE_RADIUS * 720 * u * persp * rng.uniform(0.75, 1.3, n)
    # A sparse meadow is made of tufts: side blades that share the skeleton blade's root
    # (so they belong to its sprite); past a few hundred skeletons every sprite is one blade.
    tuft = int(np.clip(round(math.sqrt(1200.0 / max(n, 1))), 1, 4))
    # Too many blades for the meadow: shrink them so that about _MEADOW_DEPTH blades cover a pixel.
    meadow_px = W * (H - hz)
    coverage = float(np.sum(length * np.maximum(r0, _MIN_RADIUS_PX) * 1.1)) * (1 + 0.7 * (tuft - 1)) / meadow_px
    scale = min(1.0, math.sqrt(_MEADOW_DEPTH / coverage)) if coverage > 0 else 1.0
    length = np.maximum(length * scale, _MIN_BLADE_PX)
    r0 = np.maximum(r0 * scale, _MIN_RADIUS_PX)
    lean_deg = rng.normal(0.0, 9.0, n) + 4.0            # a little along the wind (+x)
    bend_deg = rng.normal(0.0, 22.0, n) + np.sign(lean_deg) * 12.0
    roots = np.stack([root_x, root_y], axis=1)
    # (n, tuft, ...) arrays; blade 0 of each tuft is the skeleton's, drawn last (on top).
    t_len = np.concatenate([length[:, None], length[:, None] * rng.uniform(0.55, 0.9, (n, tuft - 1))], axis=1)
    t_r0 = np.concatenate([r0[:, None], np.maximum(r0[:, None] * rng.uniform(0.7, 0.95, (n, tuft - 1)),
                                                   _MIN_RADIUS_PX)], axis=1)
    splay = rng.uniform(8.0, 24.0, (n, tuft - 1)) * np.where(np.arange(1, tuft) % 2, 1.0, -1.0)
    t_lean = np.concatenate([lean_deg[:, None], lean_deg[:, None] + splay], axis=1)
    t_bend = np.concatenate([bend_deg[:, None], rng.normal(0.0, 22.0, (n, tuft - 1)) + np.sign(splay) * 15.0], axis=1)
    # side roots within the skeleton blade's root disk, so that the tuft is one sprite
    t_root = roots[:, None, :] + np.concatenate(
        [np.zeros((n, 1)), r0[:, None] * rng.uniform(-0.7, 0.7, (n, tuft - 1))], axis=1)[..., None] * [1.0, 0.0]
    t_axes = _integrate_curve(t_root, t_len, np.radians(t_lean), np.radians(t_bend), 8)
    axes = t_axes[:, 0]
    s = np.linspace(0, 1, 9)
    radii = _TIP_RADIUS_PX + (t_r0[..., None] - _TIP_RADIUS_PX) * (1.0 - s) ** 0.8
    # The drawn blade starts a little below its root, so that the root pixel is solid.
    dirn = t_axes[:, :, 1] - t_axes[:, :, 0]
    dirn /= np.maximum(np.hypot(dirn[..., 0], dirn[..., 1]), 1e-9)[..., None]
    drawn = np.concatenate([(t_axes[:, :, 0] - dirn * 0.6 * t_r0[..., None])[:, :, None], t_axes], axis=2)
    drawn_r = np.concatenate([radii[..., :1], radii], axis=2)
    return SimpleNamespace(n=n, tuft=tuft, depth01=depth01, root_y=root_y, length=length, r0=r0, axes=axes,
                           drawn=drawn, drawn_r=drawn_r)


def _grass_colours(g: SimpleNamespace, rng) -> SimpleNamespace:
    """Blade and flower colours, jittered and fading to the haze with distance."""
    n, tuft, depth01, r0 = g.n, g.tuft, g.depth01, g.r0
    # Colours: green or dry, jittered, fading to the haze with distance (aerial perspective).
    dry = rng.random(n) < 0.12
    base = np.where(dry[:, None], _lin((0.42, 0.40, 0.16)), _lin((0.17, 0.33, 0.08)))
    tip = np.where(dry[:, None], _lin((0.80, 0.74, 0.42)), _lin((0.55, 0.70, 0.24)))
    jitter = np.exp(rng.normal(0.0, 0.12, (n, 1, 3)) + rng.normal(0.0, 0.06, (n, tuft, 3)))
    haze = _lin((0.66, 0.74, 0.72))
    mix = (0.45 * (1.0 - depth01) ** 2)[:, None, None]
    base = base[:, None] * jitter * (1 - mix) + haze * mix           # (n, tuft, 3)
    tip = tip[:, None] * jitter * (1 - mix) + haze * mix
    mix = mix[:, 0]
    flower = rng.random(n) < 0.07
    petals = np.array([_lin(c) for c in ((0.97, 0.96, 0.92), (1.0, 0.84, 0.2), (0.62, 0.42, 0.86), (0.95, 0.45, 0.55))])
    petal_rgb = petals[rng.integers(len(petals), size=n)] * (1 - mix) + haze * mix
    heart_rgb = _lin((0.85, 0.62, 0.12)) * (1 - mix) + haze * mix
    flower_r = np.where(flower, np.maximum(r0 * rng.uniform(1.3, 2.0, n), 1.6), 0.0)
    return SimpleNamespace(base=base, tip=tip, flower=flower, petal_rgb=petal_rgb, heart_rgb=heart_rgb,
                           flower_r=flower_r)


def _grass_kinematics(g: SimpleNamespace, rng) -> SimpleNamespace:
    """Frequency, amplitude, damping and lean of each blade."""
    n, length = g.n, g.length
    # Kinematics: longer blades are slower, 3 Hz for the shortest down to 1 Hz for the longest.
    lmin, lmax = float(length.min()), float(length.max())
    frac = (length - lmin) / (lmax - lmin) if lmax > lmin else np.full(n, 0.5)
    freq = np.round(np.clip(3.0 - 2.0 * frac + rng.normal(0, 0.12, n), 1.0, 3.0), 3)
    amplitude = rng.uniform(0.03, 0.06, n) * length
    damping = rng.uniform(0.8, 1.6, n)
    lean = rng.uniform(0.01, 0.03, n) * length
    return SimpleNamespace(freq=freq, amplitude=amplitude, damping=damping, lean=lean)


def _paint_grass(g: SimpleNamespace, c: SimpleNamespace, k: SimpleNamespace) -> list:
    """One sprite per blade (tuft), painted in batches of boxes of similar size."""
    n, tuft, r0, axes, drawn, drawn_r, root_y = g.n, g.tuft, g.r0, g.axes, g.drawn, g.drawn_r, g.root_y
    base, tip, flower, petal_rgb, heart_rgb, flower_r = c.base, c.tip, c.flower, c.petal_rgb, c.heart_rgb, c.flower_r
    freq, amplitude, damping, lean = k.freq, k.amplitude, k.damping, k.lean
    # Each blade gets its own small box; boxes of similar size are painted together as one
    # (B, h, w) batch, which is what makes 20,000 blades take seconds.
    pad = (r0 + _FIELD_REACH_PX + flower_r + 1.0)[:, None]
    bx0 = np.floor((drawn[..., 0].min(axis=2) - pad).min(axis=1)).astype(int)
    by0 = np.floor((drawn[..., 1].min(axis=2) - pad).min(axis=1)).astype(int)
    bw = np.ceil((drawn[..., 0].max(axis=2) + pad).max(axis=1)).astype(int) - bx0
    bh = np.ceil((drawn[..., 1].max(axis=2) + pad).max(axis=1)).astype(int) - by0
    step = 4
    key = (-(-bh // step)) * 100000 + (-(-bw // step))
    origin = np.stack([bx0, by0], axis=1)[:, None, None, :]
    # Box-relative float32 coordinates: small numbers, so float32 keeps ~1e-5 px.
    rel_drawn = (drawn - origin).astype(np.float32)
    rel_tip = (axes[:, -1] - origin[:, 0, 0]).astype(np.float32)
    base32, tip32 = base.astype(np.float32), tip.astype(np.float32)
    sprites = [None] * n
    for k in np.unique(key):
        idx = np.flatnonzero(key == k)
        h, w = int(k // 100000) * step, int(k % 100000) * step
        px = (0.5 + np.arange(w, dtype=np.float32))[None, None, :]
        py = (0.5 + np.arange(h, dtype=np.float32))[None, :, None]
        rgba = np.zeros((len(idx), h, w, 4), np.float32)
        field = np.full((len(idx), h, w), -1e9, np.float32)
        for t in range(tuft - 1, -1, -1):
            f_t, arc, lat = _capsule_field(px, py, rel_drawn[idx, t], drawn_r[idx, t])
            c = np.clip(f_t + 0.5, 0.0, 1.0)[..., None]
            rgb = _shaded(arc, lat, base32[idx, t, None, None], tip32[idx, t, None, None], 0.35, -0.35)
            rgba[..., :3] = rgb * c + rgba[..., :3] * (1 - c)
            rgba[..., 3:] = c + rgba[..., 3:] * (1 - c)
            field = np.maximum(field, f_t)
        fl = np.flatnonzero(flower[idx])
        if len(fl):
            f_idx = idx[fl]
            dist = np.hypot(px - rel_tip[f_idx, 0, None, None], py - rel_tip[f_idx, 1, None, None])
            for radius_px, colour in ((flower_r[f_idx], petal_rgb[f_idx]),
                                      (np.maximum(flower_r[f_idx] * 0.4, 0.8), heart_rgb[f_idx])):
                m = radius_px[:, None, None] - dist
                c = np.clip(m + 0.5, 0.0, 1.0)[..., None]
                rgba[fl, ..., :3] = colour[:, None, None] * c + rgba[fl, ..., :3] * (1 - c)
                rgba[fl, ..., 3:] = c + rgba[fl, ..., 3:] * (1 - c)
                field[fl] = np.maximum(field[fl], m)
        pixels = _encode_srgb8(rgba)
        gap = field > -0.5 - _GAP_PX
        for j, b in enumerate(idx):
            sk = _Skeleton(f"grass-{b + 1}", axes[b, ::2].copy(), freq_hz=float(freq[b]),
                           amplitude_px=float(amplitude[b]), damping_time_s=float(damping[b]),
                           lean_px=float(lean[b]), modes=_modes_for(float(freq[b]), 1, 2))
            sprites[b] = _Sprite(int(bx0[b]), int(by0[b]), pixels[j].copy(), pixels[j, ..., 3] > 0, gap[j].copy(),
                                 [sk], depth=float(root_y[b]))
    return sprites


def _grass_budget(sprites) -> int:
    """Layers a group of blades may use before crossings go out of depth order."""
    if not sprites:
        return 0
    area = sum(int(s.gap.sum()) for s in sprites)
    x0 = min(s.x0 for s in sprites)
    x1 = max(s.x0 + s.mask.shape[1] for s in sprites)
    y0 = min(s.y0 + s.mask.shape[0] // 2 for s in sprites)
    y1 = max(s.y0 + s.mask.shape[0] for s in sprites)
    density = area / max((x1 - x0) * (y1 - y0), 1)
    return int(np.clip(math.ceil(1.5 * density) + 2, 2, 20))


# --------------------------------------------------------------------------
# writing


def _fmt(v: float, digits: int = 3) -> str:
    text = f"{v:.{digits}f}".rstrip("0")
    return text + "0" if text.endswith(".") else text


def _check_args(skeletons, size, seed):
    if isinstance(skeletons, bool) or not isinstance(skeletons, numbers.Integral):
        raise InputError(f"demo: skeletons: got {skeletons!r}; expected an integer from {MIN_SKELETONS} to {MAX_SKELETONS}")
    if not MIN_SKELETONS <= skeletons <= MAX_SKELETONS:
        raise InputError(f"demo: skeletons: got {skeletons}; expected an integer from {MIN_SKELETONS} to {MAX_SKELETONS}")
    try:
        w, h = size
    except (TypeError, ValueError):
        raise InputError(f"demo: size: got {size!r}; expected (width, height) in pixels") from None
    for name, v in (("width", w), ("height", h)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise InputError(f"demo: size: {name} {v!r} is not an integer; expected {MIN_SIDE_PX} to {MAX_SIDE_PX} px")
        if not MIN_SIDE_PX <= v <= MAX_SIDE_PX:
            raise InputError(f"demo: size: {name} {v} px is out of range; expected {MIN_SIDE_PX} to {MAX_SIDE_PX} px")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= seed < 2**63:
        raise InputError(f"demo: seed: got {seed!r}; expected an integer from 0 to 2**63-1")
    cap = max_skeletons(int(w), int(h))
    if skeletons > cap:
        raise InputError(f"demo: skeletons: {skeletons} do not fit a {w}x{h} meadow; expected at most {cap} "
                         "for this size (use a larger --size or fewer --skeletons)")
    return int(skeletons), int(w), int(h), int(seed)


def max_skeletons(width: int, height: int) -> int:
    """The most skeletons :func:`write_demo` accepts for a frame of ``width`` x ``height`` px.

    Extra skeletons become grass blades, which shrink as their number grows
    (about ``_MEADOW_DEPTH`` blades over each meadow pixel). Blades of one
    layer keep a gap, so the layers needed grow with the blades' footprints
    (blade plus gap); the cap is where, at ``_MIN_BLADE_SCALE`` of their size,
    about ``_MAX_FOOTPRINT_DEPTH`` footprints would cover each meadow pixel.

    Parameters
    ----------
    width, height : int
        Frame size in pixels.

    Returns
    -------
    int
        At most :data:`MAX_SKELETONS`.
    """
    lay = _layout(width, height, MAX_SKELETONS)
    u = lay.unit
    persp = 0.4 + 0.6 * _MEAN_DEPTH01
    k = _MIN_BLADE_SCALE
    length = max(_BLADE_LENGTH * 720 * u * persp * k, _MIN_BLADE_PX)
    radius = max(_BLADE_RADIUS * 720 * u * persp * 1.025 * k, _MIN_RADIUS_PX)
    footprint = length * 2.0 * (radius + _GAP_PX + 0.5)
    blades = _MAX_FOOTPRINT_DEPTH * width * (height - lay.horizon_y) / footprint
    return int(min(MAX_SKELETONS, 14 + blades))


def write_demo(directory, skeletons: int = DEMO_DEFAULT_SKELETONS, size=DEMO_DEFAULT_SIZE, seed: int = 1, *,
               skeleton_files: bool | None = None) -> Path:
    """Paint the procedural demo scene into ``directory`` and return its ``scene.toml`` path.

    Parameters
    ----------
    directory : str or Path
        Folder to write into (created if missing). Files of the same names are replaced.
    skeletons : int
        Number of skeletons, 10 to 20000 (and at most :func:`max_skeletons` for the size):
        a tree (trunk and 3 or 6 branches), 3 or 7 bamboo stems, and grass for the rest.
    size : (int, int)
        Output frame (width, height) in pixels, 64 to 8192 each.
    seed : int
        Seeds the painting and the scene's wind; the same arguments give byte-identical files.
    skeleton_files : bool or None
        Each layer's skeletons in a skeleton file ``<layer>.skeletons.npz`` (True) or spelled out in
        the TOML (False); None: in files when there are more than :data:`SKELETON_FILE_ABOVE`. The
        scene is the same either way.

    Returns
    -------
    Path
        The ``scene.toml`` written.

    Raises
    ------
    InputError
        For a bad ``skeletons``, ``size`` or ``seed``, or a ``directory`` that is a file; nothing is written.

    Examples
    --------
    >>> scene_path = write_demo("/tmp/demo", skeletons=200, size=(960, 540), seed=7)   # doctest: +SKIP
    """
    skeletons, W, H, seed = _check_args(skeletons, size, seed)
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise InputError(f"{directory}: exists and is not a folder")
    lay = _layout(W, H, skeletons)
    background, groups = _paint(lay, seed)
    directory.mkdir(parents=True, exist_ok=True)
    write_image(directory / "background.png", background, unassociated=True)
    doc = _scene_tables(W, H, seed)
    files = skeletons > SKELETON_FILE_ABOVE if skeleton_files is None else bool(skeleton_files)
    for group, layers in groups:
        for li, sprites in enumerate(layers):
            name = "tree" if group == "tree" else f"{group}-{li:02d}"
            doc["layers"].append(_write_layer(directory, name, sprites, skeleton_file=files))
    from ..scene.write import write_scene_file

    header = (f"dyntex-cl demo scene: write_demo(skeletons={skeletons}, size=({W}, {H}), seed={seed})\n"
              "Background image behind everything; layers back to front.")
    return write_scene_file(directory / "scene.toml", doc, header)   # whole and checked, or not at all


def _paint(lay, seed: int) -> tuple:
    """The background image and the layer groups (back to front) of sprites, from independent streams."""
    W = lay.width
    # Independent streams per part: from 40 skeletons up, N changes the grass only.
    bg_seq, tree_seq, bamboo_seq, grass_seq, place_seq = np.random.SeedSequence(seed).spawn(5)
    tree = _tree(lay, np.random.default_rng(tree_seq))
    bamboo = _bamboo(lay, np.random.default_rng(bamboo_seq))
    u = lay.unit * 720
    shadows = [(lay.tree_x + 0.03 * u, lay.tree_root_y + 0.004 * u, 0.16 * u, 0.022 * u, 0.35)]
    shadows += [(b.skeletons[0].points[0, 0] + 0.01 * u, b.skeletons[0].points[0, 1], 0.035 * u, 0.008 * u, 0.3)
                for b in bamboo]
    background = _paint_background(lay, np.random.default_rng(bg_seq), shadows)
    far, near = _grass(lay, np.random.default_rng(grass_seq))
    place_rng = np.random.default_rng(place_seq)
    groups = []
    if far:
        groups.append(("meadow-far", _place(far, _grass_budget(far), (1.0, W - 1.0), place_rng)[0]))
    groups.append(("tree", [[tree]]))
    groups.append(("bamboo", _place(bamboo, 3)[0]))
    if near:
        groups.append(("meadow-near", _place(near, _grass_budget(near), (1.0, W - 1.0), place_rng)[0]))
    return background, groups


def _scene_tables(W: int, H: int, seed: int) -> dict:
    """The demo's ``[scene]`` and ``[wind]`` (figures rounded as :func:`_fmt` spells them); no layers yet."""
    return {
        "scene": {"width": W, "height": H, "fps": FPS, "period": float(_fmt(PERIOD_S)),
                  "background": "background.png", "seed": seed},
        "wind": {"speed": float(_fmt(0.35 * W, 1)), "direction": 0.0, "turbulence": 0.4,
                 "gust_size": float(_fmt(0.3 * W, 1)), "strength": 1.0},
        "layers": [],
    }


def _write_layer(directory: Path, name: str, sprites, *, skeleton_file: bool = False) -> dict:
    """Paint one layer's sprites into its image (written now); return its ``[[layers]]`` table.

    Figures are rounded as :func:`_fmt` spells them. With ``skeleton_file`` the skeletons go to
    ``<name>.skeletons.npz`` (written now), holding the same values the TOML tables would.
    """
    x0 = min(s.x0 + s.dx for s in sprites) - _LAYER_MARGIN_PX
    y0 = min(s.y0 for s in sprites) - _LAYER_MARGIN_PX
    x1 = max(s.x0 + s.dx + s.mask.shape[1] for s in sprites) + _LAYER_MARGIN_PX
    y1 = max(s.y0 + s.mask.shape[0] for s in sprites) + _LAYER_MARGIN_PX
    img = np.zeros((y1 - y0, x1 - x0, 4), np.uint8)
    for s in sprites:
        j, i = s.y0 - y0, s.x0 + s.dx - x0
        win = img[j:j + s.mask.shape[0], i:i + s.mask.shape[1]]
        win[s.mask] = s.pixels[s.mask]            # sprites of a layer never overlap
    write_image(directory / f"{name}.png", img, unassociated=True)
    layer = {"name": name, "image": f"{name}.png", "offset": [int(x0), int(y0)]}
    tables = []
    for s in sorted(sprites, key=lambda s: s.depth):
        for sk in s.skeletons:
            pts = sk.points - [x0 - s.dx, y0]
            t = {"name": sk.name, "points": [[float(_fmt(p[0], 2)), float(_fmt(p[1], 2))] for p in pts],
                 "frequency": float(_fmt(sk.freq_hz)), "amplitude": float(_fmt(sk.amplitude_px, 2)),
                 "damping_time": float(_fmt(sk.damping_time_s, 2)), "lean": float(_fmt(sk.lean_px, 2)),
                 "modes": int(sk.modes)}
            if sk.parent:
                t["parent"] = sk.parent
            tables.append(t)
    if skeleton_file:
        from ..scene.skeleton_file import write_skeleton_file

        ref = f"{name}.skeletons.npz"
        write_skeleton_file(directory / ref, tables)
        layer["skeletons"] = ref
    else:
        layer["skeletons"] = tables
    return layer