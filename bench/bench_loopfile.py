"""Loop files per format: encode time, file size and the seam measure, on the demo loop.

User scenario: someone writes the demo loop as a loop file to play on repeat (signage, a stream
background, an editor's overlay). For each format at its defaults this renders the loop once, encodes
it as ``dyntex render -o loop.EXT`` does (io/video.py), decodes it with imageio-ffmpeg and prints the
encode time, the file size and the seam measure: the mean absolute difference (8-bit RGB codes)
between consecutive decoded frames, the seam step being frame F-1 -> frame 0, against the ordinary
steps; and each frame's error against the lossless frames at frame 0 and frame F-1. ``--before`` adds
the inter-coded settings a plain encode uses (one keyframe at frame 0), to compare.

    python bench/bench_loopfile.py [--skeletons 120] [--size 1280x720] [--before]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

BEFORE = {  # a plain encode: one keyframe at frame 0, then predicted frames
    ".mp4 (x264 crf 18, one GOP)": ("libx264", ("-pix_fmt", "yuv420p", "-crf", "18", "-preset", "medium")),
    ".webm (VP9 crf 30, one GOP)": ("libvpx-vp9", ("-pix_fmt", "yuv420p", "-b:v", "0", "-crf", "30", "-row-mt", "1")),
}


def _decode(path: Path, alpha: bool) -> np.ndarray:
    import imageio_ffmpeg

    pix, c = ("rgba", 4) if alpha else ("rgb24", 3)
    gen = imageio_ffmpeg.read_frames(str(path), pix_fmt=pix, bpp=c)
    w, h = next(gen)["size"]
    return np.stack([np.frombuffer(b, np.uint8).reshape(h, w, c) for b in gen])


def _row(name, fmt, frames, fps, folder: Path) -> str:
    import imageio_ffmpeg

    from dyntex_cl.io.video import Ffmpeg, composite_on_black, seam_steps

    src = frames if fmt.alpha else composite_on_black(frames)
    ext = name.split()[0]
    out = folder / f"loop{ext}"
    t0 = time.perf_counter()
    enc = Ffmpeg(imageio_ffmpeg.get_ffmpeg_exe(), out, (frames.shape[2], frames.shape[1]), fps, fmt)
    for f in src:
        enc.send(np.ascontiguousarray(f), out)
    enc.finish(out)
    enc.kill()
    seconds = time.perf_counter() - t0
    dec = _decode(out, fmt.alpha)
    m = seam_steps(dec[..., :3], src[..., :3])
    o = m["ordinary"]
    return (f"| {name} | {seconds:.1f} | {out.stat().st_size / 1e6:.2f} | {m['seam']:.3f} | {np.median(o):.3f} / "
            f"{np.percentile(o, 95):.3f} / {o.max():.3f} | {m['seam'] / np.median(o):.2f} | "
            f"{m['error_first']:.3f} / {m['error_last']:.3f} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skeletons", type=int, default=120)
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--before", action="store_true", help="also the inter-coded settings of a plain encode")
    ap.add_argument("--device", default=None)
    args = ap.parse_args()

    from dyntex_cl.demo.painter import write_demo
    from dyntex_cl.device.runtime import Runtime
    from dyntex_cl.io.video import FORMATS, LoopFormat, seam_steps
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    w, h = map(int, args.size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="dyntex-bench-loopfile-"))
    try:
        scene = load_scene(write_demo(tmp / "scene", skeletons=args.skeletons, size=(w, h), seed=1))
        renderer = Renderer(Runtime.get(args.device), scene)
        F = scene.loop_frames
        frames = np.concatenate([np.stack(list(renderer.render(np.arange(i, min(i + 8, F)), "srgb8")))
                                 for i in range(0, F, 8)])
        lossless = seam_steps(frames[..., :3])
        print(f"device: {renderer.runtime.description}; demo {args.skeletons} skeletons {w}x{h}, {F} frames; "
              f"lossless loop: seam {lossless['seam']:.3f}, ordinary median {lossless['median']:.3f}, "
              f"max {lossless['max']:.3f}")
        print("| file | encode s | MB | seam step | ordinary steps: median / p95 / max | seam / median "
              "| error at frame 0 / F-1 |")
        print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
        cases = [(f"{ext} ({fmt.codec})", fmt) for ext, fmt in FORMATS.items()]
        if args.before:
            cases = [(name, LoopFormat(codec, params)) for name, (codec, params) in BEFORE.items()] + cases
        for name, fmt in cases:
            print(_row(name, fmt, frames, scene.fps, tmp), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
