"""The Python part of bench/device_check.sh: devices, PoCL-vs-GPU reference frames, GPU benchmark table.

User scenario: a machine with a GPU is lent for a few minutes; one command must show whether our
kernels run there, draw the same pictures as on PoCL, and how fast they are. Steps (``all`` runs
them in order):

* ``devices``: every OpenCL platform and device the ICD loader sees;
* ``reference``: render reference frames of the 1,000-skeleton demo on a CPU device (PoCL) to an
  ``.npz`` (to carry to a machine where PoCL cannot be installed);
* ``compare``: render the same frames on the target device and compare them with PoCL's, rendered
  in this process when a CPU device is there, else read from ``--reference``: 8-bit frames within
  one code, float frames within 1/255;
* ``bench``: on the target device, the raster bench (skinning + rasterizing + 8-bit frames copied
  to the host, bench_raster.py's sway poses, per frame) and the batch bench (render-only frames/s of
  ``Renderer.render`` in 8-bit and half, and end to end to uncompressed TIFF and EXR half piz), for
  every ``--sizes`` x ``--skeletons`` case, printed as one table.

The target device is the first GPU; with none (``--target auto``), the CPU device with the GPU work
layout forced (a pixel per work item instead of a tile per work item, ``Rasterizer(item_px=1)``), so
the same steps run, and are tested, here.

    python bench/device_check.py all [--sizes 1280x720,1920x1080,3840x2160] [--skeletons 1000,20000]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

HERE = Path(__file__).resolve().parent
REF_FRAMES = (0, 37, 211)


def list_devices_text() -> str:
    import pyopencl as cl

    from dyntex_cl.device.runtime import list_devices

    lines = []
    for ip, idev, platform, device in list_devices():
        kind = cl.device_type.to_string(device.type)
        lines.append(f"{ip}:{idev}  {platform.name.strip()} | {device.name.strip()} | {kind} | "
                     f"{device.global_mem_size / 2**30:.1f} GiB | {device.max_compute_units} compute units | "
                     f"{device.version.strip()}")
    return "\n".join(lines) if lines else "(no OpenCL device)"


def find_device(kind: str) -> str | None:
    """'P:D' of the first device of ``kind`` ('gpu' or 'cpu'), or None."""
    import pyopencl as cl

    from dyntex_cl.device.runtime import list_devices

    want = cl.device_type.GPU if kind == "gpu" else cl.device_type.CPU
    for ip, idev, _p, device in list_devices():
        if device.type & want:
            return f"{ip}:{idev}"
    return None


def make_runtime(spec: str):
    from dyntex_cl.device.runtime import Runtime

    return Runtime(spec)            # a runtime per device: PoCL and the GPU live side by side


def make_renderer(rt, scene, force_gpu_layout: bool):
    """``Renderer`` on ``rt``; on a CPU device with ``force_gpu_layout``, a pixel per work item."""
    from dyntex_cl.io.layered import load_background
    from dyntex_cl.raster.rasterizer import Rasterizer
    from dyntex_cl.pipeline import Renderer

    renderer = Renderer(rt, scene)
    if force_gpu_layout and renderer.raster.item_w != 1:
        renderer.raster = Rasterizer(rt, scene, renderer.raster.atlas, renderer.meshes, load_background(scene),
                                     item_px=1)
    return renderer


def demo_scene(folder: Path, skeletons: int, size):
    from dyntex_cl.demo.painter import write_demo
    from dyntex_cl.scene.parse import load_scene

    return load_scene(write_demo(folder, skeletons=skeletons, size=size, seed=1))


def render_reference(rt, scene, frames, force_gpu_layout=False) -> dict:
    renderer = make_renderer(rt, scene, force_gpu_layout)
    return {"srgb8": np.stack(renderer.render(frames, "srgb8")),
            "float": np.stack(renderer.render(frames, "float")),
            "frames": np.asarray(frames), "layout": np.int32(renderer.raster.item_w)}


def compare(ref: dict, got: dict) -> tuple[bool, str]:
    d8 = int(np.abs(ref["srgb8"].astype(np.int16) - got["srgb8"].astype(np.int16)).max())
    df = float(np.abs(ref["float"].astype(np.float64) - got["float"]).max())
    ok = d8 <= 1 and df <= 1.0 / 255.0
    return ok, (f"frames {','.join(map(str, ref['frames']))}: 8-bit max |d| {d8} code(s) (limit 1), "
                f"float max |d| {df:.2e} (limit {1 / 255:.2e}): {'OK' if ok else 'FAIL'}")


def time_raster(rt, scene_folder: Path, skeletons, size, frames, repeats, force_gpu_layout) -> tuple[float, int]:
    """bench_raster.py's dyntex 8-bit case: median s per frame, triangles."""
    sys.path.insert(0, str(HERE))
    import bench_raster

    case = bench_raster.Case(rt, scene_folder, skeletons, size, frames)
    if force_gpu_layout and case.raster.item_w != 1:
        from dyntex_cl.io.layered import load_background
        from dyntex_cl.raster.rasterizer import Rasterizer

        case.raster = Rasterizer(rt, case.scene, case.raster.atlas, case.meshes, load_background(case.scene),
                                 item_px=1)
    batch = max(1, min(case.raster.batch_frames, frames))
    return bench_raster.time_dyntex(case, "srgb8", batch, repeats), case.triangles


