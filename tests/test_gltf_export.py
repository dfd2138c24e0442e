"""``dyntex export`` (issue 13): the loop as a glTF 2.0 asset, held against ``simulate --with-mesh``.

The evaluator here is written from the glTF 2.0 specification with json + numpy only (not pygltflib,
not the exporter's own self-check): accessors, node TRS -> global matrices, LINEAR samplers (slerp for
rotations), joint matrices = global(joint) * inverseBindMatrix, the weighted sum over every
JOINTS_n/WEIGHTS_n set. Blender (PyPI ``bpy``) is the real client, run in a subprocess.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli, write_tiny_scene

# ---------------------------------------------------------------------------
# a small glTF 2.0 reader and evaluator (the specification, section 3 and 5)

COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class Asset:
    def __init__(self, path: Path):
        path = Path(path)
        data = path.read_bytes()
        if path.suffix == ".glb":
            magic, version, length = struct.unpack_from("<4sII", data, 0)
            assert magic == b"glTF" and version == 2 and length == len(data)
            jlen, jtype = struct.unpack_from("<I4s", data, 12)
            assert jtype == b"JSON"
            self.doc = json.loads(data[20:20 + jlen])
            blen, btype = struct.unpack_from("<I4s", data, 20 + jlen)
            assert btype == b"BIN\x00"
            self.buffers = [data[28 + jlen:28 + jlen + blen]]
        else:
            self.doc = json.loads(data)
            self.buffers = [(path.parent / b["uri"]).read_bytes() for b in self.doc["buffers"]]
        for b, raw in zip(self.doc["buffers"], self.buffers):
            assert len(raw) >= b["byteLength"]

    def view_bytes(self, index):
        v = self.doc["bufferViews"][index]
        off = v.get("byteOffset", 0)
        return self.buffers[v["buffer"]][off:off + v["byteLength"]], v.get("byteStride")

    def accessor(self, index) -> np.ndarray:
        a = self.doc["accessors"][index]
        dt = np.dtype(COMPONENTS[a["componentType"]])
        n = WIDTH[a["type"]]
        raw, stride = self.view_bytes(a["bufferView"])
        off = a.get("byteOffset", 0)
        assert off % dt.itemsize == 0
        if stride and stride != n * dt.itemsize:
            rows = [np.frombuffer(raw, dt, n, off + i * stride) for i in range(a["count"])]
            out = np.array(rows)
        else:
            out = np.frombuffer(raw, dt, a["count"] * n, off).reshape(a["count"], n)
        if a.get("normalized"):
            out = out / float(np.iinfo(dt).max)
        return out

    def image_bytes(self, image, folder: Path | None = None) -> bytes:
        if "bufferView" in image:
            return self.view_bytes(image["bufferView"])[0]
        return (folder / image["uri"]).read_bytes()


def quat_matrix(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def slerp(a, b, t):
    """The specification's slerp (Appendix: interpolation), the shorter arc."""
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        q = a + t * (b - a)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - t) * th) * a + np.sin(t * th) * b) / np.sin(th)


def sample(times, values, t, path):
    times = np.asarray(times, np.float64).ravel()
    values = np.asarray(values, np.float64)
    if t <= times[0]:
        return values[0]
    if t >= times[-1]:
        return values[-1]
    k = int(np.searchsorted(times, t, side="right") - 1)
    u = (t - times[k]) / (times[k + 1] - times[k])
    if path == "rotation":
        return slerp(values[k], values[k + 1], u)
    return (1 - u) * values[k] + u * values[k + 1]


def node_trs(asset, t):
    """Local TRS of every node at time t of the asset's first animation."""
    nodes = asset.doc["nodes"]
    trs = [{"translation": np.array(n.get("translation", [0, 0, 0]), np.float64),
            "rotation": np.array(n.get("rotation", [0, 0, 0, 1]), np.float64),
            "scale": np.array(n.get("scale", [1, 1, 1]), np.float64)} for n in nodes]
    for anim in asset.doc.get("animations", [])[:1]:
        for ch in anim["channels"]:
            s = anim["samplers"][ch["sampler"]]
            assert s.get("interpolation", "LINEAR") == "LINEAR"
            v = sample(asset.accessor(s["input"]), asset.accessor(s["output"]), t, ch["target"]["path"])
            trs[ch["target"]["node"]][ch["target"]["path"]] = v
    return trs


