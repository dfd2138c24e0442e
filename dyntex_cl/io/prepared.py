"""The prepared-rig store: frame-independent work kept on disk, keyed by content (issue 11).

A prepared rig is a tree of frozen dataclasses holding NumPy arrays and plain fields
(:class:`dyntex_cl.pipeline.PreparedRig`). :func:`flatten` turns such a tree into JSON plus a dict of
arrays and :func:`unflatten` turns it back, for the classes it is told about only (no pickle: a store
may be shared farm storage).

Layout of a store (``--cache DIR``, ``DYNTEX_CACHE`` or the user cache folder)::

    rigs/KEY/manifest.json     format, versions, the tree, and per array: offset, dtype, shape, bytes, XXH3-128
    rigs/KEY/manifest.sha256   sha256 of manifest.json
    rigs/KEY/arrays.bin        the arrays' bytes (C order, 64-byte aligned), memory-mapped on load
    index/ID.json              scene file -> the inputs it read (with their sha256) and the KEY

An entry is written whole into a private folder and renamed into place, so many tasks starting at once
on one key are safe: the first rename wins and the others use the winner's entry. Every file of an
entry is checked against its checksum before use; a corrupt, truncated or foreign-format entry is moved
aside and removed, and the caller rebuilds it. ``prune`` removes the least recently used entries.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import socket
import time
from pathlib import Path

import numpy as np

from .._version import __version__
from ..errors import DyntexError
from .writer import write_bytes_atomic

FORMAT = 5                 # bump when the layout of an entry or of any stored class changes
ARRAYS_FILE = "arrays.bin"  # every array of an entry, one after the other, each at a 64-byte boundary
ARRAY_ALIGN = 64
HASH_CHUNK = 8 << 20


_PLAIN = (int, float, str, bool, type(None))
_FINITE = (int, float)


class CorruptEntry(Exception):
    """An entry that fails its checks (the message says which); the caller rebuilds it."""


# --------------------------------------------------------------------------------------------------
# tree <-> JSON + arrays

COLUMNS_MIN = 8            # a tuple of at least this many dataclasses of one class is stored by columns


def _plain_value(v) -> bool:
    """A value JSON keeps as it is: a plain scalar (finite if a float), or a tuple of them."""
    t = type(v)
    if t is float:
        return math.isfinite(v)
    if t in _PLAIN:
        return True
    if t is tuple:
        return all(_plain_value(w) and type(w) is not tuple for w in v)
    return False


def _polyline(v) -> bool:
    """A tuple of tuples of finite numbers (a polyline: ``((x, y), ...)``)."""
    return type(v) is tuple and all(type(w) is tuple and all(type(z) in _FINITE for z in w) and
                                    all(math.isfinite(z) for z in w if type(z) is float) for w in v)


def _polyline_column(col: list, enc) -> dict:
    """A column of polylines: float (x, y) points as two arrays (all points, and the points per row),
    so that 20,000 skeletons' points are neither JSON to write nor JSON to parse; other numbers as JSON."""
    if all(len(w) == 2 and type(w[0]) is float and type(w[1]) is float for c in col for w in c):
        lens = np.fromiter((len(c) for c in col), np.int64, len(col))
        xy = np.array([w for c in col for w in c], np.float64).reshape(-1, 2)
        return {"__polyline_arrays__": {"xy": enc(xy), "len": enc(lens)}}
    return {"__polylines__": [[list(w) for w in c] for c in col]}


def _polyline_rows(node: dict, arrays: dict) -> list:
    xy, lens = arrays[node["xy"]["__array__"]], arrays[node["len"]["__array__"]]
    if xy.ndim != 2 or xy.shape[1:] != (2,) or lens.ndim != 1 or int(lens.sum()) != len(xy) or (lens < 0).any():
        raise CorruptEntry("a polyline column's arrays do not match")
    pts = list(map(tuple, xy.tolist()))
    ends = np.cumsum(lens).tolist()
    return [tuple(pts[b - n:b]) for b, n in zip(ends, lens.tolist())]


