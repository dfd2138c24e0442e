"""Scene loading speed: ``load_scene`` of a demo scene with its skeletons in TOML tables or in skeleton files.

User scenario: the cold start of a render: the scene file read, decoded and validated, image headers
read, before any prepared rig exists. The same demo (``write_demo``, same seed, so the same images and
skeletons) is written twice: its skeletons spelled out as ``[[layers.skeletons]]`` tables (decoded by
rtoml) and in one ``.npz`` skeleton file per layer. Both are loaded in the same process, alternating
run for run, so that both see the same machine (other processes on a shared machine move both);
``rtoml.loads`` of the TOML text alone is timed in the same rounds, for scale. With ``--baseline REV``
the ``dyntex_cl/scene/parse.py`` of that git revision (loaded from git beside the current one, with
the current package's other modules) loads the TOML scene too. Every run's skeletons are compared
with the TOML scene's (every field but the key path, which names the file in a skeleton file's case).

    python bench/bench_parse.py [--skeletons 1000,20000] [--size 1280x720] [--repeats 9] [--baseline REV]

The demo folders are made once under ``--dir`` (default ``/tmp/bench_parse``). Each line: skeletons,
implementation, median wall seconds over the repeats (and min..max), the ratio of the TOML scene's
median to that line's, and the same for the CPU seconds of the process (``time.process_time``), which
other processes on the machine move less.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load_baseline(rev: str):
    """The ``load_scene`` of ``rev``'s parse.py, loaded from git as module ``dyntex_cl.scene._parse_baseline``."""
    text = subprocess.run(["git", "show", f"{rev}:dyntex_cl/scene/parse.py"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout
    spec = importlib.util.spec_from_loader("dyntex_cl.scene._parse_baseline", loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "dyntex_cl.scene"
    sys.modules[spec.name] = mod
    exec(compile(text, f"{rev[:7]}:dyntex_cl/scene/parse.py", "exec"), mod.__dict__)
    return mod.load_scene


def ensure_demo(folder: Path, n: int, size, files: bool) -> Path:
    scene = folder / "scene.toml"
    if not scene.exists():
        from dyntex_cl.demo.painter import write_demo

        write_demo(folder, skeletons=n, size=size, skeleton_files=files)
    return scene


def skeletons_of(scene) -> list:
    return [dataclasses.replace(s, key="") for s in scene.skeletons]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--skeletons", default="1000,20000")
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--baseline", default=None, help="git revision whose parse.py also loads the TOML scene")
    ap.add_argument("--dir", default="/tmp/bench_parse")
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))

    import rtoml

    from dyntex_cl.scene.parse import load_scene

    old = load_baseline(args.baseline) if args.baseline else None
    print(f"{args.repeats} rounds, alternating" + (f"; baseline {args.baseline[:7]}" if old else ""))
    print(f"{'skeletons':>9} {'code':<30} {'wall s (median)':>15} {'min..max':>15} {'TOML / this':>11} "
          f"{'CPU s (median)':>14} {'TOML / this':>11}  same")
    for n in (int(v) for v in args.skeletons.split(",")):
        toml_path = ensure_demo(Path(args.dir) / f"d{n}-toml", n, size, False)
        npz_path = ensure_demo(Path(args.dir) / f"d{n}-npz", n, size, True)
        text = toml_path.read_text(encoding="utf-8")
        impls = {"TOML tables (rtoml)": lambda: load_scene(toml_path),
                 "skeleton files (.npz)": lambda: load_scene(npz_path),
                 "rtoml.loads of the TOML alone": lambda: rtoml.loads(text)}
        if old is not None:
            impls[f"TOML tables, {args.baseline[:7]}"] = lambda: old(toml_path)
        ref = skeletons_of(load_scene(toml_path))
        ref_repr = repr(ref)
        load_scene(npz_path)                               # warm-up: imports, caches
        wall = {k: [] for k in impls}
        cpu = {k: [] for k in impls}
        same = {k: True for k in impls}
        for _ in range(args.repeats):
            for name, fn in impls.items():
                t, c = time.perf_counter(), time.process_time()
                out = fn()
                wall[name].append(time.perf_counter() - t)
                cpu[name].append(time.process_time() - c)
                if not name.startswith("rtoml"):
                    got = skeletons_of(out)
                    same[name] &= got == ref and repr(got) == ref_repr
        base = statistics.median(wall["TOML tables (rtoml)"])
        cbase = statistics.median(cpu["TOML tables (rtoml)"])
        for name in impls:
            med, cmed = statistics.median(wall[name]), statistics.median(cpu[name])
            flag = "" if name.startswith("rtoml") else "yes" if same[name] else "NO"
            print(f"{n:>9} {name:<30} {med:>15.3f} {min(wall[name]):>7.3f}..{max(wall[name]):<7.3f} "
                  f"{base / med:>11.2f} {cmed:>14.3f} {cbase / cmed:>11.2f}  {flag}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
