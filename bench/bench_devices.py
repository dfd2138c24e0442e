"""Render rate and frames of every usable CPU implementation, in one process, alternating.

User scenario: a render job on the procedural demo (``dyntex demo DIR --skeletons N --size WxH``) on a
CPU farm node that has more than one OpenCL implementation (PoCL, and Intel's CPU runtime from the
``[cpu]`` extra): which one should the default be, and do they give the same frames? Each timed run is
``Renderer.render`` of ``--frames`` frames to 8-bit frames in host memory, in the renderer's own batches
(as ``bench_peers.py`` times ours); the implementations take turns run by run (after a warm-up run each
that absorbs kernel builds), so a drift of the shared machine hits all of them. The table gives the
median ms per frame, its ratio to PoCL's median and the median of the ratios of runs taken back to back
(the steadier figure on a loaded machine), and the largest difference of frames 0 and F/2 against
PoCL's in 8-bit codes.

``--busy-cores N`` keeps N other processes spinning on the CPU while it times: a render that shares
the CPU, as ``dyntex preview``'s does with the browser playing the loop.

    python bench/bench_devices.py [--cases 1000:1280x720,20000:1920x1080] [--frames 16] [--repeats 5]
                                  [--busy-cores N]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

POCL = "Portable Computing Language"


def cpu_model() -> str:
    """'MODEL NAME (family F, model M), N logical CPUs' from /proc/cpuinfo."""
    import os

    info = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        return platform.processor() or "unknown CPU"
    flags = info.get("flags", "").split()
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
    return (f"{info.get('model name', '?')} (family {info.get('cpu family', '?')}, model {info.get('model', '?')}, "
            f"{isa}), {os.cpu_count()} logical CPUs")


def usable_cpus():
    """(spec 'P:D', Runtime) of every usable CPU device, PoCL's first."""
    import pyopencl as cl

    from dyntex_cl.device.runtime import Runtime, list_devices, probe

    out = []
    for ip, idev, plat, dev in list_devices():
        if dev.type & cl.device_type.CPU and probe(plat, dev).usable:
            out.append((f"{ip}:{idev}", Runtime(f"{ip}:{idev}")))
    return sorted(out, key=lambda e: e[1].platform.name.strip() != POCL)


def run_case(runtimes, scene_path: Path, frames: int, repeats: int):
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    scene = load_scene(scene_path)
    renderers = [Renderer(rt, scene) for _, rt in runtimes]
    times = [[] for _ in renderers]
    half = max(1, int(round(scene.period_s * scene.fps)) // 2)
    firsts = [np.concatenate([r.render(np.array([0, half]), "srgb8")]) for r in renderers]  # warm-up: builds
    for rep in range(repeats):
        for k, r in enumerate(renderers):
            batch = r.batch_size()
            t0 = time.perf_counter()
            for i in range(0, frames, batch):
                r.render(np.arange(i, min(i + batch, frames)), "srgb8")
            times[k].append((time.perf_counter() - t0) / frames)
    ref = firsts[0].astype(np.int16)
    rows = []
    for k, (spec, rt) in enumerate(runtimes):
        d = np.abs(firsts[k].astype(np.int16) - ref)
        pair = statistics.median(t / t0 for t, t0 in zip(times[k], times[0]))   # runs back to back
        rows.append(dict(spec=spec, impl=f"{rt.short_implementation} ({spec})", ms=statistics.median(times[k]) * 1e3,
                         pair=pair,
                         runs=[round(t * 1e3, 1) for t in times[k]], maxd=int(d.max()),
                         differing=int(np.count_nonzero(d.max(axis=-1)))))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="1000:1280x720,20000:1920x1080", help="SKELETONS:WxH,...")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--busy-cores", type=int, default=0, help="processes kept spinning while it times [0]")
    args = ap.parse_args()
    from dyntex_cl.demo.painter import write_demo

    runtimes = usable_cpus()
    if not runtimes or runtimes[0][1].platform.name.strip() != POCL:
        sys.exit("bench_devices: needs a usable PoCL device (the reference)")
    print(f"CPU: {cpu_model()}")
    for spec, rt in runtimes:
        print(f"  {spec}: {rt.description} -- {rt.implementation}, tunables {rt.tunables}")
    busy = f", {args.busy_cores} other process(es) spinning on the CPU meanwhile" if args.busy_cores else ""
    print(f"\nms per frame, median of {args.repeats} alternating runs of {args.frames} frames (8-bit, readback "
          f"included{busy}); max |d| in 8-bit codes of frames 0 and F/2 against PoCL's\n")
    print("| case | implementation | ms per frame | / PoCL (medians) | / PoCL (median of run pairs) | runs (ms) "
          "| max abs diff | pixels differing |")
    print("| --- | --- | ---: | ---: | ---: | --- | ---: | ---: |")
    with tempfile.TemporaryDirectory(prefix="dyntex-devbench") as tmp:
        for case in args.cases.split(","):
            n, size = case.split(":")
            w, h = map(int, size.lower().split("x"))
            scene = write_demo(Path(tmp) / case.replace(":", "_"), skeletons=int(n), size=(w, h), seed=1)
            spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy_cores)]
            try:
                rows = run_case(runtimes, scene, args.frames, args.repeats)
            finally:
                for sp in spinners:
                    sp.kill()
                    sp.wait()
            for r in rows:
                print(f"| {n} at {w}x{h} | {r['impl']} | {r['ms']:.1f} | {r['ms'] / rows[0]['ms']:.2f} | "
                      f"{r['pair']:.2f} | {r['runs']} | {r['maxd']} | {r['differing']} |", flush=True)


if __name__ == "__main__":
    main()