def flatten(obj) -> tuple:
    """``(tree, arrays)``: a JSON-able tree and the NumPy arrays it refers to by name.

    A dataclass object met again (the scene's skeletons are also its layers' skeletons) is stored
    once and referred to by its number (objects are numbered as their encoding ends), and a long
    tuple of dataclasses of one class with plain fields (20,000 skeletons) is stored by columns:
    loading then makes one object per row without decoding a tree per field.
    """
    arrays: dict = {}
    seen: dict = {}            # id(object) -> its number
    keep: list = []            # the objects numbered, kept alive so that their ids stay theirs

    def number(x):
        seen[id(x)] = len(keep)
        keep.append(x)

    def columns(x):
        cls = type(x[0])
        if len(x) < COLUMNS_MIN or not dataclasses.is_dataclass(cls) or any(type(v) is not cls or id(v) in seen
                                                                              for v in x):
            return None
        names = [f.name for f in dataclasses.fields(cls)]
        cols = {}
        for name in names:
            col = [getattr(v, name) for v in x]
            if all(_plain_value(c) for c in col):
                cols[name] = {"__plain__": [list(c) if type(c) is tuple else c for c in col],
                              "tuple": [type(c) is tuple for c in col] if any(type(c) is tuple for c in col) else False}
            elif all(_polyline(c) for c in col):
                cols[name] = _polyline_column(col, enc)
            else:
                return None
        for v in x:
            number(v)
        return {"__columns__": cls.__name__, "n": len(x), "fields": cols}

    def enc(x):
        if isinstance(x, np.ndarray):
            name = f"a{len(arrays):04d}"
            arrays[name] = x
            return {"__array__": name}
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            if id(x) in seen:
                return {"__ref__": seen[id(x)]}
            out = {"__dataclass__": type(x).__name__,
                   "fields": {f.name: enc(getattr(x, f.name)) for f in dataclasses.fields(x)}}
            number(x)
            return out
        if isinstance(x, tuple):
            if x and all(id(v) in seen for v in x) and all(dataclasses.is_dataclass(v) for v in x):
                return {"__refs__": [seen[id(v)] for v in x]}
            if x and dataclasses.is_dataclass(x[0]):
                packed = columns(x)
                if packed is not None:
                    return packed
            if x and _polyline(x):
                return {"__tuples__": [list(v) for v in x]}   # polylines: a tuple of (x, y) tuples
            if all(type(v) in _PLAIN for v in x):       # the common case (names, offsets): no recursion
                if any(type(v) is float and not math.isfinite(v) for v in x):
                    return {"__tuple__": [enc(v) for v in x]}
                return {"__tuple__": list(x)}
            return {"__tuple__": [enc(v) for v in x]}
        if isinstance(x, list):
            return [enc(v) for v in x]
        if isinstance(x, Path):
            return {"__path__": str(x)}
        if isinstance(x, dict):
            if not all(isinstance(k, str) for k in x):
                raise TypeError("prepared-rig dicts need string keys")
            return {"__dict__": {k: enc(v) for k, v in x.items()}}
        if isinstance(x, np.generic):
            return enc(x.item())
        if x is None or isinstance(x, (bool, int, float, str)):
            if isinstance(x, float) and not np.isfinite(x):
                return {"__float__": repr(x)}
            return x
        raise TypeError(f"cannot store a {type(x).__name__} in a prepared rig")

    return enc(obj), arrays


def _rows(cls, x: dict, arrays: dict) -> list:
    """The objects of a ``__columns__`` node, made without ``__init__`` (every field is given)."""
    names = [f.name for f in dataclasses.fields(cls)]
    cols, n = x["fields"], x["n"]
    if sorted(cols) != sorted(names) or type(n) is not int:
        raise CorruptEntry(f"columns of {cls.__name__} do not match its fields")
    values = []
    for name in names:
        col = cols[name]
        if "__plain__" in col:
            v, tup = col["__plain__"], col["tuple"]
            if tup:
                v = [tuple(c) if t else c for c, t in zip(v, tup)]
        elif "__polylines__" in col:
            v = [tuple(map(tuple, c)) for c in col["__polylines__"]]
        elif "__polyline_arrays__" in col:
            v = _polyline_rows(col["__polyline_arrays__"], arrays)
        else:
            raise CorruptEntry(f"unreadable column {name!r} of {cls.__name__}")
        if len(v) != n:
            raise CorruptEntry(f"column {name!r} of {cls.__name__} holds {len(v)} of {n} rows")
        values.append(v)
    out = []
    new = object.__new__
    for row in zip(*values):
        obj = new(cls)
        obj.__dict__.update(zip(names, row))
        out.append(obj)
    return out


