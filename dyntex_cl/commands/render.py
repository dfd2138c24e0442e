"""``dyntex render`` and ``dyntex simulate``: check the request, run the pipeline, write and report.

Every option and path is checked (exit 2) before any work (:func:`plan_render`); the frames are then
rendered by :class:`dyntex_cl.pipeline.Renderer` on this machine or by a Dask cluster, written by the
safe frame writer (``io/writer.py``) and reported.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._version import __version__
from ..pipeline import Renderer
from .output_options import check_output_options
from .progress import Progress
from ..store.rigcache import describe, finish_store, open_renderer, open_scene, prepared_rig, print_note
from ..errors import DyntexError, InputError
from ..raster.encode import encoding_for
from ..io.frames import VIDEO_FORMATS, check_pattern, expand_pattern, parse_frames
from ..io.writer import (EXR_COMPRESSIONS, EXR_LEVELLED, TIFF_COMPRESSIONS, FrameWriter, Interrupt,
                     check_compression, check_output_path, format_options, frame_file_ok, refuse_folder,
                     refuse_inputs, write_bytes_atomic)
from ..scene.parse import Scene



def estimate_device_memory(scene: Scene, batch_frames: int = 8) -> int:
    """A rough upper estimate of the device memory a render of ``scene`` needs, in bytes (budget.estimate)."""
    from ..budget import estimate

    return estimate(scene, batch_frames=batch_frames).device


def scene_hash(scene: Scene) -> str:
    """SHA-256 of the scene file, every image and every skeleton file it names (for run reports)."""
    h = hashlib.sha256(scene.path.read_bytes())
    for layer in scene.layers:
        h.update(Path(layer.image).read_bytes())
        if getattr(layer, "skeleton_file", None) is not None:
            h.update(Path(layer.skeleton_file).read_bytes())
    return h.hexdigest()


@dataclass
class RenderJob:
    """A checked ``dyntex render`` request: everything decided before any work starts."""

    scene: Scene
    frames: np.ndarray                 # every frame asked for
    pattern: str
    todo: list                         # (frame, path) pairs still to write
    skipped: int                       # frames left alone by --skip-existing
    encoding: str                      # raster encoding: float, half or srgb8
    options: dict                      # OpenImageIO attributes of the format
    report: Path | None
    dask_address: str | None


@dataclass
class RenderResult:
    written: list
    hashes: dict
    interrupted: int | None
    device_text: str
    timings: dict
    batch: int
    workers: int
    encode_s: float
    elapsed_s: float
    implementation: str = ""
    compiler_output: list = field(default_factory=list)


def plan_render(scene: Scene, args) -> RenderJob:
    """Check every option and path of ``dyntex render`` (exit 2 on any of them) before any work."""
    frames = parse_frames(args.frames, scene.loop_frames)
    pattern = str(args.output)
    check_pattern(pattern, frames)
    if args.png_level is not None and not 0 <= args.png_level <= 9:
        raise InputError(f"--png-level: got {args.png_level}; expected 0 to 9")
    if not 1 <= args.jpeg_quality <= 100:
        raise InputError(f"--jpeg-quality: got {args.jpeg_quality}; expected 1 to 100")
    if args.batch < 0 or args.workers < 0:
        raise InputError("--batch and --workers: expected numbers >= 0")
    check_compression("--exr-compression", args.exr_compression, EXR_COMPRESSIONS, EXR_LEVELLED)
    check_compression("--tiff-compression", args.tiff_compression, TIFF_COMPRESSIONS)
    check_output_path(pattern)
    dask_address = getattr(args, "dask", None)
    if dask_address:
        from ..farm.dask import check_dask_address

        check_dask_address(dask_address)
        if args.chunk < 1:
            raise InputError(f"--chunk: got {args.chunk}; expected at least 1 frame per task")
    report = Path(args.report) if args.report else None
    if report is not None:
        refuse_folder("--report", report)
        check_output_path(str(report.with_suffix(".exr")), option="--report")
    paths = [Path(expand_pattern(pattern, int(f))) for f in frames]
    refuse_inputs(scene, [("--report", report)] if report else [], frames=paths)
    # --skip-existing leaves only frames that look whole: a 0-byte or undecodable file is rendered again
    todo = [(int(f), p) for f, p in zip(frames, paths)
            if not (args.skip_existing and p.exists() and frame_file_ok(p, scene.width, scene.height))]
    ext = Path(pattern).suffix.lower()
    encoding = encoding_for(pattern)
    if ext == ".exr" and not args.exr_float:
        encoding = "half"   # converted on the device: half the bytes to copy back and to compress
    options = format_options(ext, exr_compression=args.exr_compression, png_level=args.png_level,
                             jpeg_quality=args.jpeg_quality, tiff_compression=args.tiff_compression)
    return RenderJob(scene=scene, frames=frames, pattern=pattern, todo=todo, skipped=len(frames) - len(todo),
                     encoding=encoding, options=options, report=report, dask_address=dask_address)


def render_command(scene_path, args, renderer: "Renderer | None" = None, *, wrap=None) -> int:
    """``dyntex render``: validate everything, then render, write and report.

    ``renderer`` reuses stages already built for the same scene (benchmarks, tests);
    ``wrap`` (e.g. the rig overlay) wraps the renderer built here, after every check passed.
    """
    from ..budget import check_scene

    if renderer is not None:
        scene, prepared, cache = renderer.scene, renderer.prepared, None
    else:
        scene, prepared, cache = open_scene(scene_path, args)
    max_memory = getattr(args, "max_memory", None)
    rig = prepared.rig if prepared is not None else None       # a stored rig: the estimate need not build one
    estimate = check_scene(scene, rig, max_memory=max_memory) if renderer is None else None   # before any work
    if str(args.output).lower().endswith(VIDEO_FORMATS):
        parse_frames(args.frames, scene.loop_frames)
        from .loopfile import render_video

        return render_video(scene, args, prepared=prepared, cache=cache, renderer=renderer,
                            estimate=estimate, max_memory=max_memory, kept=RENDERER_CACHE, keep=KEEP_RENDERERS)
    for opt in ("loops", "duration"):
        if getattr(args, opt, None) is not None:
            raise InputError(f"--{opt}: applies to loop files (-o loop.mp4, .webm, .mov, .mkv), not to "
                             f"'{args.output}'")
    job = plan_render(scene, args)
    progress = Progress(len(job.todo), quiet=args.quiet)
    t_start = time.perf_counter()
    if job.skipped and not args.quiet:
        progress.message(f"skipping {job.skipped} existing frame(s)")
    if job.dask_address:
        result = _render_on_dask(job, args, progress, prepared, cache)
    else:
        result = _render_here(job, args, progress, renderer, wrap, estimate, max_memory, prepared, cache)
    done = len(result.written)
    if result.interrupted is not None:
        progress.message(f"stopped by signal {result.interrupted} after {done} of {len(job.todo)} frames; "
                         "rerun with --skip-existing to resume")
    elif not args.quiet:
        rate = done / max(result.elapsed_s, 1e-9)
        progress.message(f"rendered {done} frames in {result.elapsed_s:.2f} s: {rate:.1f} frames/s "
                         f"end to end on {result.device_text}")
    if job.report is not None:
        _write_json_atomic(job.report, _report(job, result, time.perf_counter() - t_start))
    return 0 if result.interrupted is None else 128 + int(result.interrupted)


#: ``dyntex serve`` sets a dict here: device stages kept per prepared-rig key across its jobs
RENDERER_CACHE: dict | None = None
KEEP_RENDERERS = 2               # prepared rigs whose device stages a server keeps


def _render_here(job: RenderJob, args, progress, renderer, wrap, estimate, max_memory, prepared,
                 cache) -> RenderResult:
    """Render on this machine's device, encoding on a pool of threads while the device renders on."""
    if renderer is None:
        # a new entry is stored on a thread while the first frames render (a shorter cold start)
        renderer = open_renderer(job.scene, prepared, cache, estimate=estimate, max_memory=max_memory,
                                 background=True, kept=RENDERER_CACHE, keep=KEEP_RENDERERS)
        if cache.pending is None:
            print_note(cache, args.quiet)
            if not args.quiet:
                progress.message(describe(cache))
    rt = renderer.runtime
    if wrap is not None:
        renderer = wrap(renderer)
    renderer.set_output(*check_output_options(args))
    created = _make_folders([p for _, p in job.todo])
    for note in renderer.motion.notes:
        progress.message(f"note: {note}")
    writer = FrameWriter(workers=args.workers or None, progress=progress)
    batch = renderer.batch_size(args.batch)
    unassociated = job.encoding == "srgb8"
    t_render = time.perf_counter()
    with Interrupt() as stop:
        ok = False
        try:
            for i in range(0, len(job.todo), batch):
                if stop.stopped:
                    break
                chunk = job.todo[i:i + batch]
                images = renderer.render([f for f, _ in chunk], job.encoding)
                for (f, path), img in zip(chunk, images):
                    if stop.stopped:     # between frames too: never queue the rest of a batch
                        break
                    writer.submit(path, img, unassociated=unassociated, options=job.options)
            ok = True
        finally:
            try:
                # stopped or failed: drop the queued encodes, finish only those in flight
                writer.close(cancel=not ok or stop.stopped)
            finally:
                if not writer.written:
                    _remove_empty_folders(created)
        interrupted = stop.signum
    if cache is not None and cache.pending is not None and interrupted is None:
        finish_store(cache)            # stopped by a signal: not waited for (a daemon thread)
        print_note(cache, args.quiet)
        if not args.quiet:
            progress.message(describe(cache))
    return RenderResult(written=writer.written, hashes=writer.hashes, interrupted=interrupted,
                        device_text=rt.description, timings=renderer.timings, batch=batch,
                        workers=writer.workers, encode_s=writer.encode_seconds,
                        elapsed_s=time.perf_counter() - t_render, implementation=rt.implementation,
                        compiler_output=list(rt.compiler_output))


