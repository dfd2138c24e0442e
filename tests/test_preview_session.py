"""The preview's short way to validate an edit of skeleton or wind values gives what parsing the whole
edited document gives: the same Scene for a good edit, the same message and key for a bad one."""

from __future__ import annotations

import math

import pytest

from conftest import write_tiny_scene
from dyntex_cl.preview.session import PatchError, SceneSession, _copy_for, check_body


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    scene = write_tiny_scene(tmp_path_factory.mktemp("preview-session") / "scene")
    text = scene.read_text()
    # a skeleton without a name (its default name) and one whose layer is the third
    text = text.replace('[[layers.skeletons]]\nname = "twig"',
                        '[[layers.skeletons]]\npoints = [[60, 50], [66, 40]]\nfrequency = 1.5\n\n'
                        '[[layers.skeletons]]\nname = "twig"')
    scene.write_text(text)
    return SceneSession(scene.resolve())


def whole(session, patch):
    """The reference: ``patch`` checked value by value (nulls, integers past 64 bits, NaN: before any
    table), applied, then the whole document written as TOML and parsed."""
    check_body(patch)
    doc = _copy_for(session.doc, patch)
    session._apply_tables(doc, patch)
    session._apply_skeletons(doc, patch)
    session._apply_structure(doc, patch)
    return session.validate(doc)


def outcome(fn):
    try:
        scene, rig = fn()
    except PatchError as exc:
        return ("refused", exc.error, exc.key)
    return ("accepted", scene, rig.names)


EDITS = [
    {"skeletons": {"stem-a": {"frequency": 1.7}}},
    {"skeletons": {"stem-a": {"frequency": 2}}},                     # an integer
    {"skeletons": {"stem-b": {"amplitude": 0, "damping_time": 3.5, "lean": -4.25, "modes": 1}}},
    {"skeletons": {"front-1": {"frequency": 0.4}}},                  # the default name
    {"skeletons": {"twig": {"base_excitation": 0.0, "parent": ""}}},
    {"skeletons": {"stem-a": {"points": [[20.5, 61], [24, 30], [30, 9]]}}},
    {"skeletons": {"stem-a": {"frequency": 1.1}, "twig": {"frequency": 3.0}}, "wind": {"speed": 90}},
    {"wind": {"speed": 250, "turbulence": 0.1, "direction": 45, "gust_size": 12.5, "strength": 0.5}},
    # refused: each is the parser's message for the whole document
    {"skeletons": {"stem-a": {"frequency": -1}}},
    {"skeletons": {"stem-a": {"frequency": 6.5}}},                   # over half the frame rate
    {"skeletons": {"stem-a": {"frequency": "fast"}}},
    {"skeletons": {"stem-a": {"frequency": True}}},
    {"skeletons": {"stem-a": {"frequency": None}}},
    {"skeletons": {"stem-a": {"frequency": math.nan}}},
    {"skeletons": {"stem-a": {"frequency": math.inf}}},
    {"skeletons": {"stem-a": {"frequency": 10 ** 400}}},
    {"skeletons": {"stem-a": {"frequency": {"hz": 1}}}},
    {"skeletons": {"stem-a": {"damping_time": 0.001}}},
    {"skeletons": {"stem-a": {"frequency": 0.05, "damping_time": 0.2}}},   # overdamped
    {"skeletons": {"stem-a": {"modes": 2.5}}},
    {"skeletons": {"stem-a": {"modes": 99}}},
    {"skeletons": {"stem-b": {"amplitude": -3}}},
    {"skeletons": {"stem-a": {"points": [[1, 2]]}}},
    {"skeletons": {"stem-a": {"points": [[1, 2], [1, 2]]}}},
    {"skeletons": {"stem-a": {"points": [[1, 2], [1, "x"]]}}},
    {"skeletons": {"stem-a": {"points": [[1, 2], [3, None]]}}},
    {"skeletons": {"stem-a": {"points": "none"}}},
    {"skeletons": {"twig": {"parent": "nobody"}}},
    {"skeletons": {"twig": {"parent": "twig"}}},
    {"skeletons": {"stem-b": {"parent": "twig"}}},                   # a cycle
    {"skeletons": {"stem-a": {"frequency": -1}, "twig": {"frequency": -2}}},   # the first in the file
    {"skeletons": {"twig": {"frequency": -2}}, "wind": {"speed": -5}},         # [wind] comes first
    {"wind": {"speed": 0}},
    {"wind": {"speed": "calm"}},
    {"wind": {"gusts": 3}},
    {"wind": {"direction": None}},
]


@pytest.mark.parametrize("patch", EDITS, ids=range(len(EDITS)))
def test_an_edit_of_values_validates_as_the_whole_document(session, patch):
    got = outcome(lambda: session.patch(patch)[1:])
    want = outcome(lambda: whole(session, patch))
    assert got == want


def test_the_short_way_is_taken_for_values_only(session):
    """Values of skeletons and [wind]: the edited scene is the old one with the edited tables parsed
    again (every other skeleton the very object it was: nothing was parsed whole); any other edit
    parses the whole document (every skeleton a new object)."""
    old = session.scene.skeletons

    def same(patch) -> list:
        return [a is b for a, b in zip(old, session.patch(patch)[1].skeletons)]

    assert same({"skeletons": {"stem-a": {"frequency": 1.3}}, "wind": {"speed": 80}}) == \
        [s.name != "stem-a" for s in old]
    assert not any(same({"scene": {"seed": 5}}))
    assert not any(same({"remove": ["twig"]}))
