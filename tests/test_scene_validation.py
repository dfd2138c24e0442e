"""Scene file validation (CONTRACT.md "Scene file"; dyntex_cl.scene.parse).

Every bad scene must raise InputError with a message naming the file, the key
path (``layers[1].skeletons[0].frequency``) and what was expected. The table
below starts from one valid scene and breaks one thing at a time.
"""

from __future__ import annotations

import math
import re
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from dyntex_cl.errors import InputError, SceneError
from dyntex_cl.io.writer import write_image
from dyntex_cl.scene.parse import depth_order, load_scene, parse_scene

from conftest import paint_bar, run_cli

GOOD = """\
[scene]
width = 96
height = 64
fps = 24
period = 2.0
background = [0.2, 0.3, 0.5, 1.0]
seed = 3

[wind]
speed = 200.0
direction = 10.0
turbulence = 0.4
gust_size = 100.0
strength = 1.0

[[layers]]
name = "back"
image = "back.png"

[[layers.skeletons]]
name = "stem-a"
points = [[20.5, 61.0], [20.5, 40.0], [20.5, 8.0]]
frequency = 1.2
amplitude = 3.0
damping_time = 0.8
lean = 2.0
modes = 3

[[layers]]
name = "front"
image = "front.png"
offset = [4, 0]

[[layers.skeletons]]
name = "stem-b"
points = [[52.5, 62.0], [52.5, 14.0]]
frequency = 0.9
amplitude = 3.5
damping_time = 1.2
modes = 2

[[layers.skeletons]]
name = "twig"
points = [[53.0, 29.5], [71.0, 20.5]]
frequency = 2.0
amplitude = 1.5
damping_time = 0.5
modes = 1
parent = "stem-b"
base_excitation = 0.5
"""

SK_A = "layers[0].skeletons[0]"
SK_B = "layers[1].skeletons[0]"
TWIG = "layers[1].skeletons[1]"


