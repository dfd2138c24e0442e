"""Issue 11: the fast path of typed skeleton blocks gives what the careful path gives, value for value.

``dyntex_cl.scene.parse`` decodes ``[[layers.skeletons]]`` blocks written in a strict subset of TOML
from their text and validates them in one loop per layer (``_decode_typed``, ``_typed_skeletons``);
with ``_decode_typed`` switched off, every file takes the careful path (rtoml or tomllib for the whole
text, then ``_skeleton_table`` for every table). On randomized scenes the two must give equal scenes
of the same types, and, with one bad key anywhere, the same error message.
"""

from __future__ import annotations

import math
import random
import tomllib
from pathlib import Path

import pytest

import dyntex_cl.scene.parse as P
from dyntex_cl.errors import InputError
from dyntex_cl.scene.model import (MAX_BASE_EXCITATION, MAX_COORD_PX, MAX_DAMPING_S, MAX_MODES, MIN_DAMPING_S,
                                   MIN_FREQ_HZ)

PATH = Path("/nonexistent/scene.toml")      # check_images=False: no file is read
FPS = (2.5, 12, 24, 30, 60.0, 1000)


def _lit(rng: random.Random, lo: float, hi: float) -> str:
    """A TOML number literal of a value in [lo, hi], spelled one of several ways."""
    r = rng.random()
    if r < 0.12:
        v = rng.choice((lo, hi))
    elif r < 0.2 and lo <= 0 <= hi:
        v = rng.choice((0.0, -0.0, 0))
    else:
        v = rng.uniform(lo, hi) if rng.random() < 0.7 else lo + (hi - lo) * rng.random() ** 6
    for text in (str(int(v)) if float(int(v)) == v or rng.random() < 0.25 else None,
                 f"{v:.{rng.randint(0, 4)}f}", f"{v:.{rng.randint(1, 6)}e}", f"{v:.3E}", repr(float(v))):
        if text is not None and lo <= float(text) <= hi and text != "-0":
            return text
    return repr(float(v))


def _points(rng: random.Random) -> str:
    span = rng.choice((100.0, 2000.0, MAX_COORD_PX))
    pts: list = []
    while len(pts) < rng.randint(2, 7):
        p = [_lit(rng, -span, span), _lit(rng, -span, span)]
        if not pts or [float(c) for c in p] != [float(c) for c in pts[-1]]:
            pts.append(p)
    return "[" + ", ".join(f"[{x}, {y}]" for x, y in pts) + "]"


def _block(rng: random.Random, fps: float, names: list, k: int) -> list:
    """The lines of one valid skeleton block (keys in the fast path's order, optional ones at random)."""
    freq = _lit(rng, MIN_FREQ_HZ, fps / 2.0 * 0.999)
    tau_lo = max(MIN_DAMPING_S, 1.0 / (2.0 * math.pi * float(freq) * 9.99))
    lines = []
    if rng.random() < 0.8:
        names.append(rng.choice(("stem", "Grass blade", "ветка", "枝", "a-b_c.d")) + f" {k}")
        lines.append(f'name = "{names[-1]}"')
    lines.append(f"points = {_points(rng)}")
    lines.append(f"frequency = {freq}")
    optional = [("amplitude", lambda: _lit(rng, 0.0, MAX_COORD_PX)),
                ("damping_time", lambda: _lit(rng, tau_lo, MAX_DAMPING_S)),
                ("lean", lambda: _lit(rng, -MAX_COORD_PX, MAX_COORD_PX)),
                ("modes", lambda: str(rng.randint(1, MAX_MODES))),
                ("parent", lambda: f'"{rng.choice(names[:-1])}"' if len(names) > 1 else '""'),
                ("base_excitation", lambda: _lit(rng, 0.0, MAX_BASE_EXCITATION))]
    for key, value in optional:
        if rng.random() < 0.6 or (key == "damping_time" and tau_lo > 1.0):
            lines.append(f"{key} = {value()}")
    return lines


def random_scene(seed: int) -> tuple[str, list]:
    """A valid scene's text and its blocks' line lists (for mutation)."""
    rng = random.Random(seed)
    fps = rng.choice(FPS)
    head = f"# seed {seed}\n[scene]\nwidth = 320\nheight = 200\nfps = {fps}\nperiod = 2.0\n\n[wind]\nspeed = 300.0\n"
    names: list = []
    layers = []
    for il in range(rng.randint(1, 4)):
        blocks = [_block(rng, fps, names, 100 * il + js) for js in range(rng.randint(1, 12))]
        layers.append((il, blocks))
    return head, layers


