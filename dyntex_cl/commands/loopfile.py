"""``dyntex render -o loop.mp4``: one seamless loop rendered into a loop file (io/video.py encodes).

``--loops N`` or ``--duration D`` make a long file: the loop is encoded once and ffmpeg repeats it
into the container by stream copy (no second encode), so a file of an hour costs one loop's encode.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np

from ..budget import human_bytes
from ..errors import DyntexError, InputError
from ..io.video import (FORMATS, REPEATABLE, Ffmpeg, composite_on_black, repeat_args, verify_repeats,
                        verify_video)
from ..io.writer import (Interrupt, check_output_path, refuse_folder, refuse_inputs, remove_stale_temps,
                         temp_name)
from .output_options import check_output_options
from .progress import Progress
from ..store.rigcache import describe, finish_store, open_renderer, print_note

MAX_LOOP_FILE_FRAMES = 2**31 - 1            # frames of one file: what containers' counters hold
_UNITS = {"": 1.0, "s": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0}


def parse_duration(text: str) -> float:
    """``--duration``: seconds, or a number with a unit s, m (min) or h: '90', '90s', '1.5m', '1h'."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*(s|m|min|h)?\s*", str(text))
    if not m:
        raise InputError(f"--duration: got '{text}'; expected seconds or a number with a unit s, m or h "
                         "(e.g. 90, 90s, 1.5m, 1h)")
    seconds = float(m.group(1)) * _UNITS[m.group(2) or ""]
    if not np.isfinite(seconds) or seconds <= 0:
        raise InputError(f"--duration: got '{text}'; expected a length above 0")
    return seconds


def loop_count(scene, args) -> int:
    """How many times the file holds the loop: ``--loops``, or ``--duration`` rounded to whole loops
    (the nearest, at least one), so the long file itself also loops seamlessly; default 1."""
    loops, duration = getattr(args, "loops", None), getattr(args, "duration", None)
    if loops is not None and duration is not None:
        raise InputError("--loops and --duration: give one of them")
    if duration is not None:
        loops = max(1, int(round(parse_duration(duration) / (scene.loop_frames / scene.fps))))
    elif loops is None:
        return 1
    elif loops < 1:
        raise InputError(f"--loops: got {loops}; expected a whole number of loops, 1 or more")
    if loops * scene.loop_frames > MAX_LOOP_FILE_FRAMES:
        raise InputError(f"--loops/--duration: {loops} loops of {scene.loop_frames} frames exceed "
                         f"{MAX_LOOP_FILE_FRAMES:,} frames in one file")
    return loops


def _check_video_args(scene, args, out: Path) -> int:
    """Every check of a loop-file render, before any work; the number of loops."""
    ext = out.suffix.lower()
    if ext not in FORMATS:
        raise InputError(f"-o: '{out}': loop files are {', '.join(sorted(FORMATS))}")
    if args.frames is not None:
        raise InputError("--frames: a loop file always holds one whole loop, frames 0 to F-1; "
                         "drop --frames or write an image sequence")
    loops = loop_count(scene, args)
    if loops > 1 and ext not in REPEATABLE:
        raise InputError(f"--loops/--duration: a {ext} file repeats itself when played; they apply to "
                         f"{', '.join(REPEATABLE)}")
    W, H = scene.width, scene.height
    if FORMATS[ext].even and (W % 2 or H % 2):
        raise InputError(f"{scene.path}: scene.width x height = {W}x{H}; {ext} (yuv420p) needs even sizes")
    return loops


def _encode_loop(renderer, enc: Ffmpeg, fmt, out: Path, progress, stop) -> bool:
    """Render frames 0..F-1 into ``enc``; whether any frame had pixels that are not opaque."""
    F = renderer.scene.loop_frames
    batch = renderer.batch_size(0)
    transparent = False
    for i in range(0, F, batch):
        if stop.stopped:
            break
        frames = np.arange(i, min(i + batch, F))
        for f, img in zip(frames, renderer.render(frames, "srgb8")):
            transparent = transparent or bool((img[..., 3] < 255).any())
            enc.send(np.ascontiguousarray(img if fmt.alpha else composite_on_black(img)), out)
            progress.saved(f"{out} frame {int(f)}")
    return transparent


