"""``dyntex serve`` (issue 11): a farm session's chunks rendered by one warm process, the same files bit for
bit as a task rendering in its own process; cancels, errors, a missing or dying server handled."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import frames_of, run_cli

pytest.importorskip("pyopencl")


def test_a_served_render_writes_the_files_a_local_render_writes(tiny_scene, tmp_path, server):
    store = tmp_path / "store"
    args = ["--frames", "0-5", "--cache", store]
    local = run_cli("render", tiny_scene, "-o", tmp_path / "local" / "f.####.png", *args)
    assert local.returncode == 0, local.stderr
    for run in ("a", "b"):                                  # the second reuses the first's device stages
        served = run_cli("render", tiny_scene, "-o", tmp_path / run / "f.####.png", *args, "--server", server)
        assert served.returncode == 0, served.stderr
        assert "openjd_progress: 100" in served.stdout and "no dyntex server" not in served.stderr
        assert frames_of(tmp_path / run) == frames_of(tmp_path / "local")
    # relative paths are the task's: the server works in the client's folder
    rel = run_cli("render", tiny_scene, "-o", "rel/f.####.png", *args, cwd=tmp_path,
                  env={"DYNTEX_SERVER": str(server)})
    assert rel.returncode == 0, rel.stderr
    assert frames_of(tmp_path / "rel") == frames_of(tmp_path / "local")


def test_a_served_error_is_the_tasks_error(tmp_path, server):
    proc = run_cli("render", tmp_path / "missing.toml", "-o", tmp_path / "o" / "f.####.png", "--server", server)
    assert proc.returncode == 2 and "missing.toml" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()


def test_without_a_server_a_task_renders_itself(tiny_scene, tmp_path):
    proc = run_cli("render", tiny_scene, "-o", tmp_path / "o" / "f.####.png", "--frames", "0-1",
                   "--server", tmp_path / "nobody.sock")
    assert proc.returncode == 0 and "no dyntex server" in proc.stderr
    assert len(frames_of(tmp_path / "o")) == 2


def test_a_job_for_another_device_setting_is_rendered_by_the_task(tiny_scene, tmp_path, server):
    proc = run_cli("render", tiny_scene, "-o", tmp_path / "o" / "f.####.png", "--frames", "0", "--server", server,
                   env={"PYOPENCL_CTX": "0"})
    assert proc.returncode == 0 and "did not take this job" in proc.stderr
    assert len(frames_of(tmp_path / "o")) == 1


def test_a_cancelled_task_stops_its_job_and_the_server_serves_on(tiny_scene, tmp_path, server):
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).parents[1]))
    cmd = [sys.executable, "-m", "dyntex_cl", "render", str(tiny_scene), "-o", str(tmp_path / "o" / "f.####.exr"),
           "--frames", "0-400", "--batch", "2", "--exr-compression", "zip", "--server", str(server)]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list((tmp_path / "o").glob("f.*.exr")) and time.monotonic() < deadline:
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 128 + signal.SIGTERM, (out, err)
    assert "stopped by signal 15" in out + err and "no dyntex server" not in err
    assert 0 < len(list((tmp_path / "o").glob("f.*.exr"))) < 401
    assert not list((tmp_path / "o").glob(".*tmp*"))          # no half-written frame left
    again = run_cli("render", tiny_scene, "-o", tmp_path / "o2" / "f.####.png", "--frames", "0-1", "--server", server)
    assert again.returncode == 0 and "no dyntex server" not in again.stderr, again.stderr
    assert len(frames_of(tmp_path / "o2")) == 2


def test_stop_removes_the_socket_and_a_second_server_is_refused(tmp_path, server):
    again = run_cli("serve", "--socket", server, "--detach")
    assert again.returncode == 2 and "already answers" in again.stderr
    assert run_cli("serve", "--socket", server, "--stop").returncode == 0
    deadline = time.monotonic() + 30
    while server.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not server.exists()
    long = "/tmp/" + "x" * 120 + ".sock"
    bad = run_cli("serve", "--socket", long, "--detach")
    assert bad.returncode == 2 and "at most 107" in bad.stderr


def test_the_command_line_imports_nothing_heavy_before_it_knows_it_needs_to():
    code = ("import sys, dyntex_cl.cli, dyntex_cl.farm.client; "
            "print(sorted(m for m in ('numpy', 'pyopencl', 'OpenImageIO') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(Path(__file__).parents[1])))
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
