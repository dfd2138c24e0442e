"""The motion cache of ``dyntex simulate`` (CONTRACT.md, "Motion cache"), written as it is computed.

A NumPy ``.npz`` holding, for the frames of a range::

    fps, period        ()          float64   as in the scene
    frame              (F,)        int64     frame numbers, as in the range
    time               (F,)        float64   (frame mod loop_frames) / fps
    skeleton_names     (S,)        <U        in scene order
    skeleton_offsets   (S+1,)      int64     points of skeleton s: offsets[s]:offsets[s+1]
    rest_points        (P, 2)      float32   output-frame pixels
    points             (F, P, 2)   float32   deformed polylines
    modal              (F, S, R)   float32   modal coordinates, 0 past a skeleton's modes
    wind               (F, S)      float32   wind speed at each root (px/s)

The per-frame arrays are streamed into the archive chunk by chunk (an ``.npy``
member is a header followed by the C-ordered data, so frames can be appended
in order), which keeps memory bounded however long the range: a 10-minute loop
of 10,000 skeletons holds about 14 GB of points. The file is written under a
temporary name in the same folder and renamed into place when complete, so a
reader never sees a partial cache.

Examples
--------
>>> write_motion_cache("motion.npz", scene, rig, motion, poser, np.arange(240))   # doctest: +SKIP
>>> np.load("motion.npz")["points"].shape                                  # doctest: +SKIP
(240, 360, 2)
"""

from __future__ import annotations

import os
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

# Host memory for one chunk of one streamed array.
CHUNK_BYTES = 64 << 20

CONTRACT_ARRAYS = ("fps", "period", "frame", "time", "skeleton_names", "skeleton_offsets", "rest_points",
                   "points", "modal", "wind")


@dataclass(frozen=True)
class FrameArray:
    """An extra array with one row per frame, computed chunk by chunk while the cache is written.

    Parameters
    ----------
    shape : tuple of int
        Shape of one frame's row (the array is ``(F,) + shape``).
    dtype : numpy dtype
    compute : callable
        ``compute(frames) -> ndarray`` of shape ``(len(frames),) + shape``,
        ``frames`` being absolute frame numbers (int64).

    Examples
    --------
    >>> FrameArray((V, 2), np.float32, lambda f: skinner_vertices(f))   # doctest: +SKIP
    """

    shape: tuple
    dtype: object
    compute: Callable


def _open_member(zf: zipfile.ZipFile, name: str):
    return zf.open(name + ".npy", "w", force_zip64=True)


def _copy_spooled(zf: zipfile.ZipFile, spool: dict) -> None:
    """Members spooled to files, copied in through members opened like every other one (fixed 1980
    date, no file mode): ``zf.write`` would stamp each spool file's clock time, and the cache's bytes
    must not depend on when it was written."""
    for name, file in spool.items():
        with open(file, "rb") as src, _open_member(zf, name) as dst:
            shutil.copyfileobj(src, dst, 8 << 20)


def _write_small(zf: zipfile.ZipFile, name: str, array) -> None:
    with _open_member(zf, name) as f:
        np.lib.format.write_array(f, np.asanyarray(array), allow_pickle=False)


def _write_streamed(zf: zipfile.ZipFile, name: str, frames: np.ndarray, row_shape: tuple, dtype, compute,
                    chunk_bytes: int) -> None:
    """Write an ``(F,) + row_shape`` member whose rows ``compute(frames[i:j])`` returns, chunk by chunk."""
    dtype = np.dtype(dtype)
    row_shape = tuple(int(n) for n in row_shape)
    row_bytes = max(1, int(np.prod(row_shape, dtype=np.int64)) * dtype.itemsize)
    step = max(1, chunk_bytes // row_bytes)
    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
              "shape": (int(frames.size),) + row_shape}
    with _open_member(zf, name) as f:
        np.lib.format.write_array_header_2_0(f, header)
        for i in range(0, frames.size, step):
            chunk = frames[i:i + step]
            rows = np.asarray(compute(chunk))
            if rows.shape != (chunk.size,) + row_shape or rows.dtype != dtype:
                raise ValueError(f"motion cache array '{name}': a chunk of {chunk.size} frames came back as "
                                 f"{rows.shape} {rows.dtype}; expected {(chunk.size,) + row_shape} {dtype}")
            f.write(np.ascontiguousarray(rows).tobytes())


