"""Skeleton files: one layer's skeletons as the columns of an ``.npz`` archive (CONTRACT.md, "Skeleton files").

A layer table names one with ``skeletons = "blades.npz"``. Its arrays are the keys of a
``[[layers.skeletons]]`` table, one row per skeleton, with the points of every skeleton stored one
after the other and found through ``offsets``:

* ``offsets`` (integers, N + 1): skeleton ``i`` has the points ``points[offsets[i]:offsets[i + 1]]``;
  ``offsets[0] == 0``, ``offsets[N] == len(points)``, never decreasing;
* ``points`` (numbers, P x 2): layer pixel coordinates, each skeleton's root first;
* ``frequency`` (numbers, N): required, as in the tables;
* ``name``, ``parent`` (strings, N) and ``amplitude``, ``damping_time``, ``lean``,
  ``base_excitation`` (numbers, N), ``modes`` (integers, N): optional, with the tables' defaults.

This module reads the archive and checks its layout (which arrays, their dtypes and shapes, the
offsets); :mod:`dyntex_cl.scene.parse` validates the values with the rules and messages of the
tables. :func:`bad_rows` is those rules over whole columns, so that a valid file of 20,000
skeletons is checked by array operations; a row it flags goes through the tables' own code, which
words the error. :func:`write_skeleton_file` writes the format (``dyntex demo`` uses it).

NumPy reads the archive with ``allow_pickle=False``: an array of Python objects is refused, never
unpickled. The file is an input of the scene (its bytes are in the prepared-rig key).
"""

from __future__ import annotations

import io
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, did_you_mean
from ..io.images import check_input_file, short_path
from .model import (MAX_BASE_EXCITATION, MAX_COORD_PX, MAX_DAMPING_RATIO, MAX_DAMPING_S, MAX_MODES,
                    MIN_DAMPING_S, MIN_FREQ_HZ)

SKELETON_FILE_EXT = ".npz"
REQUIRED = ("offsets", "points", "frequency")
_NUMBERS = ("amplitude", "damping_time", "lean", "base_excitation")
_STRINGS = ("name", "parent")
ARRAYS = REQUIRED + ("name",) + _NUMBERS[:3] + ("modes", "parent", "base_excitation")
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")     # a zip with members, an empty zip


def is_skeleton_file(ref) -> bool:
    """Whether a layer's ``skeletons`` string names a skeleton file (by its extension)."""
    return isinstance(ref, str) and ref.lower().endswith(SKELETON_FILE_EXT)


@dataclass(frozen=True)
class SkeletonColumns:
    """A skeleton file's arrays, their layout checked (values unchecked): N skeletons, P points."""

    path: Path                   # resolved
    ref: str                     # as the scene names it
    arrays: dict                 # array name -> ndarray, only the arrays the file holds

    @property
    def count(self) -> int:
        return len(self.arrays["offsets"]) - 1

    def row_table(self, j: int) -> dict:
        """Row ``j`` as a ``[[layers.skeletons]]`` table (plain Python values, the keys the file has)."""
        a = self.arrays
        o = a["offsets"]
        t = {k: a[k][j].item() for k in ARRAYS if k in a and k not in ("offsets", "points")}
        t["points"] = a["points"][int(o[j]):int(o[j + 1])].tolist()
        return t


def _fail(ref: str, msg: str):
    raise InputError(f"{ref}: {msg}")


