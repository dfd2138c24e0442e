"""Reading and writing the records of a cache as hints, never orders (issue 26).

Every cache dyntex-cl reads (the device verdicts and the compiled programs of ``device/``, the demo
scene of ``dyntex demo``, the prepared-rig store of :mod:`.prepared`) opens its records through
:func:`read_regular`: a regular file only, no symbolic link followed, a FIFO or a device never waited
on (opened non-blocking, then refused on ``fstat``), at most a bounded number of bytes read. A record
that is anything else is absent to the caller, who says so in one note at most (:func:`note_once`),
makes it again and writes it afresh with :func:`write_record` (atomic; a folder in its place is left
alone and leaves no temporary behind). Text that came from a cache is printed through
:func:`printable`, so a forged record cannot send terminal escapes.
"""

from __future__ import annotations

import errno
import os
import stat
import sys
from pathlib import Path

READ_CHUNK = 8 << 20


def cache_home() -> Path:
    """The one folder every cache of dyntex-cl lives under unless told otherwise (issue 28): the user cache
    folder of ``platformdirs.user_cache_dir("dyntex-cl")`` (``$XDG_CACHE_HOME/dyntex-cl``, else
    ``~/.cache/dyntex-cl`` on Linux). The prepared-rig store is this folder (``--cache``, ``DYNTEX_CACHE``
    override it), the compiled programs its ``kernels/`` (``DYNTEX_KERNEL_CACHE``) with the device
    verdicts in ``kernels/probes/``, the built-in demo its ``demo-*/``."""
    import platformdirs

    return Path(platformdirs.user_cache_dir("dyntex-cl"))


def file_kind(mode: int) -> str:
    """What a file of ``st_mode`` ``mode`` is, in words ("a symbolic link", "a FIFO"...)."""
    for test, what in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISREG, "a regular file")):
        if test(mode):
            return what
    return "something else"


def open_regular(path, *, follow: bool = False) -> int:
    """A read-only descriptor of ``path`` when it is a regular file: no link followed (unless ``follow``),
    and a FIFO or a device is never waited on (opened non-blocking, then refused)."""
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | (0 if follow else os.O_NOFOLLOW)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise OSError(errno.ELOOP, "a symbolic link (not followed)", str(path)) from None
        raise
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise OSError(errno.EINVAL, f"{file_kind(mode)}, not a regular file", str(path))
    return fd


def read_regular(path, limit: int | None = None, *, follow: bool = False) -> bytes:
    """The bytes of the regular file ``path`` (see :func:`open_regular`); more than ``limit`` of them
    (checked on ``fstat`` and again while reading, for a file that grows) is an ``OSError`` (EFBIG)."""
    fd = open_regular(path, follow=follow)
    try:
        size = os.fstat(fd).st_size
        if limit is not None and size > limit:
            raise OSError(errno.EFBIG, f"{size} bytes, more than a record of its kind holds", str(path))
        chunks, total = [], 0
        while True:
            chunk = os.read(fd, READ_CHUNK if limit is None else min(READ_CHUNK, limit + 1 - total))
            if not chunk:
                return b"".join(chunks)
            chunks.append(chunk)
            total += len(chunk)
            if limit is not None and total > limit:
                raise OSError(errno.EFBIG, f"more than {limit} bytes, more than a record of its kind holds",
                              str(path))
    finally:
        os.close(fd)


def why(exc: BaseException) -> str:
    """An OS error (or a malformed record) in words, without the path it names."""
    if isinstance(exc, OSError):
        return exc.strerror or str(exc)
    return str(exc) or type(exc).__name__


def write_record(path, data: bytes) -> bool:
    """Write ``data`` to ``path`` atomically (a hidden temporary beside it, then a rename over whatever
    file or link is there). False, with nothing left behind, when it cannot be written: a read-only or
    full cache, or a folder in the record's place, which is left alone (a FIFO, a link or a device
    file there is replaced, never opened). The caller makes the record again next time."""
    path = Path(path)
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        mode = None
    except OSError:
        return False
    if mode is not None and stat.S_ISDIR(mode):
        return False
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.unlink(tmp)             # ours by its name (a dead process of this PID's, or planted): never opened
        except FileNotFoundError:
            pass
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        try:
            view = memoryview(data).cast("B")
            while view:
                view = view[os.write(fd, view):]
        finally:
            os.close(fd)
        os.replace(tmp, path)
        return True
    except OSError:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        return False


_ESCAPES = {"\n": "\\n", "\r": "\\r", "\t": "\\t", "\\": "\\\\"}


def printable(text) -> str:
    """``text`` with every control character (C0, DEL, C1: terminal escapes included) and backslash
    written as a visible escape (``\\x1b``, ``\\n``...), so it prints as one harmless line."""
    out = []
    for ch in str(text):
        code = ord(ch)
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif code < 0x20 or 0x7F <= code < 0xA0 or code in (0x2028, 0x2029) or 0xD800 <= code < 0xE000:
            out.append(f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}")
        else:
            out.append(ch)
    return "".join(out)


_NOTED: set = set()


def note_once(key, text: str) -> None:
    """Print ``dyntex: note: TEXT`` on stderr once per ``key`` and process (``text`` made printable)."""
    if key in _NOTED:
        return
    _NOTED.add(key)
    print(f"dyntex: note: {printable(text)}", file=sys.stderr)
