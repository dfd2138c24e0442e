"""The prepared-rig store: frame-independent work kept on disk, keyed by content.

A prepared rig is a tree of frozen dataclasses holding NumPy arrays and plain fields
(:class:`dyntex_cl.pipeline.PreparedRig`). :func:`flatten` turns such a tree into JSON plus a dict of
arrays and :func:`unflatten` turns it back, for the classes it is told about only (no pickle: a store
may be shared farm storage).

Layout of a store (``--cache DIR``, ``DYNTEX_CACHE`` or the user cache folder)::

    rigs/KEY/manifest.json     format, versions, key, inputs, the tree, and per array: offset, dtype, shape,
                               bytes, XXH3-128
    rigs/KEY/manifest.sha256   sha256 of manifest.json
    rigs/KEY/arrays.bin        the arrays' bytes (C order, 64-byte aligned), memory-mapped on load
    index/ID.json              scene file -> the inputs it read (with their sha256) and the KEY

An entry is written whole into a private folder and renamed into place, so many tasks starting at once
on one key are safe: the first rename wins and the others use the winner's entry. Every file of an
entry is checked against its checksum before use; a corrupt, truncated or foreign-format entry is moved
aside and removed, and the caller rebuilds it. ``prune`` removes the least recently used entries.

A store may be shared storage anyone could have written into, so it trusts nothing it reads: names
built from records must be of its own form (:func:`own_name`), only regular files are opened
(:func:`read_regular`), no link is followed when it removes, renames or sets times
(:func:`remove_tree`), and index records and manifests are checked against their schemas
(:func:`check_index`, :func:`check_manifest`) and the tree against its classes (:func:`check_types`).
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import math
import mmap
import operator
import os
import re
import shutil
import socket
import stat
import time
import types
import typing
from pathlib import Path

import numpy as np

from .._version import __version__
from ..errors import DyntexError
from .cachefile import file_kind, read_regular  # noqa: F401  (file_kind: the store's messages, server.py)
from .cachefile import open_regular as _open_regular
from .writer import write_bytes_atomic

FORMAT = 8                 # bump when the layout of an entry or of any stored class changes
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
    except CorruptEntry:
        raise
    except Exception as exc:           # a tree off its schema, whatever it breaks: never a traceback
        raise CorruptEntry(f"unreadable tree ({type(exc).__name__}: {str(exc)[:120]})") from None


def _type_ok(t: type, hint) -> bool:
    """True when a value of type ``t`` fits the annotation ``hint`` (ints for floats; no bool for an int)."""
    if hint is object or hint is typing.Any:
        return True
    args = typing.get_args(hint)
    if args and (isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union):
        return any(_type_ok(t, h) for h in args)
    if hint is float:
        return t is float or t is int
    if hint is int:
        return t is int
    origin = typing.get_origin(hint) or hint
    return isinstance(origin, type) and issubclass(t, origin)


def check_types(obj) -> None:
    """Every field of every dataclass object in ``obj`` holds the type its class declares (CorruptEntry
    naming the first that does not): a tree of the right shape whose values are of the wrong kinds
    fails here, not in the middle of a render. Objects are checked once each, by columns (the set of
    types a field holds across all objects of a class met together), so 20,000 skeletons cost
    milliseconds, not a Python call per field."""
    hints: dict = {}
    seen = {id(obj)}
    todo = [(obj,)]
    while todo:
        group = todo.pop()
        cls = type(group[0])
        if cls not in hints:
            hints[cls] = typing.get_type_hints(cls)
        nested: list = []
        for f in dataclasses.fields(cls):
            try:
                col = list(map(operator.attrgetter(f.name), group))
            except AttributeError:
                raise CorruptEntry(f"a {cls.__name__} without its field {f.name}") from None
            kinds = set(map(type, col))
            for t in kinds:
                if not _type_ok(t, hints[cls].get(f.name, object)):
                    raise CorruptEntry(f"{cls.__name__}.{f.name} holds a {t.__name__}")
            if any(dataclasses.is_dataclass(t) for t in kinds):
                nested.extend(v for v in col if dataclasses.is_dataclass(v))
            if tuple in kinds or list in kinds:
                seqs = [v for v in col if type(v) in (tuple, list) and v]
                if any(dataclasses.is_dataclass(t) for t in {type(v[0]) for v in seqs}):
                    items = [w for v in seqs for w in v]
                    if not all(dataclasses.is_dataclass(t) for t in set(map(type, items))):
                        raise CorruptEntry(f"{cls.__name__}.{f.name} mixes objects with other values")
                    nested.extend(items)
        by_class: dict = {}
        for w in nested:
            if id(w) not in seen:
                seen.add(id(w))
                by_class.setdefault(type(w), []).append(w)
        todo.extend(tuple(g) for g in by_class.values())


# --------------------------------------------------------------------------------------------------
# the store

OWN_NAME = re.compile(r"[0-9a-f]{64}")      # every key and index id the store writes: a sha256, in hex
_PRIVATE = re.compile(r"(?:trash-)?[0-9a-f]{64}-(?P<host>.+)-(?P<pid>\d+)-\d+")   # RigStore._private
INDEX_LIMIT = 64 << 20                     # bytes: an index record or a manifest larger than this is not ours
MANIFEST_KEYS = {"format", "dyntex_cl", "key", "inputs", "tree", "arrays_bytes", "arrays"}
ARRAY_KEYS = {"offset", "dtype", "shape", "bytes", "xxh3_128"}
ARRAY_KINDS = "biuf"                       # bool, signed and unsigned integers, floats: all a rig holds


class ForeignRecord(Exception):
    """A record the store did not write (a name not of its form, a link, a record off its schema)."""


def own_name(name) -> bool:
    """True for a name of the store's own form (64 lowercase hex digits)."""
    return type(name) is str and OWN_NAME.fullmatch(name) is not None


