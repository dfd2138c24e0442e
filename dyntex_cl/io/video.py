"""Loop files: ``-o loop.mp4``, ``.webm``, ``.gif``, ``.mov`` or ``.mkv`` encode one seamless loop.

The file holds frames 0 to F-1 and never frame F (which equals frame 0): a
player that repeats the file then shows the loop without a doubled frame. The
encoder is the ffmpeg binary that imageio-ffmpeg ships; frames are piped to it
as 8-bit sRGB (straight alpha for the formats that keep it) while the device
renders the next batch, into a temporary name that is renamed when ffmpeg has
finished and the file reads back whole.

No pop at the seam. An inter-coded loop (one keyframe, then predicted frames)
shows a step at the seam that no other frame pair shows: consecutive predicted
frames share most of their coding error (unchanged blocks are copied), and the
keyframe of frame 0 codes the picture afresh, so the step from frame F-1 to
frame 0 carries a whole new error pattern (1.9x the median step for x264 at
crf 18, whatever the I/P quantizer ratio, mb-tree or keyframe placement, and
encoding a pre-roll does not help: the predicted frames of a second pass over
the loop differ from the first's by as much). So every lossy format here codes
each frame on its own, at one constant quantizer: every step of the loop,
the seam included, is a step between two independently coded frames with the
same error statistics (docs/LOOPFILES.md has the measurements).

- ``.mp4``: H.264 (libx264), every frame an IDR frame at qp 22, yuv420p.
- ``.webm``: VP9 (libvpx-vp9), every frame a keyframe at crf 34, yuv420p.
- ``.gif``: one palette over the whole loop (palettegen stats_mode=full), the
  same error-diffusion dithering for every frame (paletteuse, no diff_mode).
- ``.mov``: ProRes 4444 (prores_ks, yuva444p10le), intra-only, with the
  scene's straight alpha.
- ``.mkv``: FFV1 (lossless, intra-only), 8-bit straight RGBA.

Opaque formats (mp4, webm, gif) composite a transparent scene over black.

A long file (``--duration``, ``--loops``) is the one loop encoded once and
repeated into the container by ffmpeg's stream copy: every frame is a keyframe,
so every repeat decodes exactly as the first.

This module is the encoder only; ``commands/loopfile.py`` drives a render into it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DyntexError


@dataclass(frozen=True)
class LoopFormat:
    """How ffmpeg writes one loop-file format."""

    codec: str
    params: tuple
    alpha: bool = False         # the file keeps the frames' straight alpha (else composited over black)
    even: bool = True           # the width and height must be even (4:2:0 chroma)


FORMATS = {  # extension -> LoopFormat
    ".mp4": LoopFormat("libx264", ("-pix_fmt", "yuv420p", "-qp", "22", "-preset", "medium",
                                   "-x264-params", "keyint=1:scenecut=0", "-movflags", "+faststart")),
    ".webm": LoopFormat("libvpx-vp9", ("-pix_fmt", "yuv420p", "-b:v", "0", "-crf", "34", "-g", "1",
                                       "-deadline", "realtime", "-cpu-used", "8", "-row-mt", "1")),
    # One palette for the whole loop (stats over every frame), so colours do not flicker at the seam.
    ".gif": LoopFormat("gif", ("-filter_complex",
                               "[0:v]split[a][b];[a]palettegen=stats_mode=full[p];"
                               "[b][p]paletteuse=dither=sierra2_4a:diff_mode=none",
                               "-loop", "0"), alpha=False, even=False),
    ".mov": LoopFormat("prores_ks", ("-profile:v", "4444", "-pix_fmt", "yuva444p10le", "-vendor", "apl0",
                                     "-alpha_bits", "16"), alpha=True, even=False),
    ".mkv": LoopFormat("ffv1", ("-pix_fmt", "bgra", "-level", "3", "-g", "1", "-slicecrc", "1"), alpha=True,
                       even=False),
}
REPEATABLE = (".mp4", ".webm", ".mov", ".mkv")     # a GIF repeats itself (-loop 0)


def composite_on_black(rgba: np.ndarray) -> np.ndarray:
    """Opaque video: straight sRGB uint8 RGBA -> RGB over black (in sRGB, as viewers do)."""
    a = rgba[..., 3:4].astype(np.uint16)
    return ((rgba[..., :3].astype(np.uint16) * a + 127) // 255).astype(np.uint8)


def seam_steps(frames: np.ndarray, reference: np.ndarray | None = None) -> dict:
    """The seam measure of a decoded loop ``frames`` (F, H, W, C) uint8.

    ``steps[i]`` is the mean absolute difference (8-bit codes) from frame i to frame i+1, the last one
    (F-1 -> 0) being the seam; with the lossless ``reference`` frames, ``error[i]`` is frame i's mean
    absolute error against it.
    """
    f = np.asarray(frames).astype(np.int16)
    steps = np.array([np.abs(f[(i + 1) % len(f)] - f[i]).mean() for i in range(len(f))])
    out = {"seam": float(steps[-1]), "ordinary": steps[:-1], "median": float(np.median(steps[:-1])),
           "max": float(steps[:-1].max())}
    if reference is not None:
        ref = np.asarray(reference).astype(np.int16)
        out["error_first"] = float(np.abs(f[0] - ref[0]).mean())
        out["error_last"] = float(np.abs(f[-1] - ref[-1]).mean())
    return out


class Ffmpeg:
    """ffmpeg reading raw frames (RGB, or straight RGBA for ``fmt.alpha``) on stdin, or any other
    ffmpeg command with ``args``; its exit status and stderr are checked (a full disk's "Error
    writing trailer: No space left on device" is a failure, not a success)."""

    def __init__(self, exe, path: Path, size=None, fps=None, fmt: LoopFormat | None = None, *, args=None):
        import subprocess
        import tempfile
        from fractions import Fraction

        self.path = Path(path)
        self.log = tempfile.TemporaryFile()     # stderr: a file, so a chatty ffmpeg never blocks on a pipe
        if args is None:
            args = ["-f", "rawvideo", "-vcodec", "rawvideo", "-s", f"{size[0]}x{size[1]}",
                    "-pix_fmt", "rgba" if fmt.alpha else "rgb24", "-r", str(Fraction(fps).limit_denominator()),
                    "-i", "-", "-an", "-vcodec", fmt.codec, *fmt.params]
        cmd = [exe, "-y", "-hide_banner", "-v", "error", *args, str(self.path)]
        # its own process group: the user's Ctrl-C reaches us, and we decide what ffmpeg does; it dies
        # with this process (a killed render leaves no ffmpeg writing on)
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self.log,
                                     start_new_session=True, preexec_fn=_die_with_parent)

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

    def finish(self, out: Path, stop=None) -> None:
        """Wait for ffmpeg and check it; with ``stop`` (an Interrupt), kill it once a signal came."""
        import subprocess

        try:
            self.proc.stdin.close()
        except OSError:
            pass
        while True:
            try:
                rc = self.proc.wait(timeout=0.2)
                break
            except subprocess.TimeoutExpired:
                if stop is not None and stop.stopped:
                    self.kill()
                    return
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