def unflatten(tree, arrays: dict, classes: dict):
    """The inverse of :func:`flatten`; ``classes`` maps class names to the dataclasses allowed."""
    objects: list = []

    def cls_of(name):
        cls = classes.get(name)
        if cls is None:
            raise CorruptEntry(f"unknown class {name!r}")
        return cls

    def dec(x):
        if isinstance(x, list):
            return [dec(v) for v in x]
        if not isinstance(x, dict):
            return x
        if "__array__" in x:
            return arrays[x["__array__"]]
        if "__dataclass__" in x:
            cls = cls_of(x["__dataclass__"])
            obj = cls(**{k: dec(v) for k, v in x["fields"].items()})
            objects.append(obj)
            return obj
        if "__ref__" in x:
            return objects[x["__ref__"]]
        if "__refs__" in x:
            return tuple(objects[k] for k in x["__refs__"])
        if "__columns__" in x:
            rows = _rows(cls_of(x["__columns__"]), x, arrays)
            objects.extend(rows)
            return tuple(rows)
        if "__tuples__" in x:
            return tuple(map(tuple, x["__tuples__"]))
        if "__tuple__" in x:
            items = x["__tuple__"]
            if all(type(v) in _PLAIN for v in items):   # plain numbers and strings: nothing to decode
                return tuple(items)
            return tuple(dec(v) for v in items)
        if "__path__" in x:
            return Path(x["__path__"])
        if "__dict__" in x:
            return {k: dec(v) for k, v in x["__dict__"].items()}
        if "__float__" in x:
            return float(x["__float__"])
        raise CorruptEntry(f"unreadable tree node with keys {sorted(x)}")

    try:
        return dec(tree)
    except (IndexError, TypeError, KeyError) as exc:
        raise CorruptEntry(f"unreadable tree ({type(exc).__name__}: {exc})") from None


# --------------------------------------------------------------------------------------------------
# the store

def array_digest(buf) -> str:
    """The checksum of an array's bytes in an entry: XXH3-128, ten times sha256's speed (14 against
    1.3 GB/s here), as good at catching a truncated or damaged file; the manifest, which names every
    array's checksum, is itself checked by sha256."""
    import xxhash

    return xxhash.xxh3_128_hexdigest(buf)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            chunk = f.read(HASH_CHUNK)
            if not chunk:
                return h.hexdigest()
            h.update(chunk)


def _dead_writer(name: str) -> bool:
    """True when private folder ``name`` (``RigStore._private``) belongs to a process of this host that
    is gone (killed while storing an entry)."""
    prefix, pid, _ = (name.rsplit("-", 2) + ["", ""])[:3]
    if not pid.isdigit() or not prefix.endswith("-" + socket.gethostname()) or int(pid) == os.getpid():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except (OSError, OverflowError):
        return False
    return False