def array_digest(buf) -> str:
    """The checksum of an array's bytes in an entry: XXH3-128, ten times sha256's speed (14 against
    1.3 GB/s here), as good at catching a truncated or damaged file; the manifest, which names every
    array's checksum, is itself checked by sha256."""
    import xxhash

    return xxhash.xxh3_128_hexdigest(buf)


def file_sha256(path: Path) -> str:
    """sha256 of a scene input: a regular file (links followed: inputs are the user's), never a FIFO."""
    h = hashlib.sha256()
    fd = _open_regular(path, follow=True)
    with os.fdopen(fd, "rb") as f:
        while True:
            chunk = f.read(HASH_CHUNK)
            if not chunk:
                return h.hexdigest()
            h.update(chunk)


def _real_dir(path) -> bool:
    """True when ``path`` is a folder itself, not a link to one."""
    try:
        return stat.S_ISDIR(os.lstat(path).st_mode)
    except OSError:
        return False


def _lexists(path) -> bool:
    try:
        os.lstat(path)
    except OSError:
        return False
    return True


def remove_tree(path) -> list:
    """Remove ``path`` without following any link: a link or a file is unlinked (its target untouched), a
    folder removed with everything in it (links inside unlinked, never followed). Returns the
    ``(path, OSError)`` of every removal that failed."""
    failed = []
    if not _lexists(path):
        return failed
    if not _real_dir(path):
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
        except OSError as exc:
            failed.append((str(path), exc))
        return failed

    def note(_func, p, info):
        if not isinstance(info[1], FileNotFoundError):
            failed.append((p, info[1]))

    shutil.rmtree(path, onerror=note)        # fd-based on Linux: links inside are unlinked, not followed
    return failed


def _dead_writer(name: str) -> bool:
    """True when private folder ``name`` (``RigStore._private``) belongs to a process of this host that
    is gone (killed while storing an entry)."""
    m = _PRIVATE.fullmatch(name)
    if m is None or m.group("host") != socket.gethostname() or int(m.group("pid")) == os.getpid():
        return False
    try:
        os.kill(int(m.group("pid")), 0)
    except ProcessLookupError:
        return True
    except (OSError, OverflowError):
        return False
    return False


def _nonneg_int(v) -> bool:
    return type(v) is int and v >= 0


def check_inputs(inputs) -> list:
    """``[(path, sha256), ...]`` of a record's ``inputs``; ForeignRecord when off the schema."""
    if type(inputs) is not list or not inputs:
        raise ForeignRecord(f"'inputs' is {type(inputs).__name__}, not a list of [path, sha256] pairs")
    out = []
    for item in inputs:
        if type(item) is not list or len(item) != 2 or type(item[0]) is not str or not item[0] \
                or "\0" in item[0] or not own_name(item[1]):
            raise ForeignRecord("an item of 'inputs' is not a [path, sha256] pair")
        out.append((item[0], item[1]))
    return out


def check_index(data, index_id: str) -> dict:
    """An index record checked against its schema; ForeignRecord naming what is off."""
    if type(data) is not dict:
        raise ForeignRecord(f"the record is a JSON {type(data).__name__}, not an object")
    if set(data) != {"format", "scene", "inputs", "key"}:
        raise ForeignRecord(f"the record holds the keys {sorted(data)[:8]}")
    if type(data["format"]) is not int or data["format"] != FORMAT:
        raise ForeignRecord(f"format {data['format']!r}, not {FORMAT}")
    if type(data["scene"]) is not str or not own_name(data["key"]):
        raise ForeignRecord("'scene' is not a path or 'key' not a key of the store")
    return {"scene": data["scene"], "inputs": check_inputs(data["inputs"]), "key": data["key"]}


