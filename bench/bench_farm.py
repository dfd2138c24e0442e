"""Farm start-up: process start to first frame written, cold and warm, and OpenJD chunks against one process.

User scenario: on a render farm every chunk is a new process. This measures, as a farm runs it
(a fresh `dyntex` process each time):

* start-up, from just before the process is started to the modification time of its first (only)
  frame, for the 1,000-skeleton demo at 1280x720 and the 20,000-skeleton demo at 1920x1080;
  cold = an empty ``--cache`` folder (the prepared rig is made), warm = the same folder again
  (it is loaded). The OpenCL program caches are warm in both: a node that has rendered before.
  The stage breakdown is the ``--report`` JSON's ``stages``; "outside report" is the wall time
  before the report's clock starts (interpreter start, imports, scene load); "no stage" is the
  report's time outside its stages (the prepared rig made or loaded, the frame written);
* ``openjd run`` of farm/openjd/dyntex-render.yaml (its Prepare step, then 240 frames in 10 tasks
  of 24) against one process rendering the same 240 frames, both from an empty cache, in the
  same run.

    python bench/bench_farm.py [--repeats 3] [--openjd-repeats 1] [--big /tmp/d20k/scene.toml]

The demos are generated once (`dyntex demo`) into /tmp/dyntex-bench-farm-1k and -20k (the 20,000
one takes a while) and reused by later runs; ``--small`` / ``--big`` name other scenes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TEMPLATE = ROOT / "farm" / "openjd" / "dyntex-render.yaml"
FARM_TARGET = 1.1                                  # issue 27: 10 tasks x 24 within 1.1x of one process
TARGETS = {"1k": (0.6, 2.0), "20k": (2.5, 9.0)}     # warm, cold (half of the 4.0 s and ~18 s)


def _dyntex(command: str | None) -> list:
    """The command that starts dyntex as a farm would: the console script, else ``python -m``."""
    found = command or shutil.which("dyntex")
    if found and not command and f"{os.sep}shims{os.sep}" in found:
        # a pyenv shim runs bash and pyenv before Python: 0.3-0.7 s a process here, paid by every task
        real = subprocess.run(["pyenv", "which", "dyntex"], capture_output=True, text=True).stdout.strip()
        found = real or found
    return [found] if found else [sys.executable, "-m", "dyntex_cl"]


def _demo(folder: Path, skeletons: int, size: str, dyntex: list) -> Path:
    scene = folder / "scene.toml"
    if not scene.is_file():
        print(f"generating the {skeletons:,}-skeleton demo at {size} into {folder} (once)", flush=True)
        subprocess.run([*dyntex, "demo", str(folder), "--skeletons", str(skeletons), "--size", size, "--force"],
                       check=True, stdout=subprocess.DEVNULL)
    return scene


def _start_up(dyntex: list, scene: Path, cache: Path, work: Path) -> dict:
    """One process rendering frame 0: seconds from start to its frame's mtime, and its report."""
    out = work / "out"
    shutil.rmtree(out, ignore_errors=True)
    report = work / "report.json"
    frame = out / "f.0000.png"
    t0 = time.time()
    subprocess.run([*dyntex, "render", str(scene), "-o", str(out / "f.####.png"), "--frames", "0", "--quiet",
                    "--cache", str(cache), "--report", str(report)], check=True)
    first = os.stat(frame).st_mtime_ns / 1e9 - t0
    data = json.loads(report.read_text())
    return {"first_frame_s": first, "report_s": data["seconds_total"], "stages": data["stages"]}


def _median_runs(runs: list) -> dict:
    stages = {k: statistics.median(r["stages"].get(k, 0.0) for r in runs) for k in runs[0]["stages"]}
    first = statistics.median(r["first_frame_s"] for r in runs)
    report = statistics.median(r["report_s"] for r in runs)
    return {"first_frame_s": first, "report_s": report, "stages": stages}


def start_up(dyntex: list, scene: Path, repeats: int, work: Path) -> tuple:
    """(cold, warm) medians over ``repeats`` pairs: an empty cache folder, then the same one again."""
    cold, warm = [], []
    for r in range(repeats):
        cache = work / f"cache-{r}"
        shutil.rmtree(cache, ignore_errors=True)
        cold.append(_start_up(dyntex, scene, cache, work))
        warm.append(_start_up(dyntex, scene, cache, work))
        shutil.rmtree(cache, ignore_errors=True)
    return _median_runs(cold), _median_runs(warm)


