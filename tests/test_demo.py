"""The procedural demo scene (dyntex_cl.demo.painter): what it writes must be a scene the method can animate.

Pixel convention: pixel (i, j) covers [i, i+1) x [j, j+1), so a point lies on
the pixel ``floor(point)``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from skimage.measure import label

from dyntex_cl.demo.painter import (DEMO_DEFAULT_SIZE, DEMO_DEFAULT_SKELETONS, FPS, MAX_SKELETONS, MIN_SKELETONS,
                            max_skeletons, write_demo)
from dyntex_cl.errors import InputError
from dyntex_cl.io.images import read_image
from dyntex_cl.scene.parse import load_scene

from conftest import run_cli

MODE_RATIOS = (1.0, 6.2669, 17.5475, 34.3861)   # (b_r / b_1)^2, METHOD.md section 2

_cache: dict = {}


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """``demo(n, size, seed)`` -> scene.toml path, each case written once per module."""

    def make(n=DEMO_DEFAULT_SKELETONS, size=DEMO_DEFAULT_SIZE, seed=1, copy=0):
        key = (n, tuple(size), seed, copy)
        if key not in _cache:
            folder = tmp_path_factory.mktemp(f"demo-n{n}-{size[0]}x{size[1]}-s{seed}-c{copy}")
            _cache[key] = write_demo(folder, skeletons=n, size=size, seed=seed)
        return _cache[key]

    return make


def _files(scene_path: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(scene_path.parent.iterdir())}


def _pixel(alpha, point):
    """Alpha of the pixel holding ``point`` (x, y), or -1 outside the image."""
    i, j = math.floor(point[0]), math.floor(point[1])
    if 0 <= j < alpha.shape[0] and 0 <= i < alpha.shape[1]:
        return float(alpha[j, i])
    return -1.0


class Loaded:
    """A demo scene with its layers' alpha and connected components (8-connected, alpha > 0)."""

    def __init__(self, path):
        self.scene = load_scene(path)
        self.alpha = [read_image(layer.image)[..., 3] for layer in self.scene.layers]
        self.labels = [label(a > 0, connectivity=2) for a in self.alpha]
        self.by_name = {s.name: s for s in self.scene.skeletons}

    def component(self, layer_index, point):
        i, j = math.floor(point[0]), math.floor(point[1])
        lab = self.labels[layer_index]
        assert 0 <= j < lab.shape[0] and 0 <= i < lab.shape[1], (layer_index, point, lab.shape)
        return int(lab[j, i])


_loaded: dict = {}


def loaded(path) -> Loaded:
    if path not in _loaded:
        _loaded[path] = Loaded(path)
    return _loaded[path]


# --------------------------------------------------------------------------
# counts, sizes, loading

@pytest.mark.parametrize("n", [10, DEMO_DEFAULT_SKELETONS, 2000])
def test_skeleton_count_is_n_and_scene_loads(demo, n):
    d = loaded(demo(n))
    sc = d.scene
    assert len(sc.skeletons) == n, (len(sc.skeletons), n)
    kinds = {name: sum(s.name.startswith(name) for s in sc.skeletons) for name in ("tree-", "bamboo-", "grass-")}
    assert sum(kinds.values()) == n, kinds
    assert kinds["tree-"] >= 4 and kinds["bamboo-"] >= 2 and kinds["grass-"] >= 1, kinds
    assert (sc.width, sc.height, sc.fps, sc.period_s, sc.seed) == (1280, 720, 30.0, 8.0, 1)
    assert sc.loop_frames == 240


@pytest.mark.parametrize("size", [(64, 64), (320, 180), (720, 1280)])
def test_sizes_are_honoured(demo, size):
    sc = load_scene(demo(40, size))
    assert (sc.width, sc.height) == size
    assert isinstance(sc.background, Path), sc.background
    assert read_image(sc.background).shape == (size[1], size[0], 4)
    assert len(sc.skeletons) == 40


def test_smallest_frame_at_its_skeleton_cap(demo):
    cap = max_skeletons(64, 64)
    assert MIN_SKELETONS < cap < MAX_SKELETONS
    d = loaded(demo(cap, (64, 64)))
    assert len(d.scene.skeletons) == cap
    _check_sprites(d)


def test_background_is_an_opaque_sky_to_ground_gradient(demo):
    sc = load_scene(demo())
    bg = read_image(sc.background)
    assert np.all(bg[..., 3] == 1.0)
    sky, ground = bg[5, :, :3].mean(axis=0), bg[-5, :, :3].mean(axis=0)
    assert sky[2] > sky[1] > sky[0], sky                 # blue above
    assert ground[1] > ground[2] and ground[1] > ground[0], ground     # green below


# --------------------------------------------------------------------------
# the sprites: roots on opaque pixels, one sprite per blade, children on their parents