def read_skeleton_file(path: Path, ref: str) -> SkeletonColumns:
    """The arrays of the skeleton file at ``path`` (``ref`` as the scene names it), layout checked.

    Raises
    ------
    InputError
        A message starting with ``ref``: a missing or unreadable file, not an ``.npz`` archive, an
        unknown or missing array, an array of objects, a wrong dtype or shape, bad offsets.
    """
    try:
        check_input_file(path, ".npz skeleton file")
    except InputError as exc:
        _fail(ref, str(exc))
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as exc:
        _fail(ref, f"cannot read the skeleton file {short_path(path)}: {exc.strerror}")
    if magic not in _ZIP_MAGIC:
        _fail(ref, "is not an .npz archive (a zip of .npy arrays, as numpy.savez writes); "
              "expected the arrays offsets, points, frequency, ...")
    arrays = {}
    try:
        with np.load(path, allow_pickle=False) as z:
            for name in z.files:
                if name not in ARRAYS:
                    _fail(ref, f"array '{name}': unknown{did_you_mean(name, ARRAYS)}; expected arrays "
                          f"named: {', '.join(ARRAYS)}")
                arrays[name] = _member(z, name, ref)
    except InputError:
        raise
    except Exception as exc:    # a damaged archive fails in many ways: zipfile, zlib, numpy's .npy header
        _fail(ref, f"is not a readable .npz archive ({type(exc).__name__}: {str(exc)[:200]})")
    _check_layout(ref, arrays)
    return SkeletonColumns(path=path, ref=ref, arrays=arrays)


def _member(z, name: str, ref: str) -> np.ndarray:
    """One array of the archive; an array of Python objects (pickled) is refused."""
    try:
        v = z[name]
    except ValueError as exc:
        if "allow_pickle" in str(exc):
            _fail(ref, f"array '{name}' holds Python objects (pickled data, which is never loaded); "
                  "expected numbers or strings (a NumPy 'U' array)")
        raise
    if not isinstance(v, np.ndarray):
        _fail(ref, f"member '{name}' is not an .npy array; expected arrays named: {', '.join(ARRAYS)}")
    return v


def _check_layout(ref: str, a: dict) -> None:
    """Which arrays, their dtypes and shapes, and the offsets; see the module docstring."""
    for name in REQUIRED:
        if name not in a:
            _fail(ref, f"no array '{name}'; expected the arrays {', '.join(REQUIRED)} (and optionally "
                  f"{', '.join(k for k in ARRAYS if k not in REQUIRED)})")
    for name, v in a.items():
        want = "iu" if name in ("offsets", "modes") else "U" if name in _STRINGS else "fiu"
        if v.dtype.kind not in want:
            kind = {"iu": "integers", "U": "strings (a NumPy 'U' array)", "fiu": "numbers (float or integer)"}[want]
            _fail(ref, f"array '{name}' has dtype {v.dtype}; expected {kind}")
    off = a["offsets"]
    if off.ndim != 1 or len(off) < 1:
        _fail(ref, f"array 'offsets' has shape {off.shape}; expected (N + 1,): where each of the N "
              "skeletons' points start in 'points', then len(points)")
    pts = a["points"]
    if pts.ndim != 2 or pts.shape[1] != 2:
        _fail(ref, f"array 'points' has shape {pts.shape}; expected (P, 2): x and y of every point")
    n = len(off) - 1
    for name, v in a.items():
        if name not in ("offsets", "points") and v.shape != (n,):
            _fail(ref, f"array '{name}' has shape {v.shape}; expected ({n},): one value per skeleton "
                  f"(len(offsets) - 1 = {n})")
    if int(off[0]) != 0:
        _fail(ref, f"offsets[0] = {int(off[0])}; expected 0 (the first skeleton's first point)")
    if int(off[-1]) != len(pts):
        _fail(ref, f"offsets[{n}] = {int(off[-1])}; expected len(points) = {len(pts)}")
    if int(off.max()) > len(pts):
        i = int(np.argmax(off))
        _fail(ref, f"offsets[{i}] = {int(off[i])} is past len(points) = {len(pts)}; expected offsets that "
              "never decrease, from 0 to len(points)")
    off = off.astype(np.int64)                   # every value is within 0..len(points) now
    step = np.diff(off)
    if (step < 0).any():
        i = int(np.flatnonzero(step < 0)[0]) + 1
        _fail(ref, f"offsets[{i}] = {int(off[i])} is less than offsets[{i - 1}] = {int(off[i - 1])}; "
              "expected offsets that never decrease, from 0 to len(points)")
    a["offsets"] = off


