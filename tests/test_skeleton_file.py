"""Skeleton files (``skeletons = "front.npz"`` on a layer table; dyntex_cl.scene.skeleton_file).

A layer's skeletons in an .npz give the same scene as the same skeletons in TOML tables, with the same
rules and the same messages (the key path names the file and the row); a bad file is an input error,
never a traceback; the file is an input of the scene (prepared-rig key, never overwritten).
"""

from __future__ import annotations

import dataclasses
import os
import random
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

import dyntex_cl.scene.parse as P
from dyntex_cl.errors import InputError
from dyntex_cl.scene import build_rig
from dyntex_cl.scene.model import MAX_COORD_PX, MAX_DAMPING_S, MIN_DAMPING_S, MIN_FREQ_HZ
from dyntex_cl.scene.parse import load_scene
from dyntex_cl.scene.skeleton_file import (SkeletonColumns, bad_rows, skeleton_arrays, skeleton_file_bytes,
                                           write_skeleton_file)

from conftest import run_cli, write_tiny_scene

# the front layer's two skeletons of conftest.TINY_SCENE, as skeleton-file rows
FRONT = [
    {"name": "stem-b", "points": [[52.5, 62.0], [52.5, 40.0], [52.5, 14.0]], "frequency": 0.9, "amplitude": 3.0,
     "damping_time": 1.2, "modes": 2},
    {"name": "twig", "points": [[53.0, 29.5], [62.0, 25.0], [71.0, 20.5]], "frequency": 2.0, "amplitude": 1.5,
     "damping_time": 0.5, "modes": 1, "parent": "stem-b"},
]
KEY = "layers[1].skeletons: front.npz: row"


def _side_scene(folder: Path, arrays: dict | None = None, ref: str = "front.npz") -> Path:
    """The tiny scene with its front layer's skeletons in ``folder/ref`` (``arrays``, default FRONT's)."""
    toml = write_tiny_scene(folder)
    text = toml.read_text()
    head, tail = text.split('offset = [4, 0]\n', 1)
    (folder / "side.toml").write_text(head + f'offset = [4, 0]\nskeletons = "{ref}"\n')
    if arrays is not None:
        (folder / ref).write_bytes(skeleton_file_bytes(arrays))
    elif ref == "front.npz":
        write_skeleton_file(folder / ref, FRONT)
    return folder / "side.toml"


def _plain(scene) -> list:
    return [dataclasses.replace(s, key="") for s in scene.skeletons]


