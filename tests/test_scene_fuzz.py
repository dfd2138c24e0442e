"""Property-based fuzzing of dyntex_cl.scene.parse.parse_scene.

Whatever text it is given, parse_scene returns a Scene or raises InputError,
never any other exception; and a Scene it returns keeps every promise the
validation makes. Documents are valid scenes with keys deleted, retyped or
perturbed, written back as TOML; and raw text, edited or random.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dyntex_cl.errors import InputError
from dyntex_cl.io.writer import write_image
from dyntex_cl.scene.parse import MAX_MODES, Scene, parse_scene

from conftest import paint_bar
from test_scene_validation import GOOD

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
IMAGE_NAMES = ["back.png", "front.png", "text.png", "missing.png", "folder.png", "back.png#0", "back.png#1", ""]


@pytest.fixture(scope="module")
def scene_path(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fuzz")
    write_image(d / "back.png", paint_bar(96, 64, 17, 24, 6, 62), unassociated=True)
    write_image(d / "front.png", paint_bar(96, 64, 49, 56, 12, 63), unassociated=True)
    (d / "text.png").write_text("not an image")
    (d / "folder.png").mkdir()
    return d / "scene.toml"


# --------------------------------------------------------------------------
# TOML writing: every value inline, so that any mutated structure stays writable

def _toml_string(s: str) -> str:
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        r = repr(v)
        return r if any(c in r for c in ".e") else r + ".0"
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_string(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(doc: dict) -> str:
    return "".join(f"{_toml_string(k)} = {_toml_value(v)}\n" for k, v in doc.items())


def test_writer_round_trips_the_good_scene():
    doc = tomllib.loads(GOOD)
    assert tomllib.loads(to_toml(doc)) == doc


# --------------------------------------------------------------------------
# strategies

scalars = st.one_of(
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 0.0, -0.0, 12.0, 11.999999, 1e-300, 1e308, -1e308, 2**63, 10**309, -(10**309),
                     True, False]),
    st.booleans(),
    st.text(st.characters(min_codepoint=1, max_codepoint=0x2FF, exclude_categories=("Cs",)), max_size=12),
    st.sampled_from(IMAGE_NAMES + ["stem-a", "stem-b", "twig", "back", "front"]),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                     st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                      max_leaves=8)


def _paths(node, prefix=()):
    """Every (path, value) inside a document: dict keys and list indices."""
    yield prefix, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


def _perturb(v, how: int):
    if isinstance(v, bool):
        return not v
    if isinstance(v, (int, float)):
        big = 10**309 if isinstance(v, int) else 1e308       # past the float range / at its edge
        third = v // 3 if isinstance(v, int) else v / 3
        return [0, -v, v * big, third if v else 1e-9, v + 12, float("nan")][how % 6]
    if isinstance(v, str):
        return ["", v + "x", v[:-1], "stem-a", "twig", "back.png"][how % 6]
    if isinstance(v, list):
        return [v[:1], v[:-1], v + v[-1:], [], v[::-1], v * 2][how % 6]
    return v


@st.composite
def mutated_documents(draw):
    doc = tomllib.loads(GOOD)
    for _ in range(draw(st.integers(1, 4))):
        paths = [p for p, _ in _paths(doc) if p]
        if not paths:                        # everything deleted already
            break
        path = draw(st.sampled_from(paths))
        parent = doc
        for step in path[:-1]:
            parent = parent[step]
        last = path[-1]
        action = draw(st.sampled_from(["delete", "retype", "perturb", "add"]))
        if action == "delete":
            del parent[last]
        elif action == "retype":
            parent[last] = draw(values)
        elif action == "perturb":
            parent[last] = _perturb(parent[last], draw(st.integers(0, 5)))
        elif isinstance(parent, dict):
            parent[draw(st.sampled_from(["frequncy", "parent", "offset", "modes", "name", "x"]))] = draw(values)
        else:
            parent.append(draw(values))
    return doc


def _check(text: str, path: Path):
    """parse_scene returns a sound Scene or raises InputError naming the file."""
    try:
        scene = parse_scene(text, path)
    except InputError as exc:
        assert str(path) in str(exc), str(exc)
        return None
    assert isinstance(scene, Scene)
    assert scene.width >= 1 and scene.height >= 1 and scene.fps > 0 and scene.loop_frames >= 1
    names = [s.name for s in scene.skeletons]
    assert len(set(names)) == len(names)
    for s in scene.skeletons:
        assert 0 < s.freq_hz < scene.fps / 2, s
        assert 1 <= s.modes <= MAX_MODES
        assert s.amplitude_px >= 0 and s.damping_time_s > 0 and math.isfinite(s.lean_px)
        assert len(s.points) >= 2 and all(a != b for a, b in zip(s.points, s.points[1:]))
        assert all(math.isfinite(c) for p in s.points for c in p)
        assert s.parent == "" or (s.parent in names and s.parent != s.name)
    for layer in scene.layers:
        assert layer.width >= 1 and layer.height >= 1
    return scene


@FUZZ
@given(doc=mutated_documents())
def test_mutated_scenes_parse_or_raise_input_error(scene_path, doc):
    _check(to_toml(doc), scene_path)


@FUZZ
@given(data=st.data())
def test_edited_scene_text_parses_or_raises_input_error(scene_path, data):
    text = GOOD
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(text)))
        j = data.draw(st.integers(i, min(len(text), i + 12)))
        text = text[:i] + data.draw(st.text(max_size=6)) + text[j:]
    _check(text, scene_path)


@FUZZ
@given(text=st.text(max_size=300))
def test_random_text_parses_or_raises_input_error(scene_path, text):
    _check(text, scene_path)


def test_unmutated_scene_is_accepted(scene_path):
    """The fuzzers start from a valid scene: make sure it is one."""
    assert _check(to_toml(tomllib.loads(GOOD)), scene_path) is not None
    assert _check(GOOD, scene_path) is not None
