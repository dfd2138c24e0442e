"""Every ``DYNTEX_*`` environment variable, read and checked in one place (issue 26).

:data:`VARIABLES` lists each with what it accepts, what it does and whether it changes frames; they are
documented in docs/LIMITS.md ("Environment variables"). A value that does not parse is an
:class:`~dyntex_cl.errors.InputError` (exit 2) naming the variable and what it accepts, raised by
:func:`check_all` before a command starts (dyntex_cl/cli.py) and by :func:`get` wherever one is
read. A variable that changes frames (``frames=True``) is part of the prepared-rig store's key
(:func:`frame_settings`), so a rig made under one value is never served to a render under another.
Test-only switches are marked ``test=True``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Callable

from .errors import InputError


def parse_size(text: str, option: str = "--max-memory") -> int:
    """``"8G"``, ``"512M"``, ``"1.5T"``, ``"4096"`` (bytes) -> bytes; binary units (G = 2^30)."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*([kKmMgGtT]?)(?:i?[bB])?\s*", str(text))
    if not m:
        raise InputError(f"{option}: got {str(text)[:40]!r}; expected a size such as 8G, 512M or 1.5T")
    value = float(m.group(1)) * {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}[m.group(2).lower()]
    if not 1 <= value <= 2**60:
        raise InputError(f"{option}: got {text!r}; expected a size from 1 byte to 1 EiB")
    return int(value)


_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off", "")


def _switch(text: str, name: str) -> bool:
    low = text.strip().lower()
    if low in _TRUE:
        return True
    if low in _FALSE:
        return False
    raise ValueError("expected 1/true/yes/on or 0/false/no/off")


def _int_in(lo: int, hi: int):
    def parse(text: str, name: str) -> int:
        t = text.strip()
        if not re.fullmatch(r"[0-9]{1,19}", t) or not lo <= int(t) <= hi:
            raise ValueError(f"expected a whole number from {lo:,} to {hi:,}")
        return int(t)
    return parse


def _seconds(text: str, name: str) -> float:
    try:
        value = float(text.strip())
    except ValueError:
        value = float("nan")
    if not 0 < value < 1e6:
        raise ValueError("expected a number of seconds above 0 and below 1,000,000")
    return value


def _size(text: str, name: str) -> int:
    return parse_size(text, name)


def _path(text: str, name: str) -> str:
    if "\0" in text:
        raise ValueError("expected a folder path (no NUL)")
    return text


def _tile_algo(text: str, name: str) -> str:
    algos = ("fragments", "spans")              # raster.rasterizer.TILE_ALGOS (checked by tests/test_env.py)
    if text.strip() not in algos:
        raise ValueError(f"expected one of {', '.join(algos)}")
    return text.strip()


def _anything(text: str, name: str) -> str:
    return text


@dataclass(frozen=True)
class Variable:
    name: str
    parse: Callable            # (text, name) -> value; ValueError (or InputError) when malformed
    accepts: str               # in words, for docs/LIMITS.md
    frames: bool = False       # changes frames: part of the prepared-rig key
    test: bool = False         # a test-only switch
    empty_is_unset: bool = True


VARIABLES = {v.name: v for v in (
    Variable("DYNTEX_CACHE", _path, "a folder: the prepared-rig store (as --cache DIR)"),
    Variable("DYNTEX_CACHE_MAX", _size, "a size such as 20G: the store prunes itself to it"),
    Variable("DYNTEX_KERNEL_CACHE", _path, "a folder: the compiled-program store; empty: none", empty_is_unset=False),
    Variable("DYNTEX_SCRATCH", _path, "a folder: scratch space for encoders (else /dev/shm, the temp folder)"),
    Variable("DYNTEX_SERVER", _path, "a socket path: the render server (as --server SOCKET)"),
    Variable("DYNTEX_SERVER_TIMEOUT", _seconds, "seconds (> 0): how long a task waits for a server"),
    Variable("DYNTEX_VERBOSE", _switch, "1/true/yes/on or 0/false/no/off: compiler output, the device chosen"),
    Variable("DYNTEX_OPENCL_ICD", _switch, "1/true/yes/on or 0/false/no/off: register the CPU runtimes"),
    Variable("DYNTEX_RASTER_TILE", _tile_algo, "fragments or spans: the tile stage's algorithm (A/B timing; "
                                               "the frames are the same)"),
    Variable("DYNTEX_WIND_BLOCKED_NODES", _int_in(0, 1 << 40),
             "a whole number of nodes from 0: wind tables longer than this are made by segments (0: always)",
             frames=True),
    Variable("DYNTEX_WIND_SEGMENT_NODES", _int_in(8, 1 << 30),
             "a whole number of nodes from 8 to 2^30: the length of a wind segment", frames=True),
    Variable("DYNTEX_TEST_REFUSE_BUILD", _anything, "test only: platform text whose builds are refused ('*': all)",
             test=True),
    Variable("DYNTEX_TEST_DEVICE", _anything, "test only: the device the test suite runs on (--device forms)",
             test=True),
)}


def raw(name: str) -> str | None:
    """The text of ``name`` as set (None when unset, or empty where empty means unset)."""
    text = os.environ.get(name)
    if text is None or (text == "" and VARIABLES[name].empty_is_unset):
        return None
    return text


def get(name: str, default=None):
    """The parsed value of ``name``, else ``default``; a malformed one is an InputError naming it."""
    var = VARIABLES[name]
    text = raw(name)
    if text is None:
        return default
    try:
        return var.parse(text, name)
    except ValueError as exc:
        shown = text if len(text) <= 40 else text[:40] + "..."
        raise InputError(f"{name}: got {shown!r}; {exc}") from None


def check_all() -> None:
    """Parse every variable that is set: the first malformed one is an InputError (exit 2)."""
    for name in VARIABLES:
        get(name)


def frame_settings() -> dict:
    """``{name: value}`` of every set variable that changes frames: a part of the prepared-rig key."""
    return {name: get(name) for name, var in VARIABLES.items() if var.frames and raw(name) is not None}
