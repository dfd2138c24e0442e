"""A Dask farm under faults (issue 26): a cluster of separate scheduler and worker processes on
127.0.0.1, a worker killed by SIGKILL in the middle of its chunk (no frame lost, every frame whole and
equal to a local render, the dead worker's temporaries gone), and a scheduler killed mid-render (exit 1
with a clear message, the frames written so far whole, a rerun with --skip-existing completes them).

The chunk is held in the middle deterministically: the worker is stopped (SIGSTOP) as soon as the first
frame file of its chunk exists, with the rest of the chunk not yet written, then killed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli, write_tiny_scene

distributed = pytest.importorskip("distributed")

REPO = Path(__file__).resolve().parents[1]
FRAMES = 24                     # one loop: 2 s at 12 fps


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])   # this checkout
    env["DASK_DISTRIBUTED__WORKER__DAEMON"] = "False"
    return env


def _start_scheduler(folder: Path) -> tuple:
    sched_file = folder / "scheduler.json"
    log = open(folder / "scheduler.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                             "--port", "0", "--no-dashboard", "--scheduler-file", str(sched_file)],
                            stdout=log, stderr=subprocess.STDOUT, env=_env(), cwd=folder)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            address = json.loads(sched_file.read_text())["address"]
            return proc, address
        except (OSError, ValueError, KeyError):
            assert proc.poll() is None, (folder / "scheduler.log").read_text()
            time.sleep(0.1)
    raise AssertionError("the scheduler did not start in 60 s")


def _start_worker(folder: Path, address: str, name: str) -> subprocess.Popen:
    """One worker process, no nanny (the process we kill is the one that renders), one thread."""
    log = open(folder / f"{name}.log", "w")
    return subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--no-nanny",
                             "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard", "--name", name,
                             "--death-timeout", "60"],
                            stdout=log, stderr=subprocess.STDOUT, env=_env(), cwd=folder)


def _wait_for_workers(address: str, n: int, timeout: float = 90) -> None:
    with distributed.Client(address, timeout="30s") as c:
        c.wait_for_workers(n, timeout=timeout)


def _stop(*procs) -> None:
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill()
    for p in procs:
        if p is not None:
            p.wait(timeout=30)


def _pixels(path: Path) -> np.ndarray:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, f"{path} does not open as an image: {oiio.geterror()}"
    px = inp.read_image(oiio.UINT8)
    inp.close()
    return np.asarray(px)


def _frames(folder: Path) -> list:
    return sorted(p.name for p in folder.glob("f.*.png")) if folder.is_dir() else []


def _temporaries(folder: Path) -> list:
    return sorted(p.name for p in folder.glob(".*partial*")) if folder.is_dir() else []


def _render(scene, out: Path, address: str, chunk: int, *more) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "dyntex_cl", "render", str(scene), "-o", str(out / "f.####.png"),
                             "--dask", address, "--chunk", str(chunk), "--batch", "1", "--quiet", *more],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=REPO)


def _wait_for_a_frame(out: Path, watch: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not _frames(out):
        assert watch.poll() is None, "the render ended before a frame was written"
        assert time.monotonic() < deadline, "no frame was written"
        time.sleep(0.002)


@pytest.fixture
def farm_scene(tmp_path) -> Path:
    # frames large enough that a chunk of 24 takes a while: the first frame is seen well before the last
    return write_tiny_scene(tmp_path / "scene", width=640, height=480, fps=12, period=2.0)


@pytest.fixture
def local_frames(farm_scene, tmp_path) -> Path:
    local = tmp_path / "local"
    run_cli("render", farm_scene, "-o", local / "f.####.png", "--quiet", check=True)
    assert len(_frames(local)) == FRAMES
    return local


def _same_as_local(out: Path, local: Path) -> None:
    assert _frames(out) == _frames(local)
    for name in _frames(local):
        assert np.array_equal(_pixels(out / name), _pixels(local / name)), name


@pytest.mark.slow
def test_a_worker_killed_mid_chunk_loses_no_frame(farm_scene, local_frames, tmp_path):
    out = tmp_path / "dask"
    sched = a = b = render = None
    try:
        sched, address = _start_scheduler(tmp_path)
        a = _start_worker(tmp_path, address, "a")
        _wait_for_workers(address, 1)
        render = _render(farm_scene, out, address, FRAMES)        # one chunk: all of it on worker a
        _wait_for_a_frame(out, render)
        os.kill(a.pid, signal.SIGSTOP)                            # held mid-chunk ...
        held = _frames(out)
        assert 0 < len(held) < FRAMES, f"the chunk was not held in its middle: {len(held)} frames"
        os.kill(a.pid, signal.SIGKILL)                            # ... and killed there
        a.wait(timeout=30)
        b = _start_worker(tmp_path, address, "b")                 # the scheduler gives the chunk to b
        stdout, stderr = render.communicate(timeout=240)
        assert render.returncode == 0, stderr
        assert "Traceback" not in stderr
        _same_as_local(out, local_frames)
        assert _temporaries(out) == [], "the dead worker's temporaries were left"
    finally:
        _stop(render, a, b, sched)


@pytest.mark.slow
def test_a_scheduler_that_goes_away_is_exit_1_and_a_rerun_completes(farm_scene, local_frames, tmp_path):
    out = tmp_path / "dask"
    sched = a = render = None
    try:
        sched, address = _start_scheduler(tmp_path)
        a = _start_worker(tmp_path, address, "a")
        _wait_for_workers(address, 1)
        render = _render(farm_scene, out, address, 4)            # six chunks, one after the other on a
        _wait_for_a_frame(out, render)
        os.kill(a.pid, signal.SIGSTOP)                           # the worker writes nothing more
        os.kill(sched.pid, signal.SIGKILL)
        sched.wait(timeout=30)
        stdout, stderr = render.communicate(timeout=120)
        assert render.returncode == 1, stderr
        assert "Traceback" not in stderr and "scheduler" in stderr.lower(), stderr
        os.kill(a.pid, signal.SIGKILL)
        a.wait(timeout=30)
        done = _frames(out)
        assert 0 < len(done) < FRAMES
        for name in done:                                        # what is there is whole
            assert np.array_equal(_pixels(out / name), _pixels(local_frames / name)), name
    finally:
        _stop(render, a, sched)
    p = run_cli("render", farm_scene, "-o", out / "f.####.png", "--skip-existing", "--quiet")
    assert p.returncode == 0, p.stderr
    _same_as_local(out, local_frames)
    assert _temporaries(out) == []
