"""``dyntex bench``: the throughput benchmark of the installed package.

Standard cases (the ``dyntex demo`` painting at a number of skeletons and a frame size, made once into
the user cache: :func:`.timing.demo_scene`), rendered on the default device, ``--device P:D`` or
every usable device (``--all-devices``). Per case and device: a warm-up run (kernel builds), then
``--repeats`` timed runs of ``--frames`` frames; the median and spread ((max - min) / median) of

* the whole frame, rendered to 8-bit host arrays in the renderer's batches (``Renderer.render``):
  frames/s, megapixels/s, fragments/s (the frame's fragments are the summed areas of its triangles,
  frame 0) and the fraction of the device's measured peak (:func:`..device.peak.measure_peak`);
* each stage alone, waited for: dynamics, pose and skinning, setup, binning, tiles, encoding (8-bit
  tiles minus float tiles), read-back, and file writing (the frames as uncompressed TIFF through the
  render's own writer, :class:`..io.writer.FrameWriter`, into a temporary folder);
* frames to disk: render and writer overlapped, as ``dyntex render -o f.####.tif --tiff-compression
  none`` does;

and, with ``moderngl`` installed, the llvmpipe peer (:mod:`.peer`, its 8-bit UNORM path) on the
same meshes. The table is printed row by row as cases finish (progress on stderr); ``--json FILE``
writes the records (schema ``dyntex-bench/1``, docs/BENCHMARKS.md), ``--plot FILE.png`` a chart of
frames/s per case.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path


from ..errors import DeviceError, InputError
from .timing import STAGES, demo_scene, median_spread, time_render

SCHEMA = "dyntex-bench/1"
#: name -> (skeletons, width, height)
CASES = {"tiny": (40, 192, 108), "1k": (1000, 1280, 720), "20k": (20000, 1920, 1080)}
DEFAULT_CASES = ("1k", "20k")
STAGE_TITLES = {"dynamics": "dynamics", "pose_skin": "pose+skin", "setup": "setup", "binning": "binning",
                "tiles": "tiles", "encoding": "encoding", "readback": "read-back", "writing": "writing"}
COLUMNS = ("case", "device", "frames/s", "spread", "ms/frame", "MPix/s", "Mfrag/s", "of peak", "to disk fps")


def add_parser(sub) -> None:
    """The ``bench`` subcommand's options."""
    b = sub.add_parser("bench", help="throughput benchmark: standard demo cases, per stage, frames/s and the "
                       "fraction of this machine's measured peak")
    where = b.add_mutually_exclusive_group()
    where.add_argument("--device", help="OpenCL device: 'PLATFORM:DEVICE' or part of its name (default: "
                       "dyntex's choice; 'dyntex devices' lists them)")
    where.add_argument("--all-devices", action="store_true", help="every usable OpenCL device, one after another")
    b.add_argument("--case", action="append", metavar="NAME",
                   help=f"a standard case: {', '.join(f'{k} ({v[0]:,} skeletons, {v[1]}x{v[2]})' for k, v in CASES.items())}"
                   f"; repeat for several [default: {' and '.join(DEFAULT_CASES)}]")
    b.add_argument("--skeletons", type=int, help="a case of your own: this many skeletons (with --size)")
    b.add_argument("--size", help="a case of your own: WIDTHxHEIGHT (with --skeletons)")
    b.add_argument("--frames", type=int, default=8, help="frames per timed run [8]")
    b.add_argument("--repeats", type=int, default=3, help="timed runs after the warm-up [3]")
    b.add_argument("--no-peer", action="store_true", help="leave out the llvmpipe peer row")
    b.add_argument("--json", metavar="FILE", help="write the records as JSON (schema dyntex-bench/1)")
    b.add_argument("--plot", metavar="FILE.png", help="draw frames/s per case and device into a PNG")
    b.add_argument("--cache", metavar="DIR", help="where the demo scenes are kept (default: DYNTEX_CACHE, else "
                   "the user cache folder; bench/ below it)")


