"""Timing helpers shared by ``dyntex bench`` (:mod:`dyntex_cl.bench.command`) and the deeper scripts in
``bench/``: the standard demo scenes (made once by the ``dyntex demo`` machinery, kept in the user
cache), medians and spreads, render and per-stage timings, and a description of the machine."""

from __future__ import annotations

import os
import shutil
import statistics
import time
from pathlib import Path


#: the stages a frame's time is split into (``stage_times``), in pipeline order
STAGES = ("dynamics", "pose_skin", "setup", "binning", "tiles", "encoding", "readback")


def bench_cache(root=None) -> Path:
    """Where the benchmark's demo scenes are kept: ``root``, else ``DYNTEX_CACHE``, else the user
    cache folder, each with ``bench/`` below it."""
    if root is None:
        from ..env import raw

        root = raw("DYNTEX_CACHE")                   # every DYNTEX_* variable is read through env.py
    if not root:
        from ..io.cachefile import cache_home        # the one cache-folder rule

        root = cache_home()
    return Path(root) / "bench"


def demo_scene(skeletons: int, width: int, height: int, seed: int = 1, root=None) -> Path:
    """The ``scene.toml`` of the demo of ``skeletons`` at ``width`` x ``height`` (``dyntex demo``'s
    painting), made once into the benchmark cache and reused; a folder is made under a temporary name
    and renamed, so a folder under its final name is whole."""
    from .._version import __version__
    from ..demo.painter import write_demo

    folder = bench_cache(root) / f"demo-{skeletons}-{width}x{height}-s{seed}-v{__version__}"
    scene = folder / "scene.toml"
    if scene.is_file():
        return scene
    tmp = folder.with_name(f".{folder.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    write_demo(tmp, skeletons, (width, height), seed)
    try:
        os.replace(tmp, folder)
    except OSError:                      # another process made it first
        shutil.rmtree(tmp, ignore_errors=True)
    return scene


def median_spread(values) -> tuple:
    """(median, spread) of ``values``: the spread is (max - min) / median (0 for one value)."""
    values = [float(v) for v in values]
    med = statistics.median(values)
    return med, ((max(values) - min(values)) / med if med > 0 and len(values) > 1 else 0.0)


def render_frames(renderer, frames, encoding: str = "srgb8", batch: int | None = None) -> None:
    """``renderer.render`` of ``frames`` in its own batches (or ``batch``)."""
    import numpy as np

    frames = np.asarray(frames, np.int64)
    batch = batch or renderer.batch_size()
    for i in range(0, len(frames), batch):
        renderer.render(frames[i:i + batch], encoding)


def time_render(renderer, frames: int, repeats: int, encoding: str = "srgb8", start: int = 0) -> list:
    """Seconds per frame of ``repeats`` timed runs of ``frames`` frames, after one warm-up run."""
    import numpy as np

    runs = []
    for r in range(repeats + 1):                    # run 0 is the warm-up (kernel builds)
        t0 = time.perf_counter()
        render_frames(renderer, np.arange(start, start + frames), encoding)
        if r:
            runs.append((time.perf_counter() - t0) / frames)
    return runs


def marginal(fn, counts=(60, 120)) -> float:
    """Seconds per frame of ``fn(n)`` (a run of n frames) as (t[b] - t[a]) / (b - a)."""
    a, b = counts
    times = {}
    for n in (a, b):
        t0 = time.perf_counter()
        fn(n)
        times[n] = time.perf_counter() - t0
    return (times[b] - times[a]) / (b - a)


def _timed(fn, queue) -> float:
    queue.finish()
    t0 = time.perf_counter()
    fn()
    queue.finish()
    return time.perf_counter() - t0