def _check_sprites(d: Loaded):
    sc = d.scene
    for il, layer in enumerate(sc.layers):
        alpha, lab = d.alpha[il], d.labels[il]
        owners: dict = {}
        for s in layer.skeletons:
            a = _pixel(alpha, s.points[0])
            assert a >= 0.5, f"{s.key} ({s.name}): root {s.points[0]} lies on alpha {a:.3f} of {layer.image.name}; expected >= 0.5"
            comp = d.component(il, s.points[0])
            # the whole polyline lies on the painted shape, in the root's sprite
            for k, p in enumerate(s.points):
                assert _pixel(alpha, p) > 0, f"{s.name}.points[{k}] = {p} is off the painted shape"
                assert d.component(il, p) == comp, f"{s.name}.points[{k}] leaves its sprite"
            owners.setdefault(comp, []).append(s.name)
        n_comp = int(lab.max())
        orphans = sorted(set(range(1, n_comp + 1)) - set(owners))
        assert not orphans, f"{layer.name}: {len(orphans)} of {n_comp} sprites hold no skeleton"
        for comp, names in owners.items():
            if layer.name.startswith(("meadow-", "bamboo-")):
                assert len(names) == 1, f"{layer.name}: one sprite holds {names}; expected one skeleton per sprite"
            else:
                roots = [n for n in names if not d.by_name[n].parent]
                assert len(roots) == 1, f"{layer.name}: sprite holds root skeletons {roots}"
        # children ride on their parent's sprite (METHOD.md section 5)
        for s in layer.skeletons:
            if s.parent:
                parent = d.by_name[s.parent]
                pl = parent.layer_index
                ox = layer.offset[0] - sc.layers[pl].offset[0]
                oy = layer.offset[1] - sc.layers[pl].offset[1]
                root_in_parent = (s.points[0][0] + ox, s.points[0][1] + oy)
                assert _pixel(d.alpha[pl], root_in_parent) >= 0.5, (s.name, root_in_parent)
                assert d.component(pl, root_in_parent) == d.component(pl, parent.points[0]), \
                    f"{s.name}'s root is not on the sprite of its parent {parent.name}"


@pytest.mark.parametrize("n", [10, DEMO_DEFAULT_SKELETONS, 2000])
def test_sprites_hold_exactly_their_skeletons(demo, n):
    _check_sprites(loaded(demo(n)))


def test_tree_branches_are_children_of_the_trunk(demo):
    d = loaded(demo())
    trunk = d.by_name["tree-trunk"]
    branches = [s for s in d.scene.skeletons if s.name.startswith("tree-branch-")]
    assert len(branches) >= 3
    assert all(b.parent == trunk.name for b in branches)
    assert all(b.layer_index == trunk.layer_index for b in branches)
    # a branch starts on the trunk's axis: its root is within the trunk's painted half-width
    trunk_pts = np.asarray(trunk.points)
    for b in branches:
        r = np.asarray(b.points[0])
        a, seg = trunk_pts[:-1], np.diff(trunk_pts, axis=0)
        t = np.clip(np.einsum("ij,ij->i", r - a, seg) / np.einsum("ij,ij->i", seg, seg), 0, 1)
        dist = np.hypot(*(a + t[:, None] * seg - r).T).min()
        assert dist < 1.0, f"{b.name} root is {dist:.2f} px from the trunk axis"


def test_grass_blades_spread_over_several_layers(demo):
    d = loaded(demo(2000))
    meadow = [layer for layer in d.scene.layers if layer.name.startswith("meadow-")]
    assert len(meadow) >= 4
    assert sum(len(layer.skeletons) for layer in meadow) == sum(s.name.startswith("grass-") for s in d.scene.skeletons)
    names = [layer.name for layer in d.scene.layers]
    tree = names.index("tree")
    assert all(n.startswith("meadow-far") for n in names[:tree])
    assert names[-1].startswith("meadow-near")


def test_edges_are_antialiased(demo):
    d = loaded(demo())
    for il, layer in enumerate(d.scene.layers):
        a = np.round(d.alpha[il] * 255).astype(int)
        edge = hard = 0
        for x, y in ((a[:, 1:], a[:, :-1]), (a[1:], a[:-1])):
            step = (x == 0) != (y == 0)                          # a transparent pixel next to a painted one
            edge += int(step.sum())
            hard += int((step & ((x == 255) | (y == 255))).sum())  # ...that jumps straight to opaque
        assert edge > 0
        assert hard <= 0.01 * edge, f"{layer.name}: {hard} of {edge} edge steps jump from 0 to 255 alpha"
        partial = int(((a > 0) & (a < 255)).sum())
        assert partial >= 0.4 * edge / 2, f"{layer.name}: {partial} partly covered pixels for {edge} edge steps"