def _render_on_dask(job: RenderJob, args, progress, prepared, cache) -> RenderResult:
    """Send chunks of frames to a Dask cluster; its workers render and write them.

    The prepared rig is made once, here, into the store the workers read (``--cache`` on shared
    storage); a worker with another device, or with no access to the store, prepares its own.
    """
    from ..farm.dask import render_on_dask

    if cache is not None and cache.store is not None:
        prepared_rig(job.scene, prepared, cache)
        print_note(cache, args.quiet)
    cache_dir = str(cache.store.root) if cache is not None and cache.store is not None else None

    hashes: dict = {}
    created: list = []
    t_render = time.perf_counter()
    with Interrupt() as stop:
        try:
            # the folders are made once the scheduler answered: a failed connection leaves nothing
            written = render_on_dask(job.dask_address, job.scene, job.todo, encoding=job.encoding,
                                     unassociated=job.encoding == "srgb8", options=job.options,
                                     device=args.device, batch=args.batch, chunk=args.chunk, progress=progress,
                                     stop=stop, hashes=hashes, cache_dir=cache_dir,
                                     on_connected=lambda: created.extend(_make_folders([p for _, p in job.todo])))
        except BaseException:
            _remove_empty_folders(created)
            raise
        interrupted = stop.signum
    return RenderResult(written=written, hashes=hashes, interrupted=interrupted,
                        device_text=f"Dask cluster {job.dask_address}", timings={}, batch=args.batch, workers=0,
                        encode_s=0.0, elapsed_s=time.perf_counter() - t_render)