def _die_with_parent() -> None:
    """In the ffmpeg child before exec: SIGKILL it when its parent dies (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


def repeat_args(one_loop: Path, loops: int) -> list:
    """ffmpeg arguments that write ``loops`` copies of the loop file ``one_loop`` by stream copy."""
    faststart = ["-movflags", "+faststart"] if one_loop.suffix.lower() == ".mp4" else []
    return ["-stream_loop", str(loops - 1), "-i", str(one_loop), "-map", "0:v:0", "-c", "copy", *faststart]


def verify_video(imageio_ffmpeg, tmp: Path, out: Path, frames: int) -> None:
    """The loop file decodes, every one of its ``frames`` frames."""
    if not tmp.exists() or tmp.stat().st_size == 0:
        raise DyntexError(f"encoding {out} failed: ffmpeg wrote nothing")
    try:
        n, _ = imageio_ffmpeg.count_frames_and_secs(str(tmp))
    except Exception as exc:
        raise DyntexError(f"encoding {out} failed: the written file does not read back: {exc}") from exc
    if n != frames:
        raise DyntexError(f"encoding {out} failed: the written file holds {n} frames; expected {frames}")


def verify_repeats(exe, tmp: Path, out: Path, frames: int, stop=None) -> None:
    """A long file of repeats holds ``frames`` frames: its packets counted by a stream copy to nowhere
    (no decode: each packet is a copy of one of the verified loop's)."""
    import re
    import subprocess

    if not tmp.exists() or tmp.stat().st_size == 0:
        raise DyntexError(f"encoding {out} failed: ffmpeg wrote nothing")
    count = Ffmpeg(exe, Path("-"), args=["-nostats", "-v", "info", "-i", str(tmp), "-map", "0:v:0", "-c", "copy",
                                         "-f", "null"])
    try:
        count.proc.stdin.close()
        while count.proc.poll() is None:
            if stop is not None and stop.stopped:
                return
            try:
                count.proc.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                pass
        count.log.seek(0)
        text = count.log.read().decode("utf-8", "replace")
    finally:
        count.kill()
    found = re.findall(r"frame=\s*(\d+)", text)
    if count.proc.returncode != 0 or not found:
        raise DyntexError(f"encoding {out} failed: the written file does not read back "
                          f"(ffmpeg exit {count.proc.returncode})")
    if int(found[-1]) != frames:
        raise DyntexError(f"encoding {out} failed: the written file holds {found[-1]} frames; expected {frames}")