def render(head: str, layers: list) -> str:
    out = [head]
    for il, blocks in layers:
        out.append(f'\n[[layers]]\nname = "layer {il}"\nimage = "l{il}.png"\n')
        for lines in blocks:
            out.append("\n[[layers.skeletons]]\n" + "\n".join(lines) + "\n")
            if len(lines) % 3 == 0:
                out.append("# a comment between blocks\n\n")
    return "".join(out)


def outcome(text: str, monkeypatch, *, careful: bool):
    """The Scene (or the error message) of ``text``, by the fast path or, with ``careful``, the careful path."""
    with monkeypatch.context() as m:
        if careful:
            m.setattr(P, "_decode_typed", lambda text: None)
        try:
            return P.parse_scene(text, PATH, check_images=False)
        except InputError as exc:
            return f"InputError: {exc}"


def types_of(scene) -> list:
    return [(type(s.points), *(type(p) for p in s.points), *(type(c) for p in s.points for c in p),
             *(type(getattr(s, f)) for f in ("name", "freq_hz", "amplitude_px", "damping_time_s", "lean_px",
                                             "modes", "parent", "base_excitation", "layer_index", "key")))
            for s in scene.skeletons]


def _materialized(doc: dict) -> dict:
    for lt in doc.get("layers", []):
        if type(lt.get("skeletons")) is P._TypedTables:
            lt["skeletons"] = [P._typed_table(b) for b in lt["skeletons"]]
    return doc


@pytest.mark.parametrize("seed", range(60))
def test_the_fast_path_gives_the_careful_paths_scene(seed, monkeypatch):
    text = render(*random_scene(seed))
    doc = P._decode_typed(text)
    assert doc is not None, "a scene in the fast path's subset went the old way"
    assert _materialized(doc) == tomllib.loads(text)
    with monkeypatch.context() as m:               # every block passes the one-loop test: none is re-read
        m.setattr(P, "_skeleton_table", None)
        fast = outcome(text, monkeypatch, careful=False)
    careful = outcome(text, monkeypatch, careful=True)
    assert not isinstance(careful, str), careful
    assert fast == careful
    assert repr(fast) == repr(careful)              # -0.0 and 0.0 are ==, not the same
    assert types_of(fast) == types_of(careful)


# One bad (or merely unusual) line in one block: the value in range no longer, of the wrong type, an
# unknown or repeated key, a syntax error, a key out of the fast path's order or spacing. The flag says
# whether the text is still in the fast path's subset (its blocks then fail or pass _typed_skeletons'
# test, which must match _skeleton_table's); a key of a block is put where the subset's order has it.
MUTATIONS = [
    ("frequency", "0", 1), ("frequency", "-1.5", 1), ("frequency", "HALF", 1), ("frequency", "1e999", 1),
    ("frequency", "nan", 0), ("frequency", "inf", 0), ("frequency", "true", 0), ("frequency", '"2.0"', 0),
    ("frequency", "1_0.5", 0), ("frequency", "0.0009", 1), ("frequency", "0.001", 1),
    ("amplitude", "-0.5", 1), ("amplitude", "1000000.1", 1), ("amplitude", "-0", 0), ("amplitude", "-0.0", 1),
    ("amplitude", "0", 1), ("damping_time", "0", 1), ("damping_time", "10001", 1), ("damping_time", "0.0001", 1),
    ("damping_time", "ZETA", 1), ("lean", "1e7", 1), ("lean", "-1000001", 1), ("lean", "-1000000", 1),
    ("lean", "-0", 0), ("lean", "+1.0", 0), ("modes", "0", 1), ("modes", "5", 1), ("modes", "4", 1),
    ("modes", "2.0", 0), ("modes", "-1", 1), ("modes", "99999999999999999999", 0), ("modes", "1e0", 0),
    ("base_excitation", "-1", 1), ("base_excitation", "100.0001", 1), ("base_excitation", "100", 1),
    ("name", '""', 1), ("name", '"  "', 1), ("name", "3", 0), ("name", "DUP", 1), ("name", '"tab\\tname"', 0),
    ("parent", '"no such stem"', 1), ("parent", "SELF", 1), ("parent", "1", 0), ("parent", '""', 1),
    ("points", "[[0, 0]]", 1), ("points", "[[0, 0], [0, 0]]", 1), ("points", "[[1, 2], [1.0, 2.0]]", 1),
    ("points", "[[10000000, 0], [1, 1]]", 1), ("points", "[[1000000, 0], [1, -1000000.0]]", 1),
    ("points", "[[1, 2, 3], [4, 5]]", 0), ("points", "[]", 0), ("points", '"x"', 0),
    ("points", "[[0, nan], [1, 1]]", 0), ("points", "[[1, 2], [3, 4]", 0), ("points", "[[1,2],[3,4]]", 0),
    ("points", "[[1e400, 0], [1, 1]]", 1), ("points", "[[-0, 1], [2, 3]]", 0), ("points", "[[1, 2], [3, 4],]", 0),
    ("frequncy", "1.0", 0), ("frequency ", "1.0", 0), ("DUPLICATE", None, 0), ("DROP", "points", 0),
    ("DROP", "frequency", 1), ("SWAP", None, 0), ("HEADER", None, 0),
]
ORDER = list(P._SKEL_KEYS)


