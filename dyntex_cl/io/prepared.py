"""The prepared-rig store: frame-independent work kept on disk, keyed by content (issue 11).

A prepared rig is a tree of frozen dataclasses holding NumPy arrays and plain fields
(:class:`dyntex_cl.pipeline.PreparedRig`). :func:`flatten` turns such a tree into JSON plus a dict of
arrays and :func:`unflatten` turns it back, for the classes it is told about only (no pickle: a store
may be shared farm storage).

Layout of a store (``--cache DIR``, ``DYNTEX_CACHE`` or the user cache folder)::

    rigs/KEY/manifest.json     format, versions, the tree, and per array: file, dtype, shape, bytes, sha256
    rigs/KEY/manifest.sha256   sha256 of manifest.json
    rigs/KEY/a0000.npy ...     the arrays (NumPy .npy, memory-mapped on load)
    index/ID.json              scene file -> the inputs it read (with their sha256) and the KEY

An entry is written whole into a private folder and renamed into place, so many tasks starting at once
on one key are safe: the first rename wins and the others use the winner's entry. Every file of an
entry is checked against its sha256 before use; a corrupt, truncated or foreign-format entry is moved
aside and removed, and the caller rebuilds it. ``prune`` removes the least recently used entries.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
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

FORMAT = 1                 # bump when the layout of an entry or of any stored class changes
HASH_CHUNK = 8 << 20


_PLAIN = (int, float, str, bool, type(None))
_FINITE = (int, float)


class CorruptEntry(Exception):
    """An entry that fails its checks (the message says which); the caller rebuilds it."""


# --------------------------------------------------------------------------------------------------
# tree <-> JSON + arrays

def flatten(obj) -> tuple:
    """``(tree, arrays)``: a JSON-able tree and the NumPy arrays it refers to by name."""
    arrays: dict = {}

    def enc(x):
        if isinstance(x, np.ndarray):
            name = f"a{len(arrays):04d}"
            arrays[name] = x
            return {"__array__": name}
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            return {"__dataclass__": type(x).__name__,
                    "fields": {f.name: enc(getattr(x, f.name)) for f in dataclasses.fields(x)}}
        if isinstance(x, tuple):
            if x and all(type(v) is tuple and all(type(w) in _FINITE for w in v) and
                         all(math.isfinite(w) for w in v if type(w) is float) for v in x):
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


def unflatten(tree, arrays: dict, classes: dict):
    """The inverse of :func:`flatten`; ``classes`` maps class names to the dataclasses allowed."""

    def dec(x):
        if isinstance(x, list):
            return [dec(v) for v in x]
        if not isinstance(x, dict):
            return x
        if "__array__" in x:
            return arrays[x["__array__"]]
        if "__dataclass__" in x:
            cls = classes.get(x["__dataclass__"])
            if cls is None:
                raise CorruptEntry(f"unknown class {x['__dataclass__']!r}")
            return cls(**{k: dec(v) for k, v in x["fields"].items()})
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

    return dec(tree)


# --------------------------------------------------------------------------------------------------
# the store

def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            chunk = f.read(HASH_CHUNK)
            if not chunk:
                return h.hexdigest()
            h.update(chunk)


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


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
            table = {}
            for name, a in arrays.items():
                blob = _npy_bytes(a)
                write_bytes_atomic(tmp / f"{name}.npy", blob)
                table[name] = {"file": f"{name}.npy", "dtype": np.asarray(a).dtype.str, "shape": list(np.shape(a)),
                               "bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()}
            manifest = json.dumps({"format": FORMAT, "dyntex_cl": __version__, "key": key, "tree": tree,
                                   "arrays": table}, sort_keys=True).encode()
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
        for name, info in meta["arrays"].items():
            path = folder / info["file"]
            try:
                if path.stat().st_size != info["bytes"]:
                    raise CorruptEntry(f"{info['file']} is {path.stat().st_size} bytes, not {info['bytes']}")
                if file_sha256(path) != info["sha256"]:
                    raise CorruptEntry(f"{info['file']} checksum mismatch")
                a = np.load(path, mmap_mode="r", allow_pickle=False)
            except OSError as exc:
                raise CorruptEntry(f"{info['file']}: {exc}") from exc
            if a.dtype.str != info["dtype"] or list(a.shape) != info["shape"]:
                raise CorruptEntry(f"{info['file']} holds {a.dtype}{a.shape}")
            arrays[name] = a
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
        if tmp.is_dir():       # leftovers of killed writers, a day old
            for p in tmp.iterdir():
                try:
                    if now - p.stat().st_mtime > 86400:
                        shutil.rmtree(p, ignore_errors=True)
                except OSError:
                    continue
        return removed, freed
