"""Loop files: ``-o loop.mp4``, ``.webm`` or ``.gif`` encode one seamless loop.

The file holds frames 0 to F-1 and never frame F (which equals frame 0): a
player that repeats the file then shows the loop without a doubled frame. The
encoder is the ffmpeg binary that imageio-ffmpeg ships; frames are piped to it
as 8-bit sRGB while the device renders the next batch, into a temporary name
that is renamed when ffmpeg has finished and the file reads back whole.

This module is the encoder only; ``app/loopfile.py`` drives a render into it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import DyntexError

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


def composite_on_black(rgba: np.ndarray) -> np.ndarray:
    """Video has no alpha: straight sRGB uint8 RGBA -> RGB over black (in sRGB, as viewers do)."""
    a = rgba[..., 3:4].astype(np.uint16)
    return ((rgba[..., :3].astype(np.uint16) * a + 127) // 255).astype(np.uint8)


class Ffmpeg:
    """ffmpeg reading raw RGB frames on stdin; its exit status and stderr are checked (issue 9:
    "Error writing trailer: No space left on device" was reported as success)."""

    def __init__(self, exe, path: Path, size, fps, codec, params):
        import subprocess
        import tempfile
        from fractions import Fraction

        self.path = Path(path)
        self.log = tempfile.TemporaryFile()     # stderr: a file, so a chatty ffmpeg never blocks on a pipe
        cmd = [exe, "-y", "-hide_banner", "-f", "rawvideo", "-vcodec", "rawvideo",
               "-s", f"{size[0]}x{size[1]}", "-pix_fmt", "rgb24", "-r", str(Fraction(fps).limit_denominator()),
               "-i", "-", "-an", "-vcodec", codec, "-v", "error", *params, str(self.path)]
        # its own process group: the user's Ctrl-C reaches us, and we decide what ffmpeg does
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self.log,
                                     start_new_session=True)

    def _stderr(self) -> str:
        self.log.seek(0)
        text = self.log.read().decode("utf-8", "replace").strip()
        return " / ".join(line.strip() for line in text.splitlines()[-4:] if line.strip())

    def send(self, rgb: np.ndarray, out: Path) -> None:
        try:
            self.proc.stdin.write(rgb.tobytes())
        except (BrokenPipeError, OSError) as exc:
            self.proc.wait()
            raise DyntexError(f"encoding {out} failed: ffmpeg stopped (exit {self.proc.returncode}): "
                              f"{self._stderr() or exc}") from exc

    def finish(self, out: Path) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        rc = self.proc.wait()
        err = self._stderr()
        if rc != 0 or err:
            raise DyntexError(f"encoding {out} failed: ffmpeg exit {rc}: {err or 'no message'}")
        try:
            fd = os.open(self.path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as exc:
            raise DyntexError(f"cannot write {out}: {exc.strerror or exc}") from exc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        self.log.close()


def verify_video(imageio_ffmpeg, tmp: Path, out: Path, frames: int) -> None:
    """The loop file decodes as a container with every frame (read back without decoding pixels)."""
    if not tmp.exists() or tmp.stat().st_size == 0:
        raise DyntexError(f"encoding {out} failed: ffmpeg wrote nothing")
    try:
        n, _ = imageio_ffmpeg.count_frames_and_secs(str(tmp))
    except Exception as exc:
        raise DyntexError(f"encoding {out} failed: the written file does not read back: {exc}") from exc
    if n != frames:
        raise DyntexError(f"encoding {out} failed: the written file holds {n} frames; expected {frames}")
