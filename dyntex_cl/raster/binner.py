"""The binner: set-up triangles appended to the bins of the screen tiles they touch (``bin.cl``).

Bins have a fixed capacity per tile, planned from the rest pose (twice the rest count plus
``BIN_SLACK``). The kernel keeps counting past a full bin and raises an overflow flag, so the host
learns exactly how much room each tile needed: the :class:`Binner` then enlarges the bins and bins
the batch again, as cudaraster does ("enlarge buffers and try again"). Nothing is dropped.

Examples
--------
>>> binner = Binner(rt, 1280, 720, 16, rest_vertices, triangles, defines)   # doctest: +SKIP
>>> binner.bin(params, batch, frames)                                      # doctest: +SKIP
"""

from __future__ import annotations

import numpy as np

from ..device.arrays import empty, fill_value, to_device
from ..device.kernels import I32, I64, KernelArgs
from .params import PARAMS_DTYPE, SUBPIXEL

BIN_TRIANGLES = KernelArgs("raster/bin.cl", "bin_triangles", P=PARAMS_DTYPE, tri_edge=I32, tri_c=I64, tri_bbox=I32,
                           bin_offset=I32, bin_count=I32, bins=I32, overflow=I32)

BIN_SLACK = 16                   # extra bin room per tile on top of twice the rest count


def tile_counts(vertices, triangles, width: int, height: int, tile_size: int) -> np.ndarray:
    """Triangles per screen tile, (tiles,) int64, from their pixel boxes (as ``bin.cl`` counts them).

    Parameters
    ----------
    vertices : ndarray (V, 2)
        Vertex positions in output-frame pixels.
    triangles : ndarray (T, >= 3) int
        Global vertex indices in the first three columns.
    width, height, tile_size : int
        Frame size and tile side, pixels.
    """
    tiles_x, tiles_y = -(-width // tile_size), -(-height // tile_size)
    counts = np.zeros((tiles_y + 1, tiles_x + 1), np.int64)
    if len(triangles) == 0:
        return counts[:-1, :-1].ravel()
    v = np.asarray(vertices, np.float64)
    q = np.rint(v[np.asarray(triangles)[:, :3]] * SUBPIXEL).astype(np.int64)       # (T, 3, 2) subpixels
    lo, hi = q.min(axis=1), q.max(axis=1)
    x0 = np.maximum(-((-(lo[:, 0] - SUBPIXEL // 2)) // SUBPIXEL), 0)
    y0 = np.maximum(-((-(lo[:, 1] - SUBPIXEL // 2)) // SUBPIXEL), 0)
    x1 = np.minimum((hi[:, 0] - SUBPIXEL // 2) // SUBPIXEL, width - 1)
    y1 = np.minimum((hi[:, 1] - SUBPIXEL // 2) // SUBPIXEL, height - 1)
    ok = (x0 <= x1) & (y0 <= y1)
    s = tile_size
    tx0, tx1, ty0, ty1 = x0[ok] // s, x1[ok] // s, y0[ok] // s, y1[ok] // s
    # Count every tile of each box with a 2D difference array (corner counts by bincount: np.add.at is
    # several times slower, and this runs at every start).
    w, n = tiles_x + 1, counts.size

    def corners(y, x):
        return np.bincount(y * w + x, minlength=n)

    counts = (corners(ty0, tx0) - corners(ty0, tx1 + 1) - corners(ty1 + 1, tx0)
              + corners(ty1 + 1, tx1 + 1)).reshape(counts.shape).astype(np.int64)
    counts = counts.cumsum(axis=0).cumsum(axis=1)
    return counts[:-1, :-1].ravel()


class Binner:
    """Owns the bin capacity per tile and the overflow retry of ``bin_triangles``.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    width, height, tile_size : int
        Frame size and tile side, pixels.
    rest_vertices : ndarray (V, 2)
        The rest pose in output-frame pixels: the capacity is planned from it.
    triangles : ndarray (T, 4) int32
        The drawing list (``TextureAtlas.triangles``).
    defines : dict
        The ``-D`` constants of the raster build.

    Attributes
    ----------
    capacity : ndarray (tiles,) int64
        Room per tile in one frame's bins.
    offsets : ndarray (tiles + 1,) int32
        Tile ``k``'s bin is ``[offsets[k], offsets[k + 1])`` in a frame's ``total`` entries.
    retries : int
        Times a batch was binned again after an overflow.
    """

    def __init__(self, runtime, width, height, tile_size, rest_vertices, triangles, defines):
        self.rt = runtime
        self.tile_count = -(-width // tile_size) * -(-height // tile_size)
        self.kernel = runtime.kernel(BIN_TRIANGLES, **defines)
        self.retries = 0
        self.set_capacity(2 * tile_counts(rest_vertices, triangles, width, height, tile_size) + BIN_SLACK)

    def set_capacity(self, capacity) -> None:
        """Size every tile's bin to ``capacity`` (tiles,); the next :meth:`bin` re-allocates to match."""
        self.capacity = np.asarray(capacity, np.int64).reshape(self.tile_count)
        self.offsets = np.zeros(self.tile_count + 1, np.int32)
        self.offsets[1:] = np.cumsum(self.capacity)
        self.total = int(self.offsets[-1])
        self.offsets_dev = to_device(self.rt, self.offsets)

    def new_buffers(self, frames: int) -> dict:
        """The bin buffers of a batch of ``frames`` frames: ``bin_count``, ``bins``, ``overflow``."""
        return dict(bin_count=empty(self.rt, (frames, self.tile_count), np.int32),
                    bins=empty(self.rt, (frames, self.total), np.int32), bins_total=self.total,
                    overflow=empty(self.rt, (1,), np.int32))

    def bin(self, params, batch, frames: int) -> None:
        """Bin ``frames`` frames of ``batch``'s setup records; on overflow enlarge the bins and bin again.

        A triangle goes to every tile its box touches, less those it provably covers no pixel
        centre of (``bin.cl``); :func:`tile_counts` (the box count) bounds the need.

        ``params`` is the launch's ``dt_raster_params``; its ``bin_total`` is set here. On return
        ``batch.bins`` holds every triangle of every tile it touches, ``batch.bin_count`` the counts.
        """
        tri_count = int(params["tri_count"])
        while True:
            if batch.bins_total != self.total:
                batch.bins = empty(self.rt, (batch.frames, self.total), np.int32)
                batch.bins_total = self.total
            fill_value(batch.bin_count[:frames], 0)
            if tri_count == 0:
                return
            fill_value(batch.overflow, 0)
            params["bin_total"] = self.total
            self.kernel(self.rt.queue, (_round_up(tri_count, 64), frames), None, P=params, tri_edge=batch.tri_edge,
                        tri_c=batch.tri_c, tri_bbox=batch.tri_bbox, bin_offset=self.offsets_dev,
                        bin_count=batch.bin_count, bins=batch.bins, overflow=batch.overflow)
            if not batch.overflow.get()[0]:
                return
            # The counts kept growing past the capacity: they are exactly the room needed.
            need = batch.bin_count[:frames].get().max(axis=0).astype(np.int64)
            self.set_capacity(np.maximum(self.capacity, need + need // 4 + BIN_SLACK))
            self.retries += 1


def _round_up(n: int, m: int) -> int:
    return max(m, -(-int(n) // m) * m)
