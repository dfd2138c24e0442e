"""Issue 9, the input half: hostile or absurd inputs exit 2 with the file, the key and the value and
what is expected; never a traceback, never a hang, never a huge allocation.

Each case is one defect of the issue; the scene is the tiny two-layer scene of conftest, edited.
"""

from __future__ import annotations

import os
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from dyntex_cl.dynamics.plan import check_plan
from dyntex_cl.errors import InputError
from dyntex_cl.io.images import read_image
from dyntex_cl.io.writer import write_image
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.scene.parse import load_scene

from conftest import paint_bar, run_cli, write_tiny_scene
from test_artwork import write_ora


def edit(scene: Path, old: str, new: str) -> Path:
    text = scene.read_text()
    assert old in text, old
    scene.write_text(text.replace(old, new, 1))
    return scene


def refused(path, *fragments):
    """load_scene(path) raises InputError whose message names the file and holds every fragment."""
    with pytest.raises(InputError) as info:
        sc = load_scene(path)
        check_plan(sc, build_rig(sc))
    msg = str(info.value)
    for f in fragments:
        assert f in msg, f"missing {f!r} in:\n{msg}"
    return msg


# ------------------------------------------------------------------ numeric keys of the scene

@pytest.mark.parametrize("old,new,key,expect", [
    ("frequency = 1.2", "frequency = 1e-300", "layers[0].skeletons[0].frequency", ">= 0.001 Hz"),
    ("damping_time = 0.8", "damping_time = 1e-300", "layers[0].skeletons[0].damping_time", "from 0.001 to 10000"),
    ("damping_time = 0.8", "damping_time = 1e300", "layers[0].skeletons[0].damping_time", "from 0.001 to 10000"),
    # a damping ratio of 1 / (2 pi 1.2 0.01) = 13 would make the periodic state undefined (LinAlgError)
    ("damping_time = 0.8", "damping_time = 0.01", "layers[0].skeletons[0].damping_time", "damping ratio"),
    ("[20.5, 61]", "[20.5, 1e300]", "layers[0].skeletons[0].points[0]", "within +-1e+06 px"),
    ("[20.5, 8]]", "[20.5, -1e9]]", "layers[0].skeletons[0].points[3]", "within +-1e+06 px"),
    ("amplitude = 1.5", "amplitude = 1e300", "layers[1].skeletons[1].amplitude", "from 0 to 1e+06 px"),
    ("lean = 2.0", "lean = -1e300", "layers[0].skeletons[0].lean", "from -1e+06 to 1e+06 px"),
    ("modes = 1\n", "modes = 1\nbase_excitation = 1e300\n", "layers[1].skeletons[1].base_excitation", "100"),
    ("offset = [4, 0]", "offset = [1e300, 0]", "layers[1].offset", "within +-1e+06 px"),
    ("speed = 200.0", "speed = 1e-300", "wind.speed", "from 0.001 to 1e+07 px/s"),
    ("gust_size = 100.0", "gust_size = 1e300", "wind.gust_size", "from 0.001 to 1e+07 px"),
    ("turbulence = 0.4", "turbulence = 1e300", "wind.turbulence", "10"),
    ("strength = 1.0", "strength = 1e300", "wind.strength", "1000"),
    ("direction = 0.0", "direction = 1e300", "wind.direction", "degrees"),
    ("fps = 12", "fps = 1000000", "scene.fps", "1000"),
    ("period = 1.0", "period = 1e9", "scene.period", "32-bit"),
    ("background = [0.2, 0.3, 0.5, 1.0]", "background = [1e300, 0.3, 0.5, 1.0]", "scene.background", "65504"),
])
def test_numeric_extremes_are_refused_with_key_and_range(tmp_path, old, new, key, expect):
    scene = edit(write_tiny_scene(tmp_path / "s"), old, new)
    msg = refused(scene, f": {key}: ", expect)
    assert str(scene.resolve()) in msg


def test_ordinary_scene_passes_the_host_plan_check(tmp_path):
    sc = load_scene(write_tiny_scene(tmp_path / "s"))
    check_plan(sc, build_rig(sc))


# ------------------------------------------------------------------ [rig] values, SVG rigs, ORA stacks