def farm_run(dyntex: list, scene: Path, work: Path, frames: str, chunk: int) -> tuple:
    """(seconds of `openjd run` of the template, seconds of one process), same frames, both cold."""
    openjd = shutil.which("openjd")
    if openjd is None:
        raise SystemExit("openjd is not on PATH (pip install openjd-cli)")
    for name in ("ojd-out", "ojd-cache", "one-out", "one-cache"):
        shutil.rmtree(work / name, ignore_errors=True)
    params = [f"SceneFile={scene}", f"OutputPattern={work / 'ojd-out' / 'f.####.png'}", f"Frames={frames}",
              f"ChunkSize={chunk}", f"CacheDir={work / 'ojd-cache'}", f"DyntexCommand={' '.join(dyntex)}"]
    t0 = time.perf_counter()
    subprocess.run([openjd, "run", str(TEMPLATE), "--step", "Render", "--run-dependencies",
                    *[a for p in params for a in ("-p", p)]], check=True, stdout=subprocess.DEVNULL)
    ojd = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run([*dyntex, "render", str(scene), "-o", str(work / "one-out" / "f.####.png"), "--frames", frames,
                    "--quiet", "--cache", str(work / "one-cache")], check=True)
    one = time.perf_counter() - t0
    a = sorted(p.name for p in (work / "ojd-out").iterdir())
    b = sorted(p.name for p in (work / "one-out").iterdir())
    same = a == b and all((work / "ojd-out" / n).read_bytes() == (work / "one-out" / n).read_bytes() for n in a)
    return ojd, one, same, len(a)


def _stage_text(stages: dict) -> str:
    return ", ".join(f"{k.removesuffix('_s')} {v:.2f}" for k, v in stages.items() if v >= 0.005)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", type=Path, help="scene for the 1,000-skeleton case (default: generated)")
    ap.add_argument("--big", type=Path, help="scene for the 20,000-skeleton case (default: generated)")
    ap.add_argument("--skip-big", action="store_true", help="leave out the 20,000-skeleton case")
    ap.add_argument("--repeats", type=int, default=3, help="cold/warm pairs per scene [3]")
    ap.add_argument("--openjd-repeats", type=int, default=1, help="OpenJD/one-process pairs [1]")
    ap.add_argument("--frames", default="0-239")
    ap.add_argument("--chunk", type=int, default=24)
    ap.add_argument("--dyntex", help="dyntex command (default: the console script on PATH)")
    args = ap.parse_args()

    dyntex = _dyntex(args.dyntex)
    work = Path(tempfile.mkdtemp(prefix="dyntex-bench-farm-"))
    tmp = Path(tempfile.gettempdir())
    try:
        small = args.small or _demo(tmp / "dyntex-bench-farm-1k", 1000, "1280x720", dyntex)
        cases = [("1k", "1,000 skeletons, 1280x720", small)]
        if not args.skip_big:
            big = args.big or _demo(tmp / "dyntex-bench-farm-20k", 20000, "1920x1080", dyntex)
            cases.append(("20k", "20,000 skeletons, 1920x1080", big))
        rows = []
        for key, name, scene in cases:
            cold, warm = start_up(dyntex, scene, args.repeats, work)
            for label, res, target in (("cold", cold, TARGETS[key][1]), ("warm", warm, TARGETS[key][0])):
                unstaged = res["report_s"] - sum(res["stages"].values())
                rows.append((f"start-up {label}: {name}", res["first_frame_s"], target,
                             f"outside report {res['first_frame_s'] - res['report_s']:.2f}; in report, no "
                             f"stage (prepared rig made or loaded, frame written) {unstaged:.2f}; "
                             + _stage_text(res["stages"])))
        ojd, one, same = [], [], True
        for _ in range(args.openjd_repeats):
            o, s, ok, n = farm_run(dyntex, small, work, args.frames, args.chunk)
            ojd.append(o)
            one.append(s)
            same = same and ok
        ojd_s, one_s = statistics.median(ojd), statistics.median(one)
        print(f"dyntex: {' '.join(dyntex)}; medians of {args.repeats} cold/warm pairs and {args.openjd_repeats} "
              f"OpenJD/one-process pairs; {os.cpu_count()} cores")
        print("| case | seconds | target | ratio to target | breakdown (s) |")
        print("| --- | ---: | ---: | ---: | --- |")
        for case, s, target, text in rows:
            print(f"| {case} | {s:.2f} | <= {target:.1f} | {s / target:.2f} | {text} |")
        tasks = -(-n // args.chunk)
        print(f"| one process, frames {args.frames} | {one_s:.1f} | | | from an empty cache |")
        print(f"| openjd run, Prepare + {tasks} tasks of {args.chunk} | {ojd_s:.1f} | <= {FARM_TARGET * one_s:.1f} | "
              f"{ojd_s / (FARM_TARGET * one_s):.2f} | x{ojd_s / one_s:.2f} of one process (runs: "
              f"{', '.join(f'x{o / s:.2f}' for o, s in zip(ojd, one))}); files "
              f"{'byte-identical' if same else 'DIFFER'} |")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