class RigStore:
    """A folder of prepared rigs (see the module docstring for the layout)."""

    def __init__(self, root):
        self.root = Path(root)

    # ------------------------------------------------------------------ paths
    def entry_dir(self, key: str) -> Path:
        return self.root / "rigs" / key

    def index_path(self, index_id: str) -> Path:
        return self.root / "index" / f"{index_id}.json"

    def _private(self, what: str) -> Path:
        return self.root / "tmp" / f"{what}-{socket.gethostname()}-{os.getpid()}-{time.monotonic_ns()}"

    # ------------------------------------------------------------------ index
    def index_get(self, index_id: str) -> dict | None:
        try:
            data = json.loads(self.index_path(index_id).read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) and data.get("format") == FORMAT else None

    def index_put(self, index_id: str, data: dict) -> None:
        path = self.index_path(index_id)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(path, json.dumps({"format": FORMAT, **data}, indent=1).encode())

    # ------------------------------------------------------------------ entries
    def save(self, key: str, tree, arrays: dict) -> tuple:
        """Store an entry; return ``(folder, bytes)``. A racing writer's entry, if first, is kept."""
        final = self.entry_dir(key)
        if final.is_dir():
            return final, self.size_of(final)
        tmp = self._private(key)
        tmp.mkdir(parents=True)
        try:
            table, chunks, offset = {}, [], 0
            for name, a in arrays.items():
                a = np.ascontiguousarray(a)
                if a.dtype.hasobject or a.dtype.fields is not None:
                    raise TypeError(f"cannot store a {a.dtype} array in a prepared rig")
                pad = -offset % ARRAY_ALIGN
                if pad:
                    chunks.append(bytes(pad))
                    offset += pad
                view = memoryview(a.reshape(-1).view(np.uint8)) if a.size else memoryview(b"")
                chunks.append(view)
                table[name] = {"offset": offset, "dtype": a.dtype.str, "shape": list(a.shape), "bytes": len(view),
                               "xxh3_128": array_digest(view)}
                offset += len(view)
            write_bytes_atomic(tmp / ARRAYS_FILE, chunks)
            manifest = json.dumps({"format": FORMAT, "dyntex_cl": __version__, "key": key, "tree": tree,
                                   "arrays_bytes": offset, "arrays": table},
                                  separators=(",", ":")).encode()   # not sorted: the tree's order numbers its objects
            write_bytes_atomic(tmp / "manifest.json", manifest)
            write_bytes_atomic(tmp / "manifest.sha256", hashlib.sha256(manifest).hexdigest().encode())
            final.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.rename(tmp, final)              # atomic: the entry appears whole or not at all
            except OSError:
                if not final.is_dir():
                    raise
                # another task won the race with the same content: use its entry
        except OSError as exc:
            raise DyntexError(f"cannot store the prepared rig in {self.root}: {exc}") from exc
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return final, self.size_of(final)

    def load(self, key: str) -> tuple | None:
        """``(tree, arrays)`` of a verified entry (arrays memory-mapped), or None when there is none.

        Raises :class:`CorruptEntry` (after removing the entry) when it fails any check.
        """
        folder = self.entry_dir(key)
        if not folder.is_dir():
            return None
        try:
            tree, arrays = self._verified(folder, key)
        except CorruptEntry:
            self.discard(key)
            raise
        try:
            os.utime(folder / "manifest.json")     # last use, for prune
        except OSError:
            pass
        return tree, arrays

    def _verified(self, folder: Path, key: str) -> tuple:
        try:
            manifest = (folder / "manifest.json").read_bytes()
            digest = (folder / "manifest.sha256").read_text().strip()
        except OSError as exc:
            raise CorruptEntry(f"manifest unreadable: {exc}") from exc
        if hashlib.sha256(manifest).hexdigest() != digest:
            raise CorruptEntry("manifest checksum mismatch")
        try:
            meta = json.loads(manifest)
        except ValueError as exc:
            raise CorruptEntry(f"manifest is not JSON: {exc}") from exc
        if meta.get("format") != FORMAT or meta.get("dyntex_cl") != __version__ or meta.get("key") != key:
            raise CorruptEntry(f"entry of format {meta.get('format')} / dyntex-cl {meta.get('dyntex_cl')}")
        arrays = {}
        path = folder / ARRAYS_FILE
        try:
            size = path.stat().st_size
            if size != meta.get("arrays_bytes"):
                raise CorruptEntry(f"{ARRAYS_FILE} is {size} bytes, not {meta.get('arrays_bytes')}")
            blob = np.memmap(path, np.uint8, mode="r") if size else np.zeros(0, np.uint8)
        except (OSError, ValueError) as exc:
            raise CorruptEntry(f"{ARRAYS_FILE}: {exc}") from exc
        for name, info in meta["arrays"].items():
            try:
                off, nbytes, dtype = int(info["offset"]), int(info["bytes"]), np.dtype(info["dtype"])
                shape = tuple(int(n) for n in info["shape"])
            except (KeyError, TypeError, ValueError) as exc:
                raise CorruptEntry(f"array {name}: unreadable entry ({exc})") from exc
            if dtype.hasobject or off < 0 or off + nbytes > size or nbytes != dtype.itemsize * math.prod(shape):
                raise CorruptEntry(f"array {name}: {dtype}{shape} at {off}+{nbytes} does not fit {ARRAYS_FILE}")
            part = blob[off:off + nbytes]
            if array_digest(part) != info.get("xxh3_128"):
                raise CorruptEntry(f"array {name} checksum mismatch")
            arrays[name] = part.view(dtype).reshape(shape) if nbytes else np.zeros(shape, dtype)
        return meta["tree"], arrays

    def discard(self, key: str) -> None:
        """Move an entry aside (atomic), then remove it; racing discards are harmless."""
        folder = self.entry_dir(key)
        trash = self._private(f"trash-{key}")
        trash.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(folder, trash)
        except OSError:
            return
        shutil.rmtree(trash, ignore_errors=True)

    # ------------------------------------------------------------------ size and prune
    @staticmethod
    def size_of(folder: Path) -> int:
        return sum(p.stat().st_size for p in folder.iterdir() if p.is_file())

    def entries(self) -> list:
        """``(key, bytes, last_used_time)`` of every entry, least recently used first."""
        rigs = self.root / "rigs"
        out = []
        if rigs.is_dir():
            for folder in rigs.iterdir():
                try:
                    out.append((folder.name, self.size_of(folder), (folder / "manifest.json").stat().st_mtime))
                except OSError:
                    continue
        return sorted(out, key=lambda e: e[2])

    def prune(self, *, max_bytes: int | None = None, older_than_s: float | None = None, keep=()) -> tuple:
        """Remove entries unused for ``older_than_s`` and then the least recently used past ``max_bytes``.

        Returns ``(entries removed, bytes freed)``. Entries named in ``keep`` stay.
        """
        entries = self.entries()
        total = sum(e[1] for e in entries)
        now = time.time()
        removed = freed = 0
        for key, size, used in entries:
            if key in keep:
                continue
            old = older_than_s is not None and now - used > older_than_s
            big = max_bytes is not None and total > max_bytes
            if old or big:
                self.discard(key)
                total -= size
                removed += 1
                freed += size
        tmp = self.root / "tmp"
        if tmp.is_dir():       # leftovers of killed writers: of a dead process of this host, or a day old
            for p in tmp.iterdir():
                try:
                    if now - p.stat().st_mtime > 86400 or _dead_writer(p.name):
                        shutil.rmtree(p, ignore_errors=True)
                except OSError:
                    continue
        return removed, freed