def global_matrices(asset, t):
    nodes = asset.doc["nodes"]
    trs = node_trs(asset, t)
    local = []
    for n, x in zip(nodes, trs):
        if "matrix" in n:
            local.append(np.array(n["matrix"], np.float64).reshape(4, 4).T)
            continue
        M = np.eye(4)
        M[:3, :3] = quat_matrix(x["rotation"]) @ np.diag(x["scale"])
        M[:3, 3] = x["translation"]
        local.append(M)
    out = [None] * len(nodes)

    def visit(i, parent):
        out[i] = parent @ local[i]
        for c in nodes[i].get("children", []):
            visit(c, out[i])

    for root in asset.doc["scenes"][asset.doc.get("scene", 0)]["nodes"]:
        visit(root, np.eye(4))
    return out


def skinned_positions(asset, mesh_node, t):
    """World positions of the vertices of the node's mesh (first primitive) at time t."""
    node = asset.doc["nodes"][mesh_node]
    prim = asset.doc["meshes"][node["mesh"]]["primitives"][0]
    pos = asset.accessor(prim["attributes"]["POSITION"]).astype(np.float64)
    G = global_matrices(asset, t)
    hom = np.column_stack([pos, np.ones(len(pos))])
    if "skin" not in node:
        return (hom @ G[mesh_node].T)[:, :3]
    skin = asset.doc["skins"][node["skin"]]
    ibm = asset.accessor(skin["inverseBindMatrices"]).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    jm = np.stack([G[j] @ ibm[k] for k, j in enumerate(skin["joints"])])
    out = np.zeros((len(pos), 4))
    k = 0
    while f"JOINTS_{k}" in prim["attributes"]:
        J = asset.accessor(prim["attributes"][f"JOINTS_{k}"]).astype(np.int64)
        W = asset.accessor(prim["attributes"][f"WEIGHTS_{k}"]).astype(np.float64)
        for c in range(4):
            out += W[:, c:c + 1] * np.einsum("vij,vj->vi", jm[J[:, c]], hom)
        k += 1
    return out[:, :3]


def weights_of(asset, prim):
    k, ws = 0, []
    while f"WEIGHTS_{k}" in prim["attributes"]:
        ws.append(asset.accessor(prim["attributes"][f"WEIGHTS_{k}"]).astype(np.float64))
        k += 1
    return np.concatenate(ws, axis=1) if ws else np.zeros((0, 0))


# ---------------------------------------------------------------------------
# fixtures: a scene, its export and its motion cache