def check_manifest(meta, key: str, size: int) -> dict:
    """The array table of a manifest checked against its schema and ``arrays.bin``'s ``size``;
    CorruptEntry naming what is off."""
    if type(meta) is not dict:
        raise CorruptEntry(f"the manifest is a JSON {type(meta).__name__}, not an object")
    if set(meta) != MANIFEST_KEYS:
        raise CorruptEntry(f"the manifest holds the keys {sorted(map(str, meta))[:10]}, not {sorted(MANIFEST_KEYS)}")
    if type(meta["format"]) is not int or meta["format"] != FORMAT or meta["dyntex_cl"] != __version__ \
            or meta["key"] != key:
        raise CorruptEntry(f"entry of format {meta['format']!r} / dyntex-cl {meta['dyntex_cl']!r}")
    if not _nonneg_int(meta["arrays_bytes"]) or meta["arrays_bytes"] != size:
        raise CorruptEntry(f"{ARRAYS_FILE} is {size} bytes, not {meta['arrays_bytes']!r}")
    try:
        check_inputs(meta["inputs"])
    except ForeignRecord as exc:
        raise CorruptEntry(str(exc)) from None
    table = meta["arrays"]
    if type(table) is not dict:
        raise CorruptEntry("'arrays' is not an object")
    out = {}
    for name, info in table.items():
        if type(info) is not dict or set(info) != ARRAY_KEYS:
            raise CorruptEntry(f"array {name[:40]!r}: not an object of {sorted(ARRAY_KEYS)}")
        off, nbytes, shape, dt = info["offset"], info["bytes"], info["shape"], info["dtype"]
        if not (_nonneg_int(off) and _nonneg_int(nbytes) and type(shape) is list and len(shape) <= 8
                and all(_nonneg_int(n) for n in shape) and type(dt) is str and len(dt) <= 8
                and type(info["xxh3_128"]) is str):
            raise CorruptEntry(f"array {name[:40]!r}: a value of the wrong type")
        try:
            dtype = np.dtype(dt)
        except (TypeError, ValueError):
            raise CorruptEntry(f"array {name[:40]!r}: dtype {dt!r}") from None
        if dtype.kind not in ARRAY_KINDS or dtype.fields is not None or dtype.subdtype is not None \
                or off + nbytes > size or nbytes != dtype.itemsize * math.prod(shape):
            raise CorruptEntry(f"array {name[:40]!r}: {dtype}{tuple(shape)} at {off}+{nbytes} does not fit "
                               f"{ARRAYS_FILE}")
        out[name] = (off, nbytes, dtype, tuple(shape), info["xxh3_128"])
    return out


