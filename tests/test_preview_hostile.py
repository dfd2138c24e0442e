"""dyntex preview under hostile input, by real sockets to a real process: files a PATCH names outside the
scene's folder, slow and silent clients while the token holder works, methods the server does not
serve, malformed bodies, frame numbers out of range, two clients at two scales, an empty PATCH and a
PATCH past the size limit (issue 26)."""

from __future__ import annotations

import io
import json
import socket
import threading
import time

import pytest
from PIL import Image

from conftest import write_tiny_scene
from preview_server import PreviewProcess


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("preview-hostile")
    scene = write_tiny_scene(root / "scene")
    # things outside the scene's folder a hostile PATCH may name: an image, a folder, a link out
    private = root / "elsewhere"
    private.mkdir()
    Image.new("RGBA", (96, 64), (255, 0, 255, 255)).save(private / "private.png")
    (scene.parent / "link-out.png").symlink_to(private / "private.png")
    (scene.parent / "sub").mkdir()
    Image.new("RGBA", (96, 64), (10, 200, 30, 255)).save(scene.parent / "sub" / "own.png")
    with PreviewProcess(scene) as p:
        p.scene, p.private = scene, private
        yield p


def test_a_patch_names_no_file_outside_the_scene_folder(served):
    p = served
    before = p.json("GET", "/api/scene")[1]
    frame = p.request("GET", "/api/frame/2.png")[2]
    outside = str(p.private / "private.png")
    refs = [outside, str(p.private / "missing.png"), str(p.private), "/etc/passwd", "/dev/zero",
            "../elsewhere/private.png", "../elsewhere/missing.png", "../elsewhere", "sub/../../elsewhere/private.png",
            "link-out.png", "link-out.png#0", "missing.png", "sub", ".", "", "scene.toml/..", "~/x.png",
            "sub/../back.png"]
    messages = set()
    for ref in refs:
        status, body = p.json("PATCH", "/api/scene", {"scene": {"background": ref}})
        assert status == 400, (ref, body)
        assert body["key"] == "scene.background"
        messages.add(body["error"])
    # one message whatever is there (an image, a folder, nothing, a link, a device): no oracle
    assert len(messages) == 1, messages
    assert "inside the scene's folder" in messages.pop()
    assert p.json("GET", "/api/scene")[1] == before
    assert p.request("GET", "/api/frame/2.png")[2] == frame          # nothing of it in any frame
    assert p.json("GET", "/api/stats")[1]["full"] == 1
    # a file the scene owns is taken, and shows; then back to the colour
    status, st = p.json("PATCH", "/api/scene", {"scene": {"background": "sub/own.png"}})
    assert status == 200 and st["scene"]["background"] == "sub/own.png", st
    own = p.request("GET", "/api/frame/2.png")[2]
    assert own != frame
    status, _ = p.json("PATCH", "/api/scene", {"scene": {"background": before["scene"]["background"]}})
    assert status == 200
    assert p.request("GET", "/api/frame/2.png")[2] == frame


def _slow_client(port, mode, stop, opened):
    """A client without the token: silent, or trickling header bytes (never a whole head), until stopped."""
    try:
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
    except OSError:
        return
    opened.append((mode, s))
    try:
        if mode == "trickle":
            s.sendall(b"GET /api/scene HTTP/1.1\r\n")
            while not stop.wait(0.2):
                s.sendall(b"X-a: b\r\n")
        else:
            stop.wait(10)
    except OSError:
        pass
    finally:
        s.close()


