"""What the compositing passes and true motion blur cost, and how exact the blur's sub-frame motion is.

User scenario: a farm renders the demo to EXR for compositing and asks for passes
(``--passes layers,cryptomatte,motion``) and motion blur (``--motion-blur 0.5``). This prints, in one
process on one device:

1. per case (beauty alone, each pass, all three, motion blur with N samples): render ms per frame
   (median of ``--repeats``, frames rendered by ``Renderer.render`` into what the writer takes), its
   ratio to the beauty alone, and the bytes and single-thread encode ms of one EXR frame (zip, half;
   float32 where Cryptomatte is asked for);
2. the sub-frame motion's error: the cubic Lagrange interpolant the blur uses (``dynamics.subframe``)
   against the band-limited (trigonometric) interpolant of the whole periodic loop, in posed pixels,
   beside the largest motion per frame;
3. stepping: the largest screen motion (the motion pass, px / frame), the samples a shutter needs
   for one pixel or less between samples, and the 8-bit difference of blur(N) from blur(64).

    python bench/bench_passes.py [--skeletons 120] [--size 1280x720] [--frames 4] [--repeats 3] [--shutter 0.5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _render_ms(r, frames, repeats: int) -> tuple:
    """(median ms per frame, the frames of the last run) of ``r.render(frames, "half")``."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = r.render(frames, "half")
        times.append((time.perf_counter() - t0) * 1e3 / len(frames))
    return statistics.median(times), out


def _encode(frame) -> tuple:
    """(bytes, ms) of one frame encoded as the writer does (zip EXR)."""
    from dyntex_cl.io.exr_passes import PassFrame
    from dyntex_cl.io.images import encode_image

    t0 = time.perf_counter()
    data = frame.encode({"compression": "zip"}) if isinstance(frame, PassFrame) else \
        encode_image(frame, ".exr", unassociated=False, options={"compression": "zip"})
    return len(data), (time.perf_counter() - t0) * 1e3


def _interpolation_error(r, offsets=(0.25, 0.5)) -> tuple:
    """(max px error of the cubic sub-frame pose against the trigonometric one, max px motion a frame)."""
    from dyntex_cl.device.arrays import to_device
    from dyntex_cl.dynamics.subframe import modal_at

    F = r.motion.loop_frames
    q = r.motion.modal(np.arange(F)).astype(np.float64)               # (F, S, R)
    spec = np.fft.rfft(q, axis=0)
    k = np.arange(spec.shape[0])
    pts0 = r.poser.points(r.motion, np.arange(F))
    step = np.abs(np.roll(pts0, -1, 0) - pts0).max()
    worst = 0.0
    for s in offsets:
        shift = np.exp(2j * np.pi * k * s / F)[:, None, None]
        if F % 2 == 0:
            shift[-1] = np.cos(np.pi * s)      # the Nyquist term of a real signal: its real part
        trig = np.fft.irfft(spec * shift, n=F, axis=0).astype(np.float32)
        frames = np.arange(F)
        a, _ = r.poser.pose(modal_at(r.motion, frames, s), frames)
        b, _ = r.poser.pose(to_device(r.runtime, trig, np.float32), frames)
        worst = max(worst, float(np.abs(a.get() - b.get()).max()))
    return worst, float(step)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--skeletons", type=int, default=120)
    p.add_argument("--size", default="1280x720")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--shutter", type=float, default=0.5)
    args = p.parse_args(argv)
    from dyntex_cl.demo.painter import write_demo
    from dyntex_cl.device.runtime import Runtime
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    w, h = (int(v) for v in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        scene = load_scene(write_demo(Path(tmp) / "scene", skeletons=args.skeletons, size=(w, h), seed=1))
        rt = Runtime.get()
        r = Renderer(rt, scene)
        frames = np.arange(1, 1 + args.frames)
        r.render(frames[:1], "half")                             # build the kernels before timing
        print(f"device: {rt.description}; demo {args.skeletons} skeletons {w}x{h}, {len(scene.layers)} layers; "
              f"{args.frames} frames, median of {args.repeats}")
        cases = [("beauty alone", (), 0.0, 1), ("layers", ("layers",), 0.0, 1),
                 ("cryptomatte", ("cryptomatte",), 0.0, 1), ("motion", ("motion",), 0.0, 1),
                 ("all three", ("layers", "cryptomatte", "motion"), 0.0, 1)]
        cases += [(f"blur {args.shutter} N={n}", (), args.shutter, n) for n in (4, 8, 16)]
        cases += [(f"all three + blur N=8", ("layers", "cryptomatte", "motion"), args.shutter, 8)]
        print(f"{'case':<28}{'ms/frame':>10}{'x beauty':>10}{'MB/frame':>10}{'x beauty':>10}{'encode ms':>11}")
        base_ms = base_b = None
        for name, passes, shutter, n in cases:
            r.set_output(passes, shutter, n)
            r.render(frames[:1], "half")                         # this case's kernels built
            ms, out = _render_ms(r, frames, args.repeats)
            nbytes, enc_ms = _encode(out[0])
            base_ms, base_b = (ms, nbytes) if base_ms is None else (base_ms, base_b)
            print(f"{name:<28}{ms:>10.1f}{ms / base_ms:>10.2f}{nbytes / 1e6:>10.2f}{nbytes / base_b:>10.2f}"
                  f"{enc_ms:>11.1f}")
        r.set_output(())
        err, step = _interpolation_error(r)
        print(f"\nsub-frame pose, cubic against trigonometric interpolation: max {err:.4f} px "
              f"(largest vertex motion a frame: {step:.2f} px)")
        r.set_output(("motion",))
        mv = np.stack([f.planes()[2][..., -4:-2] for f in r.render(frames, "half")])
        vmax = float(np.hypot(mv[..., 0], mv[..., 1]).max())
        need = int(np.ceil(args.shutter * vmax))
        print(f"largest screen motion {vmax:.2f} px/frame: shutter {args.shutter} needs N >= {need} for <= 1 px "
              "between samples")
        r.set_output((), args.shutter, 64)
        ref = np.stack(r.render(frames, "srgb8")).astype(int)
        for n in (4, 8, 16, 32):
            r.set_output((), args.shutter, n)
            d = np.abs(np.stack(r.render(frames, "srgb8")).astype(int) - ref)
            print(f"blur N={n:<3} against N=64: max {d.max():3d} codes, pixels off by > 2 codes: "
                  f"{(d.max(-1) > 2).mean() * 100:.3f}%")


if __name__ == "__main__":
    main()
