"""The frame writer alone, A/B against another checkout: 60 pre-rendered 8-bit 1280x720 frames written as
uncompressed TIFF through ``FrameWriter`` (encoding threads, durability, renames), wall and CPU ms a frame.

User scenario: the writing half of ``dyntex render -o f.####.tif --tiff-compression none``, without the
render, so the writer's own cost is seen on a loaded machine. Processes of the two checkouts alternate.

    python bench/bench_writer_ab.py --against /tmp/base [--pairs 5] [--scene DEMO/scene.toml]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def child(frames_npy: str, out: str, n: int) -> None:
    import numpy as np

    from dyntex_cl.io.writer import FrameWriter

    class Quiet:
        def saved(self, path):
            pass

    frames = np.load(frames_npy)
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out)
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    w = FrameWriter(progress=Quiet())
    for i in range(n):
        w.submit(f"{out}/f.{i:04d}.tif", frames[i % len(frames)], unassociated=True, options={"compression": "none"})
    w.close()
    t, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    print(f"{1e3 * t / n:.2f} {1e3 * cpu / n:.2f}")
    shutil.rmtree(out, ignore_errors=True)


def run(checkout: Path, frames_npy: str, out: str, n: int) -> tuple:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    text = subprocess.run([sys.executable, "-P", __file__, "--child", frames_npy, out, str(n)], env=env,
                          capture_output=True, text=True, check=True).stdout.split()
    return float(text[0]), float(text[1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", type=Path, required=False)
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--scene", help="scene.toml (default: the 1,000-skeleton demo at 1280x720, cached)")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], args.child[1], int(args.child[2]))
        return
    import numpy as np

    sys.path.insert(0, str(HERE))
    from dyntex_cl import Renderer, Runtime, load_scene
    from dyntex_cl.bench.timing import demo_scene

    scene = args.scene or demo_scene(1000, 1280, 720)
    work = Path(tempfile.mkdtemp(prefix="dyntex-writer-ab-"))
    try:
        r = Renderer(Runtime.get(None), load_scene(scene))
        npy = str(work / "frames.npy")
        np.save(npy, np.stack([np.asarray(a) for a in r.render(list(range(8)), "srgb8")]))
        print("| pair | this wall ms | this CPU ms |" + (" other wall ms | other CPU ms |" if args.against else ""))
        print("| ---: | ---: | ---: |" + (" ---: | ---: |" if args.against else ""))
        for k in range(args.pairs):
            other = run(args.against.resolve(), npy, str(work / "o"), args.frames) if args.against else None
            this = run(HERE, npy, str(work / "t"), args.frames)
            print(f"| {k + 1} | {this[0]:.1f} | {this[1]:.1f} |" + (f" {other[0]:.1f} | {other[1]:.1f} |" if other else ""),
                  flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
