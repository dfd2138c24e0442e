"""Layered files (issue 6): PSD, multi-page TIFF, multi-part EXR and OpenRaster come back as the
layers, offsets, order, opacity and visibility that the test wrote.

Files are written here: PSD with psd-tools (OpenImageIO cannot write PSD), TIFF and EXR with
OpenImageIO, OpenRaster with zipfile. The pixel reference is float64 NumPy: decode straight sRGB
(IEC 61966-2-1), premultiply, multiply by the layer's opacity. read_layer returns float32 of values
in [0, 1], so 2e-6 absolute is ~10x the float32 rounding; 8-bit opacities are exact in psd-tools'
byte (opacity = byte / 255).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from dyntex_cl.io import layered as artwork
from dyntex_cl.errors import InputError
from dyntex_cl.io.writer import write_image
from dyntex_cl.io.layered import read_layer
from dyntex_cl.scene.parse import load_scene

from conftest import run_cli

TOL = 2e-6


def srgb_decode_ref(code):
    c = np.asarray(code, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def layer_ref(rgba_u8, opacity=1.0):
    """Reference of read_image for a straight sRGB uint8 layer at ``opacity``."""
    a = rgba_u8[..., 3].astype(np.float64) / 255.0 * opacity
    out = np.empty(rgba_u8.shape[:2] + (4,))
    out[..., :3] = srgb_decode_ref(rgba_u8[..., :3] / 255.0) * a[..., None]
    out[..., 3] = a
    return out


def assert_close(got, ref, tol=TOL, what=""):
    assert got.shape == ref.shape, (what, got.shape, ref.shape)
    assert not np.isnan(got).any(), f"{what}: NaN in the result"
    err = float(np.max(np.abs(got.astype(np.float64) - ref)))
    assert err <= tol, f"{what}: max abs error {err:.3g} > tolerance {tol:.3g} (ratio {err / tol:.2f})"


def sprite(h, w, rgb, seed=0, alpha=255):
    """A uint8 straight-alpha layer with varied colour and a soft edge column, so that a mix-up shows."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 4), np.uint8)
    img[..., :3] = np.clip(np.asarray(rgb) + rng.integers(-30, 30, (h, w, 3)), 0, 255)
    img[..., 3] = alpha
    img[:, 0, 3] = alpha // 3
    return img


# --------------------------------------------------------------------------- writers (also used by other tests)


def write_ora(path, canvas, entries, merged=None):
    """An OpenRaster file. ``entries``: top first, as stack.xml lists them; each
    ``("layer", name, image_u8, x, y, opacity, visible)`` or
    ``("stack", name, x, y, opacity, visible, [entries])``."""
    path = Path(path)
    tmp = path.with_suffix(".tmp.png")
    blobs = {}

    def png(img):
        write_image(tmp, img, unassociated=True)
        return tmp.read_bytes()

    def xml(items, indent="  "):
        out = []
        for e in items:
            if e[0] == "layer":
                _, name, img, x, y, op, vis = e
                src = f"data/{len(blobs)}.png"
                blobs[src] = png(img)
                out.append(f'{indent}<layer name="{name}" src="{src}" x="{x}" y="{y}" opacity="{op}" '
                           f'visibility="{"visible" if vis else "hidden"}" composite-op="svg:src-over"/>')
            else:
                _, name, x, y, op, vis, children = e
                out.append(f'{indent}<stack name="{name}" x="{x}" y="{y}" opacity="{op}" '
                           f'visibility="{"visible" if vis else "hidden"}">')
                out += xml(children, indent + "  ")
                out.append(f"{indent}</stack>")
        return out

    body = "\n".join(xml(entries))
    stack = (f'<?xml version="1.0" encoding="UTF-8"?>\n<image version="0.0.6" w="{canvas[0]}" h="{canvas[1]}">\n'
             f"<stack>\n{body}\n</stack>\n</image>\n")
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("mimetype", "image/openraster", compress_type=zipfile.ZIP_STORED)
        z.writestr("stack.xml", stack)
        for src, data in blobs.items():
            z.writestr(src, data)
        if merged is not None:
            z.writestr("mergedimage.png", png(merged))
    tmp.unlink()
    return path