def _scene_facts(scene_path: Path):
    sc = tomllib.loads(Path(scene_path).read_text())
    return sc["scene"], sc["layers"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny")
    scene = write_tiny_scene(folder / "scene")
    run_cli("export", scene, "-o", folder / "out" / "loop.glb", check=True)
    run_cli("simulate", scene, "-o", folder / "m.npz", "--with-mesh", "--quiet", check=True)
    return scene, folder / "out" / "loop.glb", np.load(folder / "m.npz")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The procedural demo: a tree with child branches, a background image; as .glb and .gltf."""
    folder = tmp_path_factory.mktemp("demo")
    run_cli("demo", folder / "d", "--skeletons", "10", "--size", "640x360", check=True)
    scene = folder / "d" / "scene.toml"
    glb = run_cli("export", scene, "-o", folder / "glb" / "loop.glb", check=True)
    gltf = run_cli("export", scene, "-o", folder / "gltf" / "loop.gltf", check=True)
    run_cli("simulate", scene, "-o", folder / "m.npz", "--with-mesh", "--quiet", check=True)
    return dict(scene=scene, glb=folder / "glb" / "loop.glb", gltf=folder / "gltf" / "loop.gltf",
                npz=np.load(folder / "m.npz"), out_glb=glb.stdout, out_gltf=gltf.stdout, folder=folder)


def _mesh_nodes(asset):
    return {n["name"]: i for i, n in enumerate(asset.doc["nodes"]) if "mesh" in n}


def _check_against_cache(asset, scene, npz, frames, *, tol=0.5):
    sc, layers = _scene_facts(scene)
    H, fps = sc["height"], sc["fps"]
    nodes = _mesh_nodes(asset)
    worst = 0.0
    checked = 0
    for i, layer in enumerate(layers):
        rest = npz[f"mesh{i}_rest"]
        if len(rest) == 0:
            assert layer["name"] not in nodes
            continue
        node = nodes[layer["name"]]
        for n in frames:
            got = skinned_positions(asset, node, n / fps)
            want = npz[f"mesh{i}_vertices"][n % len(npz["frame"])]
            want = np.column_stack([want[:, 0], H - want[:, 1]])
            err = np.linalg.norm(got[:, :2] - want, axis=1)
            worst = max(worst, float(err.max()))
            np.testing.assert_allclose(got[:, 2], 0.01 * i, atol=1e-5)
            checked += 1
    assert checked and worst < tol, worst
    return worst


# ---------------------------------------------------------------------------
# the frame, the meshes, the animation


@pytest.mark.parametrize("kind", ["glb", "gltf"])
def test_demo_export_matches_simulate_every_frame(demo, kind):
    asset = Asset(demo[kind])
    F = len(demo["npz"]["frame"])
    worst = _check_against_cache(asset, demo["scene"], demo["npz"], range(0, F + 1))
    assert "max skinning error" in demo[f"out_{kind}"] and "bytes" in demo[f"out_{kind}"]
    printed = float(demo[f"out_{kind}"].split("max skinning error ")[1].split()[0])
    assert abs(printed - worst) < 0.05


def test_tiny_scene_with_a_child_skeleton_matches(tiny):
    scene, glb, npz = tiny
    asset = Asset(glb)
    _check_against_cache(asset, scene, npz, range(len(npz["frame"]) + 1))
    names = [n.get("name") for n in asset.doc["nodes"]]
    # the twig's root (53, 29.5) rides on stem-b's segment 40 -> 14: its root joint hangs under that joint
    twig = names.index("twig/0")
    parent = next(i for i, n in enumerate(asset.doc["nodes"]) if twig in n.get("children", []))
    assert names[parent] == "stem-b/1"
    # the chain: stem-b/1 under stem-b/0 under the still root
    s0, s1 = names.index("stem-b/0"), names.index("stem-b/1")
    assert s1 in asset.doc["nodes"][s0]["children"]
    root = next(i for i, n in enumerate(asset.doc["nodes"]) if s0 in n.get("children", []))
    still = {ch["target"]["node"] for a in asset.doc["animations"] for ch in a["channels"]}
    assert root not in still and names[root] == "root"


def test_frame_camera_background_and_materials(demo):
    asset = Asset(demo["glb"])
    doc = asset.doc
    sc, layers = _scene_facts(demo["scene"])
    W, H = sc["width"], sc["height"]
    cams = [n for n in doc["nodes"] if "camera" in n]
    assert len(cams) == 1 and cams[0]["name"] == "frame"
    cam = doc["cameras"][cams[0]["camera"]]
    assert cam["type"] == "orthographic"
    o = cam["orthographic"]
    assert o["xmag"] == W / 2 and o["ymag"] == H / 2
    tx, ty, tz = cams[0]["translation"]
    assert (tx, ty) == (W / 2, H / 2) and "rotation" not in cams[0]
    # every layer lies between the near and far planes (the camera looks down -z)
    assert tz - o["zfar"] < -0.01 and tz - o["znear"] > 0.01 * len(layers)
    # the background is the first quad, still, covering the frame exactly, with the image as texture
    first = doc["scenes"][0]["nodes"][0]
    bg = doc["nodes"][first]
    assert bg["name"] == "background" and "skin" not in bg
    prim = doc["meshes"][bg["mesh"]]["primitives"][0]
    pos = asset.accessor(prim["attributes"]["POSITION"])
    assert pos[:, 0].min() == 0 and pos[:, 0].max() == W and pos[:, 1].min() == 0 and pos[:, 1].max() == H
    for t in (0.0, 1.3, 5.0):
        np.testing.assert_array_equal(skinned_positions(asset, first, t), pos)
    # unlit, blended, textured by embedded PNGs
    assert "KHR_materials_unlit" in doc["extensionsUsed"]
    for mat in doc["materials"]:
        assert mat["alphaMode"] == "BLEND" and "KHR_materials_unlit" in mat["extensions"]
    for im in doc["images"]:
        assert asset.image_bytes(im)[:8] == b"\x89PNG\r\n\x1a\n"


def test_layer_texture_is_straight_srgb_of_the_layer(demo):
    """The PNG holds the layer's own pixels: decoding it gives back the layer image file."""
    from dyntex_cl.io.images import read_image

    asset = Asset(demo["glb"])
    sc, layers = _scene_facts(demo["scene"])
    nodes = _mesh_nodes(asset)
    layer = next(lay for lay in layers if lay["name"] in nodes)
    mat = asset.doc["materials"][asset.doc["meshes"][asset.doc["nodes"][nodes[layer["name"]]]["mesh"]]
                                ["primitives"][0]["material"]]
    tex = asset.doc["textures"][mat["pbrMetallicRoughness"]["baseColorTexture"]["index"]]
    png = asset.image_bytes(asset.doc["images"][tex["source"]])
    tmp = demo["folder"] / "probe.png"
    tmp.write_bytes(png)
    got = read_image(tmp)                        # premultiplied linear, as the renderer reads layers
    want = read_image(demo["scene"].parent / layer["image"])
    assert got.shape == want.shape
    assert np.abs(got - want).max() < 2.5 / 255


def test_tiny_background_colour_is_linear(tiny):
    scene, glb, _ = tiny
    asset = Asset(glb)
    bg = asset.doc["nodes"][asset.doc["scenes"][0]["nodes"][0]]
    mat = asset.doc["materials"][asset.doc["meshes"][bg["mesh"]]["primitives"][0]["material"]]
    # scene.background is linear RGBA, as glTF's baseColorFactor is: the same numbers, no texture
    np.testing.assert_allclose(mat["pbrMetallicRoughness"]["baseColorFactor"], [0.2, 0.3, 0.5, 1.0], atol=1e-6)
    assert "baseColorTexture" not in mat["pbrMetallicRoughness"]


def test_animation_loop_keys_weights_and_lean_channels(demo):
    asset = Asset(demo["glb"])
    doc = asset.doc
    sc, _ = _scene_facts(demo["scene"])
    F, fps = round(sc["period"] * sc["fps"]), sc["fps"]
    assert [a["name"] for a in doc["animations"]] == ["loop"]
    anim = doc["animations"][0]
    inputs = {s["input"] for s in anim["samplers"]}
    assert len(inputs) == 1                                      # one shared time accessor
    times = asset.accessor(inputs.pop()).ravel()
    np.testing.assert_allclose(times, np.arange(F + 1) / fps, rtol=0, atol=1e-6)
    assert times[-1] == np.float32(F / fps)
    outputs = [s["output"] for s in anim["samplers"]]
    assert len(set(outputs)) == len(outputs)                     # one accessor per channel
    assert {s["interpolation"] for s in anim["samplers"]} == {"LINEAR"}
    targets = [(c["target"]["node"], c["target"]["path"]) for c in anim["channels"]]
    assert len(set(targets)) == len(targets)
    for s, c in zip(anim["samplers"], anim["channels"]):
        v = asset.accessor(s["output"]).astype(np.float64)
        assert not np.all(v == v[0])                             # no channel for what never moves
        np.testing.assert_allclose(v[-1], v[0], atol=2e-3)       # frame F repeats frame 0
        if c["target"]["path"] == "rotation":
            np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-6)
    skin = doc["skins"][0]
    for name, i in _mesh_nodes(asset).items():
        node = doc["nodes"][i]
        if name == "background":
            continue
        assert node["skin"] == 0
        prim = doc["meshes"][node["mesh"]]["primitives"][0]
        w = weights_of(asset, prim)
        np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
        J = np.concatenate([asset.accessor(prim["attributes"][f"JOINTS_{k}"]) for k in range(w.shape[1] // 4)], 1)
        assert J.max() < len(skin["joints"])


def test_loop_closes_and_motion_between_keys_is_between(demo):
    asset = Asset(demo["glb"])
    sc, _ = _scene_facts(demo["scene"])
    F, fps = round(sc["period"] * sc["fps"]), sc["fps"]
    node = _mesh_nodes(asset)["tree"]
    a, b = skinned_positions(asset, node, 0.0), skinned_positions(asset, node, F / fps)
    assert np.abs(a - b).max() < 0.01
    p0, p1 = skinned_positions(asset, node, 10 / fps), skinned_positions(asset, node, 11 / fps)
    mid = skinned_positions(asset, node, 10.5 / fps)
    assert np.linalg.norm(mid - 0.5 * (p0 + p1), axis=1).max() < 0.25


def test_gltf_files_beside_and_equal_content(demo):
    folder = demo["gltf"].parent
    names = sorted(p.name for p in folder.iterdir())
    assert "loop.gltf" in names and "loop.bin" in names and any(n.endswith(".png") for n in names)
    assert not any(n.startswith(".") for n in names)             # no temporary file left
    g, b = Asset(demo["gltf"]), Asset(demo["glb"])
    for im in g.doc["images"]:
        assert (folder / im["uri"]).is_file()
    assert [n.get("name") for n in g.doc["nodes"]] == [n.get("name") for n in b.doc["nodes"]]


def test_frames_and_fps_options(tmp_path, tiny):
    scene, _, npz = tiny
    out = tmp_path / "part.glb"
    run_cli("export", scene, "-o", out, "--frames", "0-5", check=True)
    asset = Asset(out)
    times = asset.accessor(asset.doc["animations"][0]["samplers"][0]["input"]).ravel()
    np.testing.assert_allclose(times, np.arange(7) / 12, atol=1e-6)
    _check_against_cache(asset, scene, npz, range(7))
    out = tmp_path / "fast.glb"
    run_cli("export", scene, "-o", out, "--fps", "24", check=True)
    asset = Asset(out)
    times = asset.accessor(asset.doc["animations"][0]["samplers"][0]["input"]).ravel()
    np.testing.assert_allclose(times, np.arange(25) / 24, atol=1e-6)    # period 1 s at 24 keys/s
    # key n shows the loop at time n / 24: the even keys are the scene's frames
    sc, layers = _scene_facts(scene)
    nodes = _mesh_nodes(asset)
    for i, layer in enumerate(layers):
        for n in range(0, 25, 2):
            got = skinned_positions(asset, nodes[layer["name"]], n / 24)
            want = npz[f"mesh{i}_vertices"][(n // 2) % 12]
            assert np.hypot(got[:, 0] - want[:, 0], got[:, 1] - (sc["height"] - want[:, 1])).max() < 0.5
    p = run_cli("export", scene, "-o", tmp_path / "odd.glb", "--fps", "7.5")
    assert p.returncode == 2 and "--fps" in p.stderr and "whole number" in p.stderr
    assert not (tmp_path / "odd.glb").exists()


def test_baked_window_joints_when_the_blend_is_not_enough(tmp_path, tiny):
    """With a tolerance tighter than linear blending meets, joint windows get baked joints, still exact."""
    scene, _, npz = tiny
    code = ("import sys, dyntex_cl.export.fit as g; from dyntex_cl.cli import main; g.TOLERANCE_PX = 0.002; "
            f"sys.exit(main(['export', {str(scene)!r}, '-o', {str(tmp_path / 'b.glb')!r}]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    baked = int(p.stdout.split(" baked")[0].split("(")[-1])
    assert baked > 0
    asset = Asset(tmp_path / "b.glb")
    assert _check_against_cache(asset, scene, npz, range(len(npz["frame"]))) < 0.01


# ---------------------------------------------------------------------------
# bad input and still assets


def test_unknown_extension_is_exit_2(tiny, tmp_path):
    scene = tiny[0]
    p = run_cli("export", scene, "-o", tmp_path / "loop.fbx")
    assert p.returncode == 2 and ".glb" in p.stderr and "loop.fbx" in p.stderr and "Traceback" not in p.stderr
    assert not any(tmp_path.iterdir())


def test_unwritable_output_folder_is_exit_2(tiny, tmp_path):
    scene = tiny[0]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    p = run_cli("export", scene, "-o", blocker / "sub" / "loop.glb")
    assert p.returncode == 2 and "cannot be made" in p.stderr and "Traceback" not in p.stderr
    if os.geteuid() != 0:                                # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        p = run_cli("export", scene, "-o", ro / "loop.glb")
        assert p.returncode == 2 and "not writable" in p.stderr


def test_bad_fps_and_frames_are_exit_2(tiny, tmp_path):
    scene = tiny[0]
    for opts in (["--fps", "0"], ["--fps", "-3"], ["--frames", "x-y"]):
        p = run_cli("export", scene, "-o", tmp_path / "a.glb", *opts)
        assert p.returncode == 2 and "Traceback" not in p.stderr, (opts, p.stderr)
    assert not any(tmp_path.iterdir())


def test_an_input_is_never_overwritten(tmp_path):
    scene = write_tiny_scene(tmp_path / "s")
    # a .gltf named after a layer image's stem would write beside it, but never over it
    before = {p.name: p.read_bytes() for p in (tmp_path / "s").iterdir()}
    run_cli("export", scene, "-o", tmp_path / "s" / "back.gltf", check=True)
    for name, data in before.items():
        assert (tmp_path / "s" / name).read_bytes() == data
    # a scene file named like the output: refused, left alone
    named = tmp_path / "s" / "scene.gltf"
    named.write_text(scene.read_text())
    p = run_cli("export", named, "-o", named)
    assert p.returncode == 2 and "refusing to overwrite an input" in p.stderr and "Traceback" not in p.stderr
    assert named.read_text() == scene.read_text()


def test_scene_without_skeletons_is_a_still_valid_asset(tmp_path):
    scene = write_tiny_scene(tmp_path / "s")
    text = scene.read_text()
    head, rest = text.split("[[layers]]", 1)
    blocks = ["[[layers]]" + b for b in rest.split("[[layers]]")]
    blocks = [b.split("[[layers.skeletons]]")[0] for b in blocks]
    scene.write_text(head + "".join(blocks))
    out = tmp_path / "still.glb"
    p = run_cli("export", scene, "-o", out)
    assert p.returncode == 0, p.stderr
    asset = Asset(out)
    assert not asset.doc.get("animations") and not asset.doc.get("skins")
    nodes = _mesh_nodes(asset)
    assert {"back", "front"} <= set(nodes)
    pos = skinned_positions(asset, nodes["front"], 0.0)
    assert pos[:, 0].min() >= 0 and pos[:, 1].max() <= 64


# ---------------------------------------------------------------------------
# a real client: Blender


BLENDER_SCRIPT = r"""
import json, sys
import bpy
import numpy as np
path, out, fps, frames = sys.argv[1], sys.argv[2], float(sys.argv[3]), [int(f) for f in sys.argv[4].split(",")]
bpy.ops.wm.read_factory_settings(use_empty=True)
for o in list(bpy.data.objects):
    bpy.data.objects.remove(o)
sc = bpy.context.scene
sc.render.fps, sc.render.fps_base = int(round(fps)), 1.0      # glTF time t is Blender frame t * fps
bpy.ops.import_scene.gltf(filepath=path)
objs = [o for o in sc.objects if o.type == "MESH"]
res = {"meshes": {}, "actions": [a.name for a in bpy.data.actions]}

def coords(mesh, mw):
    co = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    M = np.array(mw)
    return (co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]).tolist()

for o in objs:
    res["meshes"][o.name] = {"rest": coords(o.data, o.matrix_world), "frames": {}}
for f in frames:
    sc.frame_set(f)
    dg = bpy.context.evaluated_depsgraph_get()
    for o in objs:
        e = o.evaluated_get(dg)
        m = e.to_mesh()
        res["meshes"][o.name]["frames"][str(f)] = coords(m, e.matrix_world)
        e.to_mesh_clear()
json.dump(res, open(out, "w"))
"""


def _blender_frames(path, fps, frames, tmp_path):
    script = tmp_path / "blender_eval.py"
    script.write_text(BLENDER_SCRIPT)
    out = tmp_path / f"{Path(path).name}.json"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}   # bpy alone, away from pyopencl
    p = subprocess.run([sys.executable, str(script), str(path), str(out), str(fps), ",".join(map(str, frames))],
                       capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    return json.loads(out.read_text())


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["glb", "gltf"])
def test_blender_imports_and_plays_the_loop(demo, kind, tmp_path):
    import importlib.util

    if importlib.util.find_spec("bpy") is None:          # found, not imported: bpy runs in its own process
        pytest.skip("Blender as a Python module (bpy, Python 3.11) is not installed")
    from scipy.spatial import cKDTree

    sc, layers = _scene_facts(demo["scene"])
    H, fps = sc["height"], sc["fps"]
    F = round(sc["period"] * fps)
    frames = [0, F // 3, F - 1]
    res = _blender_frames(demo[kind], fps, frames, tmp_path)
    npz = demo["npz"]
    checked = 0
    for i, layer in enumerate(layers):
        rest = npz[f"mesh{i}_rest"]
        if len(rest) == 0:
            continue
        b = res["meshes"][layer["name"]]
        # Blender is z-up: glTF (x, y, z) is Blender (x, -z, y); match vertices by rest position
        br = np.array(b["rest"])
        assert len(br) >= len(rest)
        want_rest = rest + np.asarray(layer.get("offset", [0, 0]), np.float64)
        d, idx = cKDTree(np.column_stack([br[:, 0], br[:, 2]])).query(
            np.column_stack([want_rest[:, 0], H - want_rest[:, 1]]))
        assert d.max() < 1e-2
        np.testing.assert_allclose(-br[idx, 1], 0.01 * i, atol=1e-4)
        for f in frames:
            v = np.array(b["frames"][str(f)])[idx]
            w = npz[f"mesh{i}_vertices"][f]
            err = np.hypot(v[:, 0] - w[:, 0], v[:, 2] - (H - w[:, 1]))
            assert err.max() < 0.5, (layer["name"], f, err.max())
            checked += 1
    assert checked >= 3
    assert "background" in res["meshes"]


def test_export_is_byte_stable(tiny, tmp_path):
    scene, glb, _ = tiny
    again = tmp_path / "again.glb"
    run_cli("export", scene, "-o", again, "--quiet", check=True)
    assert again.read_bytes() == glb.read_bytes()


def test_still_rig_keeps_the_loop_clip(tmp_path):
    """Wind strength 0: nothing moves, yet the clip "loop" is there and lasts F / fps."""
    scene = write_tiny_scene(tmp_path / "s", strength=0.0)
    out = tmp_path / "still.glb"
    run_cli("export", scene, "-o", out, check=True)
    asset = Asset(out)
    (anim,) = asset.doc["animations"]
    assert anim["name"] == "loop" and len(anim["channels"]) == 1
    times = asset.accessor(anim["samplers"][0]["input"]).ravel()
    assert times[-1] == np.float32(12 / 12) and len(times) == 13
    node = _mesh_nodes(asset)["front"]
    np.testing.assert_allclose(skinned_positions(asset, node, 0.3), skinned_positions(asset, node, 0.0), atol=1e-4)


def test_triangles_are_simulates_facing_the_camera(tiny):
    scene, glb, npz = tiny
    asset = Asset(glb)
    _, layers = _scene_facts(scene)
    nodes = _mesh_nodes(asset)
    for i, layer in enumerate(layers):
        prim = asset.doc["meshes"][asset.doc["nodes"][nodes[layer["name"]]]["mesh"]]["primitives"][0]
        tri = asset.accessor(prim["indices"]).reshape(-1, 3).astype(np.int64)
        np.testing.assert_array_equal(tri, npz[f"mesh{i}_triangles"][:, ::-1])
        p = asset.accessor(prim["attributes"]["POSITION"]).astype(np.float64)
        a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
        assert (np.cross(b - a, c - a)[:, 2] > 0).all()            # counter-clockwise seen from +z