def test_kinematic_parameters_are_natural(demo):
    sc = load_scene(demo(2000))
    limit_hz = FPS / 2.0
    for s in sc.skeletons:
        pts = np.asarray(s.points)
        length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
        top_hz = s.freq_hz * MODE_RATIOS[s.modes - 1]
        assert top_hz < 0.7 * limit_hz, f"{s.name}: mode {s.modes} at {top_hz:.2f} Hz is near fps/2 = {limit_hz} Hz"
        assert 0.8 <= s.damping_time_s <= 3.0, (s.name, s.damping_time_s)
        assert 0.005 * length <= s.amplitude_px <= 0.08 * length, (s.name, s.amplitude_px, length)
        assert 0.0 < s.lean_px <= 0.05 * length, (s.name, s.lean_px, length)   # along the wind (+x)
        if s.name.startswith("grass-"):
            assert 1.0 <= s.freq_hz <= 3.0 and 1 <= s.modes <= 2, (s.name, s.freq_hz, s.modes)
        else:
            assert 0.3 <= s.freq_hz <= 0.8 and 2 <= s.modes <= 3, (s.name, s.freq_hz, s.modes)
    # longer blades are slower
    grass = [s for s in sc.skeletons if s.name.startswith("grass-")]
    lengths = np.array([np.hypot(*np.diff(np.asarray(s.points), axis=0).T).sum() for s in grass])
    freqs = np.array([s.freq_hz for s in grass])
    corr = np.corrcoef(lengths, freqs)[0, 1]
    assert corr < -0.8, f"correlation of blade length and frequency {corr:.3f}; expected strongly negative"


def test_wind_and_scene_header(demo):
    path = demo()
    sc = load_scene(path)
    assert sc.wind.direction_deg == 0.0 and 0 < sc.wind.turbulence < 1 and sc.wind.strength == 1.0
    assert sc.wind.speed_px_s > 0 and sc.wind.gust_size_px > 0
    text = path.read_text()
    assert 'background = "background.png"' in text
    assert text.count("[[layers]]") == len(sc.layers)
    assert text.count("[[layers.skeletons]]") == len(sc.skeletons)


# --------------------------------------------------------------------------
# determinism

def test_same_seed_gives_identical_files(demo):
    a, b = _files(demo(seed=1)), _files(demo(seed=1, copy=1))
    assert sorted(a) == sorted(b)
    different = [name for name in a if a[name] != b[name]]
    assert not different, f"files differ between two runs with the same seed: {different}"


def test_different_seed_gives_a_different_scene(demo):
    a, b = _files(demo(seed=1)), _files(demo(seed=2))
    assert a["scene.toml"] != b["scene.toml"]
    assert a["background.png"] != b["background.png"]
    assert a["tree.png"] != b["tree.png"]


# --------------------------------------------------------------------------
# bad arguments

@pytest.mark.parametrize("kwargs, fragment", [
    (dict(skeletons=9), "skeletons: got 9; expected an integer from 10 to 20000"),
    (dict(skeletons=20001), "skeletons: got 20001"),
    (dict(skeletons=0), "skeletons: got 0"),
    (dict(skeletons=-5), "skeletons: got -5"),
    (dict(skeletons=12.0), "skeletons: got 12.0"),
    (dict(skeletons=True), "skeletons: got True"),
    (dict(skeletons="120"), "skeletons: got '120'"),
    (dict(size=(63, 720)), "width 63 px is out of range; expected 64 to 8192 px"),
    (dict(size=(1280, 8193)), "height 8193 px is out of range"),
    (dict(size=(0, 0)), "width 0 px is out of range"),
    (dict(size=(1280.0, 720)), "width 1280.0 is not an integer"),
    (dict(size=(1280,)), "size: got (1280,); expected (width, height)"),
    (dict(size="1280x720"), "size: got '1280x720'"),
    (dict(size=(64, 64), skeletons=5000), "5000 do not fit a 64x64 meadow; expected at most"),
    (dict(seed=-1), "seed: got -1"),
    (dict(seed=1.5), "seed: got 1.5"),
])
def test_bad_arguments_raise_input_error_and_write_nothing(tmp_path, kwargs, fragment):
    target = tmp_path / "out"
    with pytest.raises(InputError) as info:
        write_demo(target, **kwargs)
    assert fragment in str(info.value), (fragment, str(info.value))
    assert not target.exists()


def test_directory_that_is_a_file_is_an_input_error(tmp_path):
    f = tmp_path / "taken"
    f.write_text("not a folder")
    with pytest.raises(InputError, match="is not a folder"):
        write_demo(f, skeletons=10, size=(64, 64))


def test_max_skeletons_grows_with_the_frame():
    small, mid = max_skeletons(64, 64), max_skeletons(320, 180)
    assert small < mid <= MAX_SKELETONS
    assert max_skeletons(*DEMO_DEFAULT_SIZE) == MAX_SKELETONS
    assert max_skeletons(1920, 1080) == MAX_SKELETONS


def test_cli_demo_writes_a_scene_and_refuses_bad_counts(tmp_path):
    p = run_cli("demo", tmp_path / "d", "--skeletons", "12", "--size", "160x90", "--seed", "4")
    assert p.returncode == 0, p.stderr
    sc = load_scene(tmp_path / "d" / "scene.toml")
    assert (sc.width, sc.height, sc.seed, len(sc.skeletons)) == (160, 90, 4, 12)
    p = run_cli("demo", tmp_path / "e", "--skeletons", "5")
    assert p.returncode == 2 and "Traceback" not in p.stderr and "skeletons" in p.stderr, p.stderr
    assert not (tmp_path / "e").exists()
