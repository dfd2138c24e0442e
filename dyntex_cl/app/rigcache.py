"""Prepared rigs for the commands: where the store lives, how a scene maps to its entry (issue 11).

``render``, ``simulate``, ``export`` and ``prepare`` open a scene through :func:`open_scene`. With a valid
entry for the scene's exact bytes, every file it reads, the dyntex-cl version and the device, the scene
is not parsed again: the prepared rig is loaded (memory-mapped) from the store. Otherwise the scene is
parsed as usual and, once every check has passed, :func:`prepared_rig` builds the rig and stores it.

The key is content only: the sha256 of the scene file, of each input file (layer images, layered
files, skeleton files, background, SVG rigs) with its path, of the format and dyntex-cl versions and of the OpenCL
device (platform, device, driver). A scene whose inputs moved or changed gets a new key; the index
(scene file -> inputs and key) is only a shortcut to that key, checked against the inputs' bytes.
"""

from __future__ import annotations

import hashlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from .._version import __version__
from ..errors import DyntexError, InputError
from ..io.prepared import FORMAT, CorruptEntry, RigStore, file_sha256, flatten, unflatten
from ..io.writer import scene_inputs
from ..pipeline import PreparedRig, prepare
from ..device.runtime import kernel_sources_digest, selected_device_identity
from ..scene.parse import load_scene, scene_file_of

DEFAULT_MAX_BYTES = 20 << 30          # the store prunes itself to this (DYNTEX_CACHE_MAX, dyntex cache prune)


@dataclass
class CacheContext:
    """How one command uses the store: its folder (None: --no-cache), the index id and the device."""

    store: RigStore | None
    scene_file: Path
    index_id: str
    device_id: str
    device_spec: str | None = None
    hit: bool = False
    key: str = ""
    entry_bytes: int = 0
    note: str = ""
    pending: object = None          # the thread storing the entry (prepared_rig(background=True))


def cache_root(args) -> Path | None:
    """``--cache DIR``, else ``DYNTEX_CACHE``, else the user cache folder; None with ``--no-cache``."""
    if getattr(args, "no_cache", False):
        return None
    chosen = getattr(args, "cache", None) or os.environ.get("DYNTEX_CACHE")
    if chosen:
        return Path(chosen)
    import platformdirs

    return Path(platformdirs.user_cache_dir("dyntex-cl"))


def max_bytes() -> int:
    text = os.environ.get("DYNTEX_CACHE_MAX")
    if not text:
        return DEFAULT_MAX_BYTES
    from ..budget import parse_size

    return parse_size(text, "DYNTEX_CACHE_MAX")


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(part if isinstance(part, bytes) else str(part).encode("utf-8", "surrogateescape"))
        h.update(b"\0")
    return h.hexdigest()


def open_scene(scene_path, args) -> tuple:
    """``(scene, prepared or None, context)``: from a valid store entry when there is one, else parsed."""
    root = cache_root(args)
    scene_file = scene_file_of(scene_path)
    try:
        scene_file = scene_file.resolve()
    except (OSError, ValueError):
        pass                                   # a NUL or an over-long path: load_scene says which
    spec = getattr(args, "device", None)
    if root is None:
        return load_scene(scene_path), None, CacheContext(None, scene_file, "", "", spec)
    try:
        scene_bytes = scene_file.read_bytes()
    except (OSError, ValueError):
        return load_scene(scene_path), None, CacheContext(None, scene_file, "", "", spec)   # load_scene says why
    device_id = selected_device_identity(spec)   # plans are float32 results of that device
    ctx = CacheContext(RigStore(root), scene_file, _digest(FORMAT, __version__, device_id,
                                                           kernel_sources_digest(), scene_file, scene_bytes), device_id, spec)
    prepared = _warm(ctx)
    if prepared is not None:
        return prepared.scene, prepared, ctx
    return load_scene(scene_path), None, ctx