def write_psd(path, canvas, layers):
    """A layered PSD written with psd-tools. ``layers``: bottom first, each
    ``(name, image_u8, left, top, opacity_byte, visible, group)`` where ``group``
    is None or ``(group name, group opacity byte, group visible)``."""
    from PIL import Image
    from psd_tools import PSDImage
    from psd_tools.api.layers import Group, PixelLayer

    psd = PSDImage.new("RGBA", canvas)
    groups = {}
    for name, img, left, top, op, vis, group in layers:
        parent = psd
        if group is not None:
            if group[0] not in groups:
                g = Group.new(psd, group[0])
                g.opacity, g.visible = group[1], group[2]
                groups[group[0]] = g
            parent = groups[group[0]]
        layer = PixelLayer.frompil(Image.fromarray(img, "RGBA"), parent, name, top=top, left=left)
        layer.opacity, layer.visible = op, vis
    psd.save(str(path))
    return Path(path)


# --------------------------------------------------------------------------- PSD


@pytest.fixture
def psd_file(tmp_path):
    bamboo = sprite(20, 10, (60, 170, 60), 1)
    leaf = sprite(8, 30, (40, 200, 90), 2, alpha=200)
    hidden = sprite(4, 4, (200, 30, 30), 3)
    path = write_psd(tmp_path / "art.psd", (64, 48), [
        ("Bamboo", bamboo, 7, 5, 255, True, None),
        ("Leaf", leaf, 20, 30, 200, True, ("Leaves", 128, True)),
        ("Hidden", hidden, 1, 1, 255, False, None),
    ])
    return path, {"Bamboo": bamboo, "Leaf": leaf, "Hidden": hidden}


def test_psd_layers_come_back_with_names_offsets_order_opacity_visibility(psd_file):
    path, pix = psd_file
    doc = artwork.list_layers(path)
    assert doc.canvas == (64, 48)
    got = [(l.name, l.ref, l.offset, (l.width, l.height), l.visible) for l in doc.layers]
    assert got == [("Bamboo", "1", (7, 5), (10, 20), True), ("Leaf", "2", (20, 30), (30, 8), True),
                   ("Hidden", "3", (1, 1), (4, 4), False)]
    # the group's opacity multiplies the layer's; psd-tools stores bytes
    assert doc.layers[1].opacity == pytest.approx(200 / 255 * 128 / 255, abs=1e-12)
    for name, op in (("Bamboo", 1.0), ("Leaf", 200 / 255 * 128 / 255)):
        assert_close(read_layer(path, name), layer_ref(pix[name], op), what=f"art.psd#{name}")
    # by index, the same layer
    assert_close(read_layer(path, "2"), layer_ref(pix["Leaf"], 200 / 255 * 128 / 255), what="art.psd#2")


def test_scene_layers_from_psd_file_and_by_name(psd_file, tmp_path):
    path, _ = psd_file
    (tmp_path / "all.toml").write_text('layers = "art.psd"\n[scene]\nfps = 24\nperiod = 1.0\n')
    sc = load_scene(tmp_path / "all.toml")
    assert (sc.width, sc.height) == (64, 48), "the canvas size is the default frame size"
    assert [(l.name, l.subimage, l.offset) for l in sc.layers] == [("Bamboo", "1", (7.0, 5.0)),
                                                                  ("Leaf", "2", (20.0, 30.0))], "hidden skipped"
    (tmp_path / "one.toml").write_text('[scene]\nwidth = 80\nheight = 60\nfps = 24\nperiod = 1.0\n'
                                       '[[layers]]\nimage = "art.psd#Leaf"\n'
                                       '[[layers]]\nimage = "art.psd#Bamboo"\noffset = [1, 2]\n')
    sc = load_scene(tmp_path / "one.toml")
    assert sc.layers[0].offset == (20.0, 30.0), "without offset, a PSD layer lies where it lies in the file"
    assert sc.layers[1].offset == (1.0, 2.0), "an explicit offset wins"
    assert (sc.layers[0].width, sc.layers[0].height) == (30, 8)


def test_psd_records_parser_agrees_with_psd_tools(psd_file):
    from psd_tools import PSDImage

    path, _ = psd_file
    recs = [r for r in artwork.psd_layer_records(path) if r.section == 0]
    ref = [l for l in PSDImage.open(str(path)).descendants() if not l.is_group()]
    assert [(r.name, r.rect[1], r.rect[0], r.opacity, not r.hidden) for r in recs] == \
        [(l.name, l.left, l.top, l.opacity, l.visible) for l in ref]


def test_truncated_psd_is_an_input_error_exit_2(psd_file, tmp_path):
    path, _ = psd_file
    bad = tmp_path / "bad.psd"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(InputError, match="truncated"):
        artwork.list_layers(bad)
    (tmp_path / "s.toml").write_text('layers = "bad.psd"\n[scene]\nfps = 24\nperiod = 1.0\n')
    p = run_cli("check", tmp_path / "s.toml")
    assert p.returncode == 2, p.stderr
    assert "bad.psd" in p.stderr and "truncated" in p.stderr and "Traceback" not in p.stderr