def test_slow_and_silent_clients_do_not_keep_the_token_holder_out(served):
    from dyntex_cl.preview.http import HEAD_S

    p = served
    p.request("GET", "/api/frame/0.jpg?scale=0.5")          # the frame cached: its answer is a lookup
    stop, opened = threading.Event(), []
    threads = [threading.Thread(target=_slow_client, args=(p.port, "trickle" if k % 2 else "silent", stop, opened),
                                daemon=True) for k in range(100)]
    for t in threads:
        t.start()
    try:
        deadline = time.monotonic() + 5
        while len(opened) < 100 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(opened) == 100
        t_end = time.monotonic() + HEAD_S + 1.5                 # past the slow clients' head deadline
        took = []
        while time.monotonic() < t_end:
            for path, token in (("/", "query"), ("/api/scene", True), ("/api/frame/0.jpg?scale=0.5", True),
                                ("/static/preview.js", False)):
                t0 = time.monotonic()
                # a server that made the token holder wait behind the slow heads would take HEAD_S or more
                assert p.request("GET", path, token=token, timeout=HEAD_S - 0.5)[0] == 200, path
                took.append(time.monotonic() - t0)
            time.sleep(0.1)
        took.sort()
        assert len(took) >= 20 and took[len(took) // 2] < 1.0, took
        # the slow ones were given HEAD_S in all: closed by now (408, or the connection gone)
        for s in [s for mode, s in opened if mode == "silent"][:10]:
            s.settimeout(2)
            try:
                data = s.recv(4096)            # a timeout here: the server kept the connection open
            except ConnectionResetError:
                data = b""
            assert data == b"" or data.startswith(b"HTTP/1.1 408"), data[:80]
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    assert p.json("GET", "/api/scene")[0] == 200


def test_every_other_method_is_a_json_405_with_allow(served):
    p = served
    for method, path, allow in [("OPTIONS", "/api/scene", "GET, HEAD, PATCH"), ("TRACE", "/", "GET, HEAD"),
                                ("CONNECT", "/api/save", "POST"), ("PROPFIND", "/nowhere", "GET, HEAD, PATCH, POST"),
                                ("DELETE", "/api/scene", "GET, HEAD, PATCH"), ("PUT", "/api/frame/1.png", "GET, HEAD"),
                                ("OPTIONS", "/api/scene", "GET, HEAD, PATCH")]:
        for token in (True, False):
            status, headers, body = p.request(method, path, token=token)
            assert status == 405, (method, path, status, body)
            assert headers["Content-Type"] == "application/json" and headers["Allow"] == allow
            assert "not served" in json.loads(body)["error"]
    status, headers, body = p.request("POST", "/api/scene", {})
    assert status == 405 and headers["Allow"] == "GET, HEAD, PATCH" and json.loads(body)["error"]
    # the standard library's own refusals are JSON too
    with socket.create_connection(("127.0.0.1", p.port), timeout=5) as s:
        s.sendall(b"GET / HTTP/9.9\r\n\r\n")
        answer = b""
        while chunk := s.recv(4096):                  # the head and the body may come in separate segments;
            answer += chunk                           # the server closes the connection after a refusal
        head, _, body = answer.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.") and b"application/json" in head and json.loads(body)["error"]


def test_malformed_bodies_are_400_naming_the_key(served):
    p = served
    before = p.json("GET", "/api/scene")[1]
    digits = "9" * 4301
    cases = [
        (f'{{"scene": {{"seed": {digits}}}}}'.encode(), "scene.seed"),
        (f'{{"wind": {{"speed": -{digits}}}}}'.encode(), "wind.speed"),
        (b'{"scene": {"seed": 99999999999999999999}}', "scene.seed"),
        (b'{"add": [{"layer": 0, "points": ' + b"[" * 800 + b"]" * 800 + b"}]}", "add[0].points"),
        (b'{"scene": ' + b"[" * 800 + b"]" * 800 + b"}", "scene"),
        (b'{"wind": {"speed": null}}', "wind.speed"),
        (b'{"scene": null}', "scene"),
        (b'{"skeletons": {"stem-a": {"points": [[1, null], [2, 3]]}}}', "skeletons.stem-a.points[0][1]"),
        (b'{"wind": {"speed": NaN}}', "wind.speed"),
        (b'{"wind": {"speed": Infinity}}', "wind.speed"),
        (b'{"wind": {"speed": "fast"}}', "wind.speed"),
        (b'{"wind": {"speed": [1, 2]}}', "wind.speed"),
        (b'{"wind": {"speed": {"a": 1}}}', "wind.speed"),
        (b'{"wind": 5}', "wind"),
        (b'{"skeletons": []}', "skeletons"),
        (b'{"skeletons": {"stem-a": 5}}', "skeletons.stem-a"),
        (b'{"skeletons": {"stem-a": {"modes": 2.5}}}', "layers[0].skeletons[0].modes"),
        (b'{"skeletons": {"stem-a": {"points": "up"}}}', "layers[0].skeletons[0].points"),
        (b'{"remove": [5]}', "remove"),
        (b'{"remove": ["stem-a", "stem-a"]}', "remove.stem-a"),
        (b'{"add": 5}', "add"),
        (b'{"add": [{"layer": true, "points": [[1, 2], [1, 9]]}]}', "add[0].layer"),
        (b'{"scene": {"background": 5}}', "scene.background"),
        (b'{"scene": {"fps": true}}', "scene.fps"),
        (b"[" * 100000 + b"]" * 100000, ""),
    ]
    for raw, key in cases:
        status, headers, data = p.request("PATCH", "/api/scene", raw=raw)
        assert status == 400, (raw[:60], status, data[:300])
        body = json.loads(data)
        assert body["key"].startswith(key) and body["error"], (raw[:60], body)
        assert len(body["key"]) < 80
        assert "Traceback" not in body["error"] and "internal" not in body["error"]
    assert p.json("GET", "/api/scene")[1] == before
    assert "Traceback" not in p.stderr_text()


def test_frame_numbers_are_bounded_in_every_route(served):
    p = served
    for path in ("/api/frame/9999999999999999.png", "/api/frame/9999999999999999.jpg",
                 "/api/pose/9999999999999999.bin"):
        status, body = p.json("GET", path)
        assert status == 400 and body["key"] == "frame", (path, body)
    for path in ("/api/pose/99999999999999999.bin", "/api/frame/99999999999999999.png", "/api/pose/x.bin"):
        assert p.json("GET", path)[0] == 404
    assert p.request("GET", f"/api/pose/{10**15}.bin")[0] == 200


def test_each_request_gets_its_own_scale(served):
    p = served
    wrong = []

    def client(scale, size):
        for k in range(24):
            status, _, data = p.request("GET", f"/api/frame/{k % 12}.jpg?scale={scale}")
            got = Image.open(io.BytesIO(data)).size if status == 200 else status
            if got != size:
                wrong.append((scale, k, got))

    threads = [threading.Thread(target=client, args=a) for a in ((0.5, (48, 32)), (0.25, (24, 16)), (1, (96, 64)))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not wrong, wrong


def test_an_empty_patch_changes_nothing(served):
    p = served
    p.request("GET", "/api/frame/1.jpg?scale=0.5")
    st0 = p.json("GET", "/api/stats")[1]
    scene0 = p.json("GET", "/api/scene")[1]
    for body in ({}, {"scene": {}, "wind": {}, "skeletons": {}, "add": [], "remove": []}):
        status, st = p.json("PATCH", "/api/scene", body)
        assert status == 200 and st["revision"] == scene0["revision"] and st["rebuilt"] == "nothing"
    st1 = p.json("GET", "/api/stats")[1]
    assert st1["revision"] == st0["revision"] and st1["plan"] == st0["plan"] and st1["full"] == st0["full"]
    assert st1["cached"] >= st0["cached"] > 0
    assert p.json("GET", "/api/scene")[1] == scene0


def test_thousands_of_skeletons_in_one_patch_are_refused_up_front(served):
    from dyntex_cl.preview.session import MAX_TABLES

    p = served
    before = p.json("GET", "/api/scene")[1]
    many = [{"layer": 0, "points": [[10 + k % 70, 60], [10 + k % 70, 30]]} for k in range(10000)]
    for body, key in (({"add": many}, "add"), ({"add": many[:MAX_TABLES + 1]}, "add"),
                      ({"remove": [f"s{k}" for k in range(MAX_TABLES + 1)]}, "remove"),
                      ({"skeletons": {f"s{k}": {"frequency": 1} for k in range(MAX_TABLES + 1)}}, "skeletons")):
        t0 = time.monotonic()
        status, body = p.json("PATCH", "/api/scene", body)
        assert status == 400 and body["key"] == key and str(MAX_TABLES) in body["error"], body
        assert time.monotonic() - t0 < 10
    assert p.json("GET", "/api/scene")[1] == before


def test_a_host_beyond_loopback_is_warned_of(tmp_path):
    from dyntex_cl.preview.command import is_loopback

    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost") and is_loopback("127.0.0.2")
    assert not is_loopback("0.0.0.0") and not is_loopback("::") and not is_loopback("192.168.1.5")
    scene = write_tiny_scene(tmp_path / "scene")
    with PreviewProcess(scene, "--host", "0.0.0.0") as p:
        deadline = time.monotonic() + 10
        while "warning" not in p.stderr_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        err = p.stderr_text()
        assert "dyntex: warning: --host 0.0.0.0" in err and "token" in err, err
