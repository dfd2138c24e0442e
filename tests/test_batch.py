"""Batch rendering for farms (issue 5): determinism over chunks, wrap, resume, signals, loop files, farms."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dyntex_cl.io.images import read_image

from conftest import run_cli, write_tiny_scene


def _pixels(path: Path) -> np.ndarray:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    px = inp.read_image()  # native format, no conversion
    inp.close()
    return np.asarray(px)


def test_frame_F_equals_frame_0_and_two_loops_repeat(tiny_scene, tmp_path):
    F = 12
    out = tmp_path / "o"
    run_cli("render", tiny_scene, "-o", out / "f.####.exr", "--frames", f"0,5,{F},{F + 5},{2 * F + 5}",
            "--quiet", check=True)
    assert np.array_equal(_pixels(out / "f.0000.exr"), _pixels(out / f"f.{F:04d}.exr"))
    assert np.array_equal(_pixels(out / "f.0005.exr"), _pixels(out / f"f.{F + 5:04d}.exr"))
    assert np.array_equal(_pixels(out / "f.0005.exr"), _pixels(out / f"f.{2 * F + 5:04d}.exr"))
    assert not np.array_equal(_pixels(out / "f.0000.exr"), _pixels(out / "f.0005.exr"))   # it moves


def test_same_bytes_for_any_chunking_and_order(tiny_scene, tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    run_cli("render", tiny_scene, "-o", whole / "f.####.png", "--frames", "0-7", "--quiet", check=True)
    run_cli("render", tiny_scene, "-o", parts / "f.####.png", "--frames", "7,6,5", "--quiet", check=True)
    run_cli("render", tiny_scene, "-o", parts / "f.####.png", "--frames", "0-4x2", "--batch", "1", "--quiet",
            check=True)
    run_cli("render", tiny_scene, "-o", parts / "f.####.png", "--frames", "1-3x2", "--batch", "3", "--quiet",
            check=True)
    for i in range(8):
        assert np.array_equal(_pixels(whole / f"f.{i:04d}.png"), _pixels(parts / f"f.{i:04d}.png")), i


def test_skip_existing_resumes(tiny_scene, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    # a whole frame is kept (issue 9: an empty or undecodable one would be rendered again)
    from dyntex_cl.io.writer import write_image

    write_image(out / "f.0001.png", np.full((64, 96, 4), 7, np.uint8), unassociated=True)
    keep = (out / "f.0001.png").read_bytes()
    p = run_cli("render", tiny_scene, "-o", out / "f.####.png", "--frames", "0-2", "--skip-existing", check=True)
    assert (out / "f.0001.png").read_bytes() == keep
    assert (out / "f.0000.png").is_file() and (out / "f.0002.png").is_file()
    assert p.stdout.count("Saved: ") == 2 and "skipping 1" in p.stdout


def _start_long_render(scene, out, frames="0-2000"):
    env = dict(os.environ)
    env["CI"] = "true"  # plain progress lines, never the bar
    return subprocess.Popen([sys.executable, "-m", "dyntex_cl", "render", str(scene), "-o", str(out / "f.####.png"),
                             "--frames", frames, "--batch", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


def _wait_for_saved(proc, count=2, timeout=120):
    t0 = time.time()
    seen = 0
    while seen < count:
        line = proc.stdout.readline()
        if not line:
            raise AssertionError(f"render ended early: {proc.stderr.read()}")
        seen += line.startswith("Saved: ")
        if time.time() - t0 > timeout:
            raise AssertionError("no frames saved in time")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_within_seconds_leaving_whole_frames(tmp_path, sig):
    scene = write_tiny_scene(tmp_path / "s")
    out = tmp_path / "o"
    proc = _start_long_render(scene, out)
    _wait_for_saved(proc)
    proc.send_signal(sig)
    rc = proc.wait(timeout=60)                         # a deadline for a hang, not a speed figure
    assert rc == 128 + sig, proc.stderr.read()
    files = sorted(out.iterdir())
    assert files and all(not f.name.startswith(".") for f in files), [f.name for f in files]
    for f in files:
        assert read_image(f).shape == (64, 96, 4)          # every file is a whole frame
    assert len(files) < 2001                           # stopped: not the whole range rendered first
    assert "stopped by signal" in proc.stdout.read()
    # resume
    p = run_cli("render", scene, "-o", out / "f.####.png", "--frames", "0-30", "--skip-existing", "--quiet",
                check=True)
    assert len(list(out.iterdir())) >= 31


def test_kill_9_leaves_no_incomplete_final_file(tmp_path):
    scene = write_tiny_scene(tmp_path / "s")
    out = tmp_path / "o"
    proc = _start_long_render(scene, out)
    _wait_for_saved(proc, count=3)
    proc.kill()
    proc.wait(timeout=30)
    for f in out.iterdir():
        if not f.name.startswith("."):
            assert read_image(f).shape == (64, 96, 4)
    # a rerun removes hidden leftovers of the frames it writes
    run_cli("render", scene, "-o", out / "f.####.png", "--frames", "0-5", "--quiet", check=True)
    assert not [f for f in out.iterdir() if f.name.startswith(".") and f.name.split(".partial")[0] in
                {f".f.{i:04d}" for i in range(6)}]


def test_never_exit_0_after_a_failed_frame(tiny_scene, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "f.0001.png").mkdir()          # a folder where a frame file must go: the rename fails
    p = run_cli("render", tiny_scene, "-o", out / "f.####.png", "--frames", "0-2")
    assert p.returncode == 1 and "frame" in p.stderr


@pytest.mark.parametrize("ext", [".gif", ".mp4", ".webm"])
def test_loop_file_holds_frames_0_to_F_minus_1(tiny_scene, tmp_path, ext):
    import imageio_ffmpeg

    out = tmp_path / f"loop{ext}"
    run_cli("render", tiny_scene, "-o", out, "--quiet", check=True)
    gen = imageio_ffmpeg.read_frames(str(out))
    meta = next(gen)
    n = sum(1 for _ in gen)
    assert meta["size"] == (96, 64) and n == 12
    assert not [f for f in tmp_path.iterdir() if f.name.startswith(".")]


def test_exr_options(tiny_scene, tmp_path):
    import OpenImageIO as oiio

    run_cli("render", tiny_scene, "-o", tmp_path / "h.####.exr", "--frames", "0", "--exr-compression", "piz",
            "--quiet", check=True)
    run_cli("render", tiny_scene, "-o", tmp_path / "f.####.exr", "--frames", "0", "--exr-float", "--quiet",
            check=True)
    h = oiio.ImageInput.open(str(tmp_path / "h.0000.exr"))
    f = oiio.ImageInput.open(str(tmp_path / "f.0000.exr"))
    assert h.spec().format == oiio.HALF and h.spec().get_string_attribute("compression") == "piz"
    assert f.spec().format == oiio.FLOAT
    h.close()
    f.close()


def test_dask_local_cluster_gives_identical_frames(tiny_scene, tmp_path):
    distributed = pytest.importorskip("distributed")
    local = tmp_path / "local"
    run_cli("render", tiny_scene, "-o", local / "f.####.png", "--frames", "0-5", "--quiet", check=True)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as cluster:
        p = run_cli("render", tiny_scene, "-o", tmp_path / "dask" / "f.####.png", "--frames", "0-5",
                    "--dask", cluster.scheduler_address, "--chunk", "2", check=True)
    assert p.stdout.count("Saved: ") == 6
    for i in range(6):
        assert np.array_equal(_pixels(local / f"f.{i:04d}.png"), _pixels(tmp_path / "dask" / f"f.{i:04d}.png"))


def test_openjd_template_runs_in_chunks(tiny_scene, tmp_path):
    openjd = shutil.which("openjd")
    if openjd is None:
        pytest.skip("openjd-cli is not installed (pip install 'dyntex-cl[test]')")
    template = Path(__file__).resolve().parent.parent / "farm" / "openjd" / "dyntex-render.yaml"
    out = tmp_path / "o"
    dyntex = shutil.which("dyntex") or f"{sys.executable}"
    params = ["-p", f"SceneFile={tiny_scene}", "-p", f"OutputPattern={out}/f.####.png", "-p", "Frames=0-5",
              "-p", "ChunkSize=3"]
    if not shutil.which("dyntex"):
        pytest.skip("the dyntex console script is not on PATH")
    params += ["-p", f"DyntexCommand={dyntex}"]
    store = tmp_path / "store"
    params += ["-p", f"CacheDir={store}"]
    p = subprocess.run([openjd, "run", str(template), "--step", "Render", "--run-dependencies", *params],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert sorted(f.name for f in out.iterdir()) == [f"f.{i:04d}.png" for i in range(6)]
    # the Prepare step stored the prepared rig once; every render task loaded it
    assert len(list((store / "rigs").iterdir())) == 1
    assert "stored:" in p.stdout and p.stdout.count("loaded from") == 2, p.stdout


def test_a_dask_worker_builds_again_when_a_file_the_scene_reads_changes(tmp_path):
    """The worker keeps its renderer while the scene's inputs stay as they were; a layer image repainted
    beside an untouched scene file gives a new renderer and the new picture, not the cached rig's."""
    from conftest import paint_bar
    from dyntex_cl.farm import dask as farm
    from dyntex_cl.io.writer import write_image

    scene = write_tiny_scene(tmp_path / "s")
    first = farm._renderer_for(str(scene), None)
    assert farm._renderer_for(str(scene), None) is first
    before = first.render(np.array([0]), "srgb8")[0]
    st = os.stat(scene)
    write_image(scene.parent / "back.png", paint_bar(96, 64, 17, 24, 6, 62, (250, 20, 20)), unassociated=True)
    os.utime(scene.parent / "back.png", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    second = farm._renderer_for(str(scene), None)
    assert second is not first
    after = second.render(np.array([0]), "srgb8")[0]
    assert not np.array_equal(before, after)
    assert np.array_equal(after, farm._renderer_for(str(scene.parent), None).render(np.array([0]), "srgb8")[0])