def auto_scene(tmp_path, rig_extra="", svg=None):
    d = tmp_path / "auto"
    d.mkdir()
    write_image(d / "stem.png", paint_bar(64, 64, 30, 34, 4, 64), unassociated=True)
    skel = '"rig.svg"' if svg is not None else '"auto"'
    if svg is not None:
        (d / "rig.svg").write_text(svg)
    (d / "scene.toml").write_text(f"[scene]\nwidth = 64\nheight = 64\nfps = 24\nperiod = 2.0\n\n[rig]\n"
                                  f"skeletons = {skel}\n{rig_extra}\n[[layers]]\nname = \"stem\"\n"
                                  "image = \"stem.png\"\n")
    return d / "scene.toml"


@pytest.mark.parametrize("key", ["frequency", "amplitude", "damping_time", "lean", "base_excitation",
                                 "reference_length", "length_exponent", "min_length", "simplify"])
@pytest.mark.parametrize("value", ["1e300", "-1e300", str(10**400)])
def test_rig_values_at_float_extremes_are_refused(tmp_path, key, value):
    refused(auto_scene(tmp_path, f"{key} = {value}\n"), f"rig.{key}: ")


SVG = ('<svg xmlns="http://www.w3.org/2000/svg" width="64" height="64">\n{body}\n</svg>\n')


@pytest.mark.parametrize("body,fragment", [
    ('<polyline id="stem" points="32,63 32,1e300"/>', "1e+300"),
    ('<path id="stem" d="M 32 63 L 32 1e300"/>', "1e+300"),
    ('<line id="stem" x1="32" y1="63" x2="nan" y2="4"/>', "nan"),
    ('<g transform="scale(1e300)"><polyline id="stem" points="32,63 32,4"/></g>', "1e+300"),
    ('<g transform="scale(1e5)"><polyline id="stem" points="32,63 32,4"/></g>', "scale by"),
    ('<g transform="translate(1e6) translate(1e6) translate(1e6) translate(1e6) translate(1e6) '
     'translate(1e6) translate(1e6) translate(1e6) translate(1e6) translate(1e6) translate(1e6)">'
     '<polyline id="stem" points="32,63 32,4"/></g>', "move by"),
    ("<g>" * 5000 + '<polyline id="stem" points="32,63 32,4"/>' + "</g>" * 5000, "nested more than 64"),
])
def test_svg_rig_extremes_are_refused(tmp_path, body, fragment):
    refused(auto_scene(tmp_path, svg=SVG.format(body=body)), "rig.skeletons: ", fragment)


def ora_scene(tmp_path, stack_xml: str):
    d = tmp_path / "ora"
    d.mkdir()
    write_ora(d / "art.ora", (64, 64), [("layer", "stem", paint_bar(64, 64, 30, 34, 4, 64), 0, 0, 1.0, True)])
    with zipfile.ZipFile(d / "art.ora") as z:
        blobs = {n: z.read(n) for n in z.namelist() if n != "stack.xml"}
    with zipfile.ZipFile(d / "art.ora", "w") as z:
        for n, b in blobs.items():
            z.writestr(n, b)
        z.writestr("stack.xml", stack_xml)
    (d / "scene.toml").write_text('layers = "art.ora"\n\n[scene]\nfps = 24\nperiod = 2.0\n\n[rig]\n'
                                  'skeletons = "auto"\n')
    return d / "scene.toml"


def stack(w="64", h="64", x="0", inner=None):
    layer = f'<layer name="stem" src="data/0.png" x="{x}" y="0"/>'
    return f'<image w="{w}" h="{h}"><stack>{inner if inner is not None else layer}</stack></image>'


@pytest.mark.parametrize("xml,fragment", [
    (stack(w="0"), "expected a canvas from 1"),
    (stack(w="-50"), "-50x64"),
    (stack(x="nan"), "x='nan'"),
    (stack(x="1e300"), "x='1e300'"),
    (stack(inner="<stack>" * 3000 + '<layer name="stem" src="data/0.png"/>' + "</stack>" * 3000),
     "nested more than 64"),
])
def test_ora_stack_extremes_are_refused(tmp_path, xml, fragment):
    refused(ora_scene(tmp_path, xml), "layers: ", fragment)


def test_ora_canvas_zero_check_exits_2_and_writes_nothing(tmp_path):
    scene = ora_scene(tmp_path, stack(w="0"))
    p = run_cli("check", scene)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "valid" not in p.stdout
    assert "expected a canvas from 1" in p.stderr


# ------------------------------------------------------------------ paths

