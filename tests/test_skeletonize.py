"""Found skeletons (issue 6): the medial axis of synthetic sprites lies within 2 px of the axis they
were drawn from, with the right tree; derived parameters follow the length rule; the scene written
back reads as the same scene; a layered file with automatic skeletons renders end to end.

The reference is the drawing itself: each shape is the set of pixel centres within a half-width of a
known axis (segments or an arc) with flat ends, so the true medial axis is that axis. The 2 px
tolerance (issue 6) covers the half-pixel offset of a one-pixel-wide skeleton of an even-width
shape, the 3-point smoothing and the 1 px simplification; junctions of a Y move towards the fork by
about a half-width, which is why the Y's arms are measured from 2 half-widths past the fork.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dyntex_cl.io.writer import write_image
from dyntex_cl.scene.parse import load_scene, parse_scene
from dyntex_cl.scene.skeletonize import RIG_DEFAULTS, find_skeletons, kinematics, scene_toml

from conftest import run_cli
from test_artwork import write_ora

AXIS_TOL_PX = 2.0


def strip_mask(shape, segments, half_width):
    """Pixels whose centre lies within ``half_width`` of a segment, between its end normals (flat ends)."""
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    m = np.zeros(shape, bool)
    for (x0, y0), (x1, y1) in segments:
        d = np.array([x1 - x0, y1 - y0], float)
        L2 = d @ d
        t = ((xx - x0) * d[0] + (yy - y0) * d[1]) / L2
        dist = np.abs((xx - x0) * d[1] - (yy - y0) * d[0]) / math.sqrt(L2)
        m |= (t >= 0) & (t <= 1) & (dist <= half_width)
    return m


def sample_polyline(pts, step=0.25):
    pts = np.asarray(pts, float)
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(int(math.ceil(np.hypot(*(b - a)) / step)), 1)
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def dist_to_polyline(p, poly):
    """Distance of each point of ``p`` (N, 2) to the polyline ``poly``, brute force in float64."""
    p = np.asarray(p, float)[:, None, :]
    a, b = np.asarray(poly[:-1], float)[None], np.asarray(poly[1:], float)[None]
    d = b - a
    t = np.clip(np.sum((p - a) * d, -1) / np.maximum(np.sum(d * d, -1), 1e-300), 0, 1)
    q = a + t[..., None] * d
    return np.min(np.hypot(*(p - q).transpose(2, 0, 1)), axis=1)


def assert_near(found_pts, axis, what, tol=AXIS_TOL_PX):
    err = float(dist_to_polyline(sample_polyline(found_pts), axis).max())
    assert err <= tol, f"{what}: a found point lies {err:.2f} px from the axis > {tol} px (ratio {err / tol:.2f})"


def assert_covers(found_pts, axis, what, tol=AXIS_TOL_PX):
    err = float(dist_to_polyline(sample_polyline(axis), found_pts).max())
    assert err <= tol, f"{what}: the axis lies {err:.2f} px from the found skeleton > {tol} px (ratio {err / tol:.2f})"


def test_straight_blade_gives_one_skeleton_on_its_axis_rooted_at_the_bottom():
    axis = np.array([[20.0, 110.0], [34.0, 12.0]])          # a leaning blade, 99 px long
    alpha = strip_mask((120, 60), [axis], 2.5).astype(float)
    found = find_skeletons(alpha)
    assert len(found) == 1 and found[0].parent == -1, [len(s.points) for s in found]
    sk = found[0]
    assert_near(sk.points, axis, "straight blade")
    assert_covers(sk.points, axis, "straight blade")
    assert sk.points[0][1] > sk.points[-1][1], "root first, at the bottom"
    assert len(sk.points) <= 4, f"a straight blade simplifies to a few points, got {len(sk.points)}"
    assert sk.length_px == pytest.approx(np.hypot(*(axis[1] - axis[0])), abs=2 * AXIS_TOL_PX)
    assert sk.width_px == pytest.approx(5.0, abs=1.5)


def test_curved_stem_follows_the_arc():
    # a quarter circle of radius 70 about (10, 110): from (80, 110) up and over to (10, 40)
    th = np.linspace(0, np.pi / 2, 60)
    arc = np.c_[10 + 70 * np.cos(th), 110 - 70 * np.sin(th)]
    alpha = strip_mask((120, 100), list(zip(arc[:-1], arc[1:])), 3.0).astype(float)
    found = find_skeletons(alpha, root="bottom")
    assert len(found) == 1, [f.length_px for f in found]
    assert_near(found[0].points, arc, "curved stem")
    assert_covers(found[0].points, arc, "curved stem")
    assert np.hypot(*(found[0].points[0] - arc[0])) <= AXIS_TOL_PX, "root at the lowest end"
    assert len(found[0].points) >= 6, "a curve keeps enough points to bend"


def test_y_branch_is_a_trunk_with_one_child():
    fork = np.array([50.0, 60.0])
    trunk = np.array([[50.0, 118.0], fork])
    left, right = np.array([fork, [22.0, 12.0]]), np.array([fork, [82.0, 16.0]])
    hw = 3.0
    alpha = strip_mask((120, 100), [trunk, left, right], hw).astype(float)
    found = find_skeletons(alpha)
    assert [f.parent for f in found] == [-1, 0], "one main skeleton and one child skeleton"
    main, child = found
    # the main skeleton runs up the trunk into the longer arm (the left one, 55.6 px vs 54.4)
    arm_main, arm_child = (left, right) if np.hypot(*(left[1] - fork)) > np.hypot(*(right[1] - fork)) else (right, left)
    main_axis = np.vstack([trunk, arm_main[1:]])
    assert_near(main.points, main_axis, "main skeleton")
    assert_covers(main.points, main_axis, "main skeleton")
    assert_near(child.points, np.vstack([arm_child[::-1], trunk[:1]]), "child skeleton")   # its root at the fork
    u = (arm_child[1] - fork) / np.hypot(*(arm_child[1] - fork))
    assert_covers(child.points, np.array([fork + 2 * hw * u, arm_child[1]]), "child skeleton")
    # the child's root lies on the parent's polyline, where the rig attaches it
    assert float(dist_to_polyline(child.points[:1], main.points)[0]) <= 1.0
    assert np.hypot(*(child.points[0] - fork)) <= 2 * hw + AXIS_TOL_PX


def test_spurs_are_pruned_and_small_specks_ignored():
    axis = np.array([[30.0, 95.0], [30.0, 10.0]])
    m = strip_mask((100, 60), [axis], 3.0)
    m[50:53, 33:37] = True           # a bump on the side: its medial axis is a short spur
    m[5:7, 50:52] = True             # a speck far from the blade
    found = find_skeletons(m.astype(float), min_length=8.0)
    assert len(found) == 1, f"expected the blade alone, got {[(f.sprite, round(f.length_px)) for f in found]}"
    assert_near(found[0].points, axis, "blade with a bump")


def test_root_side_and_several_sprites():
    a = strip_mask((80, 120), [((20.0, 70.0), (20.0, 10.0)), ((90.0, 40.0), (30.0, 40.0))], 2.5)
    found = find_skeletons(a.astype(float), root="right")
    assert [f.parent for f in found] == [-1, -1]
    roots = sorted(tuple(np.round(f.points[0])) for f in found)
    # the vertical blade is rooted at its end nearest the right side (a tie: its centre row wins);
    # the horizontal one at its right end
    assert any(abs(r[0] - 90) <= AXIS_TOL_PX and abs(r[1] - 40) <= AXIS_TOL_PX for r in roots), roots
    found_top = find_skeletons(a.astype(float), root="top")
    vertical = [f for f in found_top if abs(f.points[0][0] - 20) < 3][0]
    assert vertical.points[0][1] < vertical.points[-1][1], "root=top puts the root at the top end"


def test_empty_alpha_finds_nothing():
    assert find_skeletons(np.zeros((10, 10))) == []


def test_kinematics_longer_blades_sway_slower_and_further():
    d = dict(RIG_DEFAULTS, frequency=1.2, amplitude=8.0, lean=2.0, reference_length=100.0, length_exponent=1.0)
    k50, k100, k200 = (kinematics(L, d, fps=30.0) for L in (50.0, 100.0, 200.0))
    assert k100["frequency"] == pytest.approx(1.2) and k100["amplitude"] == pytest.approx(8.0)
    assert k200["frequency"] == pytest.approx(0.6) and k50["frequency"] == pytest.approx(2.4)
    assert k200["amplitude"] == pytest.approx(16.0) and k200["lean"] == pytest.approx(4.0)
    d2 = dict(d, length_exponent=2.0)
    assert kinematics(200.0, d2, 30.0)["frequency"] == pytest.approx(0.3)
    assert kinematics(1.0, d, fps=12.0)["frequency"] == pytest.approx(0.45 * 12.0), "capped below fps / 2"


# --------------------------------------------------------------------------- scenes


def paint_blades(h, w, blades, rgb=(60, 150, 60)):
    img = np.zeros((h, w, 4), np.uint8)
    m = strip_mask((h, w), blades, 2.5)
    img[m, :3] = rgb
    img[m, 3] = 255
    return img


def write_layered_scene(folder, extra=""):
    sky = np.zeros((64, 96, 4), np.uint8)
    sky[...] = (120, 160, 220, 255)
    grass = paint_blades(40, 60, [((10.0, 40.0), (12.0, 6.0)), ((30.0, 40.0), (26.0, 12.0)),
                                  ((48.0, 40.0), (50.0, 20.0))])
    write_ora(folder / "art.ora", (96, 64), [("layer", "Grass", grass, 20, 24, 1.0, True),
                                            ("layer", "Sky", sky, 0, 0, 1.0, True)])
    scene = folder / "scene.toml"
    scene.write_text('layers = "art.ora"\n[scene]\nfps = 12\nperiod = 1.0\n[wind]\nturbulence = 0.4\n'
                     '[rig]\nskeletons = "auto"\namplitude = 3.0\nreference_length = 30.0\n'
                     '[rig.layers.Sky]\nskeletons = []\n' + extra)
    return scene


def test_auto_skeletons_in_a_scene_are_in_layer_pixels_with_scaled_parameters(tmp_path):
    sc = load_scene(write_layered_scene(tmp_path))
    sky, grass = sc.layers
    assert sky.skeletons == () and len(grass.skeletons) == 3
    assert [s.name for s in grass.skeletons] == ["Grass-0", "Grass-1", "Grass-2"]
    for s in grass.skeletons:
        assert 38.0 <= s.points[0][1] <= 40.0, "roots at the layer's bottom row (layer pixels, not frame pixels)"
    lengths = [sum(np.hypot(*np.diff(np.asarray(s.points), axis=0).T)) for s in grass.skeletons]
    order = np.argsort(lengths)
    assert list(np.argsort([-s.freq_hz for s in grass.skeletons])) == list(order), "longer blades sway slower"
    for s, L in zip(grass.skeletons, lengths):
        assert s.amplitude_px == pytest.approx(3.0 * L / 30.0, rel=1e-9)


def test_skeletonize_writes_a_scene_that_reads_back_the_same(tmp_path):
    scene_path = write_layered_scene(tmp_path)
    sc = load_scene(scene_path)
    text = scene_toml(sc, tmp_path / "out.toml")
    back = parse_scene(text, tmp_path / "out.toml")
    assert [(l.name, l.image, l.subimage, l.offset) for l in back.layers] == \
        [(l.name, l.image, l.subimage, l.offset) for l in sc.layers]
    assert back.skeletons == tuple(s for s in sc.skeletons), "every skeleton field reads back exactly"
    assert (back.width, back.height, back.fps, back.period_s, back.wind, back.seed, back.background) == \
        (sc.width, sc.height, sc.fps, sc.period_s, sc.wind, sc.seed, sc.background)

    p = run_cli("skeletonize", scene_path, "-o", tmp_path / "edit.toml", "--svg", tmp_path / "edit.svg", check=True)
    assert "3 skeletons" in p.stdout
    assert load_scene(tmp_path / "edit.toml").skeletons == sc.skeletons
    p = run_cli("skeletonize", scene_path, "-o", tmp_path / "edit.toml")
    assert p.returncode == 2 and "--force" in p.stderr
    # the SVG rig it wrote is a drawn rig for the same layers: the same skeletons come back
    (tmp_path / "svg.toml").write_text((tmp_path / "scene.toml").read_text().replace('"auto"', '"edit.svg"'))
    via_svg = load_scene(tmp_path / "svg.toml")
    for a, b in zip(via_svg.skeletons, sc.skeletons):
        assert a.name == b.name and a.parent == b.parent and a.modes == b.modes
        assert np.allclose(a.points, b.points, atol=1e-5), (a.points, b.points)
        assert a.freq_hz == pytest.approx(b.freq_hz, rel=1e-8) and a.amplitude_px == pytest.approx(b.amplitude_px, rel=1e-8)


def test_empty_alpha_layer_with_auto_is_exit_2(tmp_path):
    write_image(tmp_path / "clear.png", np.zeros((8, 8, 4), np.uint8), unassociated=True)
    (tmp_path / "s.toml").write_text('[scene]\nwidth = 8\nheight = 8\nfps = 12\nperiod = 1.0\n'
                                     '[[layers]]\nname = "Empty"\nimage = "clear.png"\nskeletons = "auto"\n')
    p = run_cli("check", tmp_path / "s.toml")
    assert p.returncode == 2, p.stdout
    assert "layers[0].skeletons" in p.stderr and "alpha is empty" in p.stderr and "clear.png" in p.stderr
    assert "Traceback" not in p.stderr


def test_bad_rig_keys_are_input_errors(tmp_path):
    write_image(tmp_path / "a.png", paint_blades(20, 20, [((10.0, 20.0), (10.0, 2.0))]), unassociated=True)
    base = '[scene]\nwidth = 20\nheight = 20\nfps = 12\nperiod = 1.0\n'
    cases = [
        ('[[layers]]\nimage = "a.png"\nskeletons = "auto"\nroot = "up"\n', "layers[0].root", "expected one of"),
        ('[[layers]]\nimage = "a.png"\nskeletons = "magic"\n', "layers[0].skeletons", "expected \"auto\""),
        ('[[layers]]\nimage = "a.png"\nfrequency = 2.0\n', "layers[0].frequency", "applies only with"),
        ('[rig]\nskeleton = "auto"\n[[layers]]\nimage = "a.png"\n', "rig.skeleton", "did you mean 'skeletons'"),
        ('[rig]\nskeletons = "auto"\nmin_length = 50.0\n[[layers]]\nimage = "a.png"\n', "rig.skeletons",
         "found no skeleton"),
    ]
    for body, key, msg in cases:
        (tmp_path / "s.toml").write_text(base + body)
        p = run_cli("check", tmp_path / "s.toml")
        assert p.returncode == 2 and key in p.stderr and msg in p.stderr, (body, p.stderr)


def test_end_to_end_layered_file_with_auto_skeletons_renders(tmp_path):
    """Issue 6's end-to-end case: layers = "art.ora", skeletons = "auto", `python -m dyntex_cl render`."""
    scene = write_layered_scene(tmp_path)
    p = run_cli("render", scene, "-o", tmp_path / "out" / "f.####.png", "--frames", "0-2", "--quiet")
    assert p.returncode == 0, p.stderr
    frames = sorted((tmp_path / "out").glob("f.*.png"))
    assert [f.name for f in frames] == ["f.0000.png", "f.0001.png", "f.0002.png"]
    from dyntex_cl.io.images import read_image

    a, b = read_image(frames[0]), read_image(frames[2])
    assert np.abs(a - b).max() > 0.01, "the grass moves"
    assert np.array_equal(a[:10], b[:10]), "the sky (no skeletons), above the grass, stays still"
