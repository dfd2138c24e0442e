"""The compositing passes beside the beauty: layers, Cryptomatte coverage and motion vectors (``passes.cl``).

Stage order (docs/DESIGN.md): ... skin -> **raster** -> output. :class:`PassRaster` runs the
rasterizer's own stages for a batch (``Rasterizer.setup``, ``bin``, ``tile`` for the beauty), then
``passes.cl`` on the same set-up and binned triangles (sorted, split in 16 sub-bins a tile), so the passes see the beauty's triangles in
its order. What the passes mean (and the file they go to) is ``io/exr_passes.py``'s.
"""

from __future__ import annotations

import numpy as np

from ..device.arrays import empty, fill_value, to_device
from ..device.kernels import F32, I32, I64, U8, U16, U32, Buf, KernelArgs
from ..io.exr_passes import crypto_id
from .encode import check_encoding
from .params import PARAMS_DTYPE

SORT_BINS = KernelArgs("raster/passes.cl", "sort_bins", P=PARAMS_DTYPE, bins=I32, bin_offset=I32, bin_count=I32)
SPLIT_BINS = KernelArgs("raster/passes.cl", "split_bins", P=PARAMS_DTYPE, bins=I32, bin_offset=I32, bin_count=I32,
                        tri_bbox=I32, sub=I32, sub_count=I32)
RASTER_PASSES = KernelArgs(
    "raster/passes.cl", "raster_passes", P=PARAMS_DTYPE, tri_edge=I32, tri_c=I64, tri_map=F32, tri_bbox=I32,
    bins=I32, bin_offset=I32, bin_count=I32, tex=Buf(), tex_info=I32, tex8=U8, lut8=F32, tex16=U16, lut16=Buf(),
    triangles=I32, rest=F32, v_now=F32, v_prev=F32, v_next=F32, tri_skel=I32, layer_hash=U32, skel_hash=U32,
    layers=F32, crypto=F32, motion=F32)
CRYPTO_ACCUMULATE = KernelArgs("raster/passes.cl", "crypto_accumulate", count=np.int32, first=np.int32,
                               row0=np.int32, sample=F32, acc_id=U32, acc_cov=F32)
CRYPTO_FINISH = KernelArgs("raster/passes.cl", "crypto_finish", count=np.int32, scale=np.float32, acc_id=U32,
                           acc_cov=F32, out=F32)

CRYPTO_CAP = 16          # distinct IDs one pixel tracks (a full list drops the smallest coverage)
CRYPTO_DEPTH = 8         # ranks written per Cryptomatte layer: 4 channel sets


def triangle_skeletons(meshes, triangles) -> np.ndarray:
    """The skeleton owning each triangle of the drawing list ``triangles`` (T, 4) (global vertex
    indices): the one with the largest sum of the skinning weights of its three vertices (ties: the
    lower index), -1 where no skeleton binds it. (T,) int32."""
    skel = np.concatenate([np.asarray(m.skeleton, np.int64).reshape(-1, 2) for m in meshes]) if meshes else \
        np.zeros((0, 2), np.int64)
    wt = np.concatenate([np.asarray(m.weight, np.float64).reshape(-1, 2) for m in meshes]) if meshes else \
        np.zeros((0, 2))
    tri = np.asarray(triangles, np.int64).reshape(-1, 4)[:, :3]
    if len(tri) == 0:
        return np.zeros(0, np.int32)
    ids = skel[tri].reshape(len(tri), 6)                       # (T, 6) candidate skeletons
    w = np.where(ids >= 0, wt[tri].reshape(len(tri), 6), 0.0)
    score = np.zeros_like(w)
    for j in range(6):
        score[:, j] = np.sum(np.where(ids == ids[:, j:j + 1], w, 0.0), axis=1)
    score = np.where(ids >= 0, score, -1.0)
    best = np.argmax(score, axis=1)                             # first of the largest: the lower slot
    # among equal scores prefer the lower skeleton index
    top = score[np.arange(len(tri)), best]
    cand = np.where((score == top[:, None]) & (top[:, None] > 0), ids, np.iinfo(np.int64).max)
    out = cand.min(axis=1)
    return np.where(top > 0, out, -1).astype(np.int32)


