"""Shared fixtures: small scenes written into a temporary folder, and the CLI as a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dyntex_cl.io.writer import write_image

POCL = "Portable Computing Language"


def _pin_suite_device() -> str | None:
    """The suite runs on PoCL (docs/DESIGN.md): ``PYOPENCL_CTX`` is set, for this process and the CLI
    subprocesses, to the first usable PoCL device (by platform name); ``DYNTEX_TEST_DEVICE`` names
    another device instead (any ``--device`` form). None: no usable PoCL, the default choice stands."""
    chosen = os.environ.get("DYNTEX_TEST_DEVICE", "").strip()
    if not chosen:
        from dyntex_cl.device.runtime import list_devices, probe
        from dyntex_cl.errors import DeviceError

        try:
            if any(p.name.strip() == POCL and probe(p, d).usable for _, _, p, d in list_devices()):
                chosen = POCL
        except DeviceError:
            return None
    if chosen:
        os.environ["PYOPENCL_CTX"] = chosen
    return chosen or None


SUITE_DEVICE = _pin_suite_device()


def paint_bar(width, height, x0, x1, y0, y1, rgb=(200, 120, 40)) -> np.ndarray:
    """uint8 straight sRGB RGBA image, transparent but for an opaque bar [x0,x1) x [y0,y1)."""
    img = np.zeros((height, width, 4), np.uint8)
    img[y0:y1, x0:x1, :3] = rgb
    img[y0:y1, x0:x1, 3] = 255
    return img


TINY_SCENE = """\
[scene]
width = {width}
height = {height}
fps = {fps}
period = {period}
background = [0.2, 0.3, 0.5, 1.0]
seed = 3

[wind]
speed = 200.0
direction = 0.0
turbulence = 0.4
gust_size = 100.0
strength = {strength}

[[layers]]
name = "back"
image = "back.png"

[[layers.skeletons]]
name = "stem-a"
points = [[20.5, 61], [20.5, 40], [20.5, 20], [20.5, 8]]
frequency = 1.2
amplitude = {amplitude}
damping_time = 0.8
lean = 2.0
modes = 3

[[layers]]
name = "front"
image = "front.png"
offset = [4, 0]

[[layers.skeletons]]
name = "stem-b"
points = [[52.5, 62], [52.5, 40], [52.5, 14]]
frequency = 0.9
amplitude = {amplitude}
damping_time = 1.2
modes = 2

[[layers.skeletons]]
name = "twig"
points = [[53, 29.5], [62, 25], [71, 20.5]]
frequency = 2.0
amplitude = 1.5
damping_time = 0.5
modes = 1
parent = "stem-b"
"""


def write_tiny_scene(folder: Path, *, width=96, height=64, fps=12, period=1.0, strength=1.0,
                     amplitude=3.0) -> Path:
    """A two-layer scene of three skeletons small enough to render in a fraction of a second."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    back = paint_bar(96, 64, 17, 24, 6, 62, (90, 160, 60))
    front = paint_bar(96, 64, 49, 56, 12, 63, (150, 110, 60))
    # a twig from the front stem, same sprite (it touches the stem)
    for x in range(52, 72):
        y = int(round(30 - (x - 52) * 0.5))
        front[y - 1:y + 2, x, :3] = (120, 170, 70)
        front[y - 1:y + 2, x, 3] = 255
    write_image(folder / "back.png", back, unassociated=True)
    write_image(folder / "front.png", front, unassociated=True)
    scene = folder / "scene.toml"
    scene.write_text(TINY_SCENE.format(width=width, height=height, fps=fps, period=period, strength=strength,
                                       amplitude=amplitude))
    return scene


def scene_of(width, height, layers, background=(0.0, 0.0, 0.0, 0.0)):
    """An in-memory Scene (no files): the one scene builder of the tests that hand images to the stages.

    ``layers``: list of ``(offset, [polyline, ...] in layer pixels[, [parent name or "", ...]])``; a layer
    may have no polyline. Skeletons get frequency 1 Hz, amplitude 1 px, damping 1 s, one mode.
    """
    from dyntex_cl.scene.model import Layer, Scene, Skeleton, Wind

    lay, skels = [], []
    for i, spec in enumerate(layers):
        offset, polys = spec[0], spec[1]
        parents = spec[2] if len(spec) > 2 else [""] * len(polys)
        mine = tuple(Skeleton(name=f"s{i}-{k}", points=tuple(map(tuple, np.asarray(p, float))), freq_hz=1.0,
                              amplitude_px=1.0, damping_time_s=1.0, lean_px=0.0, modes=1, parent=parents[k],
                              base_excitation=1.0, layer_index=i, key=f"layers[{i}].skeletons[{k}]")
                     for k, p in enumerate(polys))
        skels += mine
        lay.append(Layer(name=f"l{i}", image=Path(f"/nonexistent/l{i}.png"), subimage=None,
                         offset=(float(offset[0]), float(offset[1])), skeletons=mine, width=0, height=0,
                         key=f"layers[{i}]"))
    return Scene(path=Path("/nonexistent/scene.toml"), width=width, height=height, fps=24.0, period_s=1.0,
                 background=background, seed=1, wind=Wind(), layers=tuple(lay), skeletons=tuple(skels))


@pytest.fixture(scope="session", autouse=True)
def _private_prepared_rig_store(tmp_path_factory):
    """Every test's renders share one prepared-rig store in a temporary folder, never the user's."""
    old = os.environ.get("DYNTEX_CACHE")
    os.environ["DYNTEX_CACHE"] = str(tmp_path_factory.mktemp("rig-store"))
    yield
    if old is None:
        os.environ.pop("DYNTEX_CACHE", None)
    else:
        os.environ["DYNTEX_CACHE"] = old


@pytest.fixture
def tiny_scene(tmp_path) -> Path:
    return write_tiny_scene(tmp_path / "scene")


def run_cli(*args, cwd=None, timeout=300, env=None, check=False):
    """Run ``python -m dyntex_cl ARGS``; return the CompletedProcess (text)."""
    full_env = dict(os.environ)
    full_env.pop("CI", None) if env and env.get("CI") == "" else None
    if env:
        full_env.update(env)
    proc = subprocess.run([sys.executable, "-m", "dyntex_cl", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env=full_env)
    if check and proc.returncode != 0:
        raise AssertionError(f"dyntex {' '.join(map(str, args))} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc


def frames_of(folder: Path) -> dict:
    """Every frame file ``f.*`` of ``folder``, by name: its bytes."""
    return {p.name: p.read_bytes() for p in sorted(folder.glob("f.*"))}


@pytest.fixture
def server(tmp_path):
    """A detached ``dyntex serve`` on a socket in ``tmp_path``; stopped after the test."""
    sock = tmp_path / "s" / "dyntex.sock"
    sock.parent.mkdir()
    proc = run_cli("serve", "--socket", sock, "--detach", "--idle-timeout", "300")
    assert proc.returncode == 0 and "dyntex server on" in proc.stdout, proc.stderr
    yield sock
    run_cli("serve", "--socket", sock, "--stop")
