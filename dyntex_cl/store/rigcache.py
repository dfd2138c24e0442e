"""Prepared rigs for the commands: where the store lives, how a scene maps to its entry.

``render`` (frames and loop files), ``simulate``, ``export``, ``prepare`` and Dask workers open a scene
through :func:`open_scene`, and those that render get their :class:`~dyntex_cl.pipeline.Renderer` from
:func:`open_renderer` (the store, ``--cache``, ``--no-cache``, the device and its memory budget). With a valid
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
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..env import frame_settings, get as env_get, raw as env_raw
from .._version import __version__
from ..errors import DyntexError, InputError
from ..io.prepared import (FORMAT, CorruptEntry, ForeignRecord, RigStore, check_types, file_sha256, flatten,
                           unflatten)
from ..io.cachefile import cache_home, printable, read_regular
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
    note: str = ""                  # a record of the store found foreign or damaged, and rebuilt
    store_error: str = ""           # why the rig was not stored (then ``stored`` stays False)
    prune_note: str = ""            # a removal the automatic prune could not make
    stored: bool = False            # the entry and its index record are in the store
    pending: object = None          # the thread storing the entry (prepared_rig(background=True))


def cache_root(args) -> Path | None:
    """``--cache DIR``, else ``DYNTEX_CACHE``, else the user cache folder; None with ``--no-cache``."""
    if getattr(args, "no_cache", False):
        return None
    chosen = getattr(args, "cache", None) or env_raw("DYNTEX_CACHE")
    if chosen:
        return Path(chosen)
    return cache_home()


def max_bytes() -> int:
    return env_get("DYNTEX_CACHE_MAX", DEFAULT_MAX_BYTES)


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
        scene_bytes = read_regular(scene_file, follow=True)   # a FIFO is never waited on: load_scene says why
    except (OSError, ValueError):
        return load_scene(scene_path), None, CacheContext(None, scene_file, "", "", spec)   # load_scene says why
    device_id = selected_device_identity(spec)   # plans are float32 results of that device
    ctx = CacheContext(RigStore(root), scene_file, _digest(FORMAT, __version__, device_id,
                                                           kernel_sources_digest(), _settings(), scene_file,
                                                           scene_bytes), device_id, spec)
    prepared = _warm(ctx)
    if prepared is not None:
        return prepared.scene, prepared, ctx
    return load_scene(scene_path), None, ctx


def _settings() -> str:
    """The set ``DYNTEX_*`` variables that change frames (dyntex_cl/env.py), as a part of a key."""
    return repr(sorted(frame_settings().items()))


def _key(ctx: CacheContext, inputs: list) -> str:
    """The key of an entry: its format, the dyntex-cl version, the device, the kernels, the
    frame-changing ``DYNTEX_*`` settings and its inputs."""
    return _digest(FORMAT, __version__, ctx.device_id, kernel_sources_digest(), _settings(),
                   *[f"{p}={h}" for p, h in sorted(inputs)])


def _warm(ctx: CacheContext) -> PreparedRig | None:
    """The stored prepared rig of the scene, when its index record, its inputs and its entry all check.

    A record the store cannot have written (a link, off its schema, a key that is not the digest of
    its inputs), a damaged entry or a tree off its classes is a note and a rebuild, never a failure.
    """
    try:
        index = ctx.store.index_get(ctx.index_id)
    except ForeignRecord as exc:
        ctx.note = f"the prepared-rig store held a record it did not write ({exc}); rebuilding it"
        return None
    if index is None:
        return None
    inputs = index["inputs"]
    if str(ctx.scene_file) not in (p for p, _ in inputs):
        ctx.note = "the prepared-rig store's index record does not name the scene among its inputs; rebuilding it"
        return None
    for path, sha in inputs:
        try:
            if file_sha256(Path(path)) != sha:
                return None                   # an input changed: a new key
        except OSError:
            return None
    key = index["key"]
    if key != _key(ctx, inputs):
        ctx.note = f"the prepared-rig store's index names {key[:12]}, not the key of the scene's inputs; rebuilding it"
        return None
    if LOADED is not None and key in LOADED:
        # A server's later job of the same rig: the key is the digest of every input's content, so the
        # rig this process decoded and checked for it is this one (no decode of the entry again).
        prepared, entry_bytes = LOADED.pop(key)
        LOADED[key] = (prepared, entry_bytes)
        ctx.hit, ctx.key, ctx.stored, ctx.entry_bytes = True, key, True, entry_bytes
        return prepared
    try:
        loaded = ctx.store.load(key, inputs)
        if loaded is None:
            return None
        prepared = unflatten(loaded[0], loaded[1], PreparedRig.classes())
        check_loaded(prepared, ctx.scene_file)
    except CorruptEntry as exc:
        ctx.store.discard(key)
        ctx.note = f"the stored prepared rig {key[:12]} was damaged or foreign ({exc}); rebuilding it"
        return None
    ctx.hit, ctx.key, ctx.stored = True, key, True
    ctx.entry_bytes = RigStore.size_of(ctx.store.entry_dir(ctx.key))
    if LOADED is not None:
        LOADED[key] = (prepared, ctx.entry_bytes)
        while len(LOADED) > KEEP_LOADED:
            LOADED.pop(next(iter(LOADED)))
    return prepared


#: ``dyntex serve`` sets a dict here: prepared rigs decoded from the store, by key, across its jobs
LOADED: dict | None = None
KEEP_LOADED = 2


def check_loaded(prepared, scene_file: Path) -> None:
    """The rules ``dyntex check`` applies, on the values a stored prepared rig carries (CorruptEntry
    naming the first that fails): the classes and types of its tree, the scene's size, rate and loop,
    the wind, and every skeleton's figures and points, in the parser's ranges (``scene.model.RANGES``)."""
    from ..scene import model as m

    if type(prepared) is not PreparedRig:
        raise CorruptEntry(f"the tree is a {type(prepared).__name__}, not a prepared rig")
    check_types(prepared)
    sc, rig, plan = prepared.scene, prepared.rig, prepared.plan
    if Path(sc.path) != scene_file:
        raise CorruptEntry(f"made for the scene {str(sc.path)[:80]}")
    w, R = sc.wind, m.RANGES
    checks = [
        ("scene.width/height", R["scene.width"].holds(sc.width) and R["scene.height"].holds(sc.height)),
        ("scene.fps", R["scene.fps"].holds(sc.fps)),
        ("scene.period", R["scene.period"].holds(sc.period_s) and 1 <= sc.loop_frames <= m.MAX_LOOP_FRAMES),
        ("the plan's loop", plan.loop_frames == sc.loop_frames and plan.fps == sc.fps),
        ("wind", R["wind.speed"].holds(w.speed_px_s) and R["wind.gust_size"].holds(w.gust_size_px)
         and R["wind.direction"].holds(w.direction_deg) and R["wind.turbulence"].holds(w.turbulence)
         and R["wind.strength"].holds(w.strength)),
        ("skeleton counts", len(rig.names) == len(sc.skeletons) and rig.offsets.shape == (len(rig.names) + 1,)),
    ]
    for what, ok in checks:
        if not ok:
            raise CorruptEntry(f"{what} off the scene's rules")
    S, off = len(rig.names), rig.offsets
    P = int(off[-1]) if off.size else 0
    if off.size and (off[0] != 0 or np.any(np.diff(off) < 1)) or rig.rest_points.shape != (P, 2):
        raise CorruptEntry("the rig's skeleton offsets do not match its points")
    per_skeleton = ("freq_hz", "amplitude_px", "damping_time_s", "lean_px", "modes", "base_excitation")
    if any(getattr(rig, n).shape != (S,) for n in per_skeleton):
        raise CorruptEntry("the rig's per-skeleton arrays do not match its skeletons")
    if not (R["skeletons.points"].holds(rig.rest_points) and R["skeletons.frequency"].holds(rig.freq_hz, sc.fps / 2)
            and R["skeletons.amplitude"].holds(rig.amplitude_px)
            and R["skeletons.damping_time"].holds(rig.damping_time_s) and R["skeletons.lean"].holds(rig.lean_px)
            and R["skeletons.modes"].holds(rig.modes) and R["skeletons.base_excitation"].holds(rig.base_excitation)):
        raise CorruptEntry("a skeleton's figures off the scene's rules")
    bg = prepared.background
    if bg is not None and (bg.shape != (sc.height, sc.width, 4) or bg.dtype != np.float32):
        raise CorruptEntry("the background image does not match the frame")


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
        ctx.store_error = f"the prepared rig was not stored ({exc}); rendering without the store"
        return prepared
    ctx.key = _key(ctx, inputs)
    if background:
        import threading

        # a daemon: a render stopped by a signal does not wait for it (its private folder is swept later)
        ctx.pending = threading.Thread(target=_store, args=(prepared, inputs, ctx), name="dyntex-store",
                                       daemon=True)
        ctx.pending.start()
    else:
        _store(prepared, inputs, ctx)
    return prepared


def open_renderer(scene, prepared: PreparedRig | None, ctx: CacheContext, *, runtime=None, estimate=None,
                  max_memory=None, background: bool = False, kept: dict | None = None, keep: int = 2):
    """The one way a command gets the :class:`~dyntex_cl.pipeline.Renderer` of a scene that
    :func:`open_scene` opened: on ``runtime`` (else the device of ``ctx``), ``estimate`` (budget.estimate)
    checked against ``max_memory`` and the device's memory first, the rig from the store when it holds it,
    else built now and stored (:func:`prepared_rig`; ``background``: on a thread, see there).

    ``kept`` (a server's dict, most recently used last) holds the device stages of up to ``keep`` prepared
    rigs by store key, so a later job of the same rig reuses them.
    """
    from ..budget import check
    from ..device.runtime import Runtime
    from ..pipeline import Renderer

    rt = runtime if runtime is not None else Runtime.get(ctx.device_spec)
    if estimate is not None:
        check(estimate, max_memory, rt.memory_bytes())
    prepared = prepared_rig(scene, prepared, ctx, background=background)
    key = (ctx.key, rt.description) if ctx.key else None
    if kept is None or key is None:
        return Renderer(rt, prepared)
    renderer = kept.pop(key, None)
    if renderer is None:
        renderer = Renderer(rt, prepared)
    else:
        renderer.timings = {k: 0.0 for k in renderer.timings}
    kept[key] = renderer                           # most recently used last
    while len(kept) > keep:
        kept.pop(next(iter(kept)))
    return renderer


def _store(prepared: PreparedRig, inputs: list, ctx: CacheContext) -> None:
    try:
        tree, arrays = flatten(prepared)
        _, ctx.entry_bytes = ctx.store.save(ctx.key, tree, arrays, inputs)
        ctx.store.index_put(ctx.index_id, {"scene": str(ctx.scene_file), "inputs": [list(i) for i in inputs],
                                           "key": ctx.key})
    except (OSError, DyntexError, InputError, ForeignRecord) as exc:
        ctx.store_error = f"the prepared rig was not stored ({exc}); rendering without the store"
        return
    ctx.stored = True
    try:
        _, _, failed = ctx.store.prune(max_bytes=max_bytes(), keep=(ctx.key,))
    except (OSError, DyntexError, InputError) as exc:
        failed = [(str(ctx.store.root), exc)]
    if failed:
        path, exc = failed[0]
        ctx.prune_note = f"the prepared-rig store could not remove {path} ({getattr(exc, 'strerror', None) or exc})"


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
    if not ctx.stored:
        return f"prepared rig {ctx.key[:12]} not stored (store {ctx.store.root})"
    state = "loaded from" if ctx.hit else "stored in"
    return f"prepared rig {ctx.key[:12]} ({ctx.entry_bytes / 2**20:.1f} MiB) {state} {ctx.store.root}"


def notes(ctx: CacheContext) -> list:
    """What the store did otherwise than asked: a foreign record rebuilt, a rig not stored, a prune that failed."""
    return [n for n in (ctx.note, ctx.store_error, ctx.prune_note) if n]


def print_note(ctx: CacheContext, quiet: bool) -> None:
    if not quiet:
        for note in notes(ctx):
            print(f"note: {printable(note)}", file=sys.stderr)      # it may quote a record of the store