def write_motion_cache(path, scene, rig, motion, poser, frames, extra_arrays=None, *,
                       chunk_bytes: int = CHUNK_BYTES):
    """Write the motion cache of ``frames`` to ``path`` atomically (CONTRACT.md, "Motion cache").

    Parameters
    ----------
    path : str or Path
        The ``.npz`` to write; it appears only once complete (a temporary
        name in the same folder, then ``os.replace``).
    scene : dyntex_cl.scene.parse.Scene
    rig : dyntex_cl.scene.rig.Rig
    motion : dyntex_cl.dynamics.motion.Motion
        Planned motion of ``scene``; frames are computed chunk by chunk.
    poser : dyntex_cl.pose.pose.Poser
        Poses ``motion``'s modal coordinates into the ``points`` array.
    frames : array of int
        Absolute frame numbers, in the order of the range (they may repeat
        or pass the loop length; frame ``n`` shows time ``(n mod F) / fps``).
    extra_arrays : dict or callable, optional
        More members (the mesh stage's ``mesh{i}_*``), in either form:

        * a dict, name -> ndarray (written as is) or :class:`FrameArray`
          (streamed like ``points``);
        * a callable ``fn(frames_chunk) -> dict`` of arrays, called once per
          chunk of frames. An array whose first dimension follows the chunk
          (it is probed with one frame and with two) is per-frame and is
          written for all frames; any other is written once. The per-frame
          rows are spooled to a temporary file beside ``path`` and copied
          into the archive, so ``fn`` runs once per chunk whatever the
          number of its arrays.

        Names must not clash with the contract's arrays.
    chunk_bytes : int
        Host memory budget of one chunk of a streamed array.

    Raises
    ------
    ValueError
        An extra array's name clashes, or a streamed chunk has the wrong shape.
    """
    path = Path(path)
    frames = np.asarray(frames, np.int64).ravel()
    extra_fn = extra_arrays if callable(extra_arrays) else None
    extra_arrays = {} if extra_fn is not None else dict(extra_arrays or {})
    spooled = {}                                      # per-frame arrays of extra_fn: name -> (row shape, dtype)
    if extra_fn is not None:
        probe = frames[:1] if frames.size else np.zeros(1, np.int64)
        one, two = extra_fn(probe), extra_fn(np.repeat(probe, 2))
        for name, a in one.items():
            a, b = np.asarray(a), np.asarray(two[name])
            if a.ndim and b.ndim and a.shape[0] == 1 and b.shape[0] == 2 and a.shape[1:] == b.shape[1:]:
                spooled[name] = (a.shape[1:], a.dtype)
            else:
                extra_arrays[name] = a
    for name in list(extra_arrays) + list(spooled):
        if name in CONTRACT_ARRAYS:
            raise ValueError(f"motion cache: extra array '{name}' would replace the contract's array of that name")
    loop = scene.loop_frames
    S, P, R = rig.count, rig.point_count, motion.r_max
    names = np.array(rig.names, dtype=str) if S else np.zeros(0, dtype="<U1")
    from .writer import WriteError, remove_stale_temps, temp_name

    remove_stale_temps(path)
    tmp = temp_name(path)                             # per host, process and thread
    spool = {name: tmp.with_name(f"{tmp.stem}.{name}.npy") for name in spooled}
    try:
        if spooled:
            _spool(extra_fn, frames, spooled, spool, chunk_bytes)
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            _write_small(zf, "fps", np.float64(scene.fps))
            _write_small(zf, "period", np.float64(scene.period_s))
            _write_small(zf, "frame", frames)
            _write_small(zf, "time", np.mod(frames, loop).astype(np.float64) / scene.fps)
            _write_small(zf, "skeleton_names", names)
            _write_small(zf, "skeleton_offsets", rig.offsets.astype(np.int64))
            _write_small(zf, "rest_points", rig.rest_points.astype(np.float32))
            _write_streamed(zf, "points", frames, (P, 2), np.float32, lambda chunk: poser.points(motion, chunk),
                            chunk_bytes)
            _write_streamed(zf, "modal", frames, (S, R), np.float32, motion.modal, chunk_bytes)
            _write_streamed(zf, "wind", frames, (S,), np.float32, motion.wind, chunk_bytes)
            for name, value in extra_arrays.items():
                if isinstance(value, FrameArray):
                    _write_streamed(zf, name, frames, value.shape, value.dtype, value.compute, chunk_bytes)
                else:
                    _write_small(zf, name, value)
            _copy_spooled(zf, spool)
        _verify(tmp, len(extra_arrays) + len(spool))
        os.replace(tmp, path)
    except BaseException as exc:
        # a stopped or failed write leaves nothing behind (CONTRACT.md: nothing partial)
        tmp.unlink(missing_ok=True)
        for file in spool.values():
            file.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise WriteError(f"cannot write {path}: {exc.strerror or exc}") from exc
        raise
    finally:
        for file in spool.values():
            file.unlink(missing_ok=True)


def _verify(tmp: Path, extra: int) -> None:
    """The bytes reached the disk (fsync) and the archive's directory reads back with every member."""
    import errno

    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        with zipfile.ZipFile(tmp) as zf:
            names = zf.namelist()
    except zipfile.BadZipFile as exc:
        raise OSError(errno.EIO, f"the written archive does not read back: {exc}") from exc
    missing = [n for n in CONTRACT_ARRAYS if n + ".npy" not in names]
    if missing or len(names) != len(CONTRACT_ARRAYS) + extra:
        raise OSError(errno.EIO, f"the written archive lacks members {missing}")


def _spool(fn, frames: np.ndarray, spooled: dict, files: dict, chunk_bytes: int) -> None:
    """Write the per-frame arrays of ``fn`` to ``.npy`` files, calling ``fn`` once per chunk."""
    row_bytes = max(1, sum(int(np.prod(shape, dtype=np.int64)) * np.dtype(dt).itemsize
                           for shape, dt in spooled.values()))
    step = max(1, chunk_bytes // row_bytes)
    handles = {}
    try:
        for name, (shape, dtype) in spooled.items():
            f = open(files[name], "wb")
            handles[name] = f
            np.lib.format.write_array_header_2_0(f, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
                                                     "fortran_order": False, "shape": (int(frames.size),) + shape})
        for i in range(0, frames.size, step):
            chunk = frames[i:i + step]
            arrays = fn(chunk)
            for name, (shape, dtype) in spooled.items():
                rows = np.asarray(arrays[name])
                if rows.shape != (chunk.size,) + shape or rows.dtype != dtype:
                    raise ValueError(f"motion cache array '{name}': a chunk of {chunk.size} frames came back as "
                                     f"{rows.shape} {rows.dtype}; expected {(chunk.size,) + shape} {dtype}")
                handles[name].write(np.ascontiguousarray(rows).tobytes())
    finally:
        for f in handles.values():
            f.close()
