"""Frame files: safe writes, a pool of encoders, interruption.

A frame file appears only when it is complete and verified: each
frame is encoded into memory (fpng for default PNG, its chunks and CRCs checked
in memory; else OpenImageIO into a scratch file on /dev/shm, its header read
back), then its bytes written under a hidden temporary name in the destination
folder with every ``write`` checked, its size checked, ``fsync``-ed, and
renamed with :func:`os.replace`, which is atomic on POSIX file systems. A
``kill -9`` can leave a hidden ``.NAME.partial-HOST-PID-TID.EXT`` behind but
never an incomplete file under a final name; leftovers whose process is gone
are removed when the frame is written again (a live writer's never are).

Frames of a render (:class:`FrameWriter`) are not fsync-ed one by one: their bytes are written and
checked under the temporary name on the encoding threads, then a :class:`Committer` thread makes
each group of them durable at once (``syncfs``, then ``fdatasync`` per file for its error) and only
then renames them; the output folders are fsync-ed when the render ends (docs/LIMITS.md: what a
crash or a power loss leaves).

Uncompressed 8-bit TIFF is laid out here (header plus the pixel rows as they are, no copy, no
scratch file); the other formats are encoded as above.

Encoding runs in a pool of threads while the device renders the next batch.
OpenImageIO releases the GIL while it compresses (fpng holds it for its few
milliseconds a frame), and its own thread pool is
set to one thread per write (``threads`` attribute) so that the pool, not
OpenImageIO, decides how many cores encode.
"""

from __future__ import annotations

import errno
import glob
import hashlib
import os
import re
import signal
import socket
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor, wait
from pathlib import Path

import numpy as np

from ..errors import DyntexError, InputError
from .images import (PNG_LEVEL_OPTION, check_image_file, encode_image, encode_tiff_fast, png_fast_applies,
                     tiff_fast_applies)

SUPPORTED_FORMATS = {".exr", ".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".tga", ".hdr", ".dpx", ".webp"}


class WriteError(DyntexError):
    """Writing an output file failed (exit status 1); the message names the file and the OS error."""


def _host_tag() -> str:
    # Temporaries on shared farm storage carry the host, so a process only judges the
    # liveness of owners on its own machine (a PID means nothing on another host).
    return re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname() or "host")[:40]


_TEMP_RE = re.compile(r"\.partial-(?:(?P<host>[A-Za-z0-9_]+)-)?(?P<pid>\d+)(?:-(?P<tid>\d+))?(?:\.|$)")


def temp_name(final: Path) -> Path:
    """The hidden temporary name ``final`` is written under before its rename.

    Named per host, process and thread (and per frame, through the final name), so two
    renders, or two threads, writing the same frame never share a temporary.
    """
    final = Path(final)
    tag = f"partial-{_host_tag()}-{os.getpid()}-{threading.get_native_id()}"
    return final.with_name(f".{final.stem}.{tag}{final.suffix}")


def stale_temps(final: Path) -> list:
    """Every temporary of ``final``, whoever owns it."""
    final = Path(final)
    return glob.glob(str(final.with_name(f".{glob.escape(final.stem)}.partial-*{final.suffix}")))


def _owner_gone(temp: str) -> bool:
    """True when ``temp``'s owner process is known to be dead (same host, PID not running)."""
    m = _TEMP_RE.search(os.path.basename(temp))
    if m is None:
        return False
    if m.group("host") is not None and m.group("host") != _host_tag():
        return False
    pid = int(m.group("pid"))
    if pid == os.getpid():
        return False        # ours: our own writes clean up after themselves
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, OSError):
        return False
    return False


def remove_stale_temps(final: Path) -> None:
    """Remove the temporaries of ``final`` left by dead processes (kill -9), never a live writer's."""
    for old in stale_temps(final):
        if _owner_gone(old):
            try:
                os.unlink(old)
            except FileNotFoundError:
                pass