def _png_0x0() -> bytes:
    """A PNG whose header claims 0x0 pixels (OpenImageIO refuses to write one)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 0, 0, 8, 6, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b""))


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    """Images the scenes name: two good layers, and bad files of several kinds."""
    d = tmp_path_factory.mktemp("scenes")
    write_image(d / "back.png", paint_bar(96, 64, 17, 24, 6, 62, (90, 160, 60)), unassociated=True)
    write_image(d / "front.png", paint_bar(96, 64, 49, 56, 12, 63, (150, 110, 60)), unassociated=True)
    (d / "text.png").write_text("this is text, not a PNG\n")
    (d / "empty.png").write_bytes(b"")
    (d / "zero.png").write_bytes(_png_0x0())
    (d / "folder.png").mkdir()
    return d


def _sub(text: str, old: str, new: str) -> str:
    """Replace the one occurrence of ``old``; fail loudly if the table entry went stale."""
    assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times in the base scene"
    return text.replace(old, new)


def _in_section(text: str, header: str, index: int, old: str, new: str) -> str:
    """Replace ``old`` inside the ``index``-th section that starts with ``header``."""
    parts = re.split(r"(?m)^(?=\[)", text)
    hits = [i for i, p in enumerate(parts) if p.startswith(header + "\n")]
    i = hits[index]
    assert parts[i].count(old) == 1, (header, index, old)
    parts[i] = parts[i].replace(old, new)
    return "".join(parts)


def sub(old, new):
    return lambda t: _sub(t, old, new)


def sk(index, old, new):
    return lambda t: _in_section(t, "[[layers.skeletons]]", index, old, new)


def layer(index, old, new):
    return lambda t: _in_section(t, "[[layers]]", index, old, new)


def after(header_line, extra):
    return lambda t: _sub(t, header_line + "\n", header_line + "\n" + extra + "\n")


# (id, mutation of GOOD, key path, fragments of the expectation)
BAD = [
    # wrong types
    ("width-string", sub("width = 96", 'width = "96"'), "scene.width", ["got '96'", "expected an integer"]),
    ("width-float", sub("width = 96", "width = 96.5"), "scene.width", ["expected an integer"]),
    ("width-bool", sub("width = 96", "width = true"), "scene.width", ["got True", "expected an integer"]),
    ("period-bool", sub("period = 2.0", "period = false"), "scene.period", ["got False", "expected a number"]),
    ("frequency-bool", sk(1, "frequency = 0.9", "frequency = true"), f"{SK_B}.frequency", ["expected a number"]),
    ("frequency-string", sk(0, "frequency = 1.2", 'frequency = "fast"'), f"{SK_A}.frequency", ["expected a number"]),
    ("modes-float", sk(0, "modes = 3", "modes = 2.0"), f"{SK_A}.modes", ["got 2.0", "expected an integer"]),
    ("seed-float", sub("seed = 3", "seed = 1.5"), "scene.seed", ["expected an integer"]),
    ("image-number", layer(0, 'image = "back.png"', "image = 5"), "layers[0].image", ["expected a string"]),
    ("parent-number", sk(2, 'parent = "stem-b"', "parent = 3"), f"{TWIG}.parent", ["expected a string"]),
    ("name-number", layer(1, 'name = "front"', "name = 7"), "layers[1].name", ["expected a string"]),
    ("offset-short", layer(1, "offset = [4, 0]", "offset = [4]"), "layers[1].offset",
     ["expected a point [x, y] of two numbers"]),
    ("offset-bool", layer(1, "offset = [4, 0]", "offset = [4, true]"), "layers[1].offset", ["expected a point"]),
    ("wind-not-table", lambda t: "wind = 5\n" + _sub(_sub(t, "[wind]\n", ""), "speed = 200.0\ndirection = 10.0\n"
                                                       "turbulence = 0.4\ngust_size = 100.0\nstrength = 1.0\n", ""),
     "wind", ["got 5", "expected a table [wind]"]),
    ("skeletons-not-array", lambda t: t + '\n[[layers]]\nname = "extra"\nimage = "back.png"\nskeletons = 5\n',
     "layers[2].skeletons", ["got 5", "expected an array of [[layers.skeletons]] tables"]),
    ("background-short", sub("background = [0.2, 0.3, 0.5, 1.0]", "background = [0.2, 0.3]"), "scene.background",
     ["expected [r, g, b, a] linear values or an image path"]),
    ("background-alpha", sub("background = [0.2, 0.3, 0.5, 1.0]", "background = [0.2, 0.3, 0.5, 2.0]"),
     "scene.background", ["alpha 2", "expected alpha in [0, 1]"]),
    ("background-nan", sub("background = [0.2, 0.3, 0.5, 1.0]", "background = [nan, 0.3, 0.5, 1.0]"),
     "scene.background", ["expected finite values >= 0"]),
    # missing keys
    ("scene-missing", lambda t: t.replace("[scene]\n", "[unused]\n", 1).replace("[unused]", "# [scene]", 1)
     .replace("width = 96\nheight = 64\nfps = 24\nperiod = 2.0\nbackground = [0.2, 0.3, 0.5, 1.0]\nseed = 3\n", ""),
     "scene", ["missing", "[scene]"]),
    ("fps-missing", sub("fps = 24\n", ""), "scene.fps", ["missing; this key is required"]),
    ("width-missing", sub("width = 96\n", ""), "scene.width", ["missing"]),
    ("layers-missing", lambda t: t[:t.index("[[layers]]")], "layers", ["missing; expected at least one [[layers]]"]),
    ("image-missing", layer(1, 'image = "front.png"\n', ""), "layers[1].image", ["missing"]),
    ("frequency-missing", sk(2, "frequency = 2.0\n", ""), f"{TWIG}.frequency", ["missing"]),
    ("points-missing", sk(0, "points = [[20.5, 61.0], [20.5, 40.0], [20.5, 8.0]]\n", ""), f"{SK_A}.points",
     ["missing", "at least two distinct points"]),
    # unknown keys, with did-you-mean
    ("unknown-scene-key", after("[scene]", "widht = 5"), "scene.widht", ["unknown key", "did you mean 'width'?"]),
    ("unknown-top-table", lambda t: t + "\n[wnd]\nspeed = 3.0\n", "wnd", ["unknown key", "did you mean 'wind'?"]),
    ("unknown-wind-key", after("[wind]", "gust_sise = 3.0"), "wind.gust_sise", ["did you mean 'gust_size'?"]),
    ("unknown-layer-key", layer(0, 'name = "back"', 'name = "back"\nopacity = 0.5'), "layers[0].opacity",
     ["unknown key", "expected one of"]),
    ("unknown-skeleton-key", sk(1, "modes = 2", "modes = 2\nfrequncy = 3.0"), f"{SK_B}.frequncy",
     ["did you mean 'frequency'?"]),
    # zero, negative, NaN, inf, out of range
    ("width-zero", sub("width = 96", "width = 0"), "scene.width", ["got 0", "expected a number > 0"]),
    ("height-negative", sub("height = 64", "height = -64"), "scene.height", ["expected a number > 0"]),
    ("height-huge", sub("height = 64", "height = 20000"), "scene.height", ["expected at most 16384 pixels"]),
    ("fps-zero", sub("fps = 24", "fps = 0"), "scene.fps", ["expected a number > 0"]),
    ("fps-nan", sub("fps = 24", "fps = nan"), "scene.fps", ["got nan", "expected a finite number"]),
    ("period-inf", sub("period = 2.0", "period = inf"), "scene.period", ["got inf", "expected a finite number"]),
    ("period-under-a-frame", sub("period = 2.0", "period = 0.01"), "scene.period", ["less than one frame"]),
    ("period-frames-overflow", lambda t: _sub(_sub(t, "fps = 24", "fps = 1000"), "period = 2.0", "period = 1e308"),
     "scene.period", ["expected a finite period * fps"]),
    ("integer-past-float-range", sub("fps = 24", "fps = 1" + "0" * 400), "scene.fps", ["expected a finite number"]),
    ("integer-past-int-parsing", sub("seed = 3", "seed = " + "9" * 5000), "", ["TOML value error", "4300 digits"]),
    ("seed-negative", sub("seed = 3", "seed = -1"), "scene.seed", ["expected an integer from 0 to 2**63-1"]),
    ("wind-speed-zero", sub("speed = 200.0", "speed = 0.0"), "wind.speed", ["expected a number > 0"]),
    ("turbulence-negative", sub("turbulence = 0.4", "turbulence = -0.1"), "wind.turbulence",
     ["expected a number >= 0"]),
    ("strength-inf", sub("strength = 1.0", "strength = inf"), "wind.strength", ["expected a finite number"]),
    ("amplitude-negative", sk(1, "amplitude = 3.5", "amplitude = -3.5"), f"{SK_B}.amplitude", [">= 0"]),
    ("damping-zero", sk(0, "damping_time = 0.8", "damping_time = 0.0"), f"{SK_A}.damping_time", ["> 0"]),
    ("lean-nan", sk(0, "lean = 2.0", "lean = nan"), f"{SK_A}.lean", ["expected a finite number"]),
    ("frequency-negative", sk(0, "frequency = 1.2", "frequency = -1.2"), f"{SK_A}.frequency", ["> 0"]),
    ("frequency-at-nyquist", sk(1, "frequency = 0.9", "frequency = 12.0"), f"{SK_B}.frequency",
     ["got 12.0", "expected a number < 12", "half the frame rate 24 fps"]),
    ("frequency-above-nyquist", sk(2, "frequency = 2.0", "frequency = 30.0"), f"{TWIG}.frequency",
     ["expected a number < 12"]),
    ("frequency-inf", sk(2, "frequency = 2.0", "frequency = inf"), f"{TWIG}.frequency", ["finite"]),
    ("modes-zero", sk(0, "modes = 3", "modes = 0"), f"{SK_A}.modes", ["got 0", "expected an integer from 1 to 4"]),
    ("modes-five", sk(0, "modes = 3", "modes = 5"), f"{SK_A}.modes", ["got 5", "expected an integer from 1 to 4"]),
    ("base-excitation-negative", sk(2, "base_excitation = 0.5", "base_excitation = -1.0"),
     f"{TWIG}.base_excitation", [">= 0"]),
    # polylines
    ("points-single", sk(1, "points = [[52.5, 62.0], [52.5, 14.0]]", "points = [[52.5, 62.0]]"), f"{SK_B}.points",
     ["expected [[x, y], ...] with at least two points"]),
    ("points-repeated", sk(1, "points = [[52.5, 62.0], [52.5, 14.0]]", "points = [[52.5, 62.0], [52.5, 62.0]]"),
     f"{SK_B}.points[1]", ["repeats the point before it", "expected consecutive points to be distinct"]),
    ("points-three-coords", sk(2, "points = [[53.0, 29.5], [71.0, 20.5]]", "points = [[53.0, 29.5, 1.0], [71.0, 20.5]]"),
     f"{TWIG}.points[0]", ["expected a point [x, y] of two numbers"]),
    ("points-nan", sk(2, "points = [[53.0, 29.5], [71.0, 20.5]]", "points = [[53.0, 29.5], [nan, 20.5]]"),
     f"{TWIG}.points[1]", ["expected finite coordinates"]),
    ("points-string", sk(2, "points = [[53.0, 29.5], [71.0, 20.5]]", 'points = "a line"'), f"{TWIG}.points",
     ["expected [[x, y], ...]"]),
    # names and parents
    ("duplicate-layer-name", layer(1, 'name = "front"', 'name = "back"'), "layers[1].name",
     ["'back' is already the name of layers[0]", "expected unique layer names"]),
    ("duplicate-skeleton-name", sk(2, 'name = "twig"', 'name = "stem-a"'), f"{TWIG}.name",
     [f"'stem-a' is already the name of {SK_A}", "expected unique skeleton names"]),
    ("empty-layer-name", layer(0, 'name = "back"', 'name = "  "'), "layers[0].name", ["expected a non-empty string"]),
    ("unknown-parent", sk(2, 'parent = "stem-b"', 'parent = "stem-c"'), f"{TWIG}.parent",
     ["'stem-c' is not a skeleton of this scene", "did you mean"]),
    ("unknown-parent-typo", sk(2, 'parent = "stem-b"', 'parent = "twgi"'), f"{TWIG}.parent",
     ["did you mean 'twig'?"]),
    ("self-parent", sk(2, 'parent = "stem-b"', 'parent = "twig"'), f"{TWIG}.parent",
     ["is the skeleton itself", "expected another skeleton"]),
    ("parent-cycle", sk(1, "modes = 2", 'modes = 2\nparent = "twig"'), f"{SK_B}.parent",
     ["parents form a cycle: stem-b -> twig -> stem-b", "expected a tree"]),
    ("parent-cycle-of-three", lambda t: _in_section(sk(0, "modes = 3", 'modes = 3\nparent = "twig"')(t),
                                                    "[[layers.skeletons]]", 1, "modes = 2",
                                                    'modes = 2\nparent = "stem-a"'),
     f"{SK_A}.parent", ["parents form a cycle: stem-a -> twig -> stem-b -> stem-a"]),
    # images
    ("image-not-found", layer(1, 'image = "front.png"', 'image = "nope.png"'), "layers[1].image",
     ["image file not found", "nope.png"]),
    ("image-is-text", layer(0, 'image = "back.png"', 'image = "text.png"'), "layers[0].image",
     ["cannot read image", "text.png"]),
    ("image-empty-file", layer(0, 'image = "back.png"', 'image = "empty.png"'), "layers[0].image",
     ["cannot read image", "empty.png"]),
    ("image-0x0", layer(1, 'image = "front.png"', 'image = "zero.png"'), "layers[1].image",
     ["cannot read image", "zero.png"]),
    ("image-is-folder", layer(0, 'image = "back.png"', 'image = "folder.png"'), "layers[0].image",
     ["is a folder, expected an image file"]),
    ("image-empty-name", layer(0, 'image = "back.png"', 'image = ""'), "layers[0].image",
     ["expected a non-empty string"]),
    ("subimage-missing", layer(0, 'image = "back.png"', 'image = "back.png#3"'), "layers[0].image",
     ["has no subimage '3'", "it has 1"]),
    ("background-image-missing", sub("background = [0.2, 0.3, 0.5, 1.0]", 'background = "sky.png"'),
     "scene.background", ["image file not found", "sky.png"]),
    # TOML syntax, with its line number
    ("toml-syntax", sub("height = 64", "height = = 64"), "", ["TOML syntax error", "line 3"]),
    ("toml-duplicate-key", sub("seed = 3", "seed = 3\nseed = 4"), "", ["TOML syntax error", "line 8"]),
    ("toml-unclosed-array", sk(0, "points = [[20.5, 61.0], [20.5, 40.0], [20.5, 8.0]]", "points = [[20.5, 61.0],"),
     "", ["TOML syntax error", "line 23"]),      # the array opened on line 22 meets 'frequency' on 23
    ("toml-nested-too-deep", lambda t: t + "\ndeep = " + "[" * 3000 + "]" * 3000 + "\n", "",
     ["TOML syntax error", "nested too deeply"]),
]


def test_the_table_is_big_enough():
    assert len(BAD) >= 30
    assert len({case[0] for case in BAD}) == len(BAD)


def test_good_scene_is_valid_and_typed(folder):
    path = folder / "good.toml"
    path.write_text(GOOD)
    sc = load_scene(path)
    assert sc.path == path.resolve()
    assert (sc.width, sc.height) == (96, 64) and type(sc.width) is int and type(sc.height) is int
    assert sc.fps == 24.0 and type(sc.fps) is float and sc.period_s == 2.0 and sc.loop_frames == 48
    assert sc.seed == 3 and type(sc.seed) is int
    assert sc.background == (0.2, 0.3, 0.5, 1.0)
    w = sc.wind
    assert (w.speed_px_s, w.direction_deg, w.turbulence, w.gust_size_px, w.strength) == (200.0, 10.0, 0.4, 100.0, 1.0)
    assert [layer.name for layer in sc.layers] == ["back", "front"]
    back, front = sc.layers
    assert back.image == (folder / "back.png").resolve() and back.subimage is None
    assert (back.width, back.height, back.offset) == (96, 64, (0.0, 0.0))
    assert front.offset == (4.0, 0.0) and all(type(c) is float for c in front.offset)
    assert [s.name for s in sc.skeletons] == ["stem-a", "stem-b", "twig"]
    a, b, twig = sc.skeletons
    assert a.points == ((20.5, 61.0), (20.5, 40.0), (20.5, 8.0))
    assert all(type(c) is float for p in a.points for c in p)
    assert (a.freq_hz, a.amplitude_px, a.damping_time_s, a.lean_px, a.modes) == (1.2, 3.0, 0.8, 2.0, 3)
    assert (a.parent, a.base_excitation, a.layer_index, a.key) == ("", 1.0, 0, SK_A)
    assert (b.lean_px, b.modes, b.layer_index, b.key) == (0.0, 2, 1, SK_B)      # lean defaults to 0
    assert (twig.parent, twig.base_excitation, twig.key) == ("stem-b", 0.5, TWIG)
    assert front.skeletons == (b, twig) and back.skeletons == (a,)
    assert sc.skeleton_index() == {"stem-a": 0, "stem-b": 1, "twig": 2}
    assert depth_order(sc) == [[0, 1], [2]]


def test_defaults_fill_optional_keys(folder):
    text = GOOD
    for line in ("background = [0.2, 0.3, 0.5, 1.0]\n", "seed = 3\n"):
        text = _sub(text, line, "")
    text = text[:text.index("[wind]")] + text[text.index("[[layers]]"):]
    for old in ("lean = 2.0\n", "amplitude = 3.0\n", "damping_time = 0.8\n", "modes = 3\n"):
        text = _sub(text, old, "")
    sc = parse_scene(text, folder / "defaults.toml")
    assert sc.background == (0.0, 0.0, 0.0, 0.0) and sc.seed == 1
    assert sc.wind.speed_px_s == 400.0 and sc.wind.turbulence == 0.35 and sc.wind.strength == 1.0
    a = sc.skeletons[0]
    assert (a.amplitude_px, a.damping_time_s, a.lean_px, a.modes, a.name) == (10.0, 1.0, 0.0, 3, "stem-a")


@pytest.mark.parametrize("given, stored", [
    ("[0.2, 0.4, 0.6, 0.5]", (0.1, 0.2, 0.3, 0.5)),       # straight linear in the file, premultiplied inside
    ("[0.2, 0.4, 0.6]", (0.2, 0.4, 0.6, 1.0)),
    ("[1, 0, 0, 0]", (0.0, 0.0, 0.0, 0.0)),
])
def test_background_colour_is_premultiplied(folder, given, stored):
    sc = parse_scene(_sub(GOOD, "[0.2, 0.3, 0.5, 1.0]", given), folder / "bg.toml")
    assert sc.background == pytest.approx(stored, abs=1e-15)


def test_background_image_path_is_resolved(folder):
    sc = parse_scene(_sub(GOOD, "[0.2, 0.3, 0.5, 1.0]", '"back.png"'), folder / "bg.toml")
    assert sc.background == (folder / "back.png").resolve()


@pytest.mark.parametrize("case", BAD, ids=[c[0] for c in BAD])
def test_bad_scene_names_file_key_and_expectation(folder, case):
    name, mutate, key, fragments = case
    text = mutate(GOOD)
    assert text != GOOD
    path = folder / f"{name}.toml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        load_scene(path)
    msg = str(info.value)
    assert str(path.resolve()) in msg, f"message does not name the file:\n{msg}"
    if key:
        assert f": {key}: " in msg, f"message does not name the key path {key!r}:\n{msg}"
        # the key path is a field of the error too: nothing needs to parse the message for it
        assert isinstance(info.value, SceneError) and info.value.key == key and info.value.path == path.resolve()
        assert msg == f"{info.value.path}: {key}: {info.value.detail}"
    for fragment in fragments:
        assert fragment in msg, f"missing {fragment!r} in:\n{msg}"


def test_scene_file_problems(tmp_path):
    with pytest.raises(InputError, match="scene file not found"):
        load_scene(tmp_path / "missing.toml")
    with pytest.raises(InputError, match="folder without a scene.toml"):
        load_scene(tmp_path)
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("# caf\xe9\n".encode("latin-1"))
    with pytest.raises(InputError, match="cannot read the scene file"):
        load_scene(bad)


def test_a_folder_holding_scene_toml_loads(folder, tmp_path):
    import shutil

    for f in ("back.png", "front.png"):
        shutil.copy(folder / f, tmp_path / f)
    (tmp_path / "scene.toml").write_text(GOOD)
    assert len(load_scene(tmp_path).skeletons) == 3


def test_images_are_not_opened_when_not_asked(folder):
    text = layer(1, 'image = "front.png"', 'image = "nope.png"')(GOOD)
    sc = parse_scene(text, folder / "x.toml", check_images=False)
    assert (sc.layers[1].width, sc.layers[1].height) == (0, 0)


# --------------------------------------------------------------------------
# the CLI: `dyntex check` exits 2 with one clear message, or prints a summary

def _has_check_command() -> bool:
    try:
        from dyntex_cl import cli
    except ImportError:
        return False
    return "check" in getattr(cli, "COMMANDS", {})


needs_check = pytest.mark.skipif(not _has_check_command(), reason="dyntex_cl.cli has no 'check' command yet")


@needs_check
@pytest.mark.parametrize("name", ["frequency-at-nyquist", "parent-cycle", "image-is-text", "toml-syntax",
                                  "unknown-skeleton-key"])
def test_cli_check_bad_scene_exits_2_without_traceback(folder, name):
    _, mutate, key, fragments = next(c for c in BAD if c[0] == name)
    path = folder / f"cli-{name}.toml"
    path.write_text(mutate(GOOD))
    p = run_cli("check", path)
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr and "Traceback" not in p.stdout
    assert p.stderr.count("\n") <= 2, f"expected one short message, got:\n{p.stderr}"
    for fragment in [key] + fragments:
        assert fragment in p.stderr, (fragment, p.stderr)


@needs_check
def test_cli_check_good_scene_prints_a_summary(folder):
    path = folder / "cli-good.toml"
    path.write_text(GOOD)
    p = run_cli("check", path)
    assert p.returncode == 0, p.stderr
    for fragment in ("96x64 px", "24 fps", "48 frames", "back", "front", "skeletons 3", "valid"):
        assert fragment in p.stdout, (fragment, p.stdout)


@needs_check
def test_cli_check_missing_scene_exits_2(tmp_path):
    p = run_cli("check", tmp_path / "nothing.toml")
    assert p.returncode == 2 and "scene file not found" in p.stderr and "Traceback" not in p.stderr


def test_a_scene_error_keeps_its_key_across_a_pickle(folder):
    """A farm's worker or a server sends the error whole: the key and the message survive a pickle."""
    import pickle

    path = folder / "wind-pickle.toml"
    path.write_text(_sub(GOOD, "speed = 200.0", "speed = -5"))
    with pytest.raises(SceneError) as info:
        load_scene(path)
    back = pickle.loads(pickle.dumps(info.value))
    assert type(back) is SceneError and back.key == "wind.speed" and str(back) == str(info.value)
    assert back.exit_status == 2


