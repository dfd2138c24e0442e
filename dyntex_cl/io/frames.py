"""Frame ranges and output file patterns (CONTRACT.md, "Commands").

Ranges use fileseq's grammar: ``A-B`` (inclusive), ``A``, comma lists, ``A-BxS``
(every S-th), and fileseq's other forms (``A-ByS``, ``A-B:S``). Numbers are absolute
frame numbers; frame ``n`` shows time ``(n mod F) / fps``.

Patterns hold the frame number as a run of ``#`` (one digit each:
``frame.####.exr`` -> ``frame.0012.exr``), printf style (``%04d``, ``%d``) or
Houdini style (``$F4``, ``$F``).

Examples
--------
>>> parse_frames("0-4x2,10", loop_frames=240)
array([ 0,  2,  4, 10])
>>> expand_pattern("out/f.####.png", 12)
'out/f.0012.png'
>>> expand_pattern("out/f.%03d.png", 7)
'out/f.007.png'
"""

from __future__ import annotations

import os
import re

import numpy as np

from ..errors import InputError

_TOKEN = re.compile(r"(#+)|%(0?)(\d*)d|\$F(\d*)")

# Frame numbers up to 10^15: exact as float64 (fileseq's) and as int64, with room for n * substeps.
MAX_FRAME = 10**15

VIDEO_FORMATS = (".mp4", ".webm", ".gif", ".mov", ".mkv")


def parse_frames(spec: str | None, loop_frames: int, *, option: str = "--frames") -> np.ndarray:
    """Frame numbers of ``spec`` in the order given, duplicates removed.

    ``None`` means one whole loop, ``0-(F-1)``.
    """
    if spec is None:
        return np.arange(loop_frames, dtype=np.int64)
    text = str(spec).strip().replace(" ", "")
    if not text:
        raise InputError(f"{option}: empty frame range; expected e.g. '0-99', '5', '0-9,20', '0-98x2'")
    fs = _simple_frames(text)
    if fs is None:
        import fileseq        # 50 ms to import: only for the forms beyond plain numbers and ranges

        try:
            fs = fileseq.FrameSet(text)
        except (fileseq.ParseException, ValueError) as exc:
            raise InputError(f"{option}: cannot parse frame range '{spec}'; expected e.g. '0-99', '5', "
                             f"'0-9,20', '0-98x2' ({str(exc).splitlines()[0]})") from exc
    frames = [int(f) for f in fs]
    if not frames:
        raise InputError(f"{option}: frame range '{spec}' holds no frames")
    big = [f for f in frames if abs(f) > MAX_FRAME]
    if big:
        # before the fractional test: a 23-digit whole number is not exact as a float
        raise InputError(f"{option}: frame {big[0]} in '{spec}' is too large; expected frame numbers "
                         f"from 0 to {MAX_FRAME:,}")
    if any(float(f) != int(f) for f in fs):
        raise InputError(f"{option}: frame range '{spec}' has fractional frames; expected whole frame numbers")
    if any(f < 0 for f in frames):
        raise InputError(f"{option}: frame range '{spec}' has negative frames; expected frame numbers >= 0")
    seen = set()
    out = []
    for f in frames:
        if f not in seen:
            seen.add(f)
            out.append(f)
    return np.asarray(out, dtype=np.int64)


_SIMPLE = re.compile(r"\d{1,16}(-\d{1,16})?(,\d{1,16}(-\d{1,16})?)*")


def _simple_frames(text: str) -> list | None:
    """The frames of a comma list of numbers and ascending ranges ``A-B`` (what a farm task passes), as
    fileseq reads them, without importing fileseq; None for every other form (fileseq decides)."""
    if _SIMPLE.fullmatch(text) is None:
        return None
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        lo, hi = int(a), int(b or a)
        if hi < lo or hi - lo > 10**7:
            return None                                   # descending, or huge: fileseq's rules
        out.extend(range(lo, hi + 1))
    return out


def has_frame_token(pattern: str) -> bool:
    return _TOKEN.search(str(pattern)) is not None


def expand_pattern(pattern: str, frame: int) -> str:
    """The file name of ``frame`` under ``pattern`` (all frame tokens replaced)."""
    def repl(m):
        if m.group(1):                                # '####': one digit per '#'
            return f"{frame:0{len(m.group(1))}d}"
        if m.group(0).startswith("%"):                # printf: '%04d' zero-padded, '%4d' space-padded
            zero, width = m.group(2), m.group(3)
            return f"{frame:{'0' if zero else ''}{width}d}" if width else f"{frame:d}"
        width = m.group(4)                            # Houdini: '$F4' zero-padded to 4
        return f"{frame:0{width}d}" if width else f"{frame:d}"

    return _TOKEN.sub(repl, str(pattern))


def check_pattern(pattern: str, frames: np.ndarray, *, option: str = "-o") -> None:
    """Refuse an empty pattern, one of an extension no writer has, and one that would write several
    frames to one file."""
    from .writer import SUPPORTED_FORMATS

    low = str(pattern).lower()
    if low.endswith(VIDEO_FORMATS):
        return
    if not str(pattern).strip():
        raise InputError(f"{option}: got {str(pattern)!r}, an empty path; expected a frame pattern such as out/frame.####.png "
                         f"or a loop file ({', '.join(VIDEO_FORMATS)})")
    ext = os.path.splitext(str(pattern))[1].lower()
    if ext not in SUPPORTED_FORMATS:
        what = f"has extension '{os.path.splitext(str(pattern))[1]}'" if ext else "has no extension"
        raise InputError(f"{option}: '{pattern}' {what}, which dyntex does not write; expected an image "
                         f"extension ({', '.join(sorted(SUPPORTED_FORMATS))}) or a loop file "
                         f"({', '.join(VIDEO_FORMATS)})")
    if len(frames) > 1 and not has_frame_token(pattern):
        raise InputError(f"{option}: '{pattern}' has no frame number but {len(frames)} frames are to be "
                         "written; put the frame number in it as '####', '%04d' or '$F4'")