def _describe(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _views(data) -> list:
    return [memoryview(d).cast("B") for d in (data if isinstance(data, (list, tuple)) else [data])]


class Written:
    """A frame's bytes written and checked under its temporary name, not yet durable nor renamed:
    :meth:`commit` (fdatasync, close, rename) or :meth:`discard` it."""

    __slots__ = ("final", "tmp", "fd")

    def __init__(self, final: Path, tmp: Path, fd: int):
        self.final, self.tmp, self.fd = final, tmp, fd

    def sync(self) -> None:
        """The data on stable storage (fdatasync: also the size; not the folder entry)."""
        try:
            os.fdatasync(self.fd)
        except OSError as exc:
            self.discard()
            raise WriteError(f"cannot write {self.final}: {_describe(exc)}") from exc

    def commit(self, *, sync: bool = True) -> Path:
        """(fdatasync unless done,) close, rename to the final name; WriteError, and no file, on failure."""
        if sync:
            self.sync()
        try:
            fd, self.fd = self.fd, None
            os.close(fd)       # close reports deferred errors (NFS): checked like a write
            os.replace(self.tmp, self.final)
        except OSError as exc:
            self.discard()
            raise WriteError(f"cannot write {self.final}: {_describe(exc)}") from exc
        return self.final

    def discard(self) -> None:
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass
            self.fd = None
        try:
            os.unlink(self.tmp)
        except OSError:
            pass


def write_temp(final, data, *, check=None, head: bytes | None = None) -> Written:
    """Write ``data`` (bytes-like, or a list of them) under ``final``'s private temporary name, every
    ``write`` checked, then its size (``fstat``) and, with ``head``, its first bytes read back
    (``pread``) and compared; ``check(temp_path)`` may read it back further. The data is not yet
    synced: :meth:`Written.commit` makes it durable and renames it. WriteError (naming ``final``,
    no temporary left) on any failure."""
    final = Path(final)
    views = _views(data)
    total = sum(len(v) for v in views)
    remove_stale_temps(final)
    tmp = temp_name(final)
    fd = None
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        for view in views:
            done = 0
            while done < len(view):
                n = os.write(fd, view[done:done + (4 << 20)])
                if n <= 0:
                    raise OSError(errno.EIO, f"the system wrote {n} bytes")
                done += n
        size = os.fstat(fd).st_size
        if size != total:
            raise OSError(errno.EIO, f"the file holds {size} of {total} bytes after writing")
        if head is not None:
            back = _read_head(tmp, len(head))
            if back != head:
                raise OSError(errno.EIO, "the file's header reads back other than written")
        if check is not None:
            check(tmp)
    except BaseException as exc:
        Written(final, tmp, fd).discard()
        if isinstance(exc, OSError):
            raise WriteError(f"cannot write {final}: {_describe(exc)}") from exc
        raise
    return Written(final, tmp, fd)


def _read_head(path, n: int) -> bytes:
    rfd = os.open(path, os.O_RDONLY)
    try:
        return os.pread(rfd, n, 0)
    finally:
        os.close(rfd)


def write_bytes_atomic(final, data, *, check=None) -> Path:
    """Write ``data`` (bytes-like, or a list of them written one after the other) to ``final``: a private
    temporary, every byte checked, size check, fsync, rename.

    ``check(temp_path)``, when given, reads the temporary back (a header) and raises if it is
    not what was meant. Any failure raises :class:`WriteError` naming ``final`` and the OS
    error, and removes the temporary: a file under a final name is always whole.
    """
    return write_temp(final, data, check=check).commit()


def write_image(path, pixels: np.ndarray, *, unassociated: bool, options: dict | None = None) -> str:
    """Write ``pixels`` (H, W, C) to ``path`` exactly as given, whole or not at all.

    Encoded in memory (:func:`encode_image`), then written by
    :func:`write_bytes_atomic` (every write checked, fsync, rename).
    Returns the SHA-256 of the file's bytes.
    """
    path = Path(path)
    data = encode_image(pixels, path.suffix, unassociated=unassociated, options=options)
    write_bytes_atomic(path, data)
    return hashlib.sha256(data).hexdigest()


def check_output_folder(path, option: str = "-o") -> Path:
    """The folder ``path`` goes into; InputError unless it exists as a writable folder or can be made."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    probe = folder
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{option}: '{probe}' is a file, so the folder '{folder}' cannot be made")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"{option}: the folder '{probe}' is not writable")
    return folder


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
    folder = check_output_folder(path, option)
    if create:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{option}: cannot create the output folder '{folder}': {exc}") from exc
        if not os.access(folder, os.W_OK | os.X_OK):
            raise InputError(f"{option}: the output folder '{folder}' is not writable")
    return folder


def format_options(ext: str, *, exr_compression: str = "zip", exr_half: bool = True,
                   png_level: int | None = None, jpeg_quality: int = 95, tiff_compression: str = "lzw") -> dict:
    """OpenImageIO attributes for one output format.

    PNG: ``png_level`` None (the default) leaves the encoder to :func:`dyntex_cl.io.images.encode_image`,
    which writes 8-bit frames with fpng (fast, about 10% larger than level 3); a level 0-9 asks for
    OpenImageIO's zlib at that level (smaller files, 7-20x the CPU time).
    """
    ext = ext.lower()
    if ext == ".exr":
        return {"compression": exr_compression}
    if ext == ".png":
        return {} if png_level is None else {PNG_LEVEL_OPTION: int(png_level)}
    if ext in (".jpg", ".jpeg"):
        return {"CompressionQuality": int(jpeg_quality), "compression": f"jpeg:{int(jpeg_quality)}"}
    if ext in (".tif", ".tiff"):
        return {"compression": tiff_compression}
    return {}


def encode_frame(final: Path, pixels: np.ndarray, *, unassociated: bool, options: dict) -> tuple:
    """``pixels`` as the bytes of ``final``'s format: (list of buffers, header bytes to read back or
    None). Uncompressed 8-bit TIFF is laid out here (:func:`~.images.encode_tiff_fast`: the pixels are
    not copied); default PNG is fpng's, checked in memory; the rest OpenImageIO's, checked by it."""
    from .exr_passes import PassFrame

    final = Path(final)
    ext = final.suffix.lower()
    if isinstance(pixels, PassFrame):                # the beauty with its passes (io/exr_passes.py)
        try:
            return [pixels.encode(options)], None
        except OSError as exc:
            raise WriteError(f"cannot write {final}: {_describe(exc)}") from exc
    if tiff_fast_applies(pixels, ext, unassociated, options):
        parts = encode_tiff_fast(pixels, unassociated)
        return parts, parts[0]
    if not (ext == ".png" and png_fast_applies(pixels, unassociated, options)):
        import OpenImageIO as oiio        # 25 ms to import: not for the default PNG (fpng)

        oiio.attribute("threads", 1)
    if ext in (".jpg", ".jpeg") and pixels.shape[-1] == 4:
        pixels = pixels[..., :3]  # JPEG has no alpha channel
    try:
        return [encode_image(pixels, final.suffix, unassociated=unassociated, options=options)], None
    except OSError as exc:
        raise WriteError(f"cannot write {final}: {_describe(exc)}") from exc


def _digest(parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p)                 # hashlib lets go of the GIL for large buffers
    return h.hexdigest()


def write_frame_file(final: Path, pixels: np.ndarray, *, unassociated: bool, options: dict,
                     committer: "Committer | None" = None) -> str:
    """Encode one frame, write it under a private temporary name, verify it, make it durable, rename it.

    Returns the SHA-256 of the bytes written (the run report lists it; nothing is read back
    to compute it). Raises :class:`WriteError` naming the file and the OS error. With a
    ``committer`` the fdatasync and rename are its (grouped, on its thread: see :class:`Committer`);
    the frame appears under its final name only after its data is on stable storage either way.
    """
    final = Path(final)
    parts, head = encode_frame(final, pixels, unassociated=unassociated, options=options)
    written = write_temp(final, parts, head=head)
    digest = _digest(parts)
    if committer is None:
        written.commit()
    else:
        committer.put(written)
    return digest


def frame_file_ok(path, width: int | None = None, height: int | None = None) -> bool:
    """A cheap test that an existing frame is whole enough to skip: not empty, and its header
    decodes at the frame size (``--skip-existing`` re-renders anything else)."""
    try:
        if os.stat(path).st_size == 0:
            return False
        check_image_file(path, width, height)
    except OSError:
        return False
    return True


class Stopped(KeyboardInterrupt):
    """A second SIGINT/SIGTERM: stop at once; the exit status is 128 + the *first* signal."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = int(signum)