# --------------------------------------------------------------------------- TIFF and EXR


def _write_multi(path, parts, fmt):
    """Subimages (name, pixels (h, w, 4), x, y) with a shared display window 16x12."""
    specs = []
    for name, pix, x, y in parts:
        s = oiio.ImageSpec(pix.shape[1], pix.shape[0], 4, fmt)
        s.x, s.y, s.full_x, s.full_y, s.full_width, s.full_height = x, y, 0, 0, 16, 12
        s.alpha_channel = 3
        s.attribute("name", name)
        if fmt == oiio.UINT8:
            s.attribute("oiio:UnassociatedAlpha", 1)
        specs.append(s)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), specs), out.geterror()
    for i, (spec, (_, pix, _, _)) in enumerate(zip(specs, parts)):
        if i:
            assert out.open(str(path), spec, "AppendSubimage"), out.geterror()
        assert out.write_image(pix), out.geterror()
    out.close()


def test_multipart_exr_parts_are_layers_with_names_and_data_windows(tmp_path):
    rng = np.random.default_rng(4)
    back = rng.uniform(0, 1, (6, 8, 4)).astype(np.float32)
    front = rng.uniform(0, 1, (3, 4, 4)).astype(np.float32)
    back[..., :3] *= back[..., 3:]
    front[..., :3] *= front[..., 3:]
    _write_multi(tmp_path / "m.exr", [("back", back, 0, 0), ("front", front, 3, 2)], oiio.FLOAT)
    doc = artwork.list_layers(tmp_path / "m.exr")
    assert [(l.name, l.ref, l.offset, (l.width, l.height)) for l in doc.layers] == \
        [("back", "0", (0, 0), (8, 6)), ("front", "1", (3, 2), (4, 3))]
    assert doc.canvas == (16, 12)
    assert_close(read_layer(tmp_path / "m.exr", "front"), front.astype(np.float64), what="m.exr#front")
    (tmp_path / "s.toml").write_text('layers = "m.exr"\n[scene]\nfps = 24\nperiod = 1.0\n')
    sc = load_scene(tmp_path / "s.toml")
    assert [(l.name, l.offset) for l in sc.layers] == [("back", (0.0, 0.0)), ("front", (3.0, 2.0))]
    assert (sc.width, sc.height) == (16, 12)


def test_multipage_tiff_pages_are_layers_by_index(tmp_path):
    p0, p1 = sprite(4, 5, (90, 90, 200), 5), sprite(2, 3, (200, 90, 90), 6)
    _write_multi(tmp_path / "m.tif", [("p0", p0, 0, 0), ("p1", p1, 2, 1)], oiio.UINT8)
    doc = artwork.list_layers(tmp_path / "m.tif")
    assert [(l.ref, l.offset, (l.width, l.height)) for l in doc.layers] == [("0", (0, 0), (5, 4)),
                                                                           ("1", (2, 1), (3, 2))]
    assert_close(read_layer(tmp_path / "m.tif", "1"), layer_ref(p1), what="m.tif#1")
    (tmp_path / "s.toml").write_text('[scene]\nwidth = 16\nheight = 12\nfps = 24\nperiod = 1.0\n'
                                     '[[layers]]\nimage = "m.tif#1"\n')
    assert load_scene(tmp_path / "s.toml").layers[0].offset == (2.0, 1.0)


# --------------------------------------------------------------------------- OpenRaster


@pytest.fixture
def ora_file(tmp_path):
    sky = sprite(24, 32, (120, 160, 220), 7)
    grass = sprite(10, 12, (60, 160, 60), 8, alpha=230)
    twig = sprite(5, 6, (140, 100, 60), 9)
    ghost = sprite(3, 3, (255, 0, 255), 10)
    merged = sprite(24, 32, (1, 2, 3), 11)
    path = write_ora(tmp_path / "art.ora", (32, 24), [
        ("stack", "Plants", 2, 1, 0.5, True, [
            ("layer", "Twig", twig, 10, 4, 0.8, True),
            ("layer", "Grass", grass, 3, 12, 1.0, True),
        ]),
        ("stack", "Hidden group", 0, 0, 1.0, False, [("layer", "Ghost", ghost, 0, 0, 1.0, True)]),
        ("layer", "Sky", sky, 0, 0, 1.0, True),
    ], merged=merged)
    return path, {"Sky": sky, "Grass": grass, "Twig": twig, "Ghost": ghost, "merged": merged}