def _put(lines: list, key: str, value: str, rng: random.Random) -> None:
    """``key = value`` in ``lines`` instead of any line of that key, where the fast path's order has it."""
    lines[:] = [ln for ln in lines if ln.split(" = ")[0] != key]
    if key in ORDER:
        at = sum(ORDER.index(ln.split(" = ")[0]) < ORDER.index(key) for ln in lines)
    else:
        at = rng.randint(0, len(lines))
    lines.insert(at, f"{key} = {value}")


def _mutate(rng: random.Random, head: str, layers: list, what: tuple, fps: float) -> str:
    key, value, _ = what
    il = rng.randrange(len(layers))
    blocks = layers[il][1]
    lines = blocks[rng.randrange(len(blocks))]
    names = [ln.split('"')[1] for _, bl in layers for b in bl for ln in b if ln.startswith("name = ")]
    own = next((ln.split('"')[1] for ln in lines if ln.startswith("name = ")), None)
    if key == "DUPLICATE":
        lines.append(rng.choice(lines))
    elif key == "DROP":
        lines[:] = [ln for ln in lines if not ln.startswith(value + " =")]
    elif key == "SWAP":
        lines.reverse()
    elif key == "HEADER":
        lines.insert(0, "# the next table")
    else:
        value = {"HALF": repr(fps / 2.0), "ZETA": "0.001", "DUP": f'"{rng.choice(names)}"' if names else '"x"',
                 "SELF": f'"{own}"' if own else '"x"'}.get(value, value)
        _put(lines, key, value, rng)
    return render(head, layers)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("what", MUTATIONS, ids=lambda w: f"{w[0]}={w[1]}")
def test_one_bad_key_anywhere_gives_the_careful_paths_message(seed, what, monkeypatch):
    head, layers = random_scene(1000 + seed)
    fps = float(head.split("fps = ")[1].split("\n")[0])
    text = _mutate(random.Random(seed), head, layers, what, fps)
    assert (P._decode_typed(text) is not None) == bool(what[2])
    fast, careful = outcome(text, monkeypatch, careful=False), outcome(text, monkeypatch, careful=True)
    assert fast == careful
    assert repr(fast) == repr(careful)          # -0.0 and 0.0 are ==, not the same
    if not isinstance(fast, str):
        assert types_of(fast) == types_of(careful)


def test_a_block_the_fast_path_cannot_prove_valid_sends_the_whole_text_the_old_way():
    ok = '[scene]\nwidth = 9\nheight = 9\nfps = 10\nperiod = 1.0\n[[layers]]\nimage = "a.png"\n' \
         '[[layers.skeletons]]\npoints = [[0, 0], [1, 1]]\nfrequency = 1.0\n'
    assert P._decode_typed(ok) is not None
    for odd in (ok.replace("frequency = 1.0", "frequency = 1.0 # why"),            # a comment on the line
                ok + '[layers.skeletons.x]\n',                                      # a key put in later
                ok.replace("image =", 'skeletons = "auto"\nimage ='),               # two sources
                ok + 'note = """\n[[layers.skeletons]]\npoints = [[0, 0], [1, 1]]\n"""\n',
                ok.replace('[[layers]]\nimage = "a.png"\n', ""),                    # no [[layers]] before it
                ok.replace("\n[[layers.skeletons]]", "\n[[ layers.skeletons ]]\n[[layers.skeletons]]"),
                ok.replace("\n", "\r\n")):
        assert P._decode_typed(odd) is None, odd
