"""Drawn rigs (issue 6): SVG skeletons come back where they were drawn, through viewBox, units,
transforms and every path command; a written rig round-trips; bad rigs are exit-2 errors.

References are float64 NumPy written here: the affine maps by hand, Bezier curves and arcs
evaluated from their definitions. Flattening keeps every output point on the true curve (it samples
the curve) and every curve point within FLATTEN_TOL_PX of the polyline; 1e-9 px covers float64
rounding of the affine maps of coordinates below 1000.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dyntex_cl.errors import InputError
from dyntex_cl.io.writer import write_image
from dyntex_cl.scene.parse import load_scene
from dyntex_cl.scene.svgrig import FLATTEN_TOL_PX, parse_transform, read_svg_rig, write_svg_rig

from conftest import run_cli
from test_artwork import write_ora
from test_skeletonize import dist_to_polyline

EXACT = 1e-9
HEAD = ('<svg xmlns="http://www.w3.org/2000/svg" xmlns:inkscape="http://www.inkscape.org/namespaces/inkscape" '
        '{attrs}>\n{body}\n</svg>\n')


def svg(tmp_path, body, attrs='width="100" height="80"', name="rig.svg"):
    path = tmp_path / name
    path.write_text(HEAD.format(attrs=attrs, body=body))
    return path


def by_name(rig):
    return {s.name: s for s in rig.skeletons}


def assert_exact(got, ref, what):
    err = float(np.max(np.abs(np.asarray(got, float) - np.asarray(ref, float))))
    assert err <= EXACT, f"{what}: error {err:.3g} px > {EXACT:g} (ratio {err / EXACT:.2f})"


def assert_on_curve(got, curve_dense, what):
    """Every output point on the curve, every curve point near the polyline."""
    on = float(dist_to_polyline(got, curve_dense).max())
    near = float(dist_to_polyline(curve_dense, got).max())
    tol = FLATTEN_TOL_PX + 0.01        # + the dense reference's own chord error (< 0.002 px here)
    assert on <= tol and near <= tol, f"{what}: {on:.3f} px off the curve, curve {near:.3f} px from the polyline, " \
                                      f"tolerance {tol:.3f} (ratios {on / tol:.2f}, {near / tol:.2f})"


def cubic_ref(p0, p1, p2, p3, n=4000):
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3


def test_straight_elements_and_every_straight_command(tmp_path):
    rig = read_svg_rig(svg(tmp_path, '''
      <polyline id="pl" points="10,70 12,40 15 10"/>
      <line id="ln" x1="50" y1="75" x2="55" y2="20"/>
      <path id="abs" d="M 20 70 L 20 50 H 30 V 20"/>
      <path id="rel" d="m 20 70 l 0 -20 h 10 v -30"/>
      <path id="implicit" d="M20,70 20,50 30,50"/>
      <path id="closed" d="M 60 70 L 70 70 L 70 60 Z"/>'''))
    s = by_name(rig)
    assert list(s) == ["pl", "ln", "abs", "rel", "implicit", "closed"], "document order, ids as names"
    assert_exact(s["pl"].points, [[10, 70], [12, 40], [15, 10]], "polyline")
    assert_exact(s["ln"].points, [[50, 75], [55, 20]], "line")
    assert_exact(s["abs"].points, [[20, 70], [20, 50], [30, 50], [30, 20]], "M L H V")
    assert_exact(s["rel"].points, s["abs"].points, "m l h v")
    assert_exact(s["implicit"].points, [[20, 70], [20, 50], [30, 50]], "pairs after M are lines")
    assert_exact(s["closed"].points, [[60, 70], [70, 70], [70, 60], [60, 70]], "Z returns to the start")
    assert rig.size_px == (100.0, 80.0)


def test_curves_are_flattened_onto_the_true_curve(tmp_path):
    rig = read_svg_rig(svg(tmp_path, '''
      <path id="c" d="M 10 70 C 10 40 40 40 40 10"/>
      <path id="cs" d="M 10 70 c 0 -30 30 -30 30 -60 s 30 -30 30 0"/>
      <path id="q" d="M 10 70 Q 50 10 90 70"/>
      <path id="qt" d="M 10 70 q 20 -30 40 0 t 40 0"/>
      <path id="a" d="M 20 50 A 30 30 0 0 1 80 50"/>
      <path id="a2" d="M20 50a30 30 0 0160 0"/>''', attrs='width="100" height="100"'))
    s = by_name(rig)
    P = np.array
    assert_on_curve(s["c"].points, cubic_ref(P([10, 70]), P([10, 40]), P([40, 40]), P([40, 10])), "C")
    # S reflects the previous control point (40, 40) - start (40, 10) ... in relative form
    cs_ref = np.vstack([cubic_ref(P([10, 70]), P([10, 40]), P([40, 40]), P([40, 10])),
                        cubic_ref(P([40, 10]), P([40, -20]), P([70, -20]), P([70, 10]))])
    assert_on_curve(s["cs"].points, cs_ref, "c s")
    q0, q1, q2 = P([10, 70]), P([50, 10]), P([90, 70])
    t = np.linspace(0, 1, 4000)[:, None]
    assert_on_curve(s["q"].points, (1 - t) ** 2 * q0 + 2 * (1 - t) * t * q1 + t ** 2 * q2, "Q")
    qt_ref = np.vstack([(1 - t) ** 2 * P([10, 70]) + 2 * (1 - t) * t * P([30, 40]) + t ** 2 * P([50, 70]),
                        (1 - t) ** 2 * P([50, 70]) + 2 * (1 - t) * t * P([70, 100]) + t ** 2 * P([90, 70])])
    assert_on_curve(s["qt"].points, qt_ref, "q t (T reflects the control point)")
    # the upper half circle about (50, 50): sweep-flag 1 runs clockwise on screen, through (50, 20)
    th = np.linspace(np.pi, 2 * np.pi, 4000)
    assert_on_curve(s["a"].points, np.c_[50 + 30 * np.cos(th), 50 + 30 * np.sin(th)], "A")
    assert_exact(s["a2"].points, s["a"].points, "compact arc flags")
    assert len(s["c"].points) < 40, "simplified, not one point per sample"


def test_viewbox_units_and_transforms_map_to_pixels(tmp_path):
    # 200 x 100 user units shown in 50.8 mm x 25.4 mm = 192 x 96 px: 0.96 px per unit
    body = '''
      <g transform="translate(10,5)">
        <g id="Bamboo" inkscape:label="stems" transform="scale(2)">
          <polyline id="p" points="0,0 10,0" transform="rotate(90 5 0)"/>
          <line id="m" x1="1" y1="1" x2="2" y2="3" transform="matrix(1 0.5 0 1 3 4)"/>
          <line id="k" x1="0" y1="0" x2="0" y2="10" transform="skewX(45)"/>
        </g>
      </g>'''
    rig = read_svg_rig(svg(tmp_path, body, attrs='width="50.8mm" height="25.4mm" viewBox="0 0 200 100"'))
    assert rig.size_px == pytest.approx((192.0, 96.0))
    s = by_name(rig)
    k = 0.96

    def ref(x, y, inner):
        x, y = inner(x, y)
        return [k * (2 * x + 10), k * (2 * y + 5)]

    rot = lambda x, y: (5 - y, x - 5)                                  # rotate 90 deg about (5, 0)  # noqa: E731
    assert_exact(s["p"].points, [ref(0, 0, rot), ref(10, 0, rot)], "rotate(a cx cy) in scale in translate")
    mat = lambda x, y: (x + 3, 0.5 * x + y + 4)                        # noqa: E731
    assert_exact(s["m"].points, [ref(1, 1, mat), ref(2, 3, mat)], "matrix")
    skew = lambda x, y: (x + y, y)                                     # noqa: E731
    assert_exact(s["k"].points, [ref(0, 0, skew), ref(0, 10, skew)], "skewX(45)")
    assert s["p"].groups == (frozenset(), frozenset({"Bamboo", "stems"}))
    assert parse_transform("translate(3) scale(2, 3)") @ [1, 1, 1] == pytest.approx([5, 3, 1])


def test_preserve_aspect_ratio_centres_the_viewbox(tmp_path):
    rig = read_svg_rig(svg(tmp_path, '<line id="l" x1="0" y1="0" x2="10" y2="10"/>',
                           attrs='width="200" height="100" viewBox="0 0 10 10"'))
    assert_exact(rig.skeletons[0].points, [[50, 0], [150, 100]], "xMidYMid meet")
    rig = read_svg_rig(svg(tmp_path, '<line id="l" x1="0" y1="0" x2="10" y2="10"/>',
                           attrs='width="200" height="100" viewBox="0 0 10 10" preserveAspectRatio="none"'))
    assert_exact(rig.skeletons[0].points, [[0, 0], [200, 100]], "none")


def test_hidden_and_non_skeleton_elements_are_left_out(tmp_path):
    rig = read_svg_rig(svg(tmp_path, '''
      <defs><path id="d" d="M 0 0 L 5 5"/></defs>
      <g style="display:none"><path id="hidden" d="M 0 0 L 5 5"/></g>
      <image href="art.png" width="100" height="80"/><rect width="5" height="5"/>
      <path id="multi" d="M 0 0 L 5 5 M 10 10 L 20 20"/>'''))
    assert [s.name for s in rig.skeletons] == ["multi-0", "multi-1"], "one skeleton per subpath"


def test_written_rig_round_trips(tmp_path):
    rng = np.random.default_rng(3)
    layers = [("Bamboo", [{"name": "stem", "points": rng.uniform(0, 640, (7, 2)), "frequency": 0.7,
                           "amplitude": 12.5, "damping_time": 1.5, "lean": -2.0, "modes": 4,
                           "base_excitation": 0.5, "parent": ""},
                          {"name": "twig", "points": rng.uniform(0, 640, (3, 2)), "frequency": 2.25,
                           "parent": "stem"}]),
              ("Leaves", [{"name": "leaf", "points": rng.uniform(0, 640, (2, 2))}])]
    write_svg_rig(tmp_path / "out.svg", (640, 480), layers)
    rig = read_svg_rig(tmp_path / "out.svg")
    assert rig.size_px == (640.0, 480.0)
    got = by_name(rig)
    for lname, skels in layers:
        for sk in skels:
            g = got[sk["name"]]
            assert lname in set().union(*g.groups)
            err = float(np.abs(g.points - sk["points"]).max())
            assert err <= 1e-6, f"{sk['name']}: points off by {err:.3g} px > 1e-6 (ratio {err / 1e-6:.2f})"
            for key in ("frequency", "amplitude", "damping_time", "lean", "modes", "base_excitation", "parent"):
                if sk.get(key) not in (None, ""):
                    assert g.params[key] == sk[key], (sk["name"], key, g.params)


# --------------------------------------------------------------------------- in scenes


def _painted(tmp_path, name="art.png", size=(100, 80)):
    img = np.zeros((size[1], size[0], 4), np.uint8)
    img[10:75, 15:25] = (60, 150, 60, 255)
    write_image(tmp_path / name, img, unassociated=True)


def test_scene_layer_takes_skeletons_and_data_attributes_from_an_svg(tmp_path):
    _painted(tmp_path)
    svg(tmp_path, '''
      <path id="stem" d="M 20 74 C 20 50 22 30 24 12" data-frequency="0.8" data-modes="2"/>
      <g data-damping-time="0.5"><polyline id="twig" points="21,40 30,33" data-parent="stem"/></g>''')
    (tmp_path / "s.toml").write_text('[scene]\nwidth = 100\nheight = 80\nfps = 24\nperiod = 2.0\n'
                                     '[[layers]]\nname = "Stems"\nimage = "art.png"\noffset = [5, 0]\n'
                                     'skeletons = "rig.svg"\namplitude = 4.0\nreference_length = 20.0\n')
    sc = load_scene(tmp_path / "s.toml")
    stem, twig = sc.skeletons
    assert (stem.name, stem.freq_hz, stem.modes, stem.parent) == ("stem", 0.8, 2, "")
    assert (twig.parent, twig.damping_time_s) == ("stem", 0.5), "data-* on a group applies to its elements"
    assert stem.points[0] == (20.0, 74.0), "SVG pixels are the image's pixels; the scene offset is separate"
    L = float(np.hypot(*np.diff(np.asarray(twig.points), axis=0).T).sum())
    assert twig.amplitude_px == pytest.approx(4.0 * L / 20.0), "left-out parameters: the layer's, scaled by length"
    assert twig.freq_hz == pytest.approx(1.0 * 20.0 / L)


def test_svg_groups_pick_each_layers_skeletons_on_the_files_canvas(tmp_path):
    a = np.zeros((20, 10, 4), np.uint8)
    a[...] = (60, 150, 60, 255)
    write_ora(tmp_path / "art.ora", (100, 80), [("layer", "Front", a, 40, 30, 1.0, True),
                                              ("layer", "Back", a, 5, 10, 1.0, True)])
    svg(tmp_path, '''
      <g inkscape:label="Back"><line id="b" x1="10" y1="29" x2="10" y2="11"/></g>
      <g id="Front"><line id="f" x1="45" y1="49" x2="44" y2="31"/></g>''')
    (tmp_path / "s.toml").write_text('layers = "art.ora"\n[scene]\nfps = 24\nperiod = 1.0\n'
                                     '[rig]\nskeletons = "rig.svg"\n')
    sc = load_scene(tmp_path / "s.toml")
    assert [(l.name, [s.name for s in l.skeletons]) for l in sc.layers] == [("Back", ["b"]), ("Front", ["f"])]
    assert sc.layers[0].skeletons[0].points == ((5.0, 19.0), (5.0, 1.0)), "canvas minus the layer's position"
    assert sc.layers[1].skeletons[0].points == ((5.0, 19.0), (4.0, 1.0))


@pytest.mark.parametrize("body, message", [
    ('<rect width="5" height="5"/>', "holds no <path>, <polyline> or <line>"),
    ('<path id="p" d="M 1 1 X 4 4"/>', "path command 'X'"),
    ('<path id="p" d="M 1 1 L 5 5 Z 3 3"/>', "command 'Z' takes no numbers"),   # once a hang
    ('<path id="p" d="M 1 1 L 5 5" data-frequncy="2"/>', "did you mean 'data-frequency'"),
    ('<path id="p" d="M 1 1 L 5 5" data-modes="two"/>', "expected an integer"),
    ('<path id="p" d="M 1 1 L 5 5" transform="spin(3)"/>', "not an SVG transform"),
    ('<path id="p" d="M 1 1 L 5 5"/><path id="p" d="M 2 2 L 5 5"/>', "two skeletons are named 'p'"),
    ('<path id="p" d="M 1 1 L 5 5"', "not a valid SVG"),
])
def test_bad_rigs_are_exit_2(tmp_path, body, message):
    _painted(tmp_path)
    (tmp_path / "rig.svg").write_text(HEAD.format(attrs='width="100" height="80"', body=body))
    (tmp_path / "s.toml").write_text('[scene]\nwidth = 100\nheight = 80\nfps = 24\nperiod = 1.0\n'
                                     '[[layers]]\nimage = "art.png"\nskeletons = "rig.svg"\n')
    p = run_cli("check", tmp_path / "s.toml")
    assert p.returncode == 2, (body, p.stdout)
    assert message in p.stderr and "rig.svg" in p.stderr and "layers[0].skeletons" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr


def test_several_layers_need_groups(tmp_path):
    _painted(tmp_path, "a.png")
    _painted(tmp_path, "b.png")
    svg(tmp_path, '<path id="p" d="M 20 70 L 20 20"/>')
    (tmp_path / "s.toml").write_text('[scene]\nwidth = 100\nheight = 80\nfps = 24\nperiod = 1.0\n'
                                     '[rig]\nskeletons = "rig.svg"\n'
                                     '[[layers]]\nname = "A"\nimage = "a.png"\n[[layers]]\nname = "B"\nimage = "b.png"\n')
    with pytest.raises(InputError, match=r"2 layers \(A, B\).*no group named after any of them"):
        load_scene(tmp_path / "s.toml")
    svg(tmp_path, '<g id="A"><path id="p" d="M 20 70 L 20 20"/></g><path id="q" d="M 1 1 L 5 5"/>')
    with pytest.raises(InputError, match=r"skeletons q lie outside the groups named after layers"):
        load_scene(tmp_path / "s.toml")
    svg(tmp_path, '<g id="A"><path id="p" d="M 20 70 L 20 20"/></g>')
    sc = load_scene(tmp_path / "s.toml")
    assert [len(l.skeletons) for l in sc.layers] == [1, 0], "a layer without a group gets no skeleton"
    assert math.isclose(sc.skeletons[0].points[1][1], 20.0)