def _same_rig(a, b) -> None:
    ra, rb = build_rig(a), build_rig(b)
    for f in dataclasses.fields(ra):
        x, y = getattr(ra, f.name), getattr(rb, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        elif f.name == "levels":
            assert len(x) == len(y) and all(np.array_equal(u, v) for u, v in zip(x, y))
        else:
            assert x == y, f.name


def _error(path) -> str:
    with pytest.raises(InputError) as exc:
        load_scene(path)
    return str(exc.value)


# ---------------------------------------------------------------------------
# the same scene as TOML tables


def test_tiny_scene_from_a_skeleton_file_is_the_toml_scene(tmp_path):
    side = _side_scene(tmp_path)
    a, b = load_scene(tmp_path / "scene.toml"), load_scene(side)
    assert _plain(a) == _plain(b) and repr(_plain(a)) == repr(_plain(b))
    _same_rig(a, b)
    assert b.skeletons[1].key == f"{KEY} 0 ('stem-b')" and b.skeletons[2].key == f"{KEY} 1 ('twig')"
    assert b.layers[1].skeleton_file == (tmp_path / "front.npz").resolve() and b.layers[0].skeleton_file is None


def test_demo_with_skeleton_files_is_the_demo_in_toml(tmp_path):
    from dyntex_cl.demo.painter import write_demo

    toml = write_demo(tmp_path / "t", skeletons=60, size=(320, 180), seed=5, skeleton_files=False)
    side = write_demo(tmp_path / "s", skeletons=60, size=(320, 180), seed=5, skeleton_files=True)
    assert not list((tmp_path / "t").glob("*.npz"))
    files = sorted(p.name for p in (tmp_path / "s").glob("*.npz"))
    assert files and "[[layers.skeletons]]" not in side.read_text()
    a, b = load_scene(toml), load_scene(side)
    assert len(a.skeletons) == 60 and _plain(a) == _plain(b) and repr(_plain(a)) == repr(_plain(b))
    _same_rig(a, b)
    assert sorted(layer.skeleton_file.name for layer in b.layers) == files
    # the same arguments give the same bytes
    again = write_demo(tmp_path / "s2", skeletons=60, size=(320, 180), seed=5, skeleton_files=True)
    for name in files:
        assert (again.parent / name).read_bytes() == (tmp_path / "s" / name).read_bytes()


def test_demo_writes_skeleton_files_past_the_threshold(tmp_path, monkeypatch):
    from dyntex_cl.demo import painter as demo

    assert demo.SKELETON_FILE_ABOVE == 2000
    small = demo.write_demo(tmp_path / "a", skeletons=40, size=(320, 180))
    assert not list(small.parent.glob("*.npz"))
    monkeypatch.setattr(demo, "SKELETON_FILE_ABOVE", 39)
    big = demo.write_demo(tmp_path / "b", skeletons=40, size=(320, 180))
    assert list(big.parent.glob("*.npz")) and 'skeletons = "' in big.read_text()
    assert _plain(load_scene(small)) == _plain(load_scene(big))


def test_float32_points_and_integer_columns_read_as_the_tables_values(tmp_path):
    arrays = skeleton_arrays(FRONT)
    arrays["points"] = arrays["points"].astype(np.float32)       # every value is exact in float32
    arrays["modes"] = arrays["modes"].astype(np.uint8)
    arrays["offsets"] = arrays["offsets"].astype(np.int32)
    b = load_scene(_side_scene(tmp_path, arrays))
    assert _plain(load_scene(tmp_path / "scene.toml")) == _plain(b)
    assert all(type(c) is float for s in b.skeletons for p in s.points for c in p)
    assert all(type(s.modes) is int for s in b.skeletons)


def test_left_out_columns_take_the_tables_defaults(tmp_path):
    arrays = {k: v for k, v in skeleton_arrays(FRONT).items() if k in ("offsets", "points", "frequency")}
    s = load_scene(_side_scene(tmp_path, arrays)).layers[1].skeletons
    assert [k.name for k in s] == ["front-0", "front-1"]
    assert (s[0].amplitude_px, s[0].damping_time_s, s[0].lean_px, s[0].modes, s[0].parent,
            s[0].base_excitation) == (10.0, 1.0, 0.0, 3, "", 1.0)


# ---------------------------------------------------------------------------
# values: the tables' rules and messages


def _toml_with(folder: Path, row: int, key: str, text: str) -> Path:
    """The tiny scene with ``key = text`` set on the front layer's skeleton ``row`` (TOML)."""
    toml = write_tiny_scene(folder)
    name = FRONT[row]["name"]
    body = toml.read_text()
    start = body.index(f'name = "{name}"')
    end = body.find("\n[[", start)
    end = len(body) if end < 0 else end
    block = body[start:end]
    lines = [ln for ln in block.split("\n") if not ln.startswith(f"{key} = ")]
    lines.insert(1, f"{key} = {text}")
    toml.write_text(body[:start] + "\n".join(lines) + body[end:])
    return toml


VALUE_CASES = [
    # (row, key, value in the file, the same value in TOML)
    (0, "frequency", 6.0, "6.0"),                 # not below fps / 2 = 6
    (1, "frequency", float("nan"), "nan"),
    (0, "frequency", float("inf"), "inf"),
    (0, "frequency", 0.0, "0.0"),
    (1, "amplitude", -1.0, "-1.0"),
    (0, "amplitude", 2e6, "2e6"),
    (0, "damping_time", 1e5, "1e5"),
    (0, "damping_time", 0.0005, "0.0005"),
    (1, "damping_time", 0.002, "0.002"),          # a damping ratio over 10 at 2 Hz
    (0, "lean", -2e6, "-2e6"),
    (1, "base_excitation", 101.0, "101.0"),
    (0, "modes", 5, "5"),
    (1, "modes", 0, "0"),
]


@pytest.mark.parametrize("row,key,value,text", VALUE_CASES)
def test_a_bad_value_has_the_tables_message_with_the_files_row(tmp_path, row, key, value, text):
    arrays = skeleton_arrays(FRONT)
    if key not in arrays:
        arrays[key] = np.full(2, {"lean": 0.0, "base_excitation": 1.0}[key])
    arrays[key] = arrays[key].copy()
    arrays[key][row] = value
    got = _error(_side_scene(tmp_path / "npz", arrays))
    want = _error(_toml_with(tmp_path / "toml", row, key, text))
    name = FRONT[row]["name"]
    skey = f"layers[1].skeletons[{row}].{key}"
    assert skey in want, want
    tail = want.split(skey, 1)[1]
    assert got.endswith(f"{KEY} {row} ('{name}').{key}{tail}"), (got, want)
    assert "front.npz" in got and name in got


POINT_CASES = [
    ("nan", [[52.5, 62.0], [float("nan"), 40.0], [52.5, 14.0]], "[[52.5, 62.0], [nan, 40.0], [52.5, 14.0]]",
     "points[1]"),
    ("far", [[52.5, 62.0], [2e6, 40.0], [52.5, 14.0]], "[[52.5, 62.0], [2e6, 40.0], [52.5, 14.0]]", "points[1]"),
    ("repeat", [[52.5, 62.0], [52.5, 62.0], [52.5, 14.0]], "[[52.5, 62.0], [52.5, 62.0], [52.5, 14.0]]",
     "points[1]"),
    ("one point", [[52.5, 62.0]], "[[52.5, 62.0]]", "points"),
]


@pytest.mark.parametrize("label,points,text,where", POINT_CASES, ids=[c[0] for c in POINT_CASES])
def test_bad_points_have_the_tables_message(tmp_path, label, points, text, where):
    rows = [dict(FRONT[0], points=points), FRONT[1]]
    got = _error(_side_scene(tmp_path / "npz", skeleton_arrays(rows)))
    want = _error(_toml_with(tmp_path / "toml", 0, "points", text))
    skey = f"layers[1].skeletons[0].{where}"
    tail = want.split(skey, 1)[1]
    assert got.endswith(f"{KEY} 0 ('stem-b').{where}{tail}"), (got, want)


def test_names_unique_across_tables_and_files(tmp_path):
    rows = [FRONT[0], dict(FRONT[1], name="stem-b", parent="")]
    msg = _error(_side_scene(tmp_path / "a", skeleton_arrays(rows)))
    assert msg.endswith(f"{KEY} 1 ('stem-b').name: 'stem-b' is already the name of {KEY} 0 ('stem-b'); "
                        "expected unique skeleton names")
    rows = [dict(FRONT[0], name="stem-a"), dict(FRONT[1], parent="stem-a")]      # stem-a: the back layer's
    msg = _error(_side_scene(tmp_path / "b", skeleton_arrays(rows)))
    assert "row 0 ('stem-a').name: 'stem-a' is already the name of layers[0].skeletons[0]" in msg
    rows = [FRONT[0], dict(FRONT[1], parent="stem-c")]
    msg = _error(_side_scene(tmp_path / "c", skeleton_arrays(rows)))
    assert f"{KEY} 1 ('twig').parent: 'stem-c' is not a skeleton of this scene" in msg
    rows = [dict(FRONT[0], name="  ")] + FRONT[1:]
    assert "row 0 ('  ').name: is empty; expected a non-empty string" in _error(_side_scene(tmp_path / "d",
                                                                                         skeleton_arrays(rows)))


def test_column_rules_agree_with_the_tables_row_by_row():
    """bad_rows flags exactly the rows skeleton_table refuses; the others it makes the same skeleton from."""
    rng = random.Random(7)
    fps = 24.0
    edges = {"frequency": (MIN_FREQ_HZ, fps / 2.0), "amplitude": (0.0, MAX_COORD_PX),
             "damping_time": (MIN_DAMPING_S, MAX_DAMPING_S), "lean": (-MAX_COORD_PX, MAX_COORD_PX),
             "base_excitation": (0.0, 100.0)}

    def value(lo, hi):
        r = rng.random()
        if r < 0.1:
            return rng.choice((lo, hi, np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf), float("nan")))
        return rng.uniform(lo, hi) if r < 0.9 else rng.uniform(2 * lo - hi, 2 * hi - lo)

    rows = []
    for j in range(400):
        n = rng.randint(1, 5)
        pts = [[rng.choice((1.0, value(-MAX_COORD_PX, MAX_COORD_PX))), rng.uniform(-50, 50)] for _ in range(n)]
        if rng.random() < 0.1 and n > 1:
            pts[1] = list(pts[0])
        row = {"name": f"s{j}" if rng.random() < 0.97 else " ", "points": pts,
               **{k: value(*edges[k]) for k in edges}, "modes": rng.randint(0, 5)}
        rows.append(row)
    cols = SkeletonColumns(path=Path("/nonexistent/x.npz"), ref="x.npz", arrays=skeleton_arrays(rows))
    bad = bad_rows(cols, fps)
    ctx = P.SceneContext(Path("/nonexistent/scene.toml"))
    flagged = 0
    for j in range(len(rows)):
        try:
            P.skeleton_table(ctx, cols.row_table(j), f"k{j}", f"l-{j}", 0, fps)
            refused = False
        except InputError:
            refused = True
        assert bool(bad[j]) == refused, (j, rows[j])
        flagged += refused
    assert 50 < flagged < 350                     # both kinds are well represented


