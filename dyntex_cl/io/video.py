"""Loop files: ``-o loop.mp4``, ``.webm`` or ``.gif`` encode one seamless loop.

The file holds frames 0 to F-1 and never frame F (which equals frame 0): a
player that repeats the file then shows the loop without a doubled frame. The
encoder is the ffmpeg binary that imageio-ffmpeg ships; frames are piped to it
as 8-bit sRGB while the device renders the next batch, into a temporary name
that is renamed when ffmpeg has finished.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from ..errors import DyntexError, InputError
from .writer import Interrupt, Progress

CODECS = {  # extension -> (ffmpeg encoder, its options)
    ".mp4": ("libx264", ["-pix_fmt", "yuv420p", "-crf", "18", "-preset", "medium"]),
    ".mov": ("libx264", ["-pix_fmt", "yuv420p", "-crf", "18"]),
    ".mkv": ("libx264", ["-pix_fmt", "yuv420p", "-crf", "18"]),
    ".webm": ("libvpx-vp9", ["-pix_fmt", "yuv420p", "-b:v", "0", "-crf", "30", "-row-mt", "1"]),
    # One palette for the whole loop (stats over every frame), so colours do not flicker at the seam.
    ".gif": ("gif", ["-filter_complex",
                     "[0:v]split[a][b];[a]palettegen=stats_mode=full[p];[b][p]paletteuse=dither=sierra2_4a",
                     "-loop", "0"]),
}


def _composite_on_black(rgba: np.ndarray) -> np.ndarray:
    """Video has no alpha: straight sRGB uint8 RGBA -> RGB over black (in sRGB, as viewers do)."""
    a = rgba[..., 3:4].astype(np.uint16)
    return ((rgba[..., :3].astype(np.uint16) * a + 127) // 255).astype(np.uint8)


def render_video(scene, args) -> int:
    """Render frames 0..F-1 of ``scene`` into the loop file ``args.output``."""
    import imageio_ffmpeg

    from .writer import check_output_path
    from ..app.commands import Renderer
    from ..device.runtime import Runtime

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
    rt = Runtime.get(args.device)
    renderer = Renderer(rt, scene)
    check_output_path(str(out.with_suffix(".png")), create=True)   # every input checked: make the folder
    tmp = out.with_name(f".{out.stem}.partial-{os.getpid()}{out.suffix}")
    progress = Progress(F, quiet=args.quiet)
    codec, params = CODECS[ext]
    writer = imageio_ffmpeg.write_frames(
        str(tmp), (W, H), fps=scene.fps, codec=codec, pix_fmt_in="rgb24", output_params=params,
        macro_block_size=1, quality=None, ffmpeg_log_level="error")
    writer.send(None)
    batch = renderer.batch_size(getattr(args, "batch", 0))
    t0 = time.perf_counter()
    ok = False
    interrupted = None
    try:
        with Interrupt() as stop:
            for i in range(0, F, batch):
                if stop.stopped:
                    break
                frames = np.arange(i, min(i + batch, F))
                for f, img in zip(frames, renderer.render(frames, "srgb8")):
                    writer.send(np.ascontiguousarray(_composite_on_black(img)))
                    progress.saved(f"{out} frame {int(f)}")
            interrupted = stop.signum
        ok = interrupted is None
    finally:
        try:
            writer.close()
        except Exception as exc:  # ffmpeg failed: report it, never leave the partial file
            ok = False
            if interrupted is None:
                raise DyntexError(f"encoding {out} failed: {exc}") from exc
        finally:
            if ok and (not tmp.exists() or tmp.stat().st_size == 0):
                ok = False
                if tmp.exists():
                    tmp.unlink()
                raise DyntexError(f"encoding {out} failed: ffmpeg wrote nothing")
            if ok:
                os.replace(tmp, out)
            elif tmp.exists():
                tmp.unlink()
    elapsed = time.perf_counter() - t0
    if interrupted is not None:
        progress.message(f"stopped by signal {interrupted}; {out} was not written")
        return 128 + int(interrupted)
    progress.message(f"wrote {out}: frames 0-{F - 1} ({F / scene.fps:g} s loop) in {elapsed:.1f} s")
    return 0
