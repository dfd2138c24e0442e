"""Render-only rate of a scene, optionally alternating with another checkout of dyntex-cl.

User scenario: a render job on the 20,000-skeleton demo (``dyntex demo DIR --skeletons 20000 --size
1920x1080``): ``Renderer.render`` of 16 frames to 8-bit frames in host memory in the renderer's own
batches, as ``bench_peers.py`` times ours (median of 3 runs after a warm-up run). With ``--against
DIR`` (a checkout, e.g. ``git worktree add /tmp/base 68a7332``) each pair of runs is one process of
that checkout and one of this one, alternating, so a drift of the shared machine hits both: compare
the ratio of each pair.

    python bench/bench_render_rate.py SCENE [--against DIR] [--pairs 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path


HERE = Path(__file__).resolve().parents[1]


def rate(scene: str, frames: int = 16, repeats: int = 3) -> float:
    """Median seconds per frame of ``Renderer.render`` (srgb8) over ``repeats`` runs after a warm-up."""
    from dyntex_cl.device.runtime import Runtime
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    from dyntex_cl.bench.timing import time_render

    renderer = Renderer(Runtime.get(None), load_scene(scene))
    return statistics.median(time_render(renderer, frames, repeats, "srgb8"))


def in_process(checkout: Path, scene: str) -> float:
    """``rate`` in a new process importing dyntex_cl from ``checkout``."""
    env = dict(os.environ, PYTHONPATH=str(checkout))
    out = subprocess.run([sys.executable, __file__, scene, "--child"], env=env, cwd=checkout,
                         capture_output=True, text=True, check=True).stdout
    return float(out.split()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", help="scene.toml (or a demo folder holding one)")
    ap.add_argument("--against", type=Path, help="another checkout to alternate with")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    scene = str(Path(args.scene) / "scene.toml") if Path(args.scene).is_dir() else args.scene
    if args.child:
        print(rate(scene))
        return
    print(f"{'run':>4s} {'this ms':>9s} {'fps':>6s}" + (f" {'other ms':>9s} {'fps':>6s} {'other/this':>10s}"
                                                        if args.against else ""))
    for k in range(args.pairs):
        other = in_process(args.against.resolve(), scene) if args.against else None
        this = in_process(HERE, scene)
        line = f"{k + 1:4d} {1e3 * this:9.1f} {1 / this:6.2f}"
        if other is not None:
            line += f" {1e3 * other:9.1f} {1 / other:6.2f} {other / this:10.2f}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