# ---------------------------------------------------------------------------
# hostile files


def _npz(path: Path, **arrays) -> None:
    buf = path.open("wb")
    np.savez(buf, **arrays)
    buf.close()


def _base(**changes) -> dict:
    a = skeleton_arrays(FRONT)
    a.update(changes)
    return {k: v for k, v in a.items() if v is not None}


HOSTILE = {
    "missing": (None, "front.npz: .npz skeleton file not found"),
    "text": (b"offsets,points\n0,1\n", "front.npz: is not an .npz archive"),
    "empty file": (b"", "front.npz: is not an .npz archive"),
    "an .npy": ("npy", "front.npz: is not an .npz archive"),
    "truncated zip": ("truncated", "front.npz: is not a readable .npz archive"),
    "empty zip": ("emptyzip", "front.npz: no array 'offsets'"),
    "pickled objects": (_base(name=np.array(["stem-b", {"x": 1}], dtype=object)),
                        "array 'name' holds Python objects (pickled data, which is never loaded)"),
    "unknown array": (_base(freq=np.ones(2)), "array 'freq': unknown (did you mean 'frequency'?)"),
    "no frequency": (_base(frequency=None), "no array 'frequency'; expected the arrays offsets, points, "
                     "frequency (and optionally name,"),
    "frequency as text": (_base(frequency=np.array(["0.9", "2"])), "array 'frequency' has dtype <U3; expected "
                          "numbers (float or integer)"),
    "complex points": (_base(points=np.zeros((6, 2), complex)), "array 'points' has dtype complex128"),
    "bool lean": (_base(lean=np.array([True, False])), "array 'lean' has dtype bool; expected numbers"),
    "float modes": (_base(modes=np.array([2.0, 1.0])), "array 'modes' has dtype float64; expected integers"),
    "numeric names": (_base(name=np.array([1, 2])), "array 'name' has dtype int64; expected strings"),
    "points of 3": (_base(points=np.zeros((6, 3))), "array 'points' has shape (6, 3); expected (P, 2)"),
    "2-d offsets": (_base(offsets=np.array([[0, 3, 6]])), "array 'offsets' has shape (1, 3); expected (N + 1,)"),
    "ragged amplitude": (_base(amplitude=np.ones(3)), "array 'amplitude' has shape (3,); expected (2,): one "
                         "value per skeleton (len(offsets) - 1 = 2)"),
    "ragged names": (_base(name=np.array(["a"])), "array 'name' has shape (1,); expected (2,)"),
    "offsets from 1": (_base(offsets=np.array([1, 3, 6])), "offsets[0] = 1; expected 0"),
    "offsets short of points": (_base(offsets=np.array([0, 3, 5])), "offsets[2] = 5; expected len(points) = 6"),
    "offsets decreasing": (_base(offsets=np.array([0, 4, 2, 6]), frequency=np.ones(3), name=None, amplitude=None,
                                 damping_time=None, modes=None, parent=None),
                           "offsets[2] = 2 is less than offsets[1] = 4; expected offsets that never decrease"),
    "offsets past points": (_base(offsets=np.array([0, 9, 6], np.uint64)), "offsets[1] = 9 is past len(points)"),
    "huge uint offsets": (_base(offsets=np.array([0, 2**64 - 1, 6], np.uint64)), "is past len(points) = 6"),
}