def time_batch(renderer, scene_path: Path, tmp: Path, frames: int, repeats: int, device: str) -> dict:
    """bench_batch.py's render-only and end-to-end rates, frames per second."""
    from dyntex_cl.commands.render import render_command

    batch = renderer.batch_size()
    idx = np.arange(frames)

    def render_only(encoding):
        t0 = time.perf_counter()
        for i in range(0, frames, batch):
            renderer.render(idx[i:i + batch], encoding)
        return frames / (time.perf_counter() - t0)

    render_only("srgb8")                                  # warm-ups: kernel builds per encoding
    render_only("half")
    out = {"render8": statistics.median(render_only("srgb8") for _ in range(repeats)),
           "renderh": statistics.median(render_only("half") for _ in range(repeats))}
    for key, ext, comp in (("tif", "tif", dict(tiff_compression="none")), ("exr", "exr", dict(exr_compression="piz"))):
        rates = []
        for r in range(repeats):
            folder = tmp / f"out-{ext}-{r}"
            ns = SimpleNamespace(frames=f"0-{frames - 1}", output=str(folder / f"f.####.{ext}"),
                                 skip_existing=False, quiet=True, report=None, batch=0, workers=0,
                                 exr_compression="zip", exr_float=False, png_level=3, jpeg_quality=95,
                                 tiff_compression="lzw", device=device, dask=None, chunk=24)
            for k, v in comp.items():
                setattr(ns, k, v)
            t0 = time.perf_counter()
            render_command(scene_path, ns, renderer=renderer)
            rates.append(frames / (time.perf_counter() - t0))
            for f in folder.glob("*"):
                f.unlink()
            folder.rmdir()
        out[key] = statistics.median(rates)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", choices=("all", "devices", "reference", "compare", "bench"))
    ap.add_argument("--target", default="auto", help="'auto' (first GPU, else the CPU with the GPU layout), "
                    "'gpu', 'cpu-gpu-layout', or an OpenCL device spec")
    ap.add_argument("--reference", default=str(HERE / "device_ref" / "reference.npz"),
                    help="reference frames rendered on PoCL (written by 'reference', read by 'compare' "
                         "when no CPU device is in this process)")
    ap.add_argument("--ref-skeletons", type=int, default=1000)
    ap.add_argument("--ref-size", default="1280x720")
    ap.add_argument("--sizes", default="1280x720,1920x1080,3840x2160")
    ap.add_argument("--skeletons", default="1000,20000")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    ref_size = tuple(int(v) for v in args.ref_size.split("x"))
    status = 0
    with tempfile.TemporaryDirectory(prefix="dyntex-device-check-") as tmp:
        tmp = Path(tmp)
        if args.step in ("all", "devices"):
            print("== OpenCL devices\n" + list_devices_text(), flush=True)
        cpu = find_device("cpu")
        gpu = find_device("gpu")
        force = False
        if args.target in ("auto", "gpu"):
            target = gpu
            if target is None:
                if args.target == "gpu":
                    print("no GPU device found", file=sys.stderr)
                    return 1
                target, force = cpu, True
                print("no GPU device: running the GPU steps on the CPU device with the GPU work layout "
                      "forced (a pixel per work item)", flush=True)
        elif args.target == "cpu-gpu-layout":
            target, force = cpu, True
        else:
            target = args.target
        ref_frames = np.array([f for f in REF_FRAMES], np.int64)

        if args.step == "reference":
            if cpu is None:
                print("no CPU (PoCL) device to render the reference on", file=sys.stderr)
                return 1
            scene = demo_scene(tmp / "ref", args.ref_skeletons, ref_size)
            ref = render_reference(make_runtime(cpu), scene, ref_frames)
            ref["float"] = ref["float"].astype(np.float16)   # half the bytes to carry; error <= 2^-12 << 1/255
            out = Path(args.reference)
            out.parent.mkdir(parents=True, exist_ok=True)
            part = out.with_name(out.name + ".partial.npz")
            np.savez_compressed(part, **ref)
            part.replace(out)
            print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB)")
            return 0

        if args.step in ("all", "compare"):
            print(f"== reference frames: {args.ref_skeletons} skeletons {args.ref_size}, PoCL vs "
                  f"{make_runtime(target).description}{' (GPU layout forced)' if force else ''}", flush=True)
            scene = demo_scene(tmp / "ref", args.ref_skeletons, ref_size)
            if cpu is not None:
                ref = render_reference(make_runtime(cpu), scene, ref_frames)
                print(f"PoCL reference rendered here: {make_runtime(cpu).description}, tile layout")
            elif Path(args.reference).is_file():
                ref = dict(np.load(args.reference))
                print(f"no CPU device here: PoCL reference read from {args.reference}")
            else:
                ref = None
                print(f"skipped: no CPU (PoCL) device here and no reference file {args.reference} "
                      "(make one with 'python3 bench/device_check.py reference' where PoCL is)")
            if ref is not None:
                got = render_reference(make_runtime(target), scene, ref_frames, force)
                ok, text = compare(ref, got)
                print(text, flush=True)
                status = status or (0 if ok else 1)

        if args.step in ("all", "bench"):
            rt = make_runtime(target)
            rows = []
            for size in (tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")):
                for n in (int(v) for v in args.skeletons.split(",")):
                    folder = tmp / f"bench-{n}-{size[0]}x{size[1]}"
                    folder.mkdir()
                    raster_s, tris = time_raster(rt, folder, n, size, args.frames, args.repeats, force)
                    scene = demo_scene(folder / "scene", n, size)
                    renderer = make_renderer(rt, scene, force)
                    rates = time_batch(renderer, scene.path, folder, args.frames, args.repeats, target)
                    rows.append((f"{n:,} skeletons, {size[0]}x{size[1]}", tris, raster_s, rates))
                    r = rows[-1]
                    print(f"  {r[0]}: raster {raster_s * 1e3:.2f} ms/frame, render-only 8-bit "
                          f"{rates['render8']:.1f} frames/s", flush=True)
                    del renderer
            print(f"\n== benchmarks on {rt.description}{' (GPU layout forced)' if force else ''}; "
                  f"median of {args.repeats} runs of {args.frames} frames")
            print("| case | triangles | raster ms/frame (8-bit, to host) | raster frames/s | render-only 8-bit "
                  "frames/s | render-only half frames/s | TIFF none frames/s | EXR half piz frames/s |")
            print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
            for name, tris, raster_s, rates in rows:
                print(f"| {name} | {tris / 1e3:.1f}k | {raster_s * 1e3:.2f} | {1 / raster_s:.1f} | "
                      f"{rates['render8']:.1f} | {rates['renderh']:.1f} | {rates['tif']:.1f} | {rates['exr']:.1f} |")
    return status


if __name__ == "__main__":
    sys.exit(main())