def _warm(ctx: CacheContext) -> PreparedRig | None:
    index = ctx.store.index_get(ctx.index_id)
    if index is None:
        return None
    for path, sha in index.get("inputs", []):
        try:
            if file_sha256(Path(path)) != sha:
                return None
        except OSError:
            return None
    try:
        loaded = ctx.store.load(index["key"])
    except CorruptEntry as exc:
        ctx.note = f"the stored prepared rig {index['key'][:12]} was damaged ({exc}); rebuilding it"
        return None
    if loaded is None:
        return None
    tree, arrays = loaded
    try:
        prepared = unflatten(tree, arrays, PreparedRig.classes())
    except (CorruptEntry, TypeError, KeyError) as exc:
        ctx.store.discard(index["key"])
        ctx.note = f"the stored prepared rig {index['key'][:12]} did not load ({exc}); rebuilding it"
        return None
    ctx.hit, ctx.key = True, index["key"]
    ctx.entry_bytes = RigStore.size_of(ctx.store.entry_dir(ctx.key))
    return prepared


def prepared_rig(scene, prepared: PreparedRig | None, ctx: CacheContext, *, background: bool = False) -> PreparedRig:
    """The prepared rig of ``scene``: the loaded one, else built now and stored (when the store is on).

    ``background``: store it on a thread while the caller goes on (a render's first frames), which must
    then call :func:`finish_store` before it reports; the rig is read-only, so both may read it. A store
    that cannot be written (full, read-only) costs a note, never the render.
    """
    if prepared is not None:
        return prepared
    from ..device.runtime import Runtime

    prepared = prepare(scene, Runtime.get(ctx.device_spec))
    if ctx.store is None:
        return prepared
    try:
        inputs = [(str(p), file_sha256(p)) for p in scene_inputs(scene)]
    except OSError as exc:
        ctx.note = f"the prepared rig was not stored ({exc}); rendering without the store"
        return prepared
    ctx.key = _digest(FORMAT, __version__, ctx.device_id, kernel_sources_digest(), *[f"{p}={h}" for p, h in sorted(inputs)])
    if background:
        import threading

        # a daemon: a render stopped by a signal does not wait for it (its private folder is swept later)
        ctx.pending = threading.Thread(target=_store, args=(prepared, inputs, ctx), name="dyntex-store",
                                       daemon=True)
        ctx.pending.start()
    else:
        _store(prepared, inputs, ctx)
    return prepared


def _store(prepared: PreparedRig, inputs: list, ctx: CacheContext) -> None:
    try:
        tree, arrays = flatten(prepared)
        _, ctx.entry_bytes = ctx.store.save(ctx.key, tree, arrays)
        ctx.store.index_put(ctx.index_id, {"scene": str(ctx.scene_file), "inputs": inputs, "key": ctx.key})
        ctx.store.prune(max_bytes=max_bytes(), keep=(ctx.key,))
    except (OSError, DyntexError, InputError) as exc:
        ctx.note = f"the prepared rig was not stored ({exc}); rendering without the store"


def finish_store(ctx: CacheContext | None) -> None:
    """Wait for a store begun by ``prepared_rig(..., background=True)``; its note, if any, is then set."""
    if ctx is not None and ctx.pending is not None:
        ctx.pending.join()
        ctx.pending = None


def describe(ctx: CacheContext) -> str:
    """One line for the log: where the prepared rig came from."""
    if ctx.store is None:
        return "prepared rig: not stored (--no-cache)"
    if ctx.pending is not None:
        return f"prepared rig {ctx.key[:12]} being stored in {ctx.store.root}"
    state = "loaded from" if ctx.hit else "stored in"
    return f"prepared rig {ctx.key[:12]} ({ctx.entry_bytes / 2**20:.1f} MiB) {state} {ctx.store.root}"


def print_note(ctx: CacheContext, quiet: bool) -> None:
    if ctx.note and not quiet:
        print(f"note: {ctx.note}", file=sys.stderr)