def test_symlink_loop_as_scene_and_as_image(tmp_path):
    scene = write_tiny_scene(tmp_path / "s")
    (tmp_path / "loop-a").symlink_to(tmp_path / "loop-b")
    (tmp_path / "loop-b").symlink_to(tmp_path / "loop-a")
    p = run_cli("check", tmp_path / "loop-a")
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert "loop-a" in p.stderr and "symbolic links" in p.stderr.lower()
    edit(scene, 'image = "back.png"', f'image = "{tmp_path / "loop-a"}"')
    refused(scene, ": layers[0].image: ", "loop-a")


def test_nul_and_overlong_paths(tmp_path):
    scene = write_tiny_scene(tmp_path / "s")
    edit(scene, 'image = "back.png"', 'image = "back\\u0000.png"')
    refused(scene, ": layers[0].image: ", "NUL")
    scene = write_tiny_scene(tmp_path / "t")
    edit(scene, 'image = "back.png"', f'image = "{"q" * 5000}.png"')
    msg = refused(scene, ": layers[0].image: ", "too long")
    assert len(msg) < 600, "a 5,000-character path must not be repeated whole in the message"
    p = run_cli("check", "x" * 5000)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "too long" in p.stderr


def test_fifo_as_layer_image_is_refused_without_hanging(tmp_path):
    scene = write_tiny_scene(tmp_path / "s")
    os.mkfifo(tmp_path / "s" / "pipe.png")
    edit(scene, 'image = "back.png"', 'image = "pipe.png"')
    p = run_cli("check", scene, timeout=60)      # before the fix: blocks forever in open()
    assert p.returncode == 2 and "FIFO" in p.stderr and "layers[0].image" in p.stderr, p.stderr
    p = run_cli("render", scene, "-o", tmp_path / "out" / "f.####.png", "--frames", "0", timeout=60)
    assert p.returncode == 2 and "FIFO" in p.stderr
    assert not (tmp_path / "out").exists()


def test_device_as_layer_image_is_refused(tmp_path):
    scene = write_tiny_scene(tmp_path / "s")
    edit(scene, 'image = "back.png"', 'image = "/dev/zero"')
    refused(scene, ": layers[0].image: ", "a device")


# ------------------------------------------------------------------ pixels

def test_non_finite_texels_are_refused_with_their_count(tmp_path):
    img = np.zeros((8, 8, 4), np.float32)
    img[2:6, 2:6] = (0.5, 0.4, 0.3, 1.0)
    img[3, 3, 0] = np.nan
    img[4, 4, 3] = np.inf
    write_image(tmp_path / "bad.exr", img, unassociated=False)
    with pytest.raises(InputError, match=r"bad\.exr has 2 texel\(s\) that are not finite"):
        read_image(tmp_path / "bad.exr")


def test_truncated_image_says_why(tmp_path):
    big = np.random.default_rng(1).integers(0, 255, (256, 256, 4), dtype=np.uint8)
    write_image(tmp_path / "full.png", big, unassociated=True)
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[:len(data) // 2])
    with pytest.raises(InputError) as info:
        read_image(tmp_path / "cut.png")
    msg = str(info.value)
    assert "cannot read the pixels of" in msg and "cut.png" in msg
    reason = msg.split("cut.png:", 1)[1].strip()
    assert reason, f"no reason given: {msg!r}"


def test_banded_read_keeps_values_and_zero_signs(tmp_path, monkeypatch):
    """Reading in bands of 3 rows gives the whole-file values, bit for bit, including -0.0."""
    import dyntex_cl.io.images as images

    rng = np.random.default_rng(4)
    img = np.zeros((40, 30, 4), np.float32)
    img[5:33, 7:19] = rng.uniform(0, 1, (28, 12, 4))
    img[20, 25] = (-0.0, 0.0, 0.0, 0.0)
    write_image(tmp_path / "a.exr", img, unassociated=False)
    whole = read_image(tmp_path / "a.exr")
    monkeypatch.setattr(images, "READ_BAND_BYTES", 3 * 30 * 4 * 4)
    banded, box = images.read_image_box(tmp_path / "a.exr")
    assert whole.view(np.uint32).tobytes() == banded.view(np.uint32).tobytes()
    assert box == (7, 5, 26, 33)


# ------------------------------------------------------------------ frame numbers

def test_23_digit_frame_is_too_large_not_fractional(tmp_path):
    scene = write_tiny_scene(tmp_path / "s")
    p = run_cli("render", scene, "--frames", "12345678901234567890123", "-o", tmp_path / "o" / "f.####.png")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "too large" in p.stderr and "fractional" not in p.stderr
    assert re.search(r"expected frame numbers from 0 to 1,000,000,000,000,000", p.stderr)