def _report(job: RenderJob, result: RenderResult, total_s: float) -> dict:
    """The ``--report`` JSON: what ran where, how long each stage took, and each frame's sha256."""
    done = len(result.written)
    return {
        "dyntex_cl": __version__, "python": sys.version.split()[0], "platform": platform.platform(),
        "device": result.device_text, "opencl_implementation": result.implementation,
        # non-empty build logs of the programs this run built from source (warm runs load stored binaries)
        "compiler_output": result.compiler_output, "scene": str(job.scene.path), "scene_sha256": scene_hash(job.scene),
        "frames_requested": len(job.frames), "frames_written": done, "frames_skipped": job.skipped,
        "interrupted_by_signal": result.interrupted, "seconds_total": total_s,
        "seconds_render_and_write": result.elapsed_s, "seconds_encoding_threads": result.encode_s,
        "frames_per_second": done / max(result.elapsed_s, 1e-9), "stages": result.timings,
        "output": job.pattern, "batch_frames": result.batch, "encoder_workers": result.workers,
        # sha256 of each file's bytes as written (a farm checks a re-rendered frame by hash)
        "frames": [{"frame": f, "path": str(p), "sha256": result.hashes.get(str(p))} for f, p in job.todo
                   if str(p) in result.hashes],
    }


def _make_folders(paths) -> list:
    """Make the folders of ``paths``; return those that did not exist, parents first."""
    created = []
    for folder in sorted({Path(p).parent for p in paths}):
        missing = []
        probe = folder
        while not probe.exists() and probe != probe.parent:
            missing.append(probe)
            probe = probe.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"-o: cannot create the output folder '{folder}': {exc}") from exc
        created.extend(reversed(missing))
    return created


def _remove_empty_folders(created) -> None:
    """Remove the folders a failed run made, when still empty (never anything else)."""
    for folder in reversed(list(created)):
        try:
            os.rmdir(folder)
        except OSError:
            pass


def _write_json_atomic(path: Path, data: dict) -> None:
    """The report: encoded first, then written whole and verified (WriteError naming it), or not at all."""
    text = json.dumps(data, indent=2, default=str) + "\n"
    _make_folders([path])
    write_bytes_atomic(path, text.encode("utf-8"))


