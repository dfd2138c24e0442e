"""Mesh building speed: ``build_meshes`` on the 1,000- and 20,000-skeleton demos, against the old code.

User scenario: the cold start of a render. Everything ``build_meshes(scene, rig, textures)``
does is timed: visible texels, grids, sprites (labels and k-d trees), skeleton ownership and blend
weights, and the bisection that puts every binding in its skeleton's frame. The inputs (scene, rig,
layer textures) are loaded once per scene, as ``pipeline.prepare`` loads them, and are not timed.

The baseline is the implementation at git revision ``--baseline`` (default: the commit before the
mesh-building work), loaded from git into a private package beside the current one, and timed in
the same process, alternating with the current code run for run, so that both see the same machine
(other processes on a shared machine move both). Every run's meshes are hashed (every array and
field of every LayerMesh); the table says whether the two implementations' hashes agree, which is
the proof that the speed-up changed no output bit.

    python bench/bench_mesh.py [--scenes /tmp/d1k/scene.toml,/tmp/d20k/scene.toml] [--repeats 5]
                               [--baseline REV | --baseline none]

A missing demo scene is made first (``dyntex demo DIR --skeletons N [--size WxH]``, N and the size
from the folder name ``d1k`` / ``d20k``). Each line: scene, implementation, median wall seconds over
the repeats (and min..max), median CPU seconds of the process (both threads), and the ratio
``baseline / current`` of the medians.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_BASELINE = "1d02242de9fb092b2109cbbac7057fef567f8256"   # main before the mesh-building work
BASELINE_FILES = ("color.py", "geometry.py", "mesh/meshes.py")
DEMOS = {"d1k": ["--skeletons", "1000"], "d20k": ["--skeletons", "20000", "--size", "1920x1080"]}


def mesh_digest(meshes) -> str:
    """sha256 over every field and array (dtype, shape and bytes) of every LayerMesh."""
    h = hashlib.sha256()
    for m in meshes:
        for f in ("layer_index", "offset", "cell_px", "margin_px"):
            h.update(repr(getattr(m, f)).encode())
        for f in ("triangles", "rest", "sprite", "skeleton", "segment", "along_px", "normal_px", "weight"):
            a = getattr(m, f)
            h.update(f"{f}{a.dtype}{a.shape}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def load_baseline(rev: str, folder: Path):
    """The baseline's ``build_meshes``: its meshes.py, color.py and geometry.py from git, as a package."""
    pkg = folder / "_dyntex_baseline"
    (pkg / "mesh").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "mesh" / "__init__.py").write_text("")
    for rel in BASELINE_FILES:
        text = subprocess.run(["git", "show", f"{rev}:dyntex_cl/{rel}"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout
        (pkg / rel).write_text(text)
    sys.path.insert(0, str(folder))
    return importlib.import_module("_dyntex_baseline.mesh.meshes").build_meshes


def inputs(scene_path: Path):
    """Scene, rig and textures as ``pipeline.prepare`` loads them (a missing demo is made first)."""
    from dyntex_cl.io.layered import read_layer
    from dyntex_cl.scene.parse import load_scene
    from dyntex_cl.scene.rig import build_rig

    if not scene_path.exists():
        args = DEMOS.get(scene_path.parent.name)
        if args is None:
            raise SystemExit(f"{scene_path} is missing (and is not a demo folder this script knows)")
        subprocess.run([sys.executable, "-m", "dyntex_cl", "demo", str(scene_path.parent), *args], check=True,
                       stdout=subprocess.DEVNULL)
    scene = load_scene(scene_path)
    rig = build_rig(scene)
    return scene, rig, [read_layer(layer.image, layer.subimage) for layer in scene.layers]


def timed(fn, *args):
    w, c = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, time.perf_counter() - w, time.process_time() - c


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="/tmp/d1k/scene.toml,/tmp/d20k/scene.toml")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision, or 'none'")
    args = ap.parse_args()

    from dyntex_cl.mesh.meshes import build_meshes

    impls = {"current": build_meshes}
    with tempfile.TemporaryDirectory(prefix="dyntex-bench-mesh") as tmp:
        if args.baseline != "none":
            impls = {"baseline": load_baseline(args.baseline, Path(tmp)), **impls}
        print(f"{'scene':<22} {'code':<9} {'wall s (median)':>15} {'min..max':>13} {'cpu s':>7} {'ratio':>6}  "
              f"same meshes")
        for path in args.scenes.split(","):
            scene, rig, textures = inputs(Path(path))
            for fn in impls.values():                      # warm-up: imports, first-touch allocations
                fn(scene, rig, textures)
            wall = {k: [] for k in impls}
            cpu = {k: [] for k in impls}
            digests = {k: set() for k in impls}
            for _ in range(args.repeats):
                for name, fn in impls.items():
                    meshes, w, c = timed(fn, scene, rig, textures)
                    wall[name].append(w)
                    cpu[name].append(c)
                    digests[name].add(mesh_digest(meshes))
            ref = statistics.median(wall["current"])
            same = len(set().union(*digests.values())) == 1
            label = f"{Path(path).parent.name} ({rig.count} sk)"
            for name in impls:
                med = statistics.median(wall[name])
                print(f"{label:<22} {name:<9} {med:>15.3f} {min(wall[name]):>6.2f}..{max(wall[name]):<6.2f} "
                      f"{statistics.median(cpu[name]):>7.2f} {med / ref:>6.2f}  {'yes' if same else 'NO'}",
                      flush=True)
            if not same:
                print(f"  digests differ: {digests}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
