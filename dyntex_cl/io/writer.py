"""Frame files: safe writes, a pool of encoders, interruption, progress.

A frame file appears only when it is complete: each frame is written under a
hidden temporary name in the destination folder (same extension, so the format
does not change) and then renamed with :func:`os.replace`, which is atomic on
POSIX file systems. A ``kill -9`` can leave a hidden ``.NAME.partial-PID.EXT``
behind but never an incomplete file under a final name; such leftovers are
removed when the frame is written again.

Encoding runs in a pool of threads while the device renders the next batch.
OpenImageIO releases the GIL while it compresses, and its own thread pool is
set to one thread per write (``threads`` attribute) so that the pool, not
OpenImageIO, decides how many cores encode.
"""

from __future__ import annotations

import glob
import os
import signal
import sys
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor, wait
from pathlib import Path

import numpy as np

from ..errors import DyntexError, InputError
from .images import FLOAT_FORMATS, write_image

SUPPORTED_FORMATS = {".exr", ".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".tga", ".hdr", ".dpx", ".webp"}


def temp_name(final: Path) -> Path:
    """The hidden temporary name a frame is written under before its rename."""
    return final.with_name(f".{final.stem}.partial-{os.getpid()}{final.suffix}")


def stale_temps(final: Path) -> list:
    return glob.glob(str(final.with_name(f".{glob.escape(final.stem)}.partial-*{final.suffix}")))


def check_output_path(pattern: str, option: str = "-o", *, create: bool = False) -> Path:
    """Refuse an output we cannot write before any rendering starts (exit 2).

    Nothing is created unless ``create``: the folder is made only once every input
    has been checked, so that bad input leaves nothing behind.
    """
    path = Path(pattern)
    ext = path.suffix.lower()
    if ext not in SUPPORTED_FORMATS:
        raise InputError(f"{option}: '{pattern}' has extension '{path.suffix}'; expected one of "
                         f"{', '.join(sorted(SUPPORTED_FORMATS))}")
    folder = path.parent if str(path.parent) else Path(".")
    probe = folder
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{option}: '{probe}' is a file, so the folder '{folder}' cannot be made")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"{option}: the folder '{probe}' is not writable")
    if create:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{option}: cannot create the output folder '{folder}': {exc}") from exc
        if not os.access(folder, os.W_OK | os.X_OK):
            raise InputError(f"{option}: the output folder '{folder}' is not writable")
    return folder


def format_options(ext: str, *, exr_compression: str = "zip", exr_half: bool = True,
                   png_level: int = 3, jpeg_quality: int = 95, tiff_compression: str = "lzw") -> dict:
    """OpenImageIO attributes for one output format."""
    ext = ext.lower()
    if ext == ".exr":
        return {"compression": exr_compression}
    if ext == ".png":
        return {"png:compressionLevel": int(png_level)}
    if ext in (".jpg", ".jpeg"):
        return {"CompressionQuality": int(jpeg_quality), "compression": f"jpeg:{int(jpeg_quality)}"}
    if ext in (".tif", ".tiff"):
        return {"compression": tiff_compression}
    return {}


def write_frame_file(final: Path, pixels: np.ndarray, *, unassociated: bool, options: dict) -> Path:
    """Write one frame under a temporary name, then rename it into place."""
    import OpenImageIO as oiio

    oiio.attribute("threads", 1)
    final = Path(final)
    for old in stale_temps(final):
        try:
            os.unlink(old)
        except FileNotFoundError:
            pass
    tmp = temp_name(final)
    try:
        if final.suffix.lower() in (".jpg", ".jpeg") and pixels.shape[-1] == 4:
            pixels = pixels[..., :3]  # JPEG has no alpha channel
        write_image(tmp, pixels, unassociated=unassociated, options=options)
        os.replace(tmp, final)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return final


class Interrupt:
    """SIGINT/SIGTERM turned into a flag the render loop polls between batches."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signum is not None:  # a second signal: stop now
            raise KeyboardInterrupt
        self.signum = signum

    @property
    def stopped(self) -> bool:
        return self.signum is not None

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


class Progress:
    """A bar on a terminal; elsewhere ``Saved: PATH`` and ``openjd_progress: NN`` lines."""

    def __init__(self, total: int, *, quiet: bool = False, stream=None):
        self.total = max(int(total), 1)
        self.done = 0
        self.quiet = quiet
        self.stream = stream or sys.stdout
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty() and not os.environ.get("CI")
        self.t0 = time.perf_counter()
        self._last_pct = -1
        self._lock = threading.Lock()

    def saved(self, path) -> None:
        with self._lock:
            self.done += 1
            if self.quiet:
                return
            pct = int(100 * self.done / self.total)
            if self.tty:
                width = 30
                fill = int(width * self.done / self.total)
                rate = self.done / max(time.perf_counter() - self.t0, 1e-9)
                self.stream.write(f"\r[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} "
                                  f"{rate:5.1f} fps")
                if self.done == self.total:
                    self.stream.write("\n")
            else:
                self.stream.write(f"Saved: {path}\n")
                if pct != self._last_pct:
                    self.stream.write(f"openjd_progress: {pct}\n")
                    self._last_pct = pct
            self.stream.flush()

    def message(self, text: str) -> None:
        if not self.quiet:
            with self._lock:
                if self.tty and 0 < self.done < self.total:
                    self.stream.write("\n")
                self.stream.write(text + "\n")
                self.stream.flush()


class FrameWriter:
    """Encode and write frames on a pool of threads, a bounded number in flight."""

    def __init__(self, *, workers: int | None = None, max_pending: int | None = None, progress: Progress):
        self.workers = workers or max(1, min(4, (os.cpu_count() or 2)))
        self.pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="dyntex-encode")
        self.max_pending = max_pending or 2 * self.workers
        self.pending: list = []
        self.progress = progress
        self.written: list = []
        self.failed: list = []
        self.encode_seconds = 0.0
        self._lock = threading.Lock()

    def _job(self, path, pixels, unassociated, options):
        t0 = time.perf_counter()
        write_frame_file(path, pixels, unassociated=unassociated, options=options)
        with self._lock:
            self.encode_seconds += time.perf_counter() - t0
        self.progress.saved(path)
        return path

    def submit(self, path: Path, pixels: np.ndarray, *, unassociated: bool, options: dict) -> None:
        while len(self.pending) >= self.max_pending:
            self._reap(block=True)
        fut: Future = self.pool.submit(self._job, Path(path), pixels, unassociated, options)
        self.pending.append(fut)
        self._reap(block=False)

    def _reap(self, block: bool) -> None:
        if block and self.pending:
            wait([self.pending[0]])
        keep = []
        for fut in self.pending:
            if fut.done():
                exc = fut.exception()
                if exc is not None:
                    self.failed.append(exc)
                else:
                    self.written.append(fut.result())
            else:
                keep.append(fut)
        self.pending = keep
        if self.failed:
            raise DyntexError(f"writing a frame failed: {self.failed[0]}")

    def close(self) -> None:
        """Wait for every frame in flight (they are whole frames: finish them)."""
        try:
            for fut in self.pending:
                exc = fut.exception()
                if exc is not None:
                    self.failed.append(exc)
                else:
                    self.written.append(fut.result())
            self.pending = []
        finally:
            self.pool.shutdown(wait=True)
        if self.failed:
            raise DyntexError(f"writing a frame failed: {self.failed[0]}")


def is_float_format(path) -> bool:
    return Path(path).suffix.lower() in FLOAT_FORMATS
