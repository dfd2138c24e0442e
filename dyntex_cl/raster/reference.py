"""The host reference of the rasterizer's rest pose: the still composite of a scene's layers in NumPy."""

from __future__ import annotations

import numpy as np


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
        The background image (``io.images.load_background``); None: the scene's background colour.

    Returns
    -------
    ndarray (H, W, 4) float64
    """
    H, W = scene.height, scene.width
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
