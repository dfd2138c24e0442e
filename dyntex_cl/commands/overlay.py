"""Rig overlay: skeletons, roots and mesh edges drawn over rendered frames.

``dyntex render --overlay`` lets an artist check a rig at a glance: every
layer's triangle mesh as faint white edges, every deformed skeleton as a line
coloured by its depth in the parent tree (red: root skeletons, orange: their
children, yellow, cyan), and every root as a blue dot (larger for root
skeletons). It is drawn on the host, after the device has rendered the frame,
with ``skimage.draw`` (lines) and NumPy (mesh edges and dots, vectorised:
tens of thousands of them per frame); the deformed polylines are ``Poser.points(motion, frames)``
and the deformed vertices come from the skinning stage, so the overlay shows
exactly the geometry the frame was rendered from.

Examples
--------
>>> renderer = OverlayRenderer(Renderer(rt, scene))            # doctest: +SKIP
>>> frames = renderer.render([0, 1, 2], "srgb8")              # doctest: +SKIP
"""

from __future__ import annotations

import math
import time

import numpy as np

MESH_RGB = (255, 255, 255)
MESH_ALPHA = 0.35
DEPTH_RGB = ((255, 48, 48), (255, 160, 0), (255, 230, 0), (0, 220, 255))
ROOT_RGB = (40, 110, 255)
ROOT_RADIUS_PX = 3.5          # root skeletons; child skeletons' roots are drawn smaller
CHILD_ROOT_RADIUS_PX = 2.5