def _cases(args) -> list:
    """[(name, skeletons, width, height)] the options ask for; InputError (exit 2) for a bad one."""
    from ..demo.painter import max_skeletons

    out = []
    for name in args.case or ([] if args.skeletons or args.size else list(DEFAULT_CASES)):
        if name not in CASES:
            raise InputError(f"--case: got '{name}'; expected one of {', '.join(CASES)}")
        out.append((name, *CASES[name]))
    if args.skeletons is not None or args.size is not None:
        if args.skeletons is None or args.size is None:
            raise InputError("--skeletons and --size go together (a case of your own)")
        try:
            w, h = (int(v) for v in args.size.lower().split("x"))
        except ValueError:
            raise InputError(f"--size: got '{args.size}'; expected WIDTHxHEIGHT, e.g. 1280x720") from None
        if not (64 <= w <= 8192 and 64 <= h <= 8192):
            raise InputError(f"--size: got {w}x{h}; expected 64 to 8192 pixels each way")
        if not 10 <= args.skeletons <= max_skeletons(w, h):
            raise InputError(f"--skeletons: got {args.skeletons}; expected 10 to {max_skeletons(w, h):,} at {w}x{h}")
        out.append((f"{args.skeletons}@{w}x{h}", args.skeletons, w, h))
    if not 1 <= args.frames <= 1000:
        raise InputError(f"--frames: got {args.frames}; expected 1 to 1000")
    if not 1 <= args.repeats <= 100:
        raise InputError(f"--repeats: got {args.repeats}; expected 1 to 100")
    return out


def _check_outputs(args) -> None:
    from ..io.writer import check_output_folder, refuse_folder

    for option, path in (("--json", args.json), ("--plot", args.plot)):
        if path:
            refuse_folder(option, path)
            check_output_folder(Path(path), option)
    if args.plot and Path(args.plot).suffix.lower() != ".png":
        raise InputError(f"--plot: '{args.plot}' has extension '{Path(args.plot).suffix}'; expected .png")


def _runtimes(args) -> list:
    """The runtimes to measure on; a bad --device is an InputError (exit 2)."""
    from ..device.choice import list_devices, probe
    from ..device.runtime import Runtime

    if args.all_devices:
        out = []
        for ip, idev, plat, dev in list_devices():
            if probe(plat, dev).usable:
                out.append(Runtime(f"{ip}:{idev}"))
        if not out:
            raise DeviceError("no usable OpenCL device ('dyntex devices' says why)")
        return out
    try:
        return [Runtime.get(args.device)]
    except DeviceError as exc:
        if args.device is None:
            raise
        raise InputError(str(exc)) from None


def machine(runtimes) -> dict:
    """The machine: CPU model, cores, OS, Python and library versions, and each device's identity."""
    import numpy as np

    import pyopencl as cl

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import OpenImageIO as oiio

        oiio_version = oiio.__version__
    except ImportError:
        oiio_version = None
    from .._version import __version__

    return {"cpu": cpu, "cores": os.cpu_count() or 1, "system": f"{platform.system()} {platform.release()}",
            "python": platform.python_version(), "pyopencl": cl.VERSION_TEXT, "numpy": np.__version__,
            "openimageio": oiio_version, "dyntex_cl": __version__,
            "devices": [device_info(rt) for rt in runtimes]}


def device_info(rt) -> dict:
    return {"spec": f"{rt.platform_index}:{rt.device_index}", "name": rt.device.name.strip(),
            "platform": rt.platform.name.strip(), "platform_version": rt.platform.version.strip(),
            "implementation": rt.short_implementation, "driver_version": rt.device.driver_version.strip(),
            "device_version": rt.device.version.strip(), "compute_units": int(rt.device.max_compute_units)}


def fragments_per_frame(renderer, frame: int = 0) -> float:
    """The summed areas (pixels) of frame ``frame``'s triangles: the fragments its tiles composite."""
    import numpy as np

    points = renderer.poser.points_dev(renderer.motion, np.array([frame], np.int64))
    verts = renderer.skinner.vertices(points)[0].astype(np.float64)
    total, start = 0.0, 0
    for m in renderer.meshes:
        v = verts[start:start + m.vertex_count]
        start += m.vertex_count
        if len(m.triangles) == 0:
            continue
        a, b, c = (v[m.triangles[:, k]] for k in range(3))
        total += 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])).sum()
    return float(total)


