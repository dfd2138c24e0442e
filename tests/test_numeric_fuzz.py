"""Issue 9: every numeric key at its float extremes (hypothesis).

Whatever value any numeric key of a scene, of ``[rig]`` or of an SVG rig's ``data-*`` attributes and
coordinates holds (inf, nan, 1e300, 1e-300, -0.0, huge integers, or a random float), ``load_scene``
then ``build_rig`` then the planning step (the budget estimate and the host half of the dynamics plan,
``check_plan``) either succeed or raise InputError; no other exception escapes. A scene that passes
also keeps the promises the ranges make: finite figures, an estimate that is a finite number of bytes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dyntex_cl import budget
from dyntex_cl.dynamics.plan import check_plan
from dyntex_cl.errors import InputError
from dyntex_cl.io.writer import write_image
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.scene.parse import parse_scene

from test_scene_fuzz import _toml_value
from conftest import TINY_SCENE, paint_bar

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                          HealthCheck.function_scoped_fixture])

EXTREMES = [math.inf, -math.inf, math.nan, 1e300, -1e300, 1e-300, -1e-300, 0.0, -0.0, 5e-324, 1.7976931348623157e308,
            10**400, -10**400, 2**63, 2**64, -(2**63), 10**15, 0, 1, -1, 1e6, 1e6 + 1, 1e-3, 999.999, 1e4]
VALUES = st.one_of(st.sampled_from(EXTREMES), st.floats(allow_nan=True, allow_infinity=True),
                   st.integers(min_value=-10**30, max_value=10**30))


def toml_number(v) -> str:
    return _toml_value(v)          # the scene fuzzer's TOML writer: nan, inf and floats written alike


# Every numeric key of the tiny scene, as a (line in the TOML, how to put the value there) pair.
SCENE_SLOTS = [
    ("width = 96", "width = {}"), ("height = 64", "height = {}"), ("fps = 12", "fps = {}"),
    ("period = 1.0", "period = {}"), ("seed = 3", "seed = {}"),
    ("background = [0.2, 0.3, 0.5, 1.0]", "background = [{}, 0.3, 0.5, 1.0]"),
    ("background = [0.2, 0.3, 0.5, 1.0]", "background = [0.2, 0.3, 0.5, {}]"),
    ("speed = 200.0", "speed = {}"), ("direction = 0.0", "direction = {}"), ("turbulence = 0.4", "turbulence = {}"),
    ("gust_size = 100.0", "gust_size = {}"), ("strength = {strength}", "strength = {}"),
    ("offset = [4, 0]", "offset = [{}, 0]"), ("offset = [4, 0]", "offset = [4, {}]"),
    ("[20.5, 61]", "[{}, 61]"), ("[20.5, 8]]", "[20.5, {}]]"), ("[52.5, 14]]", "[52.5, {}]]"),
    ("frequency = 1.2", "frequency = {}"), ("frequency = 2.0", "frequency = {}"),
    ("damping_time = 0.8", "damping_time = {}"), ("damping_time = 0.5", "damping_time = {}"),
    ("amplitude = {amplitude}", "amplitude = {}"), ("amplitude = 1.5", "amplitude = {}"),
    ("lean = 2.0", "lean = {}"), ("modes = 3", "modes = {}"), ("modes = 1", "modes = 1\nbase_excitation = {}"),
]
RIG_KEYS = ["frequency", "amplitude", "damping_time", "lean", "modes", "base_excitation", "reference_length",
            "length_exponent", "min_length", "simplify", "alpha_threshold"]
SVG_DATA = ["data-frequency", "data-amplitude", "data-damping-time", "data-lean", "data-modes",
            "data-base-excitation"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("numfuzz")
    write_image(d / "back.png", paint_bar(96, 64, 17, 24, 6, 62), unassociated=True)
    write_image(d / "front.png", paint_bar(96, 64, 49, 56, 12, 63), unassociated=True)
    write_image(d / "stem.png", paint_bar(64, 64, 30, 34, 4, 64), unassociated=True)
    return d


def plan(text, path):
    """load + rig + planning; returns the Scene, or None on InputError. Any other exception fails the test."""
    try:
        sc = parse_scene(text, path)
        rig = build_rig(sc)
        est = budget.estimate(sc, rig)
        check_plan(sc, rig)
    except InputError:
        return None
    assert math.isfinite(est.host) and math.isfinite(est.device) and est.host > 0
    for s in sc.skeletons:
        assert all(math.isfinite(v) for p in s.points for v in p)
        assert math.isfinite(s.freq_hz) and s.freq_hz > 0 and math.isfinite(s.damping_time_s)
    assert np.isfinite(rig.rest_points).all()
    return sc


def base_text():
    return TINY_SCENE.replace("{width}", "96").replace("{height}", "64").replace("{fps}", "12") \
        .replace("{period}", "1.0")


@FUZZ
@given(st.lists(st.tuples(st.integers(0, len(SCENE_SLOTS) - 1), VALUES), min_size=1, max_size=3))
def test_scene_numeric_keys_at_extremes(folder, edits):
    text = base_text()
    for slot, value in edits:
        old, new = SCENE_SLOTS[slot]
        text = text.replace(old, new.format(toml_number(value)), 1)
    text = text.replace("{strength}", "1.0").replace("{amplitude}", "3.0")
    plan(text, folder / "scene.toml")


def test_the_unedited_scene_plans(folder):
    text = base_text().replace("{strength}", "1.0").replace("{amplitude}", "3.0")
    assert plan(text, folder / "scene.toml") is not None


AUTO = ('[scene]\nwidth = 64\nheight = 64\nfps = 24\nperiod = 2.0\n\n[rig]\nskeletons = "auto"\n{rig}\n'
        '[[layers]]\nname = "stem"\nimage = "stem.png"\n')


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(RIG_KEYS), VALUES), min_size=1, max_size=3, unique_by=lambda t: t[0]))
def test_rig_numeric_keys_at_extremes(folder, edits):
    rig = "".join(f"{k} = {toml_number(v)}\n" for k, v in edits)
    plan(AUTO.format(rig=rig), folder / "auto.toml")


SVG = ('<svg xmlns="http://www.w3.org/2000/svg" width="64" height="64">\n'
       '<g transform="{transform}"><polyline id="stem" points="32,63 32,{y}" {attrs}/></g>\n</svg>\n')


def svg_number(v) -> str:
    if isinstance(v, float) and math.isinf(v):
        return "INF" if v > 0 else "-INF"
    return repr(v) if isinstance(v, float) else str(v)


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(SVG_DATA), VALUES), max_size=3, unique_by=lambda t: t[0]),
       st.one_of(st.just(4.0), VALUES), st.sampled_from(["", "scale({})", "translate({}, 0)", "rotate({})",
                                                         "matrix(1 0 0 {} 0 0)", "skewX({})"]), VALUES)
def test_svg_rig_numbers_at_extremes(tmp_path_factory, folder, data, y, transform, tv):
    d = tmp_path_factory.mktemp("svgfuzz")
    attrs = " ".join(f'{k}="{svg_number(v)}"' for k, v in data)
    (d / "rig.svg").write_text(SVG.format(transform=transform.format(svg_number(tv)), y=svg_number(y), attrs=attrs))
    for name in ("stem.png",):
        (d / name).write_bytes((folder / name).read_bytes())
    plan(AUTO.replace('"auto"', '"rig.svg"').format(rig=""), d / "scene.toml")