_external_stop: list = []          # request_stop(): the signal number a server's client asked to stop with
_received: list = []               # signals Interrupt caught (a server leaves after one)


def request_stop(signum) -> None:
    """Stop the running render between frames as if ``signum`` had reached it; None clears the request.

    For ``dyntex serve``, whose jobs are stopped by their client (cancelled, or gone), not by a signal.
    """
    _external_stop[:] = [] if signum is None else [int(signum)]


def signal_received() -> bool:
    """True once a real SIGINT or SIGTERM has reached a render in this process."""
    return bool(_received)


class Interrupt:
    """SIGINT/SIGTERM (or :func:`request_stop`) turned into a flag the render loop polls between frames."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        _received.append(signum)
        if self.signum is not None:  # a second signal: stop now, reporting the first
            raise Stopped(self.signum)
        self.signum = signum

    @property
    def stopped(self) -> bool:
        if self.signum is None and _external_stop:
            self.signum = _external_stop[0]
        return self.signum is not None

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            # Once stopped by a signal, the command only winds down (bounded work) and exits 128 + the
            # first signal: a later signal is ignored, where the default SIGINT would raise out of that
            # cleanup. Stopped by request_stop (a server's job), the handlers are given back.
            signal.signal(sig, old if self.signum is None or not _received else signal.SIG_IGN)
        return False


def _syncfs():
    """libc's ``syncfs(fd)`` (Linux), or None."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.syncfs
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int]
    return fn