def stage_runs(renderer, frames: int, repeats: int) -> dict:
    """Seconds per frame of each stage alone (every stage waited for), ``repeats`` runs (kernels warm):
    {stage: [seconds per frame, ...]} for :data:`.timing.STAGES`."""
    import numpy as np

    from .timing import _timed

    ra, q = renderer.raster, renderer.runtime.queue
    batch = min(renderer.batch_size(), frames)
    starts = list(range(0, frames - batch + 1, batch)) or [0]
    b = ra.new_batch(batch)
    out8 = np.empty((batch, ra.height, ra.width, 4), np.uint8)
    runs = {s: [] for s in STAGES}
    for r in range(1, repeats + 1):          # no warm-up run of its own: the whole frames' warmed the kernels
        sums = dict.fromkeys(STAGES, 0.0)
        for f0 in starts:
            fr = np.arange(f0, f0 + batch, dtype=np.int64)
            u, _ = renderer.motion.unique(fr)
            sums["dynamics"] += _timed(lambda: renderer.motion.modal_dev(u), q)
            holder = {}
            t_points = _timed(lambda: holder.__setitem__("p", renderer.poser.points_dev(renderer.motion, fr)), q)
            t_skin = _timed(lambda: holder.__setitem__("v", renderer.skinner.vertices_dev(holder["p"])), q)
            sums["pose_skin"] += t_points + t_skin    # the dynamics it runs again are taken out below
            v = holder["v"]
            sums["setup"] += _timed(lambda: ra.setup(b, v, 0, batch), q)
            sums["binning"] += _timed(lambda: ra.bin(b, batch), q)
            t_float = _timed(lambda: ra.tile(b, batch, "float"), q)
            ra.bin(b, batch)                          # the tile stage may reorder a bin in place
            t_8 = _timed(lambda: ra.tile(b, batch, "srgb8"), q)
            sums["tiles"] += t_float
            sums["encoding"] += max(t_8 - t_float, 0.0)
            sums["readback"] += _timed(lambda: ra.download(b.frame, batch, "srgb8", out8), q)
        if r:
            for s in STAGES:
                runs[s].append(sums[s] / (len(starts) * batch))
    # pose+skin was timed with the dynamics it calls: take them out
    runs["pose_skin"] = [max(p - d, 0.0) for p, d in zip(runs["pose_skin"], runs["dynamics"])]
    return runs


def write_runs(frames: list, repeats: int, work: Path) -> list:
    """Seconds per frame of writing 8-bit ``frames`` as uncompressed TIFF through the render's writer
    (encoding threads, grouped durability, renames), ``repeats`` runs after a warm-up."""
    from ..io.writer import FrameWriter

    class _Quiet:
        def saved(self, path):
            pass

    runs = []
    for r in range(repeats + 1):
        folder = work / f"write-{r}"
        folder.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        writer = FrameWriter(progress=_Quiet())
        try:
            for i, img in enumerate(frames):
                writer.submit(folder / f"f.{i:04d}.tif", img, unassociated=True, options={"compression": "none"})
        finally:
            writer.close()
        if r:
            runs.append((time.perf_counter() - t0) / len(frames))
        shutil.rmtree(folder, ignore_errors=True)
    return runs


def disk_runs(renderer, frames: int, repeats: int, work: Path) -> list:
    """Seconds per frame of rendering ``frames`` frames and writing them as uncompressed TIFF, overlapped
    as ``dyntex render`` overlaps them (its writer, the renderer's batches)."""
    import numpy as np

    from ..io.writer import FrameWriter

    class _Quiet:
        def saved(self, path):
            pass

    batch = renderer.batch_size()
    runs = []
    for r in range(1, repeats + 1):          # the kernels are warm (the whole frames' warm-up)
        folder = work / f"disk-{r}"
        folder.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        writer = FrameWriter(progress=_Quiet())
        try:
            for i in range(0, frames, batch):
                fr = np.arange(i, min(i + batch, frames), dtype=np.int64)
                for f, img in zip(fr, renderer.render(fr, "srgb8")):
                    writer.submit(folder / f"f.{f:04d}.tif", img, unassociated=True, options={"compression": "none"})
        finally:
            writer.close()
        if r:
            runs.append((time.perf_counter() - t0) / frames)
        shutil.rmtree(folder, ignore_errors=True)
    return runs


def _stat(runs: list, pixels: int, fragments: float, peak: float | None) -> dict:
    s, spread = median_spread(runs)
    out = {"seconds_per_frame": s, "spread": spread, "frames_per_s": 1.0 / s if s > 0 else 0.0,
           "megapixels_per_s": pixels / s / 1e6 if s > 0 else 0.0,
           "fragments_per_s": fragments / s if s > 0 else 0.0, "runs": [float(v) for v in runs]}
    out["fraction_of_peak"] = out["fragments_per_s"] / peak if peak else None
    return out