def test_ora_order_offsets_opacity_visibility(ora_file):
    path, pix = ora_file
    doc = artwork.list_layers(path)
    assert doc.canvas == (32, 24)
    got = [(l.name, l.ref, l.offset, l.visible) for l in doc.layers]
    # stack.xml lists the top first; layers come back to front; a stack's x/y adds to its children's
    assert got == [("Sky", "1", (0, 0), True), ("Ghost", "2", (0, 0), False), ("Grass", "3", (5, 13), True),
                   ("Twig", "4", (12, 5), True)]
    assert [l.opacity for l in doc.layers] == pytest.approx([1.0, 1.0, 0.5, 0.4], abs=1e-12)
    for name, op in (("Sky", 1.0), ("Grass", 0.5), ("Twig", 0.4)):
        assert_close(read_layer(path, name), layer_ref(pix[name], op), what=f"art.ora#{name}")
    assert_close(read_layer(path, "4"), layer_ref(pix["Twig"], 0.4), what="art.ora#4")
    assert_close(read_layer(path, "0"), layer_ref(pix["merged"]), what="art.ora#0 (mergedimage.png)")


def test_scene_takes_every_visible_ora_layer(ora_file, tmp_path):
    (tmp_path / "s.toml").write_text('layers = "art.ora"\n[scene]\nfps = 24\nperiod = 1.0\n')
    sc = load_scene(tmp_path / "s.toml")
    assert [(l.name, l.offset, (l.width, l.height)) for l in sc.layers] == \
        [("Sky", (0.0, 0.0), (32, 24)), ("Grass", (5.0, 13.0), (12, 10)), ("Twig", (12.0, 5.0), (6, 5))]
    assert (sc.width, sc.height) == (32, 24)
    assert [l.canvas_offset for l in sc.layers] == [l.offset for l in sc.layers]


@pytest.mark.parametrize("case, message", [
    ("no-stack", "no stack.xml"),
    ("not-zip", "not a valid zip"),
    ("bad-xml", "not valid XML"),
    ("missing-src", "does not hold"),
    ("multiply", "blend mode 'svg:multiply'"),
    ("duplicate", "two visible layers named 'A'"),
])
def test_bad_ora_files_give_clear_exit_2(tmp_path, case, message):
    path = tmp_path / "art.ora"
    img = sprite(4, 4, (10, 20, 30))
    if case == "not-zip":
        path.write_bytes(b"PK but not really a zip")
    else:
        write_ora(path, (8, 8), [("layer", "A", img, 0, 0, 1.0, True), ("layer", "B", img, 0, 0, 1.0, True)])
        with zipfile.ZipFile(path) as z:
            members = {n: z.read(n) for n in z.namelist()}
        stack = members["stack.xml"].decode()
        if case == "no-stack":
            del members["stack.xml"]
        elif case == "bad-xml":
            members["stack.xml"] = stack.replace("</stack>", "").encode()
        elif case == "missing-src":
            del members["data/1.png"]
        elif case == "multiply":
            members["stack.xml"] = stack.replace("svg:src-over", "svg:multiply", 1).encode()
        elif case == "duplicate":
            members["stack.xml"] = stack.replace('name="B"', 'name="A"').encode()
        with zipfile.ZipFile(path, "w") as z:
            for n, data in members.items():
                z.writestr(n, data)
    (tmp_path / "s.toml").write_text('layers = "art.ora"\n[scene]\nfps = 24\nperiod = 1.0\n')
    p = run_cli("check", tmp_path / "s.toml")
    assert p.returncode == 2, (case, p.stdout, p.stderr)
    assert message in p.stderr and "art.ora" in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_layer_references_that_do_not_exist(ora_file, tmp_path):
    path, _ = ora_file
    with pytest.raises(InputError, match=r"no layer 'Gras'.*did you mean 'Grass'"):
        read_layer(path, "Gras")
    (tmp_path / "s.toml").write_text('layers = "art.ora"\n[scene]\nfps = 24\nperiod = 1.0\n'
                                     '[rig.layers.Skye]\nskeletons = []\n')
    with pytest.raises(InputError, match=r"rig\.layers\.Skye: 'Skye' is not a visible layer.*did you mean 'Sky'"):
        load_scene(tmp_path / "s.toml")
    (tmp_path / "t.toml").write_text('layers = "art.ora#Sky"\n[scene]\nfps = 24\nperiod = 1.0\n')
    with pytest.raises(InputError, match="drop '#...'"):
        load_scene(tmp_path / "t.toml")