class Committer:
    """Make written frames durable and rename them, in groups, on a thread of its own.

    A frame job writes and checks its bytes under the temporary name (:func:`write_temp`) and hands
    them here; this thread takes every frame waiting, asks the file system to write them all back at
    once (``syncfs`` on Linux, one journal commit for the group, where one ``fsync`` each costs a
    commit each), then for each frame ``fdatasync`` (which reports that file's write-back error, and
    costs little once the data is clean), close and rename. So a frame is under its final name only
    once its data is on stable storage, without a serial fsync in any frame's path. :meth:`close`
    waits for every frame handed over, then fsyncs each output folder once, so that when the command
    returns the renames are durable too. Bounded: at most ``max_open`` frames (open files) wait.
    """

    def __init__(self, *, on_commit=None, max_open: int = 64, group: int = 32):
        import queue

        self.queue: "queue.Queue" = queue.Queue(maxsize=max_open)
        self.group = group
        self.on_commit = on_commit
        self.failed: list = []
        self.folders: set = set()
        self.seconds = 0.0
        self.groups = 0
        self._syncfs = _syncfs()
        self._thread = threading.Thread(target=self._run, name="dyntex-commit", daemon=True)
        self._thread.start()

    def put(self, written: Written) -> None:
        self.queue.put(written)

    def _take(self) -> list:
        import queue

        first = self.queue.get()
        items = [first]
        while first is not None and len(items) < self.group:
            try:
                items.append(self.queue.get_nowait())
            except queue.Empty:
                break
            if items[-1] is None:
                break
        return items

    def _run(self) -> None:
        while True:
            items = self._take()
            stop = items[-1] is None
            items = [w for w in items if w is not None]
            if items:
                t0 = time.perf_counter()
                self._commit(items)
                self.seconds += time.perf_counter() - t0
                self.groups += 1
            if stop:
                return

    def _commit(self, items: list) -> None:
        if len(items) > 1 and self._syncfs is not None:
            self._syncfs(items[0].fd)      # the per-file fdatasync below still checks each file
        for w in items:
            try:
                w.commit()
                self.folders.add(str(w.final.parent))
            except WriteError as exc:
                self.failed.append(exc)
                continue
            except BaseException as exc:     # noqa: BLE001 - reported by close(), never lost on this thread
                w.discard()
                self.failed.append(exc)
                continue
            if self.on_commit is not None:
                self.on_commit(w.final)

    def close(self) -> None:
        """Wait for every frame handed over to be committed; fsync their folders."""
        self.queue.put(None)
        self._thread.join()
        for folder in sorted(self.folders):
            try:
                fd = os.open(folder, os.O_RDONLY)
            except OSError:
                continue
            try:
                os.fsync(fd)
            except OSError as exc:
                self.failed.append(WriteError(f"cannot write the folder {folder}: {_describe(exc)}"))
            finally:
                os.close(fd)