def run_case(rt, case, args, peak: float, work: Path, say) -> dict:
    """Every measurement of one case on one device: a record of the JSON (docs/BENCHMARKS.md)."""
    import numpy as np

    from types import SimpleNamespace

    from ..pipeline import Renderer
    from ..store.rigcache import open_scene, prepared_rig

    name, skeletons, w, h = case
    say(f"{name}: the demo scene ({skeletons:,} skeletons, {w}x{h})")
    scene_path = demo_scene(skeletons, w, h, root=args.cache)
    say(f"{name}: preparing on {rt.short_implementation} (from the prepared-rig store when it holds the rig)")
    t0 = time.perf_counter()
    spec = f"{rt.platform_index}:{rt.device_index}"
    scene, prepared, ctx = open_scene(scene_path, SimpleNamespace(cache=args.cache, no_cache=False, device=spec))
    renderer = Renderer(rt, prepared_rig(scene, prepared, ctx))
    prepare_s = time.perf_counter() - t0
    frags = fragments_per_frame(renderer)
    pixels = w * h
    say(f"{name}: whole frames, warm-up and {args.repeats} runs of {args.frames}")
    frame = time_render(renderer, args.frames, args.repeats, "srgb8")
    say(f"{name}: stage by stage")
    stages = stage_runs(renderer, args.frames, args.repeats)
    say(f"{name}: file writing")
    images = []
    batch = renderer.batch_size()
    for i in range(0, args.frames, batch):
        images += [np.array(a) for a in renderer.render(np.arange(i, min(i + batch, args.frames)), "srgb8")]
    stages["writing"] = write_runs(images, args.repeats, work)
    say(f"{name}: frames to disk")
    disk = disk_runs(renderer, args.frames, args.repeats, work)
    overall = _stat(frame, pixels, frags, peak)
    record = {"case": name, "skeletons": skeletons, "width": w, "height": h, "device": device_info(rt)["spec"],
              "device_name": rt.description, "implementation": rt.short_implementation, "frames": args.frames,
              "repeats": args.repeats, "batch": batch, "triangles": int(renderer.raster.tri_count),
              "fragments_per_frame": frags, "prepare_s": prepare_s, "prepared_from_store": bool(ctx.hit), "overall": overall,
              "to_disk": _stat(disk, pixels, frags, peak), "stages": {}}
    for s, runs in stages.items():
        med, spread = median_spread(runs)
        record["stages"][s] = {"seconds_per_frame": med, "spread": spread,
                               "share": med / overall["seconds_per_frame"] if overall["seconds_per_frame"] else 0.0}
    if not args.no_peer:
        record["peer"] = peer_record(renderer, args, pixels, frags, say, name)
    return record


def peer_record(renderer, args, pixels: int, frags: float, say, name: str):
    """The llvmpipe peer (8-bit UNORM) on ``renderer``'s meshes, or None without moderngl / EGL."""
    from .peer import Peer, create_context, peer_inputs

    ctx, why = create_context()
    if ctx is None:
        say(f"{name}: no llvmpipe peer row ({why})")
        return None
    say(f"{name}: the llvmpipe peer")
    frames = max(args.frames, 2)
    peer = Peer(ctx, renderer.scene, *peer_inputs(renderer, frames), "8u")
    try:
        peer.draw(0)                                         # shader JIT
        runs = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for f in range(args.frames):
                peer.draw(f % peer.frames)
            runs.append((time.perf_counter() - t0) / args.frames)
    finally:
        peer.release()
        ctx.release()
    out = _stat(runs, pixels, frags, None)
    out["renderer"] = "llvmpipe 8-bit UNORM (moderngl)"
    return out


def _row(rec: dict, peer: bool = False) -> list:
    o = rec["peer"] if peer else rec["overall"]
    frac = o.get("fraction_of_peak")
    return [rec["case"], "llvmpipe (peer)" if peer else f"{rec['implementation']} [{rec['device']}]",
            f"{o['frames_per_s']:.2f}", f"{100 * o['spread']:.0f}%", f"{1e3 * o['seconds_per_frame']:.1f}",
            f"{o['megapixels_per_s']:.1f}", f"{o['fragments_per_s'] / 1e6:.0f}",
            "-" if frac is None else f"{100 * frac:.1f}%",
            "-" if peer else f"{rec['to_disk']['frames_per_s']:.2f}"]


