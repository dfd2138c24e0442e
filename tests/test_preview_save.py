"""Save of dyntex preview: every layout ``dyntex check`` accepts written back (then checked by ``dyntex
check``), the file's mode, owner and group kept, hard links said, and a Save that cannot be written (a
read-only file system, a full one, the folder gone) answered JSON with the file as it was and the edits
kept for a later Save (issue 26)."""

from __future__ import annotations

import os
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

from conftest import run_cli, write_tiny_scene

HEAD = "# my meadow: keep this comment\n"
SCENE = """[scene]  # the frame
width = 96
height = 64
fps = 12
period = 1.0
background = [0.2, 0.3, 0.5, 1.0]
seed = 3
"""
WIND = """
[wind]  # gusts from the left
speed = 200.0
turbulence = 0.4
gust_size = 100.0
"""
BACK_0 = "points = [[20.5, 61], [20.5, 40], [20.5, 20], [20.5, 8]], frequency = 1.2"
NAMED = 'name = "named", points = [[24.5, 61], [24.5, 30]], frequency = 1.0'
STEM_B = 'name = "stem-b", points = [[52.5, 62], [52.5, 40], [52.5, 14]], frequency = 0.9'


def _tables(inline: str) -> str:
    return "\n".join(kv.strip() for kv in _split(inline)) + "\n"


def _split(inline: str) -> list:
    """``a = 1, b = [[1, 2]]`` -> its key = value pairs (commas inside brackets kept)."""
    out, depth, cur = [], 0, ""
    for ch in inline:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    return out + [cur]


LAYOUTS = {
    # arrays of tables, an unnamed skeleton before a named one
    "tables": HEAD + SCENE + WIND + f"""
[[layers]]
name = "back"
image = "back.png"

[[layers.skeletons]]   # the first stem, unnamed
{_tables(BACK_0)}
[[layers.skeletons]]
{_tables(NAMED)}
[[layers]]
name = "front"
image = "front.png"
offset = [4, 0]

[[layers.skeletons]]
{_tables(STEM_B)}""",
    # skeletons as inline arrays of inline tables (one over several lines, with a comment)
    "inline_arrays": HEAD + SCENE + WIND + f"""
[[layers]]
name = "back"
image = "back.png"
skeletons = [ # the back stems
  {{{BACK_0}}},
  {{{NAMED}}},
]

[[layers]]
name = "front"
image = "front.png"
offset = [4, 0]
skeletons = [{{{STEM_B}}}]
""",
    # every table inline
    "inline_tables": HEAD + f"""scene = {{width = 96, height = 64, fps = 12, period = 1.0, background = [0.2, 0.3, 0.5, 1.0], seed = 3}}
wind = {{speed = 200.0, turbulence = 0.4, gust_size = 100.0}}  # gusts from the left
layers = [
  {{name = "back", image = "back.png", skeletons = [{{{BACK_0}}}, {{{NAMED}}}]}},
  {{name = "front", image = "front.png", offset = [4, 0], skeletons = [{{{STEM_B}}}]}},
]
""",
    # dotted keys, a layer without skeletons yet
    "dotted": HEAD + f"""scene.width = 96
scene.height = 64
scene.fps = 12
scene.period = 1.0  # one second
scene.background = [0.2, 0.3, 0.5, 1.0]
scene.seed = 3
wind.speed = 200.0
wind.turbulence = 0.4  # gusts from the left
wind.gust_size = 100.0

[[layers]]
name = "back"
image = "back.png"

[[layers.skeletons]]
{_tables(BACK_0)}
[[layers.skeletons]]
{_tables(NAMED)}
[[layers]]
name = "front"
image = "front.png"
offset = [4, 0]
skeletons = [{{{STEM_B}}}]

[[layers]]
name = "empty"
image = "front.png"
""",
}

EDITS = [
    {"wind": {"speed": 150.0, "direction": 10.0}, "scene": {"seed": 4}},
    {"skeletons": {"back-0": {"frequency": 1.1, "amplitude": 4.0}, "named": {"lean": 1.0},
                   "stem-b": {"frequency": 0.8}}},
    {"add": [{"layer": "back", "points": [[30.5, 60], [30.5, 20]]},
             {"layer": 1, "name": "nb", "points": [[60, 60], [60, 30]]}]},
    {"remove": ["named"]},
    {"skeletons": {"back-0": {"points": [[20.5, 61], [21.5, 40], [20.5, 8]]}}},
]