class FrameWriter:
    """Encode and write frames on a pool of threads, a bounded number in flight; a :class:`Committer`
    makes them durable and renames them."""

    def __init__(self, *, workers: int | None = None, max_pending: int | None = None, progress):
        self.workers = workers or max(1, min(4, (os.cpu_count() or 2)))
        self.pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="dyntex-encode")
        self.max_pending = max_pending or 2 * self.workers
        self.pending: list = []
        self.progress = progress
        self.written: list = []
        self.hashes: dict = {}          # path -> SHA-256 of the bytes written
        self.failed: list = []
        self.encode_seconds = 0.0
        self._lock = threading.Lock()
        self._digests: dict = {}        # path -> SHA-256, until the committer renames it
        self._order: dict = {}          # path -> submission number
        self._committed: list = []
        self.committer = Committer(on_commit=self._committed_one)

    def _committed_one(self, path: Path) -> None:
        with self._lock:
            self._committed.append(path)
        self.progress.saved(path)

    def _job(self, path, pixels, unassociated, options):
        t0 = time.perf_counter()
        digest = write_frame_file(path, pixels, unassociated=unassociated, options=options,
                                  committer=self.committer)
        with self._lock:
            self.encode_seconds += time.perf_counter() - t0
            self._digests[str(path)] = digest
        return path, digest

    def submit(self, path: Path, pixels: np.ndarray, *, unassociated: bool, options: dict) -> None:
        while len(self.pending) >= self.max_pending:
            self._reap(block=True)
        self._order[str(path)] = len(self._order)
        fut: Future = self.pool.submit(self._job, Path(path), pixels, unassociated, options)
        self.pending.append(fut)
        self._reap(block=False)

    def _collect(self, fut) -> None:
        exc = fut.exception()
        if exc is not None:
            self.failed.append(exc)

    def _raise_failed(self) -> None:
        failed = self.failed + self.committer.failed
        if failed:
            raise DyntexError(f"writing a frame failed: {failed[0]}") from failed[0]

    def _reap(self, block: bool) -> None:
        if block and self.pending:
            wait([self.pending[0]])
        keep = []
        for fut in self.pending:
            if fut.done():
                self._collect(fut)
            else:
                keep.append(fut)
        self.pending = keep
        self._raise_failed()

    def close(self, *, cancel: bool = False) -> None:
        """Wait for the frames in flight (they are whole frames: finish them), and for their commits.

        ``cancel`` (a signal, or a failure): frames queued but not started are dropped, so
        stopping waits for at most one encode per worker, never for a whole batch.
        """
        try:
            if cancel:
                for fut in self.pending:
                    fut.cancel()
            for fut in self.pending:
                if not fut.cancelled():
                    self._collect(fut)
            self.pending = []
        finally:
            self.pool.shutdown(wait=True, cancel_futures=cancel)
            self.committer.close()
            committed = sorted(self._committed, key=lambda p: self._order.get(str(p), 0))
            self.written = committed
            self.hashes = {str(p): self._digests[str(p)] for p in committed}
        self._raise_failed()


