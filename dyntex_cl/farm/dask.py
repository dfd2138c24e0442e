"""Past one machine: frame chunks on a Dask distributed cluster (``dyntex render --dask ADDRESS``).

Each worker process renders whole chunks and writes their frames itself (a
shared file system is assumed, as on any render farm), through the same safe
writer as a local render, so the frames are identical to a local render's on
the same kind of device. Each worker process owns one OpenCL context, created
on its first chunk and kept; Dask's worker processes are spawned, never forked
after a context exists (OpenCL drivers do not survive a fork).
"""

from __future__ import annotations

import os
import threading
from asyncio import CancelledError as _AsyncCancelled
from concurrent.futures import CancelledError
from pathlib import Path

import numpy as np

from ..errors import DyntexError, InputError

_worker_lock = threading.Lock()
_worker_cache: dict = {}


def _stamps(files) -> tuple:
    """What tells a file's version without reading it: (path, inode, size, mtime, ctime) of each;
    None for one that cannot be read."""
    out = []
    for f in files:
        try:
            st = os.stat(f)
            out.append((str(f), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns))
        except (OSError, ValueError):
            out.append((str(f), None))
    return tuple(out)


def _renderer_for(scene_path: str, device: str | None, cache_dir: str | None = None):
    """The worker process's Renderer for a scene, built once per version of the scene's inputs: the
    scene file and every file it reads (layer images, skeleton files, the background, SVG rigs).

    With ``cache_dir`` the prepared rig comes from that store (the coordinator made it), so a worker
    does not parse the scene or build meshes again.
    """
    from types import SimpleNamespace

    from ..io.writer import scene_inputs
    from ..scene.parse import scene_file_of
    from ..store.rigcache import open_renderer, open_scene

    key = (scene_path, device, cache_dir)
    with _worker_lock:
        held = _worker_cache.get(key)
        if held is not None and _stamps(f for f, *_ in held[1]) == held[1]:
            return held[0]
        _worker_cache.clear()
        before = _stamps([scene_file_of(scene_path)])[0][1:]
        opts = SimpleNamespace(cache=cache_dir, no_cache=cache_dir is None, device=device)
        scene, prepared, cache = open_scene(scene_path, opts)
        r = open_renderer(scene, prepared, cache)
        stamps = _stamps(scene_inputs(r.scene))          # the scene file first
        if stamps[0][1:] == before:                      # else it changed while it was read: not kept
            _worker_cache[key] = (r, stamps)
        return r


def render_chunk(scene_path: str, frames: list, paths: list, encoding: str, unassociated: bool,
                 options: dict, device: str | None, batch: int, cache_dir: str | None = None) -> list:
    """Render ``frames`` into ``paths`` on this worker; return ``(path, sha256)`` of each file written."""
    from ..io.writer import write_frame_file

    renderer = _renderer_for(scene_path, device, cache_dir)
    written = []
    with _worker_lock:  # one chunk at a time per process: the context and its queue are shared
        step = renderer.batch_size(batch)
        for i in range(0, len(frames), step):
            sub = frames[i:i + step]
            for path, img in zip(paths[i:i + step], renderer.render(np.asarray(sub, np.int64), encoding)):
                digest = write_frame_file(Path(path), img, unassociated=unassociated, options=options)
                written.append((path, digest))
    return written


_ADDRESS_RE = __import__("re").compile(r"^(?:(?:tcp|tls|ucx|ws|wss)://)?(?:\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+)"
                                       r"(?::\d{1,5})?/?$")


def check_dask_address(address: str) -> None:
    """Refuse an address that is not a scheduler address before anything is done (exit 2)."""
    if not isinstance(address, str):
        return
    if not _ADDRESS_RE.match(address.strip()):
        raise InputError(f"--dask: got '{address}'; expected a scheduler address such as tcp://10.0.0.5:8786 "
                         "or 10.0.0.5:8786")


def render_on_dask(address: str, scene, todo: list, *, encoding: str, unassociated: bool, options: dict,
                   device: str | None, batch: int, chunk: int, progress, stop, hashes: dict | None = None,
                   on_connected=None, cache_dir: str | None = None) -> list:
    """Send ``todo`` [(frame, path)] to the cluster at ``address`` in chunks; return paths written.

    ``hashes`` (path -> SHA-256 of the bytes written) is filled in as chunks come back;
    ``on_connected()`` runs once the scheduler answered (the caller makes the output folders
    then, so a failed connection leaves nothing behind).
    """
    try:
        from distributed import Client, as_completed
    except ImportError as exc:
        raise InputError("--dask needs the 'distributed' package: pip install 'dyntex-cl[dask]'") from exc
    try:
        client = Client(address, timeout="20s") if isinstance(address, str) else Client(address)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        raise InputError(f"--dask: cannot connect to the Dask scheduler at '{address}': {exc}") from exc
    written = []
    quiet = _quiet_distributed()
    try:
        if on_connected is not None:
            on_connected()
        futures = []
        for i in range(0, len(todo), chunk):
            part = todo[i:i + chunk]
            futures.append(client.submit(
                render_chunk, str(scene.path), [f for f, _ in part], [str(p) for _, p in part], encoding,
                unassociated, options, device, batch, cache_dir, pure=False, retries=1))
        for fut in as_completed(futures):
            if stop.stopped:
                for other in futures:
                    other.cancel()
                break
            try:
                paths = fut.result()
            except (Exception, _AsyncCancelled) as exc:   # noqa: BLE001  asyncio's cancellation is a BaseException
                raise DyntexError(_failure_text(address, exc, len(written), len(todo))) from exc
            for p, digest in paths:
                progress.saved(p)
                written.append(p)
                if hashes is not None:
                    hashes[str(p)] = digest
    finally:
        if isinstance(address, str):
            try:
                client.close(timeout=5)
            except (Exception, _AsyncCancelled):  # noqa: BLE001  a scheduler gone: nothing left to close
                pass
        quiet.restore()
    return written


def _failure_text(address, exc: BaseException, done: int, total: int) -> str:
    """Why a chunk did not come back, and what the farm can do: the frames written are whole."""
    rest = (f"the workers reported {done} of {total} frames done; every frame file on disk is whole (a "
            "frame being written has only a hidden temporary); run the same command with --skip-existing "
            "to render the rest")
    if isinstance(exc, (CancelledError, _AsyncCancelled)) and "connection" in str(exc).lower():
        return f"the Dask scheduler at {address} went away (its connection was lost); {rest}"
    return f"a Dask worker failed to render a chunk: {exc}; {rest}"


class _quiet_distributed:
    """While a render runs, distributed's own log (reconnection attempts and their tracebacks when the
    scheduler goes away) is kept off the terminal: the render's error says what happened."""

    def __init__(self):
        import logging

        self.loggers = [logging.getLogger(n) for n in ("distributed", "distributed.client", "distributed.comm",
                                                        "distributed.core", "distributed.batched", "tornado",
                                                        "asyncio")]
        self.levels = [lg.level for lg in self.loggers]
        for lg in self.loggers:
            lg.setLevel(logging.CRITICAL)

    def restore(self) -> None:
        for lg, level in zip(self.loggers, self.levels):
            lg.setLevel(level)