def _session(folder: Path, text: str):
    from dyntex_cl.preview.session import SceneSession

    scene = write_tiny_scene(folder)
    scene.write_text(text)
    return scene, SceneSession(scene.resolve())


def _edit(session, patch):
    doc, scene, _ = session.patch(patch)
    session.commit(doc, scene)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_save_writes_every_layout_check_accepts(tmp_path, layout):
    text = LAYOUTS[layout]
    if layout == "dotted":
        EDITS_HERE = EDITS + [{"add": [{"layer": "empty", "points": [[70, 60], [70, 30]]}]}]
    else:
        EDITS_HERE = EDITS
    scene, s = _session(tmp_path / "scene", text)
    assert run_cli("check", scene).returncode == 0           # the layout is one check accepts
    for patch in EDITS_HERE:
        _edit(s, patch)
        s.save()                                              # each edit saved: the next edits the saved file
        assert tomllib.loads(scene.read_text()) == s.doc
    saved = scene.read_text()
    assert saved.startswith(HEAD) and "# gusts from the left" in saved
    proc = run_cli("check", scene)
    assert proc.returncode == 0, proc.stderr
    # the saved file is the edited scene: the skeletons, their values, in order
    from dyntex_cl.scene.parse import load_scene

    sc = load_scene(scene)
    assert [x.name for x in sc.skeletons][:2] == ["back-0", "back-new-1"] and "named" not in sc.skeleton_index()
    assert sc.skeletons[0].freq_hz == 1.1 and sc.skeletons[0].points[1] == (21.5, 40.0)
    assert sc.wind.speed_px_s == 150.0 and sc.seed == 4
    assert {x.name for x in sc.skeletons} >= {"stem-b", "nb"}


def test_save_of_an_inline_array_through_the_server(tmp_path):
    """The layout that answered 500 with a traceback (issue 26): a skeleton added to an inline array, by
    HTTP to a real process, saved, then checked; every later Save works too."""
    from preview_server import PreviewProcess

    scene = write_tiny_scene(tmp_path / "scene")
    scene.write_text(LAYOUTS["inline_arrays"])
    with PreviewProcess(scene) as p:
        for patch in EDITS:
            status, body = p.json("PATCH", "/api/scene", patch)
            assert status == 200, body
            status, body = p.json("POST", "/api/save")
            assert status == 200, body
            _same_skeletons(p, scene)
        err = p.stderr_text()
    assert "Traceback" not in err, err
    assert "# the back stems" in scene.read_text()
    assert run_cli("check", scene).returncode == 0


def _same_skeletons(p, scene) -> None:
    """The saved file names the skeletons the server holds, per layer, in order, with their values."""
    st = p.json("GET", "/api/scene")[1]
    saved = tomllib.loads(scene.read_text())["layers"]
    want = [[(s["name"], s["frequency"]) for s in layer["skeletons"]] for layer in st["layers"]]
    got = [[(t.get("name", f"{lt['name']}-{j}"), t["frequency"]) for j, t in enumerate(lt["skeletons"])]
           for lt in saved]
    assert got == want


def test_save_keeps_mode_owner_and_group(tmp_path):
    scene, s = _session(tmp_path / "scene", LAYOUTS["tables"])
    os.chmod(scene, 0o600)
    if os.geteuid() == 0:
        os.chown(scene, 1234, 1235)
    before = os.stat(scene)
    _edit(s, {"wind": {"speed": 120.0}})
    s.save()
    after = os.stat(scene)
    assert after.st_ino != before.st_ino                     # a new file, renamed over the old one
    assert (after.st_mode, after.st_uid, after.st_gid) == (before.st_mode, before.st_uid, before.st_gid)
    assert oct(after.st_mode & 0o777) == "0o600"
    if os.geteuid() == 0:
        assert (after.st_uid, after.st_gid) == (1234, 1235)
    assert tomllib.loads(scene.read_text())["wind"]["speed"] == 120.0
    assert [p.name for p in scene.parent.iterdir() if "save-tmp" in p.name] == []


