"""``dyntex render -o loop.mp4``: one seamless loop rendered into a loop file (io/video.py encodes)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from ..device.runtime import Runtime
from ..errors import InputError
from ..io.video import CODECS, Ffmpeg, composite_on_black, verify_video
from ..io.writer import (Interrupt, check_output_path, refuse_folder, refuse_inputs, remove_stale_temps,
                         temp_name)
from ..pipeline import Renderer
from .progress import Progress


def render_video(scene, args) -> int:
    """Render frames 0..F-1 of ``scene`` into the loop file ``args.output``."""
    import imageio_ffmpeg


    out = Path(args.output)
    ext = out.suffix.lower()
    if ext not in CODECS:
        raise InputError(f"-o: '{out}': loop files are {', '.join(sorted(CODECS))}")
    if args.frames is not None:
        raise InputError("--frames: a loop file always holds one whole loop, frames 0 to F-1; "
                         "drop --frames or write an image sequence")
    # Folder checks use an image name in the same folder.
    check_output_path(str(out.with_suffix(".png")))
    if args.skip_existing and out.exists():
        return 0
    F = scene.loop_frames
    W, H = scene.width, scene.height
    if ext != ".gif" and (W % 2 or H % 2):
        raise InputError(f"{scene.path}: scene.width x height = {W}x{H}; {ext} (yuv420p) needs even sizes")
    refuse_folder("-o", out)
    refuse_inputs(scene, [("-o", out)])
    rt = Runtime.get(args.device)
    renderer = Renderer(rt, scene)
    check_output_path(str(out.with_suffix(".png")), create=True)   # every input checked: make the folder
    remove_stale_temps(out)
    tmp = temp_name(out)
    progress = Progress(F, quiet=args.quiet)
    codec, params = CODECS[ext]
    enc = Ffmpeg(imageio_ffmpeg.get_ffmpeg_exe(), tmp, (W, H), scene.fps, codec, params)
    batch = renderer.batch_size(getattr(args, "batch", 0))
    t0 = time.perf_counter()
    interrupted = None
    try:
        with Interrupt() as stop:
            for i in range(0, F, batch):
                if stop.stopped:
                    break
                frames = np.arange(i, min(i + batch, F))
                for f, img in zip(frames, renderer.render(frames, "srgb8")):
                    enc.send(np.ascontiguousarray(composite_on_black(img)), out)
                    progress.saved(f"{out} frame {int(f)}")
            interrupted = stop.signum
        if interrupted is None:
            enc.finish(out)
            verify_video(imageio_ffmpeg, tmp, out, F)
            os.replace(tmp, out)
    finally:
        enc.kill()
        if tmp.exists():
            tmp.unlink()
    elapsed = time.perf_counter() - t0
    if interrupted is not None:
        progress.message(f"stopped by signal {interrupted}; {out} was not written")
        return 128 + int(interrupted)
    progress.message(f"wrote {out}: frames 0-{F - 1} ({F / scene.fps:g} s loop) in {elapsed:.1f} s")
    return 0