def _limits_table() -> dict:
    """docs/LIMITS.md's table of ranges: key -> (from, to, unit) cells."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "LIMITS.md").read_text()
    rows = re.findall(r"^\| `([a-z_.]+)` \| ([^|]*)\|([^|]*)\|([^|]*)\|$", text, re.M)
    return {key: (lo.strip(), hi.strip(), unit.strip()) for key, lo, hi, unit in rows}


def _bound(cell: str):
    """A LIMITS.md bound: (value or None, excluded): '0.001', '> 0', '-', '< fps / 2' (the scene's bound)."""
    if cell == "-":
        return None, False
    if cell == "< fps / 2":
        return None, True
    excluded = cell[:2] in ("> ", "< ")
    return float(cell[2:] if excluded else cell), excluded


def test_docs_limits_table_is_the_ranges_table():
    """One source for the ranges: the table in docs/LIMITS.md says what scene.model.RANGES holds."""
    from dyntex_cl.scene.model import RANGES

    doc = _limits_table()
    assert set(doc) == set(RANGES)
    for key, r in RANGES.items():
        lo, hi, unit = doc[key]
        assert _bound(lo) == (r.lo, r.lo_open), key
        assert _bound(hi) == (r.hi, r.hi_open), key
        assert unit == r.unit, key


def test_the_rig_keys_read_the_same_ranges():
    from dyntex_cl.scene.model import RANGES
    from dyntex_cl.scene.skeletonize import RIG_RANGES

    for name, (lo, hi, unit) in RIG_RANGES.items():
        r = RANGES[f"rig.{name}"]
        assert (lo, hi, unit.strip()) == (r.lo, r.hi, r.unit)


@pytest.fixture(scope="module")
def prepared_tiny(tmp_path_factory):
    from conftest import write_tiny_scene
    from dyntex_cl.device.runtime import Runtime
    from dyntex_cl.pipeline import prepare

    path = write_tiny_scene(tmp_path_factory.mktemp("store-wind")).resolve()
    return path, prepare(load_scene(path), Runtime.get(None))


@pytest.mark.parametrize("field, key, value", [("speed_px_s", "speed", 0.0), ("gust_size_px", "gust_size", 0.0),
                                               ("turbulence", "turbulence", 10.5)])
def test_the_store_refuses_a_wind_the_parser_refuses(prepared_tiny, folder, field, key, value):
    """The store's check of a prepared rig and the parser read one table: a wind speed of 0 (which the
    store once took, the parser never) is off the rules for both."""
    import dataclasses

    from dyntex_cl.store.rigcache import check_loaded
    from dyntex_cl.io.prepared import CorruptEntry

    path, good = prepared_tiny
    check_loaded(good, path)
    wind = dataclasses.replace(good.scene.wind, **{field: value})
    bad = dataclasses.replace(good, scene=dataclasses.replace(good.scene, wind=wind))
    with pytest.raises(CorruptEntry, match="wind off the scene's rules"):
        check_loaded(bad, path)
    old = {"speed": "speed = 200.0", "gust_size": "gust_size = 100.0", "turbulence": "turbulence = 0.4"}[key]
    scene = folder / f"store-wind-{key}.toml"
    scene.write_text(_sub(GOOD, old, f"{key} = {value}"))
    with pytest.raises(SceneError) as info:
        load_scene(scene)
    assert info.value.key == f"wind.{key}"