class PassRaster:
    """Beauty and passes of batches of frames on one :class:`~.rasterizer.Rasterizer`.

    Parameters
    ----------
    raster : Rasterizer
    meshes : list of mesh.LayerMesh
    layer_names, skeleton_names : sequences of str
        The Cryptomatte names of the IDs (layer index, rig skeleton index).
    """

    def __init__(self, raster, meshes, layer_names, skeleton_names):
        self.raster = raster
        self.rt = raster.rt
        self.layer_count = raster.atlas.layer_count
        self.tri_skel = triangle_skeletons(meshes, raster.triangles)
        self.layer_hash = np.array([crypto_id(n) for n in layer_names], np.uint32)
        self.skel_hash = np.array([crypto_id(n) for n in skeleton_names], np.uint32)
        self.tri_skel_dev = to_device(self.rt, self.tri_skel if len(self.tri_skel) else np.zeros(1), np.int32)
        self.layer_hash_dev = to_device(self.rt, self.layer_hash if len(self.layer_hash) else np.zeros(1), np.uint32)
        self.skel_hash_dev = to_device(self.rt, self.skel_hash if len(self.skel_hash) else np.zeros(1), np.uint32)
        self.k_sort = self.rt.kernel(SORT_BINS, DT_PASS_LAYERS=0, DT_PASS_CRYPTO=0, DT_PASS_MOTION=0,
                                     DT_CRYPTO_CAP=CRYPTO_CAP, DT_CRYPTO_DEPTH=CRYPTO_DEPTH, **raster._defs)
        self._k = {}
        self._sub = None
        defs = dict(DT_PASS_LAYERS=0, DT_PASS_CRYPTO=0, DT_PASS_MOTION=0, DT_CRYPTO_CAP=CRYPTO_CAP,
                    DT_CRYPTO_DEPTH=CRYPTO_DEPTH, **raster._defs)
        self.k_split = self.rt.kernel(SPLIT_BINS, **defs)
        self.k_acc = self.rt.kernel(CRYPTO_ACCUMULATE, **defs)
        self.k_finish = self.rt.kernel(CRYPTO_FINISH, **defs)

    def crypto_accumulator(self, nframes: int) -> tuple:
        """Device (ID bits, coverage sum) lists of ``nframes`` frames for :meth:`render`'s ``crypto_acc``."""
        rows = int(nframes) * 2 * self.raster.width * self.raster.height
        return empty(self.rt, (rows, CRYPTO_CAP), np.uint32), empty(self.rt, (rows, CRYPTO_CAP), np.float32)

    def crypto_finish(self, acc, nframes: int, samples: int) -> np.ndarray:
        """The ranked pairs (nframes, 2, H, W, 2 CRYPTO_DEPTH) of the mean coverage over ``samples`` renders."""
        r = self.raster
        rows = int(nframes) * 2 * r.width * r.height
        out = empty(self.rt, (rows, 2 * CRYPTO_DEPTH), np.float32)
        if rows:
            self.k_finish(r.queue, (_round_up(rows, 256),), None, count=rows, scale=np.float32(1.0 / samples),
                          acc_id=acc[0], acc_cov=acc[1], out=out)
        return out.get().reshape(nframes, 2, r.height, r.width, 2 * CRYPTO_DEPTH)

    def _kernel(self, want: frozenset):
        knl = self._k.get(want)
        if knl is None:
            knl = self.rt.kernel(RASTER_PASSES, DT_PASS_LAYERS=int("layers" in want), DT_PASS_CRYPTO=int("cryptomatte" in want),
                                 DT_PASS_MOTION=int("motion" in want), DT_CRYPTO_CAP=CRYPTO_CAP,
                                 DT_CRYPTO_DEPTH=CRYPTO_DEPTH, **self.raster._defs)
            self._k[want] = knl
        return knl

    def render(self, vertices, nframes: int, want, encoding: str = "float", *, v_prev=None, v_next=None,
               beauty: bool = True, layers_half: bool = False, crypto_acc=None, first: bool = True) -> dict:
        """Beauty and passes ``want`` (of "layers", "cryptomatte", "motion") of ``nframes`` frames.

        ``vertices`` as :meth:`Rasterizer.render`; ``v_prev`` and ``v_next`` (the same shape: the
        vertices one frame before and after each frame) for "motion". Returns host arrays:
        ``beauty`` (F, H, W, 4) of ``encoding`` (when ``beauty``), ``layers`` (F, L, H, W, 4) float32
        (float16 with ``layers_half``: rounded to nearest on the device, half the bytes to copy),
        ``cryptomatte`` (F, 2, H, W, 2 CRYPTO_DEPTH) float32 ((ID, coverage) pairs, IDs' bits as
        float; set 0 layers, set 1 skeletons), ``motion`` (F, H, W, 4) float32 (forward x, y,
        backward x, y in frame pixels, y down). With ``crypto_acc`` (:meth:`crypto_accumulator`)
        the Cryptomatte ranks are added to it on the device (from empty when ``first``) instead.
        """
        r = self.raster
        want = frozenset(want)
        nframes = int(nframes)
        if "motion" in want and (v_prev is None or v_next is None):
            raise ValueError("the motion pass needs the vertices of the previous and next frames")
        H, W, L = r.height, r.width, self.layer_count
        out = {}
        new = np.empty if r.tri_count > 0 else np.zeros          # every element downloaded, else none drawn
        if beauty:
            out["beauty"] = np.empty((nframes, H, W, 4), np.dtype(_dtype(check_encoding(encoding))))
        if "layers" in want:
            out["layers"] = new((nframes, L, H, W, 4), np.float16 if layers_half else np.float32)
        if "cryptomatte" in want and crypto_acc is None:
            out["cryptomatte"] = new((nframes, 2, H, W, 2 * CRYPTO_DEPTH), np.float32)
        if "motion" in want:
            out["motion"] = new((nframes, H, W, 4), np.float32)
        step = max(1, min(r.batch_frames, nframes))
        if r._batch is None or r._batch.frames < step:
            r._batch = r.new_batch(step)
        batch = r._batch
        step = batch.frames
        bufs = None
        for f0 in range(0, nframes, step):
            nb = min(step, nframes - f0)
            r.setup(batch, vertices, f0, nb)
            r.bin(batch, nb)
            if beauty:
                r.tile(batch, nb, encoding)
                r.download(batch.frame, nb, encoding, out["beauty"][f0:f0 + nb])
            if not want or r.tri_count == 0:
                continue
            if bufs is None:
                bufs = self._buffers(step, want)
            self._passes(batch, nb, f0, want, vertices, v_prev, v_next, bufs)
            import pyopencl as cl

            for name, dev in bufs.items():
                if name == "cryptomatte" and crypto_acc is not None:
                    rows = nb * 2 * H * W
                    self.k_acc(r.queue, (_round_up(rows, 256),), None, count=rows, first=int(first),
                               row0=f0 * 2 * H * W, sample=dev, acc_id=crypto_acc[0], acc_cov=crypto_acc[1])
                    continue
                host = out[name][f0:f0 + nb]
                if name == "layers" and layers_half:
                    dev = r.encoder.encode(dev, dev.size // 4, "half", self._half_buffer(dev.size // 4))
                cl.enqueue_copy(self.rt.queue, host, dev.data)      # (nb, ...) of the (step, ...) buffer
        return out

    def _half_buffer(self, count: int):
        buf = getattr(self, "_half", None)
        if buf is None or buf.shape[0] != count:
            buf = self._half = empty(self.rt, (count, 4), np.float16)
        return buf

    def _buffers(self, frames: int, want) -> dict:
        r, rt = self.raster, self.rt
        H, W, L = r.height, r.width, self.layer_count
        bufs = {}
        if "layers" in want:
            bufs["layers"] = empty(rt, (frames, L, H, W, 4), np.float32)
        if "cryptomatte" in want:
            bufs["cryptomatte"] = empty(rt, (frames, 2, H, W, 2 * CRYPTO_DEPTH), np.float32)
        if "motion" in want:
            bufs["motion"] = empty(rt, (frames, H, W, 4), np.float32)
        return bufs

    def _passes(self, batch, nb, f0, want, vertices, v_prev, v_next, bufs) -> None:
        r = self.raster
        params = r.params(f0)
        params["bin_total"] = batch.bins_total
        self.k_sort(r.queue, (_round_up(r.tile_count, 8), nb), None, P=params, bins=batch.bins,
                    bin_offset=r.binner.offsets_dev, bin_count=batch.bin_count)
        sub, sub_count = self._sub_bins(batch)
        self.k_split(r.queue, (_round_up(r.tile_count * 16, 64), nb), None, P=params, bins=batch.bins,
                     bin_offset=r.binner.offsets_dev, bin_count=batch.bin_count, tri_bbox=batch.tri_bbox, sub=sub,
                     sub_count=sub_count)
        if "layers" in want:
            fill_value(bufs["layers"], 0.0)        # the layers a pixel does not touch stay transparent
        dummy = bufs[next(iter(bufs))]
        # one launch per pass: measured faster than one kernel doing all three (bench/bench_passes.py),
        # whose per-pixel state no longer fits the registers
        for one in sorted(want):
            self._launch(frozenset([one]), nb, params, batch, vertices, v_prev, v_next, bufs, dummy, sub, sub_count)

    def _sub_bins(self, batch) -> tuple:
        """Device room for split_bins' sub-bins of ``batch`` (16 a tile, each its tile's capacity)."""
        key = (batch.frames, batch.bins_total)
        if self._sub is None or self._sub[0] != key:
            self._sub = (key, empty(self.rt, (batch.frames, 16 * batch.bins_total), np.int32),
                         empty(self.rt, (batch.frames, 16 * self.raster.tile_count), np.int32))
        return self._sub[1], self._sub[2]

    def _launch(self, want, nb, params, batch, vertices, v_prev, v_next, bufs, dummy, sub, sub_count) -> None:
        r = self.raster
        self._kernel(want)(
            r.queue, (_round_up(r.width, 16), r.height, nb), None, P=params,
            tri_edge=batch.tri_edge, tri_c=batch.tri_c, tri_map=batch.tri_map, tri_bbox=batch.tri_bbox,
            bins=sub, bin_offset=r.binner.offsets_dev, bin_count=sub_count,
            tex=r.tex_dev, tex_info=r.tex_info_dev, tex8=r.tex8_dev, lut8=r.lut8_dev,
            tex16=r.tex16_dev, lut16=r.lut16_dev, triangles=r.triangles_dev, rest=r.rest_dev,
            v_now=vertices, v_prev=v_prev if v_prev is not None else vertices,
            v_next=v_next if v_next is not None else vertices, tri_skel=self.tri_skel_dev,
            layer_hash=self.layer_hash_dev, skel_hash=self.skel_hash_dev,
            layers=bufs.get("layers", dummy), crypto=bufs.get("cryptomatte", dummy), motion=bufs.get("motion", dummy))


def merge_crypto(samples) -> np.ndarray:
    """The Cryptomatte ranks of the average of several renders (motion blur): each ID's coverage is
    the mean of its coverage in ``samples`` (arrays (..., 2 D) of (ID bits as float, coverage)
    pairs), the D largest kept (ties: the lower ID bits first). Summed in the samples' order.

    Most pixels hold the same IDs in the same ranks in every sample (all but the moving edges):
    their means are taken rank by rank and only re-ranked; the others are merged ID by ID."""
    first = np.asarray(samples[0], np.float32)
    shape, width = first.shape[:-1], first.shape[-1]
    flat = [np.asarray(a, np.float32).reshape(-1, width) for a in samples]
    ids0 = flat[0][:, 0::2].view(np.uint32)
    same = np.ones(len(flat[0]), bool)
    for a in flat[1:]:
        same &= (a[:, 0::2].view(np.uint32) == ids0).all(axis=1)
    out = np.zeros_like(flat[0])
    if same.any():
        cov = flat[0][same, 1::2].astype(np.float64)
        for a in flat[1:]:
            cov = cov + a[same, 1::2]
        cov = cov / len(flat)
        ids = np.where(cov > 0, ids0[same].astype(np.int64), -1)
        top_ids, top_cov = ids.copy(), cov.copy()
        # re-ranked only where the mean changed the order (rarely: most keep their samples' order)
        bad = ((cov[:, 1:] > cov[:, :-1]) | ((cov[:, 1:] == cov[:, :-1]) & (ids[:, 1:] < ids[:, :-1])
                                             & (cov[:, 1:] > 0))).any(axis=1)
        if bad.any():
            rank = np.lexsort((ids[bad], -cov[bad]), axis=1)
            top_ids[bad] = np.take_along_axis(ids[bad], rank, 1)
            top_cov[bad] = np.take_along_axis(cov[bad], rank, 1)
        keep = top_cov > 0
        sub = np.zeros((int(same.sum()), width), np.float32)
        sub[:, 0::2] = np.where(keep, top_ids, 0).astype(np.uint32).view(np.float32)
        sub[:, 1::2] = np.where(keep, top_cov, 0.0)
        out[same] = sub
    if not same.all():
        out[~same] = _merge_rows([a[~same] for a in flat])
    return out.reshape(shape + (width,))


def _merge_rows(samples) -> np.ndarray:
    """:func:`merge_crypto` of (P, 2 D) arrays, ID by ID."""
    n = len(samples)
    depth = samples[0].shape[-1] // 2
    # ranks empty in every pixel of a sample hold nothing: left out (ranks are filled in order)
    used = [int((np.asarray(a)[..., 1::2] > 0).any(axis=tuple(range(np.ndim(a) - 1))).sum()) for a in samples]
    arr = np.concatenate([np.asarray(a, np.float32)[..., :2 * max(u, 1)] for a, u in zip(samples, used)], axis=-1)
    shape = arr.shape[:-1]
    flat = arr.reshape(-1, arr.shape[-1])
    P, M = flat.shape[0], flat.shape[1] // 2
    out = np.zeros((P, 2 * depth), np.float32)
    if P == 0 or M == 0:
        return out.reshape(shape + (2 * depth,))
    cov = np.ascontiguousarray(flat[:, 1::2], np.float64)
    ids = np.where(cov > 0, np.ascontiguousarray(flat[:, 0::2]).view(np.uint32).astype(np.int64), -1)
    order = np.argsort(ids, axis=1, kind="stable")           # an ID's entries side by side, in sample order
    ids = np.take_along_axis(ids, order, 1).ravel()
    cov = np.take_along_axis(cov, order, 1).ravel()
    start = np.ones(P * M, bool)
    start[1:] = ids[1:] != ids[:-1]
    start[::M] = True                                        # runs never cross rows
    first = np.flatnonzero(start)
    totals = np.zeros(P * M)
    totals[first] = np.add.reduceat(cov, first) / n          # each ID's mean, at its run's first entry
    totals[ids < 0] = 0.0
    totals = totals.reshape(P, M)
    run_ids = np.where(totals > 0, ids.reshape(P, M), -1)
    if M > depth:                                            # the depth largest, then in rank order
        part = np.argpartition(-totals, depth - 1, axis=1)[:, :depth]
        totals, run_ids = np.take_along_axis(totals, part, 1), np.take_along_axis(run_ids, part, 1)
    rank = np.lexsort((run_ids, -totals), axis=1)[:, :depth]
    top_ids, top_cov = np.take_along_axis(run_ids, rank, 1), np.take_along_axis(totals, rank, 1)
    keep = top_cov > 0
    k = top_ids.shape[1]
    out[:, 0:2 * k:2] = np.where(keep, top_ids, 0).astype(np.uint32).view(np.float32)
    out[:, 1:2 * k:2] = np.where(keep, top_cov, 0.0)
    return out.reshape(shape + (2 * depth,))


def _dtype(encoding: str):
    from .encode import DTYPES

    return DTYPES[encoding]


def _round_up(n: int, m: int) -> int:
    return max(m, -(-int(n) // m) * m)
