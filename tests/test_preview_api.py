"""dyntex preview's JSON API by plain HTTP: the first line, the token, the limits, PATCH validated by
dyntex check's rules, frames equal to dyntex render's, Save in place (comments kept, 409), signals."""

from __future__ import annotations

import io
import json
import signal
import socket

import numpy as np
import pytest
import tomllib
from PIL import Image

from conftest import run_cli, write_tiny_scene
from preview_server import PreviewProcess

COMMENTED = "# my meadow: keep this comment\n"


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    folder = tmp_path_factory.mktemp("preview-api")
    scene = write_tiny_scene(folder / "scene")
    text = scene.read_text().replace("[wind]\n", "[wind]   # gusts from the left\n")
    scene.write_text(COMMENTED + text)
    with PreviewProcess(scene) as p:
        p.scene = scene
        yield p


def pixels(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"))


def render_frame(scene, n, out):
    run_cli("render", scene, "-o", out / "f.####.png", "--frames", str(n), "--quiet", check=True)
    return (out / f"f.{n:04d}.png").read_bytes()


def check_error(scene, tmp_path, mutate) -> str:
    """dyntex check's message for the scene file with ``mutate(text)`` applied (the same folder, another name)."""
    bad = scene.with_name("bad-copy.toml")
    bad.write_text(mutate(scene.read_text()))
    proc = run_cli("check", bad)
    bad.unlink()
    assert proc.returncode == 2, proc.stdout
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("dyntex: error: ")
    return line[len("dyntex: error: "):].replace(str(bad), str(scene))


def test_first_line_and_token(served):
    assert served.first_line == f"preview: http://127.0.0.1:{served.port}/?token={served.token}"
    assert len(served.token) >= 24
    for path in ("/", "/api/scene", "/api/frame/0.png", "/api/frame/0.jpg?scale=0.5"):
        assert served.request("GET", path, token=False)[0] == 403
        assert served.request("GET", path, token="wrong" + served.token)[0] == 403
    assert served.request("PATCH", "/api/scene", {"wind": {"speed": 10}}, token=False)[0] == 403
    assert served.request("POST", "/api/save", token=False)[0] == 403
    status, headers, body = served.request("GET", "/", token="query")
    assert status == 200 and b"id=\"fps\"" in body and headers["Content-Type"].startswith("text/html")
    assert served.json("GET", "/api/scene", token="query")[0] == 200
    assert served.json("GET", "/api/scene")[1]["revision"] == 0


def test_scene_state(served):
    status, st = served.json("GET", "/api/scene")
    assert status == 200
    assert st["frames"] == 12 and st["scene"]["fps"] == 12 and st["wind"]["speed"] == 200.0
    assert [layer["name"] for layer in st["layers"]] == ["back", "front"]
    names = [s["name"] for layer in st["layers"] for s in layer["skeletons"]]
    assert names == ["stem-a", "stem-b", "twig"]
    twig = st["layers"][1]["skeletons"][1]
    assert twig["parent"] == "stem-b" and twig["frequency"] == 2.0 and twig["modes"] == 1
    assert twig["points"][0] == [53.0, 29.5] and twig["damping_time"] == 0.5


def test_refusals_are_check_messages_and_change_nothing(served, tmp_path):
    before = served.json("GET", "/api/scene")[1]
    frame_before = served.request("GET", "/api/frame/3.png")[2]
    cases = [
        ({"wind": {"speed": -5}}, "wind.speed", lambda t: t.replace("speed = 200.0", "speed = -5")),
        ({"skeletons": {"stem-a": {"frequency": 7}}}, "layers[0].skeletons[0].frequency",
         lambda t: t.replace("frequency = 1.2", "frequency = 7")),
        ({"skeletons": {"twig": {"parent": "nobody"}}}, "layers[1].skeletons[1].parent",
         lambda t: t.replace('parent = "stem-b"', 'parent = "nobody"')),
        ({"skeletons": {"stem-b": {"points": [[1, 2], [1, 2]]}}}, "layers[1].skeletons[0].points[1]",
         lambda t: t.replace("points = [[52.5, 62], [52.5, 40], [52.5, 14]]", "points = [[1, 2], [1, 2]]")),
        ({"skeletons": {"stem-a": {"modes": 9}}}, "layers[0].skeletons[0].modes",
         lambda t: t.replace("modes = 3", "modes = 9")),
        ({"scene": {"period": 0.01}}, "scene.period", lambda t: t.replace("period = 1.0", "period = 0.01")),
    ]
    for patch, key, mutate in cases:
        status, body = served.json("PATCH", "/api/scene", patch)
        assert status == 400, (patch, body)
        assert body["key"] == key
        assert body["error"] == check_error(served.scene, tmp_path, mutate)
    for patch, key in [({"skeletons": {"nobody": {"frequency": 1}}}, "skeletons.nobody"),
                       ({"skeletons": {"stem-a": {"colour": 1}}}, "skeletons.stem-a.colour"),
                       ({"remove": ["nobody"]}, "remove.nobody"), ({"add": [{"layer": "nope"}]}, "add[0].layer"),
                       ({"add": [{"layer": 0, "points": [[1, 1]]}]}, "layers[0].skeletons[1].points"),
                       ({"gravity": 1}, "gravity"), ([1, 2], "")]:
        status, body = served.json("PATCH", "/api/scene", patch)
        assert status == 400 and body["key"] == key and body["error"], (patch, body)
    assert served.json("GET", "/api/scene")[1] == before
    assert served.request("GET", "/api/frame/3.png")[2] == frame_before


def test_malformed_requests_leave_the_server_up(served):
    assert served.request("PATCH", "/api/scene", raw=b"{not json")[0] == 400
    assert served.request("PATCH", "/api/scene", raw=b"\xff\xfe")[0] == 400
    assert served.request("PATCH", "/api/scene", raw=b"[" * 100000 + b"]" * 100000)[0] in (400, 413)
    assert served.request("PATCH", "/api/scene", raw=b"{}" + b" " * (2 << 20))[0] == 413
    assert served.request("GET", "/api/frame/abc.png")[0] == 404
    assert served.request("GET", "/api/frame/1.jpg?scale=9")[0] == 400
    assert served.request("GET", "/api/frame/9999999999999999.png")[0] == 400
    assert served.request("GET", "/../../etc/passwd")[0] == 404
    assert served.request("GET", "/static/../scene.toml")[0] in (403, 404)
    assert served.request("DELETE", "/api/scene")[0] == 405
    # a bare socket that sends garbage, then hangs up
    with socket.create_connection(("127.0.0.1", served.port), timeout=5) as s:
        s.sendall(b"\x00\x01garbage\r\n\r\n")
        s.recv(100)
    assert served.json("GET", "/api/scene")[0] == 200


def test_a_flood_of_connections_is_answered_busy_and_the_server_goes_on(served):
    import time

    from dyntex_cl.preview.http import MAX_CONNECTIONS

    def answer_within(status, seconds=30.0):
        """The first answer with ``status``, asked again until a deadline (no sleep that guesses how long
        the server's threads take); the last answer when none came."""
        deadline = time.monotonic() + seconds
        while True:
            got = served.json("GET", "/api/scene")
            if got[0] == status or time.monotonic() > deadline:
                return got
            time.sleep(0.02)

    # token holders' connections kept alive after a request fill the token holders' slots
    held = []
    try:
        for _ in range(MAX_CONNECTIONS):
            s = socket.create_connection(("127.0.0.1", served.port), timeout=5)
            s.sendall(f"GET /api/stats HTTP/1.1\r\nHost: x\r\nX-Dyntex-Token: {served.token}\r\n\r\n".encode())
            held.append(s)
        for s in held:
            assert s.recv(4096).startswith(b"HTTP/1.1 200")          # each has its thread, and keeps it
        status, body = served.json("GET", "/api/scene")
        assert status == 503 and "busy" in body["error"]
    finally:
        for s in held:
            s.close()
    assert answer_within(200)[0] == 200                  # once their threads see them gone


def test_jpeg_frames_at_a_scale(served):
    status, headers, data = served.request("GET", "/api/frame/2.jpg?scale=0.5")
    assert status == 200 and headers["Content-Type"] == "image/jpeg"
    img = Image.open(io.BytesIO(data))
    assert img.size == (48, 32)
    ref = pixels(served.request("GET", "/api/frame/2.png")[2])[..., :3].astype(float)
    small = np.asarray(Image.fromarray(ref.astype(np.uint8)).resize((48, 32), Image.BILINEAR), float)
    assert np.abs(np.asarray(img.convert("RGB"), float) - small).mean() < 6


def test_edit_save_check_render(served, tmp_path):
    p = served
    rev = p.json("GET", "/api/scene")[1]["revision"]
    f5 = p.request("GET", "/api/frame/5.png")[2]
    status, st = p.json("PATCH", "/api/scene", {"wind": {"speed": 120, "turbulence": 0.8},
                                                 "skeletons": {"stem-a": {"frequency": 2.5, "amplitude": 5}}})
    assert status == 200 and st["revision"] == rev + 1 and st["wind"]["speed"] == 120
    assert st["layers"][0]["skeletons"][0]["frequency"] == 2.5 and st["dirty"]
    assert "meshes" not in st["rebuilt"]                    # parameters only: no mesh rebuilt
    f5_new = p.request("GET", "/api/frame/5.png")[2]
    assert not np.array_equal(pixels(f5), pixels(f5_new))
    status, st = p.json("PATCH", "/api/scene", {"skeletons": {"stem-b": {"points": [[52.5, 62], [54, 40], [58, 16]]}},
                                                 "remove": ["twig"],
                                                 "add": [{"layer": "back", "name": "new-one", "points": [[40, 60], [41, 30]],
                                                          "frequency": 1.7}]})
    assert status == 200, st
    assert [s["name"] for s in st["layers"][0]["skeletons"]] == ["stem-a", "new-one"]
    assert [s["name"] for s in st["layers"][1]["skeletons"]] == ["stem-b"]
    status, body = p.json("POST", "/api/save")
    assert status == 200 and body["saved"] == str(p.scene)
    text = p.scene.read_text()
    assert text.startswith(COMMENTED) and "[wind]   # gusts from the left\n" in text
    doc = tomllib.loads(text)
    assert doc["wind"]["speed"] == 120 and doc["layers"][0]["skeletons"][1]["name"] == "new-one"
    assert "twig" not in text and 'name = "stem-b"' in text
    assert "image = \"front.png\"\noffset = [4, 0]\n" in text             # untouched lines stay as written
    assert run_cli("check", p.scene).returncode == 0
    assert not p.json("GET", "/api/scene")[1]["dirty"]
    for n in (0, 7, 12):
        png = p.request("GET", f"/api/frame/{n}.png")[2]
        rendered = render_frame(p.scene, n, tmp_path)
        assert np.array_equal(pixels(png), pixels(rendered)), n
        assert png == rendered


def test_save_refused_when_the_file_changed(served):
    p = served
    assert p.json("PATCH", "/api/scene", {"wind": {"strength": 0.7}})[0] == 200
    changed = p.scene.read_text() + "\n# edited elsewhere\n"
    p.scene.write_text(changed)
    status, body = p.json("POST", "/api/save")
    assert status == 409 and "changed on disk" in body["error"]
    assert p.scene.read_text() == changed
    assert p.json("GET", "/api/scene")[1]["wind"]["strength"] == 0.7


def test_rewrite_keeps_the_file_but_changed_values():
    from dyntex_cl.preview.tomledit import rewrite

    text = ('# top\n[scene]\nfps = 30   # rate\nperiod = 8.0\n\n[[layers]]\nname = "a"\n\n[[layers.skeletons]]\n'
            'points = [[1, 2], [3, 4]]\nfrequency = 1.0  # slow\n\n[[layers.skeletons]]\nname = "b"\n'
            'points = [[5, 6], [7, 8]]\nfrequency = 2.0\n')
    old = tomllib.loads(text)
    new = json.loads(json.dumps(old))
    new["scene"]["period"] = 4.0
    new["layers"][0]["skeletons"][0]["frequency"] = 1.5
    new["layers"][0]["skeletons"][0]["name"] = "a-0"
    del new["layers"][0]["skeletons"][1]
    new["layers"][0]["skeletons"].append({"name": "c", "points": [[1, 1], [2, 2]], "frequency": 3.0})
    out = rewrite(text, old, new)
    assert tomllib.loads(out) == new
    assert out.startswith("# top\n[scene]\nfps = 30   # rate\nperiod = 4.0\n")
    assert "frequency = 1.5  # slow" in out and 'name = "b"' not in out
    assert 'points = [[1, 1], [2, 2]]' in out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_stop_it(tmp_path, sig):
    scene = write_tiny_scene(tmp_path / "scene")
    p = PreviewProcess(scene)
    assert p.json("GET", "/api/scene")[0] == 200
    assert p.stop(sig) == 128 + sig


def test_bad_scene_is_exit_2_before_any_line(tmp_path):
    scene = write_tiny_scene(tmp_path / "scene")
    scene.write_text(scene.read_text().replace("frequency = 1.2", "frequency = 70"))
    proc = run_cli("preview", scene, "--no-open", timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert "layers[0].skeletons[0].frequency: got 70" in proc.stderr


@pytest.mark.slow
def test_builtin_demo_is_read_only(tmp_path):
    with PreviewProcess(env={"XDG_CACHE_HOME": str(tmp_path / "cache")}) as p:
        st = p.json("GET", "/api/scene")[1]
        assert st["read_only"] and st["scene"]["width"] == 1280
        assert p.json("PATCH", "/api/scene", {"wind": {"speed": 300}})[0] == 200
        status, body = p.json("POST", "/api/save")
        assert status == 409 and "dyntex demo DIR" in body["error"]
        scene = tmp_path / "cache"
        assert not any("speed = 300" in f.read_text() for f in scene.rglob("scene.toml"))


def test_moved_points_rebuild_one_layer_and_frames_equal_render(tmp_path):
    scene = write_tiny_scene(tmp_path / "scene")
    with PreviewProcess(scene) as p:
        s0 = p.json("GET", "/api/stats")[1]
        status, st = p.json("PATCH", "/api/scene", {"skeletons": {"stem-a": {"points": [[20.5, 61], [21, 40], [23, 9]]}}})
        assert status == 200 and st["rebuilt"] == "plan, meshes of layers [0]"
        s1 = p.json("GET", "/api/stats")[1]
        assert (s1["plan"], s1["meshes"], s1["layers_meshed"], s1["full"]) == \
            (s0["plan"] + 1, s0["meshes"] + 1, s0["layers_meshed"] + 1, s0["full"])
        status, st = p.json("PATCH", "/api/scene", {"skeletons": {"twig": {"damping_time": 0.9, "lean": 1.0}}})
        assert status == 200 and st["rebuilt"] == "plan"
        assert p.json("GET", "/api/stats")[1]["layers_meshed"] == s1["layers_meshed"]
        assert p.json("POST", "/api/save")[0] == 200
        for n in (3, 10):
            assert p.request("GET", f"/api/frame/{n}.png")[2] == render_frame(scene, n, tmp_path), n


def test_found_skeletons_are_played_not_edited(tmp_path):
    scene = write_tiny_scene(tmp_path / "scene")
    text = scene.read_text()
    i = text.index("[[layers.skeletons]]")
    text = text[:i] + text[text.index("[[layers]]", i):]
    scene.write_text(text.replace('image = "back.png"\n', 'image = "back.png"\nskeletons = "auto"\n', 1))
    with PreviewProcess(scene) as p:
        st = p.json("GET", "/api/scene")[1]
        found = st["layers"][0]["skeletons"]
        assert found and not st["layers"][0]["editable"] and st["layers"][1]["editable"]
        status, body = p.json("PATCH", "/api/scene", {"skeletons": {found[0]["name"]: {"frequency": 1.5}}})
        assert status == 400 and "dyntex skeletonize" in body["error"] and body["key"] == f"skeletons.{found[0]['name']}"
        assert p.json("PATCH", "/api/scene", {"remove": [found[0]["name"]]})[0] == 400
        assert p.json("PATCH", "/api/scene", {"add": [{"layer": 0, "points": [[1, 60], [1, 30]]}]})[0] == 400
        status, st = p.json("PATCH", "/api/scene", {"wind": {"speed": 90}, "skeletons": {"twig": {"frequency": 2.5}}})
        assert status == 200
        assert p.json("POST", "/api/save")[0] == 200
        saved = scene.read_text()
        assert 'skeletons = "auto"' in saved and "speed = 90" in saved
        assert run_cli("check", scene).returncode == 0
        assert p.request("GET", "/api/frame/4.png")[2] == render_frame(scene, 4, tmp_path)


def test_a_port_in_use_is_exit_2(tmp_path):
    scene = write_tiny_scene(tmp_path / "scene")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        proc = run_cli("preview", scene, "--no-open", "--port", s.getsockname()[1], timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert "cannot listen there" in proc.stderr