def _repeat(exe, one: Path, tmp: Path, out: Path, loops: int, frames: int, stop) -> None:
    """Write ``loops`` copies of the verified loop file ``one`` into ``tmp`` by stream copy; verify it."""
    import shutil

    need, free = one.stat().st_size * loops, shutil.disk_usage(tmp.parent).free
    if need > free:
        raise DyntexError(f"cannot write {out}: {loops} loops take about {human_bytes(need)}; "
                          f"{human_bytes(free)} free")
    rep = Ffmpeg(exe, tmp, args=repeat_args(one, loops))
    try:
        rep.finish(out, stop)
    finally:
        rep.kill()
    if not stop.stopped:
        verify_repeats(exe, tmp, out, frames, stop)


def render_video(scene, args, *, prepared=None, cache=None, renderer=None, estimate=None, max_memory=None,
                 kept: dict | None = None, keep: int = 2) -> int:
    """Render frames 0..F-1 of ``scene`` into the loop file ``args.output`` (repeated ``--loops`` times).

    ``prepared`` and ``cache`` are what :func:`~dyntex_cl.store.rigcache.open_scene` gave: the renderer is
    opened as a frame render's is (:func:`~dyntex_cl.store.rigcache.open_renderer`: the stored rig, or one
    built and stored), unless ``renderer`` is given (stages already built for the scene).
    """
    import imageio_ffmpeg

    out = Path(args.output)
    check_output_path(str(out.with_suffix(".png")))     # folder checks use an image name in the same folder
    loops = _check_video_args(scene, args, out)
    if args.skip_existing and out.exists():
        return 0
    F, fmt = scene.loop_frames, FORMATS[out.suffix.lower()]
    refuse_folder("-o", out)
    refuse_inputs(scene, [("-o", out)])
    progress = Progress(F, quiet=args.quiet)
    if renderer is None:
        renderer = open_renderer(scene, prepared, cache, estimate=estimate, max_memory=max_memory,
                                 background=True, kept=kept, keep=keep)
    renderer.set_output(*check_output_options(args))      # --motion-blur (passes were refused: not EXR)
    check_output_path(str(out.with_suffix(".png")), create=True)   # every input checked: make the folder
    one_name = out.with_name(f"{out.stem}.one-loop{out.suffix}")
    remove_stale_temps(out)
    remove_stale_temps(one_name)
    tmp, one = temp_name(out), (temp_name(one_name) if loops > 1 else temp_name(out))
    exe = imageio_ffmpeg.get_ffmpeg_exe()
    enc = Ffmpeg(exe, one, (scene.width, scene.height), scene.fps, fmt)
    t0 = time.perf_counter()
    interrupted, transparent = None, False
    try:
        with Interrupt() as stop:
            transparent = _encode_loop(renderer, enc, fmt, out, progress, stop)
            interrupted = stop.signum
            if interrupted is None:
                enc.finish(out)
                verify_video(imageio_ffmpeg, one, out, F)
                if loops > 1:
                    _repeat(exe, one, tmp, out, loops, loops * F, stop)
                interrupted = stop.signum
            if interrupted is None:
                os.replace(tmp, out)
    finally:
        enc.kill()
        for path in {one, tmp}:
            if path.exists():
                path.unlink()
    elapsed = time.perf_counter() - t0
    if cache is not None and interrupted is None:
        finish_store(cache)            # stopped by a signal: not waited for (a daemon thread)
        print_note(cache, args.quiet)
        progress.message(describe(cache))
    if interrupted is not None:
        progress.message(f"stopped by signal {interrupted}; {out} was not written")
        return 128 + int(interrupted)
    if transparent and not fmt.alpha:
        progress.message(f"note: {out.suffix} has no alpha: the scene's transparent pixels are composited "
                         "over black (.mov and .mkv keep the alpha)")
    length = f"{loops} x {F} frames = {loops * F / scene.fps:g} s" if loops > 1 else f"{F / scene.fps:g} s loop"
    progress.message(f"wrote {out}: frames 0-{F - 1} ({length}) in {elapsed:.1f} s")
    return 0