@pytest.mark.parametrize("case", list(HOSTILE), ids=list(HOSTILE))
def test_a_hostile_skeleton_file_is_an_input_error(tmp_path, case):
    content, fragment = HOSTILE[case]
    side = _side_scene(tmp_path)
    target = tmp_path / "front.npz"
    target.unlink()
    if isinstance(content, dict):
        _npz(target, **content)
    elif isinstance(content, bytes):
        target.write_bytes(content)
    elif content == "npy":
        np.save(target.open("wb"), np.zeros(3))
    elif content == "truncated":
        data = skeleton_file_bytes(skeleton_arrays(FRONT))
        target.write_bytes(data[:len(data) // 2])
    elif content == "emptyzip":
        zipfile.ZipFile(target, "w").close()
    msg = _error(side)
    assert msg.startswith(f"{side}: layers[1].skeletons: ") and fragment in msg, msg


def test_symlink_loop_fifo_and_folder(tmp_path):
    side = _side_scene(tmp_path)
    target = tmp_path / "front.npz"
    target.unlink()
    target.symlink_to(target)
    assert "front.npz: .npz skeleton file" in _error(side) and "cannot be opened" in _error(side)
    target.unlink()
    os.mkfifo(target)
    assert "is a FIFO (named pipe); expected a regular file" in _error(side)
    target.unlink()
    target.mkdir()
    assert "is a folder, expected an .npz skeleton file" in _error(side)


def test_the_command_line_says_why_with_exit_status_2(tmp_path):
    side = _side_scene(tmp_path)
    target = tmp_path / "front.npz"
    target.unlink()
    os.mkfifo(target)
    p = run_cli("check", side, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "is a FIFO" in p.stderr, p.stderr
    target.unlink()
    _npz(target, **_base(name=np.array(["stem-b", None], dtype=object)))
    p = run_cli("check", side, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "holds Python objects" in p.stderr, p.stderr


def test_where_a_skeleton_file_may_be_named(tmp_path):
    side = _side_scene(tmp_path)
    text = side.read_text()
    side.write_text(text.replace('skeletons = "front.npz"\n', 'skeletons = "front.npz"\nfrequency = 2.0\n'))
    assert "layers[1].frequency: sets how skeletons are made" in _error(side)
    assert "give it as an array of the skeleton file instead" in _error(side)
    side.write_text(text.replace('skeletons = "front.npz"\n', "") + '\n[rig]\nskeletons = "front.npz"\n')
    assert "rig.skeletons: got 'front.npz'; a skeleton file holds the skeletons of one layer" in _error(side)
    side.write_text(text.replace("front.npz", "front.csv"))
    assert "or of an .npz skeleton file" in _error(side)


# ---------------------------------------------------------------------------
# an input of the scene: check, skeletonize, the prepared-rig store


def test_check_says_where_the_skeletons_come_from(tmp_path):
    side = _side_scene(tmp_path)
    p = run_cli("check", side, check=True)
    assert "[1] front: front.png 96x64 at (4, 0), 2 skeletons from front.npz" in p.stdout
    assert "[0] back: back.png 96x64 at (0, 0), 1 skeletons\n" in p.stdout and "valid" in p.stdout


def test_skeletonize_spells_the_files_skeletons_out_and_never_overwrites_it(tmp_path):
    side = _side_scene(tmp_path)
    p = run_cli("skeletonize", side, "-o", tmp_path / "front.npz", "--force")
    assert p.returncode == 2 and "is an input of the scene" in p.stderr, p.stderr
    run_cli("skeletonize", side, "-o", tmp_path / "out.toml", check=True)
    out = tmp_path / "out.toml"
    assert "skeletons.npz" not in out.read_text() and out.read_text().count("[[layers.skeletons]]") == 3
    assert _plain(load_scene(out)) == _plain(load_scene(side))


def test_the_store_key_follows_the_skeleton_file(tmp_path):
    from dyntex_cl.io.writer import scene_inputs

    side = _side_scene(tmp_path)
    assert (tmp_path / "front.npz").resolve() in scene_inputs(load_scene(side))
    store = tmp_path / "store"

    def key(out):
        p = run_cli("render", side, "-o", tmp_path / out / "f.####.png", "--frames", "0", "--cache", store)
        assert p.returncode == 0, p.stderr
        return re.search(r"prepared rig ([0-9a-f]{12})", p.stdout).group(1)

    first_key = key("a")
    assert key("b") == first_key
    first = (tmp_path / "front.npz").read_bytes()
    write_skeleton_file(tmp_path / "front.npz", [dict(FRONT[0], frequency=1.1), FRONT[1]])
    assert key("c") != first_key                           # the scene file is the same: the key is the file's
    (tmp_path / "front.npz").write_bytes(first)
    assert key("d") == first_key


def test_a_layered_files_layer_takes_a_skeleton_file_by_name(tmp_path):
    from test_artwork import sprite, write_ora

    write_ora(tmp_path / "art.ora", (32, 24), [("layer", "Grass", sprite(10, 12, (60, 160, 60), 8), 3, 12, 1.0, True),
                                               ("layer", "Sky", sprite(24, 32, (120, 160, 220), 7), 0, 0, 1.0, True)])
    write_skeleton_file(tmp_path / "grass.npz", [{"name": "blade", "points": [[5.0, 9.0], [5.0, 1.0]],
                                                  "frequency": 1.5}])
    (tmp_path / "s.toml").write_text('layers = "art.ora"\n[scene]\nfps = 24\nperiod = 1.0\n'
                                     '[rig.layers.Grass]\nskeletons = "grass.npz"\n')
    sc = load_scene(tmp_path / "s.toml")
    grass = [layer for layer in sc.layers if layer.name == "Grass"][0]
    assert grass.skeleton_file == (tmp_path / "grass.npz").resolve()
    assert [(s.name, s.points, s.freq_hz) for s in sc.skeletons] == [("blade", ((5.0, 9.0), (5.0, 1.0)), 1.5)]


def test_the_run_reports_scene_hash_covers_the_skeleton_file(tmp_path):
    from dyntex_cl.commands.render import scene_hash

    side = _side_scene(tmp_path)
    before = scene_hash(load_scene(side))
    write_skeleton_file(tmp_path / "front.npz", [dict(FRONT[0], amplitude=2.5), FRONT[1]])
    assert scene_hash(load_scene(side)) != before


def test_a_file_of_no_skeletons_is_a_layer_without_any(tmp_path):
    arrays = {"offsets": np.zeros(1, np.int64), "points": np.zeros((0, 2)), "frequency": np.zeros(0)}
    sc = load_scene(_side_scene(tmp_path, arrays))
    assert sc.layers[1].skeletons == () and [s.name for s in sc.skeletons] == ["stem-a"]


def test_simulate_never_writes_its_motion_cache_over_the_skeleton_file(tmp_path):
    side = _side_scene(tmp_path)
    before = (tmp_path / "front.npz").read_bytes()
    p = run_cli("simulate", side, "-o", tmp_path / "front.npz")
    assert p.returncode == 2 and "is an input of the scene" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert (tmp_path / "front.npz").read_bytes() == before
