"""``dyntex serve`` against clients that say nothing, say nonsense or leave, and paths that are not its
own: nothing a client sends stops or stalls the server, and nothing at the socket path but a dead
socket is ever removed. Real sockets, processes and renders."""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

import pytest

from conftest import frames_of, run_cli

pytest.importorskip("pyopencl")


def device_env() -> dict:
    """The device variables of this process (the suite pins its device): a job that sets them
    otherwise than the server goes back to its client, so jobs sent by hand carry them too."""
    from dyntex_cl.farm.client import DEVICE_ENV

    return {k: os.environ[k] for k in DEVICE_ENV if k in os.environ}


def connect(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(60)
    s.connect(str(path))
    return s


def replies(s: socket.socket) -> list:
    """Every reply line until the server closes the connection."""
    data = b""
    while True:
        chunk = s.recv(65536)
        if not chunk:
            break
        data += chunk
    return [json.loads(line) for line in data.splitlines() if line.strip()]


def ask(path: Path, raw: bytes) -> list:
    with connect(path) as s:
        s.sendall(raw)
        return replies(s)


def served_render(scene, out: Path, server: Path, *extra):
    proc = run_cli("render", scene, "-o", out / "f.####.png", "--frames", "0-3", "--no-cache", *extra,
                   "--server", server, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "rendering in this process" not in proc.stderr, proc.stderr     # the server did it
    return proc


@pytest.mark.parametrize("what", ["file", "link", "folder", "fifo"])
def test_anything_but_a_socket_at_the_path_is_left_alone(tmp_path, what):
    path = tmp_path / "notes.txt"
    target = tmp_path / "target.txt"
    target.write_bytes(b"the user's notes\n")
    if what == "file":
        path.write_bytes(b"the user's notes\n")
    elif what == "link":
        path.symlink_to(target)
    elif what == "folder":
        path.mkdir()
    else:
        os.mkfifo(path)
    before = os.lstat(path)
    proc = run_cli("serve", "--socket", path, "--detach", "--idle-timeout", "30", timeout=60)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    words = {"file": "regular file", "link": "symbolic link", "folder": "folder", "fifo": "FIFO"}[what]
    assert words in proc.stderr and "left alone" in proc.stderr and "Traceback" not in proc.stderr
    after = os.lstat(path)
    assert (after.st_ino, after.st_mode) == (before.st_ino, before.st_mode)
    if what == "file":
        assert path.read_bytes() == b"the user's notes\n"
    assert target.read_bytes() == b"the user's notes\n"


@pytest.mark.parametrize("name", ["", "@dyntex", "@"])
def test_an_empty_or_abstract_socket_name_is_refused(tmp_path, name):
    proc = run_cli("serve", "--socket", name, "--detach", "--idle-timeout", "30", cwd=tmp_path, timeout=60)
    assert proc.returncode == 2 and "--socket" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_dead_servers_socket_is_taken_over(tmp_path):
    path = tmp_path / "dead.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(path))
    s.close()                                         # a socket file nobody listens at
    proc = run_cli("serve", "--socket", path, "--detach", "--idle-timeout", "30", timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert run_cli("serve", "--socket", path, "--stop").returncode == 0


def test_a_silent_client_delays_nobody(tiny_scene, tmp_path, server):
    """A client that connects and says nothing, held open while a real render goes through the server:
    the render is served, and the silent client has not been answered yet (the server did not wait
    for it to time out first)."""
    silent = connect(server)
    try:
        served_render(tiny_scene, tmp_path / "a", server)
        silent.setblocking(False)
        with pytest.raises(BlockingIOError):
            silent.recv(1)                             # still waiting on its request line, not refused
    finally:
        silent.close()
    local = run_cli("render", tiny_scene, "-o", tmp_path / "b" / "f.####.png", "--frames", "0-3", "--no-cache")
    assert local.returncode == 0 and frames_of(tmp_path / "a") == frames_of(tmp_path / "b")


def test_a_silent_client_is_refused_after_the_first_line_limit(server):
    from dyntex_cl.farm.server import FIRST_LINE_S

    with connect(server) as s:
        s.settimeout(FIRST_LINE_S + 30)
        got = replies(s)
    assert got[-1] == {"exit": 2} and "no request line" in got[0]["err"]


MALFORMED = {
    "not json": b"render please\n",
    "a json list": b'["render"]\n',
    "a number": b"5\n",
    "argv a string": b'{"argv": "render x", "cwd": "/", "env": {}}\n',
    "argv of numbers": b'{"argv": ["render", 1], "cwd": "/", "env": {}}\n',
    "argv empty": b'{"argv": [], "cwd": "/", "env": {}}\n',
    "not a render": b'{"argv": ["demo", "/tmp/x"], "cwd": "/", "env": {}}\n',
    "cwd missing": b'{"argv": ["render"], "cwd": "/no/such/folder", "env": {}}\n',
    "cwd a number": b'{"argv": ["render"], "cwd": 7, "env": {}}\n',
    "env a list": b'{"argv": ["render"], "cwd": "/", "env": ["CI"]}\n',
    "env of numbers": b'{"argv": ["render"], "cwd": "/", "env": {"DYNTEX_CACHE": 5}}\n',
    "no env": b'{"argv": ["render"], "cwd": "/"}\n',
    "an extra key": b'{"argv": ["render"], "cwd": "/", "env": {}, "shell": "rm -rf /"}\n',
    "a bad stop": b'{"stop": 1}\n',
    "deep json": b"[" * 100000 + b"]" * 100000 + b"\n",
    "no newline then close": b'{"argv": ["render"]',
}


def test_malformed_requests_are_exit_2_and_the_server_renders_on(tiny_scene, tmp_path, server):
    for name, raw in MALFORMED.items():
        got = ask(server, raw)
        assert got and got[-1] == {"exit": 2}, (name, got)
        assert any("err" in m and m["err"].startswith("dyntex: error:") for m in got), (name, got)
    served_render(tiny_scene, tmp_path / "a", server)


def test_a_job_in_a_missing_folder_then_a_job_the_same_server_renders(tiny_scene, tmp_path, server):
    gone = tmp_path / "gone"
    req = {"argv": ["render", str(tiny_scene), "-o", "o/f.####.png", "--frames", "0"], "cwd": str(gone), "env": {}}
    got = ask(server, json.dumps(req).encode() + b"\n")
    assert got[-1] == {"exit": 2} and "cwd" in got[0]["err"], got
    assert not gone.exists()
    served_render(tiny_scene, tmp_path / "a", server)


def long_job(scene, tmp_path) -> tuple:
    """(its output folder, its request line): a render of 2,001 frames, long enough to be stopped."""
    out = tmp_path / "long"
    req = {"argv": ["render", str(scene), "-o", str(out / "f.####.png"), "--frames", "0-2000", "--no-cache"],
           "cwd": str(tmp_path), "env": device_env()}
    return out, json.dumps(req).encode() + b"\n"


def test_lines_after_a_job_are_read_only_as_a_cancel(tiny_scene, tmp_path, server):
    """A job followed by junk lines, then its client leaves: the job stops (cancel on disconnect still
    works), the server lives on and renders the next job."""
    out, req = long_job(tiny_scene, tmp_path)
    with connect(server) as s:
        s.sendall(req)
        s.sendall(b'[1]\n5\n"cancel"\n{"cancel": "x"}\nnot json\n{"cancel": null}\n')
        first = s.makefile("rb").readline()
        assert json.loads(first) == {"accepted": True}
    served_render(tiny_scene, tmp_path / "a", server)
    assert len(list(out.glob("f.*.png"))) < 2001


def test_an_explicit_cancel_stops_the_job(tiny_scene, tmp_path, server):
    out, req = long_job(tiny_scene, tmp_path)
    with connect(server) as s:
        s.sendall(req)
        s.sendall(b'{"cancel": 15}\n')
        got = replies(s)
    assert got[-1] == {"exit": 128 + 15}, got[-3:]
    assert len(list(out.glob("f.*.png"))) < 2001


def test_render_server_that_never_answers_renders_itself(tiny_scene, tmp_path):
    """A socket that accepts connections and never answers (a hung server): the task renders in its own
    process, with the note, once the limit has passed."""
    path = tmp_path / "hung.sock"
    hung = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    hung.bind(str(path))
    hung.listen(8)
    try:
        proc = run_cli("render", tiny_scene, "-o", tmp_path / "o" / "f.####.png", "--frames", "0-1", "--no-cache",
                       "--server", path, env={"DYNTEX_SERVER_TIMEOUT": "2"}, timeout=120)
    finally:
        hung.close()
    assert proc.returncode == 0, proc.stderr
    assert "did not answer within 2 s" in proc.stderr and "rendering in this process" in proc.stderr
    assert len(list((tmp_path / "o").glob("f.*.png"))) == 2


def test_many_idle_connections_do_not_stop_the_server(tiny_scene, tmp_path, server):
    idle = [connect(server) for _ in range(20)]
    try:
        served_render(tiny_scene, tmp_path / "a", server)
    finally:
        for s in idle:
            s.close()
    served_render(tiny_scene, tmp_path / "b", server)
    assert frames_of(tmp_path / "a") == frames_of(tmp_path / "b")


def test_a_flood_of_silent_clients_sends_the_next_job_back_to_its_client(tiny_scene, tmp_path, server):
    """Past MAX_READING connections still sending their request line, a new one is told at once to
    render itself ("fallback"), which it does; once they are gone the server takes jobs again."""
    from dyntex_cl.farm.server import MAX_READING

    silent = [connect(server) for _ in range(MAX_READING)]
    try:
        time.sleep(0.5)                                # every one of them accepted and reading
        with connect(server) as s:
            s.settimeout(10)
            got = replies(s)
        assert got and "fallback" in got[0] and str(MAX_READING) in got[0]["fallback"], got
        proc = run_cli("render", tiny_scene, "-o", tmp_path / "a" / "f.####.png", "--frames", "0-3", "--no-cache",
                       "--server", server, timeout=120)
        assert proc.returncode == 0 and "rendering in this process" in proc.stderr, proc.stderr
    finally:
        for s in silent:
            s.close()
    time.sleep(0.5)                                    # their readers see them gone
    served_render(tiny_scene, tmp_path / "b", server)
    assert frames_of(tmp_path / "a") == frames_of(tmp_path / "b")