def simulate_command(args) -> int:
    """``dyntex simulate``: write the motion cache of docs/CONTRACT.md."""
    from ..budget import check, check_scene
    from ..device.runtime import Runtime
    from ..dynamics.motion import Motion
    from ..io.motion_cache import write_motion_cache
    from ..mesh.meshes import mesh_arrays
    from ..mesh.skin import Skinner
    from ..pose.pose import Poser

    scene, prepared, cache = open_scene(args.scene, args)
    frames = parse_frames(args.frames, scene.loop_frames)
    est = check_scene(scene, prepared.rig if prepared is not None else None,
                      max_memory=getattr(args, "max_memory", None))   # before any work
    out = Path(args.output)
    if out.suffix.lower() != ".npz":
        raise InputError(f"-o: '{out}' should end in .npz (the motion cache is a NumPy .npz file)")
    refuse_folder("-o", out)
    check_output_path(str(out.with_suffix(".exr")))
    refuse_inputs(scene, [("-o", out)])
    rt = Runtime.get(args.device)
    check(est, getattr(args, "max_memory", None), rt.memory_bytes())
    t0 = time.perf_counter()
    prepared = prepared_rig(scene, prepared, cache)
    print_note(cache, args.quiet)
    rig = prepared.rig
    motion = Motion(rt, rig, prepared.plan)
    poser = Poser(rt, rig, prepared.plan.r_max)
    if not args.quiet:
        for note in motion.notes:
            print(f"note: {note}")
    extra = None
    if args.with_mesh:
        meshes = list(prepared.meshes)
        skinner = Skinner(rt, rig, meshes)
        extra = lambda chunk: mesh_arrays(meshes, skinner.vertices(poser.points_dev(motion, chunk)))  # noqa: E731
    _make_folders([out])
    write_motion_cache(out, scene, rig, motion, poser, frames, extra_arrays=extra)
    if not args.quiet:
        print(f"wrote {out}: {len(frames)} frames, {rig.count} skeletons in {time.perf_counter() - t0:.2f} s")
    return 0


def prepare_command(args) -> int:
    """``dyntex prepare``: build and store the prepared rig; print where and how big."""
    from ..budget import check_scene

    if getattr(args, "no_cache", False):
        raise InputError("--no-cache: 'dyntex prepare' stores the prepared rig; drop --no-cache")
    t0 = time.perf_counter()
    scene, prepared, cache = open_scene(args.scene, args)
    check_scene(scene, max_memory=getattr(args, "max_memory", None))
    was_stored = prepared is not None
    prepared_rig(scene, prepared, cache)
    if cache.store_error:
        raise DyntexError(cache.store_error)
    print_note(cache, args.quiet)
    if not args.quiet:
        state = "already stored" if was_stored else "stored"
        print(f"{state}: {describe(cache)}; {prepared_summary(scene)} in {time.perf_counter() - t0:.2f} s")
        print(f"size: {cache.entry_bytes} bytes")
    return 0


def prepared_summary(scene: Scene) -> str:
    return f"{len(scene.skeletons)} skeletons, {len(scene.layers)} layers, {scene.width}x{scene.height}"


KERNEL_UNUSED_DAYS = 30      # dyntex cache prune removes compiled programs unused this long


def cache_command(args) -> int:
    """``dyntex cache prune`` / ``dyntex cache info``."""
    from ..budget import parse_size
    from ..io.prepared import RigStore
    from ..store.rigcache import cache_root, max_bytes

    from ..device.runtime import binary_store_usage, prune_binaries

    store = RigStore(cache_root(args))
    if args.cache_command == "info":
        entries = store.entries()
        total = sum(e[1] for e in entries)
        print(f"{store.root}: {len(entries)} prepared rig(s), {total / 2**20:.1f} MiB")
        for key, size, _ in entries:
            print(f"  {key[:16]}  {size / 2**20:9.1f} MiB")
        folder, count, size = binary_store_usage()
        if folder is not None:
            print(f"{folder}: {count} compiled kernel program(s), {size / 2**20:.1f} MiB")
        return 0
    limit = parse_size(args.max_size, "--max-size") if args.max_size else max_bytes()
    if args.older_than is not None and not args.older_than >= 0:
        raise InputError(f"--older-than: got {args.older_than:g}; expected days >= 0")
    older = None if args.older_than is None else args.older_than * 86400.0
    removed, freed, failed = store.prune(max_bytes=limit, older_than_s=older)
    print(f"{store.root}: removed {removed} prepared rig(s), {freed / 2**20:.1f} MiB freed")
    if failed:
        from ..io.cachefile import printable

        for path, exc in failed:
            print(f"dyntex cache prune: could not remove {printable(path)}: "
                  f"{printable(getattr(exc, 'strerror', None) or exc)}", file=sys.stderr)
        raise DyntexError(f"cache prune: {len(failed)} removal(s) failed, the first {printable(failed[0][0])}")
    # compiled programs: those unused for --older-than days, else for KERNEL_UNUSED_DAYS
    days = KERNEL_UNUSED_DAYS if args.older_than is None else args.older_than
    k_removed, k_freed = prune_binaries(days * 86400.0)
    if k_removed:
        print(f"removed {k_removed} compiled kernel program(s) unused for {days:g} days, "
              f"{k_freed / 2**20:.1f} MiB freed")
    return 0