class RigStore:
    """A folder of prepared rigs (see the module docstring for the layout).

    Every name it builds from what it reads is checked to be of its own form first, it opens regular
    files only and follows no link when it deletes, renames, prunes or touches times: whatever lies in
    the store, nothing outside its folder is read, changed or removed.
    """

    def __init__(self, root):
        self.root = Path(root)

    # ------------------------------------------------------------------ paths
    def entry_dir(self, key: str) -> Path:
        if not own_name(key):
            raise ForeignRecord(f"{str(key)[:80]!r} is not a key of the store")
        return self.root / "rigs" / key

    def index_path(self, index_id: str) -> Path:
        if not own_name(index_id):
            raise ForeignRecord(f"{str(index_id)[:80]!r} is not an index id of the store")
        return self.root / "index" / f"{index_id}.json"

    def _folder(self, name: str, *, create: bool) -> Path:
        """``root/name`` when it is a folder itself (made when ``create``); ForeignRecord for a link or a file."""
        path = self.root / name
        if create:
            try:
                path.mkdir(parents=True, exist_ok=True)
            except FileExistsError:
                pass
        if _lexists(path) and not _real_dir(path):
            raise ForeignRecord(f"{path} is {file_kind(os.lstat(path).st_mode)}, not a folder of the store; "
                                "the store does not use it")
        return path

    def _private(self, what: str) -> Path:
        tmp = self._folder("tmp", create=True)
        return tmp / f"{what}-{socket.gethostname()}-{os.getpid()}-{time.monotonic_ns()}"

    # ------------------------------------------------------------------ index
    def index_get(self, index_id: str) -> dict | None:
        """The index record ``index_id`` checked against its schema, or None when there is none.

        Raises ForeignRecord for a record the store cannot have written (a link, not a regular file,
        not JSON, off the schema): the caller rebuilds and :meth:`index_put` replaces it.
        """
        path = self.index_path(index_id)
        self._folder("index", create=False)       # a link in place of index/: not read
        if not _lexists(path):
            return None
        try:
            data = json.loads(read_regular(path, INDEX_LIMIT))
        except OSError as exc:
            raise ForeignRecord(f"index record {path.name}: {exc.strerror or exc}") from None
        except (ValueError, RecursionError) as exc:
            raise ForeignRecord(f"index record {path.name} is not JSON ({str(exc)[:80]})") from None
        try:
            return check_index(data, index_id)
        except ForeignRecord as exc:
            raise ForeignRecord(f"index record {path.name}: {exc}") from None

    def index_put(self, index_id: str, data: dict) -> None:
        path = self.index_path(index_id)
        self._folder("index", create=True)
        if _lexists(path) and not stat.S_ISREG(os.lstat(path).st_mode) and not stat.S_ISLNK(os.lstat(path).st_mode):
            raise OSError(errno.EEXIST, f"{file_kind(os.lstat(path).st_mode)} lies there", str(path))
        # a rename replaces a link itself, never its target
        write_bytes_atomic(path, json.dumps({"format": FORMAT, **data}, indent=1).encode())

    # ------------------------------------------------------------------ entries
    def save(self, key: str, tree, arrays: dict, inputs: list) -> tuple:
        """Store an entry made from ``inputs`` (``(path, sha256)`` pairs); return ``(folder, bytes)``.
        A racing writer's entry, if first, is kept."""
        final = self.entry_dir(key)
        try:
            self._folder("rigs", create=True)
            if _real_dir(final):
                return final, self.size_of(final)
            if _lexists(final):
                self.discard(key)                  # a link or a file under the entry's name: not an entry
            tmp = self._private(key)
            tmp.mkdir()
        except (OSError, ForeignRecord) as exc:
            raise DyntexError(f"cannot store the prepared rig in {self.root}: {exc}") from exc
        try:
            table, chunks, offset = {}, [], 0
            for name, a in arrays.items():
                a = np.ascontiguousarray(a)
                if a.dtype.kind not in ARRAY_KINDS or a.dtype.fields is not None:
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
            manifest = json.dumps({"format": FORMAT, "dyntex_cl": __version__, "key": key,
                                   "inputs": [list(i) for i in inputs], "tree": tree,
                                   "arrays_bytes": offset, "arrays": table},
                                  separators=(",", ":")).encode()   # not sorted: the tree's order numbers its objects
            write_bytes_atomic(tmp / "manifest.json", manifest)
            write_bytes_atomic(tmp / "manifest.sha256", hashlib.sha256(manifest).hexdigest().encode())
            try:
                os.rename(tmp, final)              # atomic: the entry appears whole or not at all
            except OSError:
                if not _real_dir(final):
                    raise
                # another task won the race with the same content: use its entry
        except OSError as exc:
            raise DyntexError(f"cannot store the prepared rig in {self.root}: {exc}") from exc
        finally:
            remove_tree(tmp)
        return final, self.size_of(final)

    def load(self, key: str, inputs: list) -> tuple | None:
        """``(tree, arrays)`` of a verified entry made from ``inputs`` (arrays memory-mapped), or None
        when there is none.

        Raises :class:`CorruptEntry` (after removing the entry) when it fails any check.
        """
        folder = self.entry_dir(key)
        try:
            self._folder("rigs", create=False)
        except ForeignRecord as exc:
            raise CorruptEntry(str(exc)) from None
        if not _lexists(folder):
            return None
        try:
            if not _real_dir(folder):
                raise CorruptEntry(f"{file_kind(os.lstat(folder).st_mode)} in place of the entry")
            tree, arrays = self._verified(folder, key, inputs)
        except CorruptEntry:
            self.discard(key)
            raise
        try:
            os.utime(folder / "manifest.json", follow_symlinks=False)     # last use, for prune
        except OSError:
            pass
        return tree, arrays

    def _verified(self, folder: Path, key: str, inputs: list) -> tuple:
        try:
            manifest = read_regular(folder / "manifest.json", INDEX_LIMIT)
            digest = read_regular(folder / "manifest.sha256", 1024).decode("ascii", "replace").strip()
        except OSError as exc:
            raise CorruptEntry(f"manifest unreadable: {exc.strerror or exc}") from exc
        if hashlib.sha256(manifest).hexdigest() != digest:
            raise CorruptEntry("manifest checksum mismatch")
        try:
            meta = json.loads(manifest)
        except (ValueError, RecursionError) as exc:
            raise CorruptEntry(f"manifest is not JSON: {str(exc)[:80]}") from exc
        try:
            fd = _open_regular(folder / ARRAYS_FILE)
        except OSError as exc:
            raise CorruptEntry(f"{ARRAYS_FILE}: {exc.strerror or exc}") from exc
        try:
            size = os.fstat(fd).st_size
            table = check_manifest(meta, key, size)
            if [tuple(i) for i in meta["inputs"]] != [tuple(i) for i in inputs]:
                raise CorruptEntry("made from other inputs than the scene's")
            blob = np.frombuffer(mmap.mmap(fd, size, access=mmap.ACCESS_READ), np.uint8) if size \
                else np.zeros(0, np.uint8)
        except (OSError, ValueError) as exc:
            raise CorruptEntry(f"{ARRAYS_FILE}: {exc}") from exc
        finally:
            os.close(fd)                           # the mapping stays valid
        arrays = {}
        for name, (off, nbytes, dtype, shape, digest) in table.items():
            part = blob[off:off + nbytes]
            if array_digest(part) != digest:
                raise CorruptEntry(f"array {name[:40]!r} checksum mismatch")
            arrays[name] = part.view(dtype).reshape(shape) if nbytes else np.zeros(shape, dtype)
        return meta["tree"], arrays

    def discard(self, key: str) -> list:
        """Move an entry aside (atomic), then remove it, following no link; racing discards are harmless.
        Returns the removals that failed (see :func:`remove_tree`)."""
        folder = self.entry_dir(key)
        try:
            self._folder("rigs", create=False)      # a link in place of rigs/: nothing in it is touched
        except ForeignRecord as exc:
            return [(str(self.root / "rigs"), OSError(errno.ENOTDIR, str(exc)))]
        if not _lexists(folder):
            return []
        try:
            trash = self._private(f"trash-{key}")
            os.rename(folder, trash)               # renames the link or the folder itself, never a target
        except FileNotFoundError:
            return []                              # another process discarded it first
        except (OSError, ForeignRecord):
            return remove_tree(folder)             # no private folder to move it to: removed in place
        return remove_tree(trash)

    # ------------------------------------------------------------------ size and prune
    @staticmethod
    def size_of(folder: Path) -> int:
        total = 0
        with os.scandir(folder) as it:
            for e in it:
                if e.is_file(follow_symlinks=False):
                    total += e.stat(follow_symlinks=False).st_size
        return total

    def entries(self) -> list:
        """``(key, bytes, last_used_time)`` of every entry, least recently used first; anything in
        ``rigs/`` that is not an entry of the store's (a foreign name, a link) is left out."""
        rigs = self.root / "rigs"
        out = []
        if _real_dir(rigs):
            for folder in rigs.iterdir():
                if not own_name(folder.name) or not _real_dir(folder):
                    continue
                try:
                    out.append((folder.name, self.size_of(folder), os.lstat(folder / "manifest.json").st_mtime))
                except OSError:
                    continue
        return sorted(out, key=lambda e: e[2])

    def prune(self, *, max_bytes: int | None = None, older_than_s: float | None = None, keep=()) -> tuple:
        """Remove entries unused for ``older_than_s`` and then the least recently used past ``max_bytes``,
        and the private folders of dead writers.

        Returns ``(entries removed, bytes freed, failed)``: ``failed`` lists the ``(path, OSError)`` of
        each removal that did not happen. Entries named in ``keep`` stay.
        """
        entries = self.entries()
        total = sum(e[1] for e in entries)
        now = time.time()
        removed = freed = 0
        failed = []
        for key, size, used in entries:
            if key in keep:
                continue
            old = older_than_s is not None and now - used > older_than_s
            big = max_bytes is not None and total > max_bytes
            if old or big:
                errors = self.discard(key)
                failed.extend(errors)
                if not errors:
                    total -= size
                    removed += 1
                    freed += size
        failed.extend(self._sweep(now))
        return removed, freed, failed

    def _sweep(self, now: float) -> list:
        """Remove leftovers of killed writers in ``tmp/``: private folders of the store's own naming, of a
        dead process of this host or a day old. A ``tmp`` that is a link is not looked into."""
        tmp = self.root / "tmp"
        failed = []
        if not _real_dir(tmp):
            return failed
        for p in tmp.iterdir():
            if _PRIVATE.fullmatch(p.name) is None:
                continue
            try:
                if now - os.lstat(p).st_mtime > 86400 or _dead_writer(p.name):
                    failed.extend(remove_tree(p))
            except OSError:
                continue
        return failed