def _line(cells, widths) -> str:
    return "| " + " | ".join(str(c).rjust(w) if i > 1 else str(c).ljust(w) for i, (c, w) in enumerate(zip(cells, widths))) + " |"


WIDTHS = (14, 26, 8, 6, 8, 7, 7, 7, 11)


def print_header(out=sys.stdout) -> None:
    print(_line(COLUMNS, WIDTHS), file=out)
    print("|" + "|".join("-" * (w + 2) for w in WIDTHS) + "|", file=out, flush=True)


def print_rows(rec: dict, out=sys.stdout) -> None:
    print(_line(_row(rec), WIDTHS), file=out, flush=True)
    if rec.get("peer"):
        print(_line(_row(rec, peer=True), WIDTHS), file=out, flush=True)


def print_stages(records: list, out=sys.stdout) -> None:
    heads = ["case", "device"] + [f"{STAGE_TITLES[s]} ms" for s in (*STAGES, "writing")]
    widths = [14, 26] + [max(len(h), 7) for h in heads[2:]]
    print("\nper stage, ms per frame (median; each stage alone, waited for):", file=out)
    print(_line(heads, widths), file=out)
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|", file=out)
    for rec in records:
        cells = [rec["case"], f"{rec['implementation']} [{rec['device']}]"]
        cells += [f"{1e3 * rec['stages'][s]['seconds_per_frame']:.2f}" for s in (*STAGES, "writing")]
        print(_line(cells, widths), file=out)
    out.flush()


def print_machine(info: dict, peaks: dict, out=sys.stdout) -> None:
    print(f"machine: {info['cpu']}, {info['cores']} cores, {info['system']}; Python {info['python']}, "
          f"pyopencl {info['pyopencl']}, OpenImageIO {info['openimageio']}, dyntex-cl {info['dyntex_cl']}", file=out)
    for d in info["devices"]:
        print(f"device {d['spec']}: {d['name']} on {d['platform']} ({d['platform_version']}), driver "
              f"{d['driver_version']}, {d['compute_units']} compute units; measured peak "
              f"{peaks[d['spec']] / 1e6:.0f} Mfragments/s (calibration kernel: bilinear 4 x 8-bit texels + 'over')",
              file=out)
    out.flush()


def bench_command(args) -> int:
    """``dyntex bench``: see the module docstring."""
    from ..device.peak import measure_peak
    from ..io.writer import write_bytes_atomic

    cases = _cases(args)
    _check_outputs(args)
    t_start = time.perf_counter()

    def say(text):
        print(f"dyntex bench [{time.perf_counter() - t_start:5.1f} s]: {text}", file=sys.stderr, flush=True)

    runtimes = _runtimes(args)
    say("measuring the peak of each device (calibration kernel)")
    peaks = {}
    for rt in runtimes:
        peaks[f"{rt.platform_index}:{rt.device_index}"] = measure_peak(rt)
    info = machine(runtimes)
    print_machine(info, {k: v["fragments_per_s"] for k, v in peaks.items()})
    print(f"cases: {len(cases)}; {args.frames} frames per run, median of {args.repeats} runs after a warm-up; "
          "spread = (max - min) / median; 'of peak' = fragments/s / the device's measured peak")
    print_header()
    records = []
    work = Path(tempfile.mkdtemp(prefix="dyntex-bench-"))
    try:
        for rt in runtimes:
            spec = f"{rt.platform_index}:{rt.device_index}"
            for case in cases:
                rec = run_case(rt, case, args, peaks[spec]["fragments_per_s"], work, say)
                records.append(rec)
                print_rows(rec)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print_stages(records)
    doc = {"schema": SCHEMA, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "command": ["dyntex", "bench", *sys.argv[2:]] if sys.argv[1:2] == ["bench"] else ["dyntex", "bench"],
           "frames": args.frames, "repeats": args.repeats, "machine": info,
           "peaks": {k: v for k, v in peaks.items()}, "records": records,
           "seconds_total": time.perf_counter() - t_start}
    if args.json:
        write_bytes_atomic(Path(args.json), (json.dumps(doc, indent=1) + "\n").encode("utf-8"))
        say(f"records written to {args.json}")
    if args.plot:
        from .plot import plot

        plot(doc, Path(args.plot))
        say(f"plot written to {args.plot}")
    say(f"done in {time.perf_counter() - t_start:.0f} s")
    return 0
