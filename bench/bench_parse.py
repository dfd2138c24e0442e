"""Scene loading speed: ``load_scene`` on the 1,000- and 20,000-skeleton demos, against the old parser.

User scenario: the cold start of a render (issue 11): the scene file read, decoded and validated,
image headers read. The baseline is ``dyntex_cl/scene/parse.py`` at git revision ``--baseline``
(default: main before the parser work), loaded from git as a module beside the current one (it
imports the current package's model, sources and readers, which that work did not change) and timed
in the same process, alternating with the current code run for run, so that both see the same
machine (other processes on a shared machine move both). ``rtoml.loads`` of the whole text is timed
in the same rounds, for scale. Every run's Scene is compared with the baseline's: equal (``==``) and
the same ``repr`` (which tells -0.0 from 0.0 and an int from a float).

    python bench/bench_parse.py [--scenes /tmp/d1k/scene.toml,/tmp/d20k/scene.toml] [--repeats 9]
                                [--baseline REV]

A missing demo scene is made first (``dyntex demo DIR --skeletons N [--size WxH]``, N and the size
from the folder name ``d1k`` / ``d20k``). Each line: scene, implementation, median wall seconds over
the repeats (and min..max), and the ratio ``baseline / current`` of the medians.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_BASELINE = "e4864b957ca8973f1f0b0024c4a663bde8769568"   # main before the parser work
DEMOS = {"d1k": ["--skeletons", "1000"], "d20k": ["--skeletons", "20000", "--size", "1920x1080"]}


def load_baseline(rev: str):
    """The baseline's ``load_scene``: its parse.py from git, as module ``dyntex_cl.scene._parse_baseline``."""
    text = subprocess.run(["git", "show", f"{rev}:dyntex_cl/scene/parse.py"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout
    spec = importlib.util.spec_from_loader("dyntex_cl.scene._parse_baseline", loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "dyntex_cl.scene"
    sys.modules[spec.name] = mod
    exec(compile(text, f"{rev[:7]}:dyntex_cl/scene/parse.py", "exec"), mod.__dict__)
    return mod.load_scene


def ensure_demo(scene_path: Path) -> None:
    if scene_path.exists():
        return
    args = DEMOS.get(scene_path.parent.name)
    if args is None:
        raise SystemExit(f"{scene_path} is missing (and is not a demo folder this script knows)")
    subprocess.run([sys.executable, "-m", "dyntex_cl", "demo", str(scene_path.parent), *args], check=True,
                   stdout=subprocess.DEVNULL)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="/tmp/d1k/scene.toml,/tmp/d20k/scene.toml")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision")
    args = ap.parse_args()

    import rtoml

    from dyntex_cl.scene.parse import load_scene

    old = load_baseline(args.baseline)
    print(f"baseline {args.baseline[:7]}; {args.repeats} rounds, alternating")
    print(f"{'scene':<16} {'code':<12} {'wall s (median)':>15} {'min..max':>15} {'ratio':>6}  same scene")
    for path in args.scenes.split(","):
        path = Path(path)
        ensure_demo(path)
        text = path.read_text(encoding="utf-8")
        impls = {"baseline": lambda: old(path), "current": lambda: load_scene(path),
                 "rtoml.loads": lambda: rtoml.loads(text)}
        ref = old(path)
        load_scene(path)                                   # warm-up: imports, caches
        wall = {k: [] for k in impls}
        same = True
        for _ in range(args.repeats):
            for name, fn in impls.items():
                t = time.perf_counter()
                out = fn()
                wall[name].append(time.perf_counter() - t)
                if name != "rtoml.loads":
                    same &= out == ref and repr(out) == repr(ref)
        cur = statistics.median(wall["current"])
        label = f"{path.parent.name} ({len(ref.skeletons)} sk)"
        for name in impls:
            med = statistics.median(wall[name])
            print(f"{label:<16} {name:<12} {med:>15.3f} {min(wall[name]):>7.3f}..{max(wall[name]):<7.3f} "
                  f"{med / cur:>6.2f}  {'' if name == 'rtoml.loads' else 'yes' if same else 'NO'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