def test_save_over_a_hard_link_says_so(tmp_path):
    scene, s = _session(tmp_path / "scene", LAYOUTS["tables"])
    other = tmp_path / "other-name.toml"
    os.link(scene, other)
    _edit(s, {"wind": {"speed": 120.0}})
    out = s.save()
    assert "hard link" in out["note"] and "keep the text as it was" in out["note"]
    assert tomllib.loads(scene.read_text())["wind"]["speed"] == 120.0
    assert other.read_text() == LAYOUTS["tables"]             # the other link: the old text, whole


# ---------------------------------------------------------------- a Save that cannot be written

def _mount(*args) -> subprocess.CompletedProcess:
    return subprocess.run(["mount", *map(str, args)], capture_output=True, text=True)


@pytest.fixture
def small_fs(tmp_path):
    """A 256 KiB tmpfs of our own (root and mount needed)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root and mount(8) for a tmpfs and a read-only remount")
    point = tmp_path / "fs"
    point.mkdir()
    proc = _mount("-t", "tmpfs", "-o", "size=256k", "tmpfs", point)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
    try:
        yield point
    finally:
        if subprocess.run(["umount", str(point)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(point)], capture_output=True)


def test_a_save_that_cannot_be_written_is_json_and_keeps_file_and_edits(small_fs):
    from preview_server import PreviewProcess

    scene = write_tiny_scene(small_fs / "scene")
    scene.write_text(LAYOUTS["tables"])
    original = scene.read_bytes()
    with PreviewProcess(scene) as p:
        assert p.json("PATCH", "/api/scene", {"wind": {"speed": 111.0}})[0] == 200

        # a read-only file system
        proc = _mount("-o", "remount,ro", small_fs)
        assert proc.returncode == 0, proc.stderr
        try:
            status, body = p.json("POST", "/api/save")
        finally:
            assert _mount("-o", "remount,rw", small_fs).returncode == 0
        assert 400 <= status < 600 and status != 500, (status, body)
        assert "EROFS" in body["error"] and "Read-only file system" in body["error"], body
        assert scene.read_bytes() == original
        assert p.json("GET", "/api/scene")[1]["dirty"] is True

        # a full one
        filler = small_fs / "filler"
        fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o600)
        try:
            while os.write(fd, b"\0" * 4096):
                pass
        except OSError:
            pass
        finally:
            os.close(fd)
        assert p.json("PATCH", "/api/scene", {"wind": {"speed": 112.0}})[0] == 200
        status, body = p.json("POST", "/api/save")
        assert status == 507 and "ENOSPC" in body["error"] and "No space left" in body["error"], (status, body)
        assert scene.read_bytes() == original
        assert sorted(x.name for x in scene.parent.iterdir()) == ["back.png", "front.png", "scene.toml"]
        filler.unlink()

        # the folder gone
        moved = small_fs / "moved"
        scene.parent.rename(moved)
        status, body = p.json("POST", "/api/save")
        assert 400 <= status < 600 and status != 500 and "No such file" in body["error"], (status, body)
        moved.rename(scene.parent)
        assert scene.read_bytes() == original

        # fixed: the edits are saved
        status, body = p.json("POST", "/api/save")
        assert status == 200, body
        assert tomllib.loads(scene.read_text())["wind"]["speed"] == 112.0
        assert scene.read_text().startswith(HEAD)
        assert p.json("GET", "/api/scene")[1]["dirty"] is False
        err = p.stderr_text()
    assert "Traceback" not in err, err
    assert run_cli("check", scene).returncode == 0


def test_save_into_a_read_only_folder_keeps_file_and_edits(tmp_path):
    """Without root: a 0555 folder (root writes into one anyway: the read-only mount above covers it)."""
    from dyntex_cl.preview.session import PatchError

    if os.geteuid() == 0:
        pytest.skip("root writes into a 0555 folder; the read-only file system test covers root")
    scene, s = _session(tmp_path / "scene", LAYOUTS["tables"])
    original = scene.read_bytes()
    _edit(s, {"wind": {"speed": 120.0}})
    os.chmod(scene.parent, 0o555)
    try:
        with pytest.raises(PatchError) as info:
            s.save()
    finally:
        os.chmod(scene.parent, 0o755)
    assert info.value.status == 409 and "EACCES" in info.value.error
    assert scene.read_bytes() == original
    s.save()
    assert tomllib.loads(scene.read_text())["wind"]["speed"] == 120.0