def bad_rows(cols: SkeletonColumns, fps: float) -> np.ndarray:
    """Per row, whether it breaks a rule of the skeleton tables (parse.py ``skeleton_table``).

    The same tests over whole columns: bounds are False for NaN and infinity, and the damping ratio
    is computed by the same float64 operations in the same order.
    """
    a, n = cols.arrays, cols.count
    lim = MAX_COORD_PX
    off = a["offsets"]
    bad = np.diff(off) < 2
    pts = a["points"].astype(np.float64)
    if len(pts):
        out = ~((pts >= -lim) & (pts <= lim)).all(axis=1)
        same = np.zeros(len(pts), bool)
        same[1:] = (pts[1:] == pts[:-1]).all(axis=1)
        same[off[:-1][off[:-1] < len(pts)]] = False         # a skeleton's first point has none before it
        row_of = np.repeat(np.arange(n), np.diff(off))
        bad[np.unique(row_of[out | same])] = True
    f = a["frequency"].astype(np.float64)
    bad |= ~((f > 0) & (f >= MIN_FREQ_HZ) & (f < fps / 2.0))
    amp = _column(a, "amplitude", 10.0)
    tau = _column(a, "damping_time", 1.0)
    lean = _column(a, "lean", 0.0)
    bex = _column(a, "base_excitation", 1.0)
    bad |= ~((amp >= 0) & (amp <= lim) & (tau > 0) & (tau >= MIN_DAMPING_S) & (tau <= MAX_DAMPING_S))
    bad |= ~((lean >= -lim) & (lean <= lim) & (bex >= 0) & (bex <= MAX_BASE_EXCITATION))
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        zeta = 1.0 / (2.0 * math.pi * f * tau)
    bad |= zeta > MAX_DAMPING_RATIO
    if "modes" in a:
        m = a["modes"]
        bad |= ~((m >= 1) & (m <= MAX_MODES))
    if "name" in a:
        bad |= np.array([not s.strip() for s in a["name"].tolist()], bool)
    return bad


def _column(a: dict, name: str, default: float) -> np.ndarray:
    n = len(a["offsets"]) - 1
    return a[name].astype(np.float64) if name in a else np.full(n, default)


# ---------------------------------------------------------------------------
# writing


def skeleton_arrays(skeletons) -> dict:
    """The arrays of a skeleton file holding ``skeletons`` (dicts of the table keys, points root first).

    ``frequency`` is required of every skeleton; an optional key goes in only when some skeleton has
    it (the others get its default).
    """
    counts = [len(s["points"]) for s in skeletons]
    out = {"offsets": np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64),
           "points": np.asarray([p for s in skeletons for p in s["points"]], np.float64).reshape(-1, 2),
           "name": np.asarray([s["name"] for s in skeletons], dtype=str),
           "frequency": np.asarray([s["frequency"] for s in skeletons], np.float64)}
    defaults = {"amplitude": 10.0, "damping_time": 1.0, "lean": 0.0, "modes": 3, "parent": "",
                "base_excitation": 1.0}
    for key, default in defaults.items():
        if any(key in s for s in skeletons):
            col = [s.get(key, default) for s in skeletons]
            out[key] = np.asarray(col, dtype=str if key == "parent" else np.int64 if key == "modes" else np.float64)
    if not skeletons:
        out["name"] = np.zeros(0, "<U1")
    return out


def skeleton_file_bytes(arrays: dict) -> bytes:
    """An uncompressed ``.npz`` of ``arrays``, the same bytes for the same arrays (fixed member dates)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def write_skeleton_file(path, skeletons) -> Path:
    """Write ``skeletons`` (see :func:`skeleton_arrays`) as a skeleton file at ``path``, whole or not at all."""
    from ..io.writer import write_bytes_atomic

    return write_bytes_atomic(Path(path), skeleton_file_bytes(skeleton_arrays(skeletons)))
