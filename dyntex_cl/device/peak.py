"""The machine's measured peak for ``dyntex bench``: fragments per second of the tile stage's
per-fragment work alone (``kernels/device/peak.cl``: a bilinear sample of four 8-bit texels and one
"over", over texels that stay in the caches).

A frame of the renderer does that work and more (coverage, ordering, tiles, encoding), so the
renderer's fragments per second divided by this peak says how far a run is from the limit of the
device (:func:`measure_peak`); :func:`reference` is the same computation in NumPy (tests).
"""

from __future__ import annotations

import time

import numpy as np

from .kernels import U8, KernelArgs

PEAK_FRAGMENTS = KernelArgs("device/peak.cl", "peak_fragments", tex=U8, side=np.int32, depth=np.int32,
                            step_x=np.float32, step_y=np.float32, out=U8)

PEAK_SIDE = 256            # texture side: 256 x 256 RGBA8, 256 KiB
PEAK_SHAPE = (1024, 512)   # work items (pixels) per launch
PEAK_DEPTH = 16            # fragments per pixel per launch
STEP = (3.1, 1.3)          # texture-space step from one fragment of a pixel to the next


def texture(side: int = PEAK_SIDE, seed: int = 7) -> np.ndarray:
    """A fixed premultiplied RGBA8 texture (side, side, 4): alpha, and colour codes <= alpha."""
    rng = np.random.default_rng(seed)
    alpha = rng.integers(0, 256, (side, side, 1), dtype=np.int32)
    rgb = (rng.integers(0, 256, (side, side, 3), dtype=np.int32) * alpha) // 255
    return np.concatenate([rgb, alpha], axis=-1).astype(np.uint8)


def run(runtime, tex: np.ndarray, shape=PEAK_SHAPE, depth: int = PEAK_DEPTH, local=None):
    """Launch the kernel once over ``shape`` (width, height) pixels: (uint8 (h, w, 4) frame, seconds of
    the launch alone; ``tex``: RGBA8 (side, side, 4), side a power of two)."""
    import pyopencl as cl

    side = tex.shape[0]
    knl = runtime.kernel(PEAK_FRAGMENTS)
    mf = cl.mem_flags
    t_buf = cl.Buffer(runtime.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(tex))
    o_buf = cl.Buffer(runtime.ctx, mf.WRITE_ONLY, shape[0] * shape[1] * 4)
    runtime.queue.finish()
    t0 = time.perf_counter()
    knl(runtime.queue, tuple(shape), local, tex=t_buf, side=side, depth=depth, step_x=STEP[0], step_y=STEP[1],
        out=o_buf)
    runtime.queue.finish()
    seconds = time.perf_counter() - t0
    out = np.empty((shape[1], shape[0], 4), np.uint8)
    cl.enqueue_copy(runtime.queue, out, o_buf)
    return out, seconds


def measure_peak(runtime, launches: int = 3) -> dict:
    """Fragments per second of the calibration kernel on ``runtime``'s device: the best of ``launches``
    timed launches after a warm-up (build), with the runtime's own work-group choice and the
    renderer's (groups of one on a CPU), whichever is faster. Returns ``fragments_per_s`` (the peak),
    ``median_fragments_per_s``, ``seconds`` (the launches') and ``fragments_per_launch``."""
    tex = texture()
    frags = PEAK_SHAPE[0] * PEAK_SHAPE[1] * PEAK_DEPTH
    best, rates = 0.0, []
    for local in {None, runtime.local_size(2)}:
        run(runtime, tex, local=local)                      # warm-up: the build, first touch
        for _ in range(launches):
            rate = frags / run(runtime, tex, local=local)[1]
            rates.append(rate)
            best = max(best, rate)
    return {"fragments_per_s": best, "median_fragments_per_s": float(np.median(rates)),
            "fragments_per_launch": frags}


def reference(tex: np.ndarray, shape, depth: int) -> np.ndarray:
    """The kernel's frame computed in NumPy (float64): uint8 (h, w, 4)."""
    side = tex.shape[0]
    if side & (side - 1):
        raise ValueError(f"the texture side is {side}; expected a power of two")
    w, h = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    t = tex.astype(np.float64)
    acc = np.zeros((h, w, 4))
    for k in range(depth):
        px = np.float32(0.5) * x + np.float32(STEP[0]) * np.float32(k) + np.float32(0.25)
        py = np.float32(0.5) * y + np.float32(STEP[1]) * np.float32(k) + np.float32(0.25)
        ix = np.floor(px).astype(int) & (side - 1)
        iy = np.floor(py).astype(int) & (side - 1)
        ix1, iy1 = (ix + 1) & (side - 1), (iy + 1) & (side - 1)
        fx = (px - np.floor(px)).astype(np.float64)[..., None]
        fy = (py - np.floor(py)).astype(np.float64)[..., None]
        top = t[iy, ix] + (t[iy, ix1] - t[iy, ix]) * fx
        bottom = t[iy1, ix] + (t[iy1, ix1] - t[iy1, ix]) * fx
        c = (top + (bottom - top) * fy) / 255.0
        acc = c + acc * (1.0 - c[..., 3:4])
    return np.clip(np.rint(acc * 255.0), 0, 255).astype(np.uint8)
