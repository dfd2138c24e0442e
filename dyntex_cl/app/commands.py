"""The render pipeline: scene -> rig -> dynamics -> pose -> skin -> raster -> files.

:class:`Renderer` holds every stage for one scene on one device and renders
batches of frames; :func:`render_command` and :func:`simulate_command` are the
``dyntex render`` and ``dyntex simulate`` commands built on it.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from .._version import __version__
from ..pipeline import Renderer
from ..errors import InputError
from ..device.arrays import data
from ..io.frames import VIDEO_FORMATS, check_pattern, expand_pattern, parse_frames
from ..io.images import read_image
from ..io.writer import (EXR_COMPRESSIONS, EXR_LEVELLED, TIFF_COMPRESSIONS, FrameWriter, Interrupt, Progress,
                     check_compression, check_output_path, format_options, frame_file_ok, refuse_folder,
                     refuse_inputs, write_bytes_atomic)
from ..scene.rig import build_rig
from ..scene.parse import Scene, load_scene



def estimate_device_memory(scene: Scene, batch_frames: int = 8) -> int:
    """A rough upper estimate of the device memory a render of ``scene`` needs, in bytes (budget.estimate)."""
    from ..budget import estimate

    return estimate(scene, batch_frames=batch_frames).device


def scene_hash(scene: Scene) -> str:
    """SHA-256 of the scene file and every image it names (for run reports)."""
    h = hashlib.sha256(scene.path.read_bytes())
    for layer in scene.layers:
        h.update(Path(layer.image).read_bytes())
    return h.hexdigest()


def render_command(scene_path, args, renderer: "Renderer | None" = None, *, wrap=None) -> int:
    """``dyntex render``: validate everything, then render, write and report.

    ``renderer`` reuses stages already built for the same scene (benchmarks, tests);
    ``wrap`` (e.g. the rig overlay) wraps the renderer built here, after every check passed.
    """
    from ..raster.rasterizer import encoding_for
    from ..device.runtime import Runtime

    from ..budget import check, check_scene

    scene = renderer.scene if renderer is not None else load_scene(scene_path)
    F = scene.loop_frames
    frames = parse_frames(args.frames, F)
    max_memory = getattr(args, "max_memory", None)
    est = check_scene(scene, max_memory=max_memory) if renderer is None else None   # issue 9: before any work
    pattern = str(args.output)
    if pattern.lower().endswith(VIDEO_FORMATS):
        from .loopfile import render_video

        return render_video(scene, args)
    check_pattern(pattern, frames)
    if not 0 <= args.png_level <= 9:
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
        from .farm import check_dask_address

        check_dask_address(dask_address)
    if args.report:
        refuse_folder("--report", args.report)
        check_output_path(str(Path(args.report).with_suffix(".exr")), option="--report")
    paths = [Path(expand_pattern(pattern, int(f))) for f in frames]
    refuse_inputs(scene, [("--report", args.report)] if args.report else [], frames=paths)
    # --skip-existing leaves only frames that look whole: a 0-byte or undecodable file is rendered again
    todo = [(int(f), p) for f, p in zip(frames, paths)
            if not (args.skip_existing and p.exists() and frame_file_ok(p, scene.width, scene.height))]
    skipped = len(frames) - len(todo)

    progress = Progress(len(todo), quiet=args.quiet)
    t_start = time.perf_counter()
    ext = Path(pattern).suffix.lower()
    encoding = encoding_for(pattern)
    options = format_options(ext, exr_compression=args.exr_compression, png_level=args.png_level,
                             jpeg_quality=args.jpeg_quality, tiff_compression=args.tiff_compression)
    if ext == ".exr" and not args.exr_float:
        encoding = "half"   # converted on the device: half the bytes to copy back and to compress
    unassociated = encoding == "srgb8"
    if skipped and not args.quiet:
        progress.message(f"skipping {skipped} existing frame(s)")
    interrupted = None
    hashes: dict = {}
    created: list = []
    if dask_address:
        from .farm import render_on_dask

        if args.chunk < 1:
            raise InputError(f"--chunk: got {args.chunk}; expected at least 1 frame per task")
        t_render = time.perf_counter()
        with Interrupt() as stop:
            try:
                # the folders are made once the scheduler answered: a failed connection leaves nothing
                written = render_on_dask(dask_address, scene, todo, encoding=encoding, unassociated=unassociated,
                                         options=options, device=args.device, batch=args.batch,
                                         chunk=args.chunk, progress=progress, stop=stop, hashes=hashes,
                                         on_connected=lambda: created.extend(_make_folders(paths)))
            except BaseException:
                _remove_empty_folders(created)
                raise
            interrupted = stop.signum
        device_text, timings, workers, batch = f"Dask cluster {dask_address}", {}, 0, args.batch
        encode_s = 0.0
    else:
        rt = renderer.runtime if renderer is not None else Runtime.get(args.device)
        if est is not None:
            check(est, max_memory, rt.memory_bytes())
        renderer = renderer or Renderer(rt, scene)
        if wrap is not None:
            renderer = wrap(renderer)
        created = _make_folders(paths)
        for note in renderer.motion.notes:
            progress.message(f"note: {note}")
        writer = FrameWriter(workers=args.workers or None, progress=progress)
        batch = renderer.batch_size(args.batch)
        t_render = time.perf_counter()
        with Interrupt() as stop:
            ok = False
            try:
                for i in range(0, len(todo), batch):
                    if stop.stopped:
                        break
                    chunk = todo[i:i + batch]
                    images = renderer.render([f for f, _ in chunk], encoding)
                    for (f, path), img in zip(chunk, images):
                        if stop.stopped:     # between frames too: never queue the rest of a batch
                            break
                        writer.submit(path, img, unassociated=unassociated, options=options)
                ok = True
            finally:
                try:
                    # stopped or failed: drop the queued encodes, finish only those in flight
                    writer.close(cancel=not ok or stop.stopped)
                finally:
                    if not writer.written:
                        _remove_empty_folders(created)
            interrupted = stop.signum
        written = writer.written
        hashes = writer.hashes
        device_text, timings, workers = rt.description, renderer.timings, writer.workers
        encode_s = writer.encode_seconds
    elapsed = time.perf_counter() - t_render
    done = len(written)
    if interrupted is not None:
        progress.message(f"stopped by signal {interrupted} after {done} of {len(todo)} frames; "
                         "rerun with --skip-existing to resume")
    elif not args.quiet:
        progress.message(f"rendered {done} frames in {elapsed:.2f} s: {done / max(elapsed, 1e-9):.1f} frames/s "
                         f"end to end on {device_text}")
    if args.report:
        report = {
            "dyntex_cl": __version__, "python": sys.version.split()[0], "platform": platform.platform(),
            "device": device_text, "scene": str(scene.path), "scene_sha256": scene_hash(scene),
            "frames_requested": len(frames), "frames_written": done, "frames_skipped": skipped,
            "interrupted_by_signal": interrupted, "seconds_total": time.perf_counter() - t_start,
            "seconds_render_and_write": elapsed, "seconds_encoding_threads": encode_s,
            "frames_per_second": done / max(elapsed, 1e-9), "stages": timings,
            "output": pattern, "batch_frames": batch, "encoder_workers": workers,
            # sha256 of each file's bytes as written (issue 11: a farm checks a re-rendered frame by hash)
            "frames": [{"frame": f, "path": str(p), "sha256": hashes.get(str(p))} for f, p in todo
                       if str(p) in hashes],
        }
        _write_json_atomic(Path(args.report), report)
    if interrupted is not None:
        return 128 + int(interrupted)
    return 0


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
    """``dyntex simulate``: write the motion cache of CONTRACT.md."""
    from ..dynamics.motion import Motion
    from ..io.motion_cache import write_motion_cache
    from ..pose.pose import Poser
    from ..device.runtime import Runtime

    from ..budget import check, check_scene

    scene = load_scene(args.scene)
    frames = parse_frames(args.frames, scene.loop_frames)
    est = check_scene(scene, max_memory=getattr(args, "max_memory", None))   # issue 9: before any work
    out = Path(args.output)
    if out.suffix.lower() != ".npz":
        raise InputError(f"-o: '{out}' should end in .npz (the motion cache is a NumPy .npz file)")
    refuse_folder("-o", out)
    check_output_path(str(out.with_suffix(".exr")))
    refuse_inputs(scene, [("-o", out)])
    rt = Runtime.get(args.device)
    check(est, getattr(args, "max_memory", None), rt.memory_bytes())
    rig = build_rig(scene)
    t0 = time.perf_counter()
    motion = Motion.from_scene(rt, scene, rig)
    poser = Poser(rt, rig, motion.r_max)
    if not args.quiet:
        for note in motion.notes:
            print(f"note: {note}")
    extra = None
    if args.with_mesh:
        from ..mesh.meshes import build_meshes, mesh_arrays
        from ..mesh.skin import Skinner

        textures = [read_image(layer.image, layer.subimage) for layer in scene.layers]
        meshes = build_meshes(scene, rig, textures)
        skinner = Skinner(rt, rig, meshes)
        extra = lambda chunk: mesh_arrays(meshes, skinner.vertices(poser.points_dev(motion, chunk)))  # noqa: E731
    _make_folders([out])
    write_motion_cache(out, scene, rig, motion, poser, frames, extra_arrays=extra)
    if not args.quiet:
        print(f"wrote {out}: {len(frames)} frames, {rig.count} skeletons in {time.perf_counter() - t0:.2f} s")
    return 0
