"""What each output format costs: encode ms per frame, file size, and the end-to-end rate beside render-only.

User scenario: a farm task writes a chunk of the 1,000-skeleton demo at 1280x720 and picks its
output format. For each format and encoder this prints the single-thread encode time per frame
(``dyntex_cl.io.images.encode_image``, the call every frame write makes: fpng or OpenImageIO,
checks included), the mean file size, and the end-to-end frames/s of ``dyntex render`` (render,
encoder pool, verified writes) as a fraction of the render-only rate measured in the same run.

    python bench/bench_encode.py [--skeletons 1000] [--size 1280x720] [--frames 48] [--repeats 3]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

# (format, encoder as the table names it, CLI options of `dyntex render`)
CASES = [
    ("png", "fpng (default)", []),
    ("png", "OpenImageIO zlib level 1", ["--png-level", "1"]),
    ("png", "OpenImageIO zlib level 3", ["--png-level", "3"]),
    ("png", "OpenImageIO zlib level 6", ["--png-level", "6"]),
    ("tif", "OpenImageIO lzw (default)", []),
    ("tif", "OpenImageIO none", ["--tiff-compression", "none"]),
    ("exr", "OpenImageIO half, zip (default)", []),
    ("exr", "OpenImageIO half, piz", ["--exr-compression", "piz"]),
    ("exr", "OpenImageIO half, none", ["--exr-compression", "none"]),
    ("exr", "OpenImageIO float, zip", ["--exr-float"]),
    ("jpg", "OpenImageIO quality 95 (default)", []),
]


def _job(scene_path, out_dir: Path, ext: str, options: list, frames: int):
    """The RenderJob and parsed arguments ``dyntex render`` would run for one case."""
    from dyntex_cl.cli import build_parser
    from dyntex_cl.commands.render import plan_render
    from dyntex_cl.scene.parse import load_scene

    args = build_parser().parse_args(["render", str(scene_path), "-o", str(out_dir / f"f.####.{ext}"),
                                      "--frames", f"0-{frames - 1}", "--quiet", "--no-cache", *options])
    return args, plan_render(load_scene(scene_path), args)


def _encode_ms(renderer, job, frames: int) -> tuple:
    """(median ms to encode one frame on one thread, mean MB) over ``frames`` rendered frames."""
    from dyntex_cl.io.images import encode_image

    ext = Path(job.pattern).suffix
    unassociated = job.encoding == "srgb8"
    images = []
    for i in range(0, frames, 8):
        images.extend(renderer.render(np.arange(i, min(i + 8, frames)), job.encoding))
    times, sizes = [], []
    for img in images:
        if ext == ".jpg":
            img = img[..., :3]          # as write_frame_file does: JPEG has no alpha
        t0 = time.perf_counter()
        data = encode_image(img, ext, unassociated=unassociated, options=job.options)
        times.append(time.perf_counter() - t0)
        sizes.append(len(data))
    return statistics.median(times) * 1e3, statistics.fmean(sizes) / 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skeletons", type=int, default=1000)
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--frames", type=int, default=48, help="frames per end-to-end run [48]")
    ap.add_argument("--encode-frames", type=int, default=16, help="frames timed per encoder [16]")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default=None)
    args = ap.parse_args()

    import OpenImageIO as oiio

    from dyntex_cl.commands.render import render_command
    from dyntex_cl.demo.painter import write_demo
    from dyntex_cl.device.runtime import Runtime
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    oiio.attribute("threads", 1)        # as the encoder pool sets it: one core per encode
    w, h = map(int, args.size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="dyntex-bench-encode-"))
    try:
        scene_path = write_demo(tmp / "scene", skeletons=args.skeletons, size=(w, h), seed=1)
        rt = Runtime.get(args.device)
        renderer = Renderer(rt, load_scene(scene_path))
        batch = renderer.batch_size()

        def render_only(encoding):
            t0 = time.perf_counter()
            for i in range(0, args.frames, batch):
                renderer.render(np.arange(i, min(i + batch, args.frames)), encoding)
            return args.frames / (time.perf_counter() - t0)

        for encoding in ("srgb8", "half", "float"):
            render_only(encoding)       # warm-ups: kernel builds per encoding
        print(f"device: {rt.description}; demo {args.skeletons} skeletons {w}x{h}; end to end {args.frames} "
              f"frames per run, batch {batch}, median of {args.repeats}, each beside a render-only run of "
              f"the same frames just before it; encode: median of {args.encode_frames} frames, one thread")
        print("| format | encoder | encode ms/frame | MB/frame | render-only frames/s | end to end frames/s "
              "| vs render-only |")
        print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
        for ext, name, options in CASES:
            out = tmp / "out"
            cli_args, job = _job(scene_path, out, ext, options, args.frames)
            ms, mb = _encode_ms(renderer, job, args.encode_frames)
            bases, rates = [], []
            for _ in range(args.repeats):
                # the machine is shared: each end-to-end run is compared with a render-only run next to it
                bases.append(render_only(job.encoding))
                t0 = time.perf_counter()
                render_command(scene_path, cli_args, renderer=renderer)
                rates.append(args.frames / (time.perf_counter() - t0))
                shutil.rmtree(out)
            ratio = statistics.median(r / b for r, b in zip(rates, bases))
            print(f"| {ext} | {name} | {ms:.1f} | {mb:.2f} | {statistics.median(bases):.1f} | "
                  f"{statistics.median(rates):.1f} | {ratio:.2f} |", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