# --------------------------------------------------------------------------
# Inputs are sacred: no output may land on a file the render reads.

EXR_COMPRESSIONS = ("none", "rle", "zips", "zip", "piz", "pxr24", "b44", "b44a", "dwaa", "dwab")
EXR_LEVELLED = ("zip", "zips", "dwaa", "dwab")    # these take "NAME:LEVEL"
TIFF_COMPRESSIONS = ("none", "lzw", "zip", "packbits")


def check_compression(option: str, value: str, accepted: tuple, levelled: tuple = ()) -> str:
    """Refuse a compression OpenImageIO would silently replace by zip (exit 2, listing the accepted)."""
    name, _, level = str(value).partition(":")
    ok = name in accepted and (not level or (name in levelled and level.isdigit()))
    if not ok:
        extra = f" ({', '.join(levelled)} also take ':LEVEL', e.g. {levelled[0]}:4)" if levelled else ""
        raise InputError(f"{option}: got '{value}'; expected one of {', '.join(accepted)}{extra}")
    return value


def scene_inputs(scene) -> list:
    """Every file ``scene`` reads: the scene file, layer images (layered PSD/ORA/TIFF/EXR files
    once, whatever their '#N' part), skeleton files, the background image and the SVG rigs."""
    files = [Path(scene.path)]
    for layer in scene.layers:
        files.append(Path(layer.image))
        if getattr(layer, "skeleton_file", None) is not None:
            files.append(Path(layer.skeleton_file))
    bg = scene.background
    if isinstance(bg, Path):
        files.append(Path(str(bg).split("#", 1)[0]) if not bg.exists() else bg)
    files.extend(Path(layer.rig_file) for layer in scene.layers if getattr(layer, "rig_file", None) is not None)
    seen, out = set(), []
    for f in files:
        if str(f) not in seen:
            seen.add(str(f))
            out.append(f)
    return out


def _identity(path):
    """(realpath, (st_dev, st_ino) or None): the same file however it is named (symlink, hard link)."""
    real = os.path.realpath(path)
    try:
        st = os.stat(path)
        return real, (st.st_dev, st.st_ino)
    except (OSError, ValueError):
        return real, None


class _FileSet:
    def __init__(self, items):
        self.by_real, self.by_ino = {}, {}
        for path, what in items:
            real, ino = _identity(path)
            self.by_real.setdefault(real, (path, what))
            if ino is not None:
                self.by_ino.setdefault(ino, (path, what))

    def find(self, path):
        real, ino = _identity(path)
        if ino is not None and ino in self.by_ino:
            return self.by_ino[ino]
        return self.by_real.get(real)


def refuse_inputs(scene, outputs, frames=()) -> None:
    """Refuse (exit 2, before any work) an output that is one of ``scene``'s inputs, or that the
    same run also writes as a frame.

    ``outputs``: [(option, path)]; ``frames``: the frame paths the run writes (option ``-o``).
    """
    inputs = _FileSet((p, "the scene file" if i == 0 else "an input of the scene")
                      for i, p in enumerate(scene_inputs(scene)))
    for path in frames:
        hit = inputs.find(path)
        if hit is not None:
            raise InputError(f"-o: the frame file '{path}' is {hit[1]} ({hit[0]}); refusing to overwrite an input")
    for option, path in outputs:
        hit = inputs.find(path)
        if hit is not None:
            raise InputError(f"{option}: '{path}' is {hit[1]} ({hit[0]}); refusing to overwrite an input")
    if frames and outputs:
        frame_set = _FileSet((p, "a frame this render writes") for p in frames)
        for option, path in outputs:
            hit = frame_set.find(path)
            if hit is not None:
                raise InputError(f"{option}: '{path}' is {hit[1]}; give it another name")


def refuse_folder(option: str, path) -> None:
    if Path(path).is_dir():
        raise InputError(f"{option}: '{path}' is a folder; expected a file name")