def mesh_edges(triangles: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) int64 of a triangle list (T, 3)."""
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(tri) == 0:
        return np.zeros((0, 2), np.int64)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _segment_pixels(p: np.ndarray, q: np.ndarray, shape) -> tuple:
    """(rows, cols) of pixels along many segments at once (about one sample per pixel of length)."""
    if len(p) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    n = np.ceil(np.hypot(*(q - p).T)).astype(np.int64) + 1
    n = np.minimum(n, 4 * max(shape))                  # a vertex flung far away must not allocate the world
    seg = np.repeat(np.arange(len(p)), n)
    start = np.cumsum(n) - n
    t = (np.arange(int(n.sum())) - start[seg]) / np.maximum(n[seg] - 1, 1)
    xy = p[seg] + t[:, None] * (q[seg] - p[seg])
    # pixel (r, c) covers [c, c+1) x [r, r+1): floor, not round
    cols, rows = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
    ok = (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
    return rows[ok], cols[ok]


def _disk_pixels(centres: np.ndarray, radii: np.ndarray, shape) -> tuple:
    """(rows, cols) of the pixels whose centres lie within ``radii`` of ``centres`` (x, y), all at once."""
    if len(centres) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    R = int(math.ceil(float(np.max(radii)))) + 1
    dr, dc = (g.ravel() for g in np.mgrid[-R:R + 1, -R:R + 1])
    cy, cx = centres[:, 1] - 0.5, centres[:, 0] - 0.5          # pixel (r, c) has its centre at (c + 0.5, r + 0.5)
    rows = np.floor(cy).astype(np.int64)[:, None] + dr[None]
    cols = np.floor(cx).astype(np.int64)[:, None] + dc[None]
    inside = (rows - cy[:, None]) ** 2 + (cols - cx[:, None]) ** 2 < (np.asarray(radii, np.float64) ** 2)[:, None]
    inside &= (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
    return rows[inside], cols[inside]


def _blend(image: np.ndarray, rows, cols, rgb, alpha: float) -> None:
    """Paint ``rgb`` (sRGB 0-255) with coverage ``alpha`` "over" the pixels (rows, cols), in place.

    uint8 images are straight sRGB (the 8-bit output encoding); float images are
    premultiplied linear (the EXR encoding), as ``Renderer.render`` returns them.
    """
    if len(rows) == 0:
        return
    hit = np.zeros(image.shape[0] * image.shape[1], bool)     # each pixel once, however many strokes cross it
    hit[rows * image.shape[1] + cols] = True
    idx = np.flatnonzero(hit)
    r, c = np.divmod(idx, image.shape[1])
    px = image[r, c].astype(np.float64)
    colour = np.asarray(rgb, np.float64) / 255.0
    if image.dtype == np.uint8:
        px /= 255.0
        a_dst = px[:, 3:4]
        a_out = alpha + a_dst * (1.0 - alpha)
        rgb_out = (colour * alpha + px[:, :3] * a_dst * (1.0 - alpha)) / np.maximum(a_out, 1e-12)
        image[r, c, :3] = np.round(np.clip(rgb_out, 0, 1) * 255.0).astype(np.uint8)
        image[r, c, 3] = np.round(np.clip(a_out[:, 0], 0, 1) * 255.0).astype(np.uint8)
    else:
        from ..color import srgb_to_linear

        lin = srgb_to_linear(colour)
        image[r, c, :3] = (lin * alpha + px[:, :3] * (1.0 - alpha)).astype(image.dtype)
        image[r, c, 3] = (alpha + px[:, 3] * (1.0 - alpha)).astype(image.dtype)


def draw_overlay(image: np.ndarray, points: np.ndarray, offsets: np.ndarray, depth: np.ndarray,
                 vertices: np.ndarray | None = None, edges: np.ndarray | None = None) -> np.ndarray:
    """Draw a rig over one frame, in place.

    Parameters
    ----------
    image : ndarray (H, W, 4)
        uint8 straight sRGB or float premultiplied linear RGBA.
    points : ndarray (P, 2)
        Skeleton polylines in output-frame pixels (``Poser.points(motion, frames)[i]``).
    offsets : ndarray (S+1,)
        Skeleton ``s`` is ``points[offsets[s]:offsets[s+1]]``, root first.
    depth : ndarray (S,)
        Depth of each skeleton in the parent tree (0 for a root skeleton).
    vertices : ndarray (V, 2), optional
        Mesh vertices in output-frame pixels.
    edges : ndarray (E, 2), optional
        Vertex index pairs to draw as mesh edges.

    Returns
    -------
    ndarray
        ``image``.
    """
    from skimage.draw import line

    shape = image.shape[:2]
    if vertices is not None and edges is not None and len(edges):
        v = np.asarray(vertices, np.float64)
        rows, cols = _segment_pixels(v[edges[:, 0]], v[edges[:, 1]], shape)
        _blend(image, rows, cols, MESH_RGB, MESH_ALPHA)
    pts = np.asarray(points, np.float64)
    by_depth: dict = {}
    for s in range(len(offsets) - 1):
        poly = pts[offsets[s]:offsets[s + 1]]
        ij = np.floor(poly[:, ::-1]).astype(np.int64)          # (row, col)
        rr, cc = [], []
        for (r0, c0), (r1, c1) in zip(ij[:-1], ij[1:]):
            lr, lc = line(int(r0), int(c0), int(r1), int(c1))
            rr.append(lr)
            cc.append(lc)
        if rr:
            rr, cc = np.concatenate(rr), np.concatenate(cc)
            ok = (rr >= 0) & (rr < shape[0]) & (cc >= 0) & (cc < shape[1])
            d = min(int(depth[s]), len(DEPTH_RGB) - 1)
            by_depth.setdefault(d, []).append((rr[ok], cc[ok]))
    for d in sorted(by_depth):
        rows = np.concatenate([p[0] for p in by_depth[d]])
        cols = np.concatenate([p[1] for p in by_depth[d]])
        _blend(image, rows, cols, DEPTH_RGB[d], 1.0)
    has_points = np.diff(offsets) > 0
    roots = pts[np.asarray(offsets[:-1])[has_points]]
    radii = np.where(np.asarray(depth)[has_points] == 0, ROOT_RADIUS_PX, CHILD_ROOT_RADIUS_PX)
    rows, cols = _disk_pixels(roots, radii, shape)
    _blend(image, rows, cols, ROOT_RGB, 1.0)
    return image


def skeleton_depths(rig) -> np.ndarray:
    """(S,) depth of every skeleton of ``rig`` in its parent tree."""
    depth = np.zeros(rig.count, np.int64)
    for d, level in enumerate(rig.levels):
        depth[np.asarray(level, np.int64)] = d
    return depth


class OverlayRenderer:
    """A :class:`dyntex_cl.pipeline.Renderer` whose frames carry the rig overlay.

    It has the renderer's interface (every attribute but :meth:`render` is
    the wrapped renderer's), so ``render_command`` runs it unchanged.

    Parameters
    ----------
    renderer : dyntex_cl.pipeline.Renderer
    """

    def __init__(self, renderer):
        self.renderer = renderer
        self.runtime = renderer.runtime
        self.scene = renderer.scene
        self.timings = renderer.timings
        self.timings.setdefault("overlay_s", 0.0)
        self.depth = skeleton_depths(renderer.rig)
        self.offsets = np.asarray(renderer.rig.offsets, np.int64)
        # every layer's edges, indexed into the skinner's concatenated vertices
        voff = renderer.skinner.vertex_offsets
        self.edges = np.concatenate([mesh_edges(m.triangles) + int(voff[i]) for i, m in enumerate(renderer.meshes)]) \
            if renderer.meshes else np.zeros((0, 2), np.int64)

    def __getattr__(self, name):
        # everything but render() is the wrapped renderer's (motion, rig, meshes, batch_size...)
        return getattr(self.renderer, name)

    def render(self, frames, encoding: str = "float") -> list:
        """:meth:`Renderer.render`, then the overlay drawn over each frame."""
        images = self.renderer.render(frames, encoding)
        t0 = time.perf_counter()
        frames = np.asarray(frames, np.int64)
        points = self.renderer.poser.points(self.renderer.motion, frames)   # (F, P, 2) output-frame pixels
        vertices = self.renderer.skinner.vertices(points)   # (F, V, 2), the geometry just rendered
        out = []
        for i, img in enumerate(images):
            img = img if img.flags.writeable else img.copy()
            out.append(draw_overlay(img, points[i], self.offsets, self.depth, vertices[i], self.edges))
        self.timings["overlay_s"] += time.perf_counter() - t0
        return out
