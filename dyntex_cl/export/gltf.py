"""``dyntex export``: the loop as a glTF 2.0 skinned, animated asset (docs/CONTRACT.md, "glTF frame conventions").

Frame: 1 unit = 1 output pixel, x right, y up; output pixel (x, y) lies at glTF
(x, H - y); layer k (back to front) at z = 0.01 k; the background, when the
scene has one, is a still quad at z = -0.01; an orthographic camera "frame"
shows exactly the W x H output frame.

The skin is fitted by :mod:`dyntex_cl.export.fit` (its algorithm and its fidelity check are
written there); this module checks the output names, builds the document and writes the set.
"""

from __future__ import annotations

import json
import os
import struct
import time
import zlib
from pathlib import Path

import numpy as np

from ..color import encode_srgb8
from ..io.writer import check_output_folder, refuse_folder, refuse_inputs
from ..errors import DyntexError, InputError
from ..io.layered import load_background
from .fit import LIMIT_PX, Plan, evaluate_keys, inverse_apply, joint_matrices, key_frames, key_motion, quat_z

STILL_TRANSLATION_PX = 1e-3   # a local translation that moves less than this is written without a channel
STILL_ROTATION = 1e-7         # quaternion components, likewise
LAYER_DZ = 0.01


# ---------------------------------------------------------------------------
# small helpers


def _png(rgba8: np.ndarray) -> bytes:
    """A straight-alpha 8-bit RGBA PNG (sRGB chunk), byte-stable: zlib level 9, filter 0."""
    h, w = rgba8.shape[:2]
    raw = b"".join(b"\x00" + rgba8[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0))
            + chunk(b"sRGB", b"\x00") + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def _srgb8_straight(premul: np.ndarray) -> np.ndarray:
    """Premultiplied linear RGBA float -> straight-alpha sRGB uint8 (what glTF textures hold)."""
    return np.ascontiguousarray(encode_srgb8(np.asarray(premul, np.float64)))


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


def texture_name(stem: str, idx: int, name: str) -> str:
    """The file name of texture ``idx`` (named ``name``) beside ``STEM.gltf``."""
    return f"{stem}_{idx}_{_safe(name)}.png"


def refuse_texture_folders(out: Path, scene) -> None:
    """Exit 2 when a folder lies where a texture of ``out`` (a .gltf) would be written: any
    ``STEM_N_NAME.png`` for the background or a layer's name, whichever index it gets."""
    folder = out.parent if str(out.parent) else Path(".")
    names = {_safe("background")} | {_safe(layer.name) for layer in scene.layers}
    head = f"{out.stem}_"
    try:
        it = list(os.scandir(folder))
    except OSError:
        return                                      # no folder yet: nothing lies there
    for entry in it:
        n = entry.name
        if not (n.startswith(head) and n.endswith(".png")):
            continue
        idx, _, name = n[len(head):-4].partition("_")
        if idx.isdigit() and name in names and entry.is_dir():
            raise InputError(f"-o: '{entry.path}' is a folder where the export writes a texture; expected "
                             "no folder there")


EXPORT_BYTES_PER_VERTEX_KEY = 48     # host bytes per vertex and key: the kernel's and the skin's vertices
EXPORT_BYTES_PER_POINT_KEY = 384     # per skeleton point (~ a joint) and key: polylines, joint TRS, matrices


def export_estimate(scene, rig, keys: int):
    """The render's estimate (budget.estimate) and the keyframes an export holds at once on the host:
    ``keys`` x (vertices and skeleton points). An upper estimate, about twice the growth measured per
    key (docs/DESIGN.md, "Export")."""
    from ..budget import Item, estimate
    from ..scene.rig import build_rig

    rig = build_rig(scene) if rig is None else rig
    est = estimate(scene, rig)
    vertices = sum(max(layer.width * layer.height // 64, 4) for layer in scene.layers)
    per_key = EXPORT_BYTES_PER_VERTEX_KEY * vertices + EXPORT_BYTES_PER_POINT_KEY * rig.point_count
    est.items.append(Item("export keyframes", f"--frames: {keys:,} keyframes x ({vertices:,} vertices and "
                          f"{rig.point_count:,} skeleton points)", host=keys * per_key))
    return est


def export_command(args) -> int:
    """``dyntex export SCENE -o LOOP.glb|LOOP.gltf [--frames RANGE] [--fps N]``."""
    from ..dynamics.motion import Motion
    from ..pose.pose import Poser
    from ..io.frames import parse_frames
    from ..device.runtime import Runtime
    from ..io.layered import read_layer
    from ..mesh.skin import Skinner
    from ..budget import check
    from ..store.rigcache import open_scene, prepared_rig, print_note

    t0 = time.perf_counter()
    out = Path(args.output)
    ext = out.suffix.lower()
    if ext not in (".glb", ".gltf"):
        raise InputError(f"-o: '{out}' has extension '{out.suffix}'; expected .glb (binary glTF) or .gltf "
                         "(JSON glTF with a .bin and the textures beside it)")
    scene, prepared, cache = open_scene(args.scene, args)
    loop = scene.loop_frames
    key_fps = float(scene.fps)
    if args.fps is not None:
        if not (args.fps > 0 and np.isfinite(args.fps)):
            raise InputError(f"--fps: got {args.fps:g}; expected a keyframe rate > 0")
        key_fps = float(args.fps)
        # the clip must close on the loop: period x rate keys exactly
        per_loop = loop / scene.fps * key_fps
        if abs(per_loop - round(per_loop)) > 1e-6 * max(1.0, per_loop) or round(per_loop) < 1:
            raise InputError(f"--fps: {args.fps:g} keys/s over the loop of {loop / scene.fps:g} s gives "
                             f"{per_loop:g} keys; expected a rate that gives a whole number of keys per loop "
                             f"(e.g. {scene.fps:g}, {2 * scene.fps:g})")
        loop = int(round(per_loop))
    frames = parse_frames(args.frames, loop)
    check_output_folder(out, "-o")
    stem = out.stem
    targets = [out] + ([out.with_suffix(".bin")] if ext == ".gltf" else [])
    for tpath in targets:
        refuse_folder("-o", tpath)                 # a folder there: exit 2 before any work
    if ext == ".gltf":
        refuse_texture_folders(out, scene)
    refuse_inputs(scene, [("-o", tpath) for tpath in targets])   # the scene, its images, rigs: never outputs
    est = export_estimate(scene, prepared.rig if prepared is not None else None, frames.size + 1)
    check(est, getattr(args, "max_memory", None))  # a range too long for memory: exit 2 with the figure

    rt = Runtime.get(args.device)
    check(est, getattr(args, "max_memory", None), rt.memory_bytes())
    prepared = prepared_rig(scene, prepared, cache)
    print_note(cache, args.quiet)
    rig = prepared.rig
    motion = Motion(rt, rig, prepared.plan)
    poser = Poser(rt, rig, prepared.plan.r_max)
    textures = [read_layer(layer.image, layer.subimage) for layer in scene.layers]   # embedded as PNGs
    meshes = list(prepared.meshes)
    keys = key_frames(frames, loop)
    skinner = Skinner(rt, rig, meshes)
    if rig.count:
        pts, verts = key_motion(rt, scene, motion, poser, skinner, keys, loop, key_fps)
    else:
        pts = np.zeros((keys.size, 0, 2))
        verts = np.repeat(skinner.vertex_rest[None].astype(np.float64), keys.size, axis=0)
    plan = Plan(scene, rig, meshes, pts, verts)
    background = None
    if isinstance(scene.background, Path):
        background = ("image", load_background(scene))
    elif scene.background[3] > 0:
        background = ("colour", scene.background)
    doc, blob, images, max_err = _build(scene, plan, textures, keys, key_fps, background, animate=rig.count > 0)
    if max_err > LIMIT_PX:
        raise DyntexError(f"export: skinned vertices lie up to {max_err:.3f} px from the kernel's "
                          f"(limit {LIMIT_PX} px); nothing written")
    sizes = _write(out, doc, blob, images, stem, scene)
    if not args.quiet:
        nj = len(plan.J.names)
        nbins = sum(plan.J.baked)
        print(f"wrote {out}: {sum(sizes.values())} bytes ({', '.join(f'{p.name} {n}' for p, n in sizes.items())}); "
              f"{sum(1 for m in meshes if m.vertex_count)} meshes, {nj} joints ({nbins} baked in joint windows), "
              f"{keys.size} keyframes at {key_fps:g} fps ({(keys.size - 1) / key_fps:g} s); "
              f"max skinning error {max_err:.4f} px; in {time.perf_counter() - t0:.1f} s")
    return 0


U8, U16, U32, F32 = 5121, 5123, 5125, 5126        # glTF component types
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


class _Document:
    """A glTF document under construction: one binary buffer, accessors, textures, materials, nodes."""

    def __init__(self):
        import pygltflib as g

        self.g = g
        self.blob = bytearray()
        self.doc = g.GLTF2(asset=g.Asset(version="2.0", generator="dyntex-cl export"))
        self.doc.extensionsUsed = ["KHR_materials_unlit"]
        self.images = []      # (image index, name, png bytes)
        self.scene_nodes = []

    def view(self, data: bytes, target=None) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        self.doc.bufferViews.append(self.g.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data),
                                                      target=target))
        self.blob.extend(data)
        return len(self.doc.bufferViews) - 1

    def accessor(self, a, ctype, atype, target=None, minmax=False, normalized=False) -> int:
        a = np.ascontiguousarray(a)
        bv = self.view(a.tobytes(), target)
        kw = {}
        if minmax:
            flat = a.reshape(len(a), -1)
            kw = dict(min=flat.min(axis=0).tolist(), max=flat.max(axis=0).tolist())
        self.doc.accessors.append(self.g.Accessor(bufferView=bv, componentType=ctype, count=len(a), type=atype,
                                                  normalized=normalized or None, **kw))
        return len(self.doc.accessors) - 1

    def texture(self, name, rgba8) -> int:
        g, doc = self.g, self.doc
        png = _png(rgba8)
        self.images.append((len(doc.images), name, png))
        doc.images.append(g.Image(name=name, mimeType="image/png"))
        if not doc.samplers:
            doc.samplers.append(g.Sampler(magFilter=9729, minFilter=9729, wrapS=33071, wrapT=33071))
        doc.textures.append(g.Texture(sampler=0, source=len(doc.images) - 1))
        return len(doc.textures) - 1

    def material(self, name, factor, tex=None) -> int:
        g = self.g
        pbr = g.PbrMetallicRoughness(baseColorFactor=[float(c) for c in factor], metallicFactor=0.0,
                                     roughnessFactor=1.0,
                                     baseColorTexture=g.TextureInfo(index=tex) if tex is not None else None)
        self.doc.materials.append(g.Material(name=name, pbrMetallicRoughness=pbr, alphaMode="BLEND",
                                             doubleSided=True, extensions={"KHR_materials_unlit": {}}))
        return len(self.doc.materials) - 1

    def mesh_node(self, name, attrs: dict, indices: int, material: int, skin=None) -> None:
        g = self.g
        prim = g.Primitive(attributes=g.Attributes(**attrs), indices=indices, material=material)
        self.doc.meshes.append(g.Mesh(name=name, primitives=[prim]))
        self.doc.nodes.append(g.Node(name=name, mesh=len(self.doc.meshes) - 1, skin=skin))
        self.scene_nodes.append(len(self.doc.nodes) - 1)


def _add_background(d: _Document, scene, background) -> None:
    """The still background quad, behind layer 0: an image (textured) or a colour (material factor)."""
    W, H = scene.width, scene.height
    quad = np.array([[0, 0, -LAYER_DZ], [W, 0, -LAYER_DZ], [W, H, -LAYER_DZ], [0, H, -LAYER_DZ]], np.float32)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
    if background[0] == "image":
        mat = d.material("background", [1, 1, 1, 1], d.texture("background", _srgb8_straight(background[1])))
    else:
        r, gg, b, a = background[1]
        mat = d.material("background", [r / a, gg / a, b / a, a])       # straight linear, as glTF's factor is
    attrs = dict(POSITION=d.accessor(quad, F32, "VEC3", ARRAY_BUFFER, minmax=True),
                 TEXCOORD_0=d.accessor(uv, F32, "VEC2", ARRAY_BUFFER))
    idx = d.accessor(np.array([0, 1, 2, 0, 2, 3], np.uint16), U16, "SCALAR", ELEMENT_ARRAY_BUFFER)
    d.mesh_node("background", attrs, idx, mat)


def _joint_keys(plan):
    """Local TRS of every joint at every key: ``(parent, t3, q, moving, ibm)`` (float32)."""
    parent, rest, glob = plan.J.arrays()
    Jn = len(parent)
    loc_ang = glob[..., 0].copy()
    loc_t = glob[..., 1:].copy()
    for i, p in enumerate(parent):
        if p >= 0:
            loc_ang[:, i] = glob[:, i, 0] - glob[:, p, 0]
            loc_t[:, i] = inverse_apply(glob[:, p], glob[:, i, 1:])
    q = quat_z(loc_ang).astype(np.float32)
    q /= np.linalg.norm(q.astype(np.float64), axis=-1, keepdims=True).astype(np.float32)
    t3 = np.concatenate([loc_t, np.zeros(loc_t.shape[:-1] + (1,))], axis=-1).astype(np.float32)
    # A joint whose local translation (or rotation) moves by less than STILL_* over the loop is written
    # still, at its first key: a chain joint's offset from its parent is a rest segment, constant but for
    # float32 rounding of the posed points. The self-check evaluates exactly what is written.
    moving = {"translation": np.abs(t3 - t3[:1]).max(axis=(0, 2), initial=0.0) > STILL_TRANSLATION_PX,
              "rotation": np.abs(q - q[:1]).max(axis=(0, 2), initial=0.0) > STILL_ROTATION}
    t3[:, ~moving["translation"]] = t3[:1, ~moving["translation"]]
    q[:, ~moving["rotation"]] = q[:1, ~moving["rotation"]]
    ibm = np.zeros((Jn, 4, 4))
    for i in range(Jn):
        c, s = np.cos(rest[i, 0]), np.sin(rest[i, 0])
        ibm[i] = [[c, s, 0, -(c * rest[i, 1] + s * rest[i, 2])], [-s, c, 0, -(-s * rest[i, 1] + c * rest[i, 2])],
                  [0, 0, 1, 0], [0, 0, 0, 1]]
    return parent, t3, q, moving, ibm.astype(np.float32)


def _add_joints(d: _Document, plan, parent, t3, q, ibm) -> int:
    """The joint nodes (TRS at key 0) and the skin; returns the first joint's node index."""
    g = d.g
    Jn = len(parent)
    first_joint = len(d.doc.nodes)
    children = [[] for _ in range(Jn)]
    for i, p in enumerate(parent):
        if p >= 0:
            children[p].append(first_joint + i)
    for i in range(Jn):
        d.doc.nodes.append(g.Node(name=plan.J.names[i], translation=t3[0, i].tolist(), rotation=q[0, i].tolist(),
                                  children=children[i] or None))
    d.scene_nodes.append(first_joint)
    d.doc.skins.append(g.Skin(name="rig", joints=list(range(first_joint, first_joint + Jn)), skeleton=first_joint,
                              inverseBindMatrices=d.accessor(np.transpose(ibm, (0, 2, 1)).reshape(Jn, 16), F32,
                                                             "MAT4")))
    return first_joint


def _skin_attributes(d: _Document, plan, sl, Jn) -> tuple:
    """JOINTS_k / WEIGHTS_k accessors of the vertices ``sl``; weights summing to 1 in float32."""
    JI, JW = plan.JI[sl], plan.JW[sl].astype(np.float32)
    # sum exactly 1 as far as float32 goes: the rounding residue onto the largest (first) weight
    JW[:, 0] = (1.0 - JW[:, 1:].astype(np.float64).sum(axis=1)).astype(np.float32)
    jtype, jdt = (U8, np.uint8) if Jn <= 256 else ((U16, np.uint16) if Jn <= 65536 else (None, None))
    if jtype is None:
        raise DyntexError(f"export: {Jn} joints; glTF joint indices stop at 65535")
    attrs = {}
    for k in range(JI.shape[1] // 4):
        attrs[f"JOINTS_{k}"] = d.accessor(JI[:, 4 * k:4 * k + 4].astype(jdt), jtype, "VEC4", ARRAY_BUFFER)
        attrs[f"WEIGHTS_{k}"] = d.accessor(JW[:, 4 * k:4 * k + 4], F32, "VEC4", ARRAY_BUFFER)
    return attrs, JI, JW


def _add_layer_meshes(d: _Document, scene, plan, textures, Mj, Jn) -> float:
    """One mesh per layer that has one; returns the largest error of the skinned keys (px)."""
    skinned = Mj is not None
    start, max_err = 0, 0.0
    for li, (layer, m, tex) in enumerate(zip(scene.layers, plan.meshes, textures)):
        V = m.vertex_count
        if V == 0:
            continue
        sl = slice(start, start + V)
        pos = np.column_stack([plan.rest_gl[sl], np.full(V, LAYER_DZ * li)]).astype(np.float32)
        h, w = tex.shape[:2]
        uv = (m.rest.astype(np.float64) / np.array([w, h], np.float64)).astype(np.float32)
        mat = d.material(layer.name, [1, 1, 1, 1], d.texture(layer.name, _srgb8_straight(tex)))
        attrs = dict(POSITION=d.accessor(pos, F32, "VEC3", ARRAY_BUFFER, minmax=True),
                     TEXCOORD_0=d.accessor(uv, F32, "VEC2", ARRAY_BUFFER))
        if skinned:
            skin_attrs, JI, JW = _skin_attributes(d, plan, sl, Jn)
            attrs.update(skin_attrs)
        # simulate's triangles (a, b, c) written (c, b, a): flipping y turns them clockwise, and glTF's front
        # faces are counter-clockwise (engines that cull back faces despite doubleSided still show them)
        tri = m.triangles[:, ::-1]
        itype, idt = (U16, np.uint16) if V <= 65535 else (U32, np.uint32)
        idx = d.accessor(tri.reshape(-1).astype(idt), itype, "SCALAR", ELEMENT_ARRAY_BUFFER)
        d.mesh_node(layer.name, attrs, idx, mat, skin=0 if skinned else None)
        if skinned:
            got = evaluate_keys(Mj, JI, JW, pos)
            err = np.linalg.norm(got[..., :2] - plan.target[:, sl], axis=-1)
            max_err = max(max_err, float(err.max(initial=0.0)))
            max_err = max(max_err, float(np.abs(got[..., 2] - pos[None, :, 2]).max(initial=0.0)))
        else:
            max_err = max(max_err, float(np.abs(plan.target[:, sl] - plan.rest_gl[None, sl]).max(initial=0.0)))
        start += V
    return max_err


def _add_camera(d: _Document, scene) -> None:
    """Camera "frame": orthographic, exactly the W x H frame, above every layer, looking down -z."""
    g, W, H = d.g, scene.width, scene.height
    zc = LAYER_DZ * len(scene.layers) + 10.0
    d.doc.cameras.append(g.Camera(name="frame", type="orthographic",
                                  orthographic=g.Orthographic(xmag=W / 2, ymag=H / 2, znear=1.0, zfar=zc + 10.0)))
    d.doc.nodes.append(g.Node(name="frame", camera=0, translation=[W / 2, H / 2, zc]))
    d.scene_nodes.append(len(d.doc.nodes) - 1)


def _add_animation(d: _Document, keys, fps, t3, q, moving, first_joint) -> None:
    """Animation "loop": one shared time accessor, one accessor per channel, no channel for a still joint."""
    g = d.g
    times = (np.arange(keys.size, dtype=np.float64) / fps).astype(np.float32)
    samplers, channels = [], []
    t_acc = None
    for i in range(t3.shape[1]):
        for path, vals in (("translation", t3[:, i]), ("rotation", q[:, i])):
            if not moving[path][i]:
                continue
            if t_acc is None:
                t_acc = d.accessor(times, F32, "SCALAR", minmax=True)
            out_acc = d.accessor(vals, F32, "VEC3" if path == "translation" else "VEC4")
            samplers.append(g.AnimationSampler(input=t_acc, output=out_acc, interpolation="LINEAR"))
            channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                               target=g.AnimationChannelTarget(node=first_joint + i, path=path)))
    if not channels:
        # a rig that never moves (wind strength 0): the clip still exists and lasts F / fps, through one
        # constant channel on the still root joint (glTF wants at least one channel per animation)
        t_acc = d.accessor(times, F32, "SCALAR", minmax=True)
        samplers.append(g.AnimationSampler(input=t_acc, output=d.accessor(q[:, 0], F32, "VEC4"),
                                           interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=0, target=g.AnimationChannelTarget(node=first_joint,
                                                                                      path="rotation")))
    d.doc.animations.append(g.Animation(name="loop", samplers=samplers, channels=channels))


def _build(scene, plan, textures, keys, fps, background, *, animate):
    """The glTF document of the loop: background, joints and skin, layer meshes, camera, animation."""
    d = _Document()
    if background is not None:
        _add_background(d, scene, background)
    parent, t3, q, moving, ibm = _joint_keys(plan)
    skinned = plan.J.glob and len(plan.JI) > 0 and animate
    first_joint = _add_joints(d, plan, parent, t3, q, ibm) if skinned else None
    Mj = joint_matrices(parent, t3, q, ibm) if skinned else None
    max_err = _add_layer_meshes(d, scene, plan, textures, Mj, len(parent))
    _add_camera(d, scene)
    if skinned:
        _add_animation(d, keys, fps, t3, q, moving, first_joint)
    d.doc.scenes.append(d.g.Scene(name=scene.path.stem, nodes=d.scene_nodes))
    d.doc.scene = 0
    d.doc.buffers.append(d.g.Buffer(byteLength=len(d.blob)))
    return d.doc, d.blob, d.images, max_err


def _write(out: Path, doc, blob, images, stem, scene) -> dict:
    """Write the asset under temporary names in its folder, verify each file, then rename into place."""
    import pygltflib as g

    folder = out.parent if str(out.parent) else Path(".")
    files = {}
    if out.suffix.lower() == ".gltf":
        bin_path = out.with_suffix(".bin")
        doc.buffers[0].uri = bin_path.name
        files[bin_path] = bytes(blob)
        for idx, name, png in images:
            p = folder / texture_name(stem, idx, name)
            doc.images[idx].uri = p.name
            doc.images[idx].mimeType = None
            files[p] = png
        refuse_inputs(scene, [("-o", p) for p in files])       # the side files must not be inputs either
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"-o: cannot create the output folder '{folder}': {exc}") from exc
    tag = f".partial-{os.getpid()}"
    tmps = {}                                          # final path -> temp path
    try:
        if out.suffix.lower() == ".glb":
            blob = bytearray(blob)
            for idx, _, png in images:
                while len(blob) % 4:
                    blob.append(0)
                doc.bufferViews.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(png)))
                blob.extend(png)
                doc.images[idx].bufferView = len(doc.bufferViews) - 1
            while len(blob) % 4:
                blob.append(0)
            doc.buffers[0].byteLength = len(blob)
            doc.set_binary_blob(bytes(blob))
            tmp = folder / f".{out.name}{tag}"
            tmps[out] = tmp
            data = b"".join(doc.save_to_bytes())
            tmp.write_bytes(data)
            if tmp.read_bytes() != data:
                raise DyntexError(f"export: {tmp} did not read back whole")
            back = g.GLTF2.load_binary(str(tmp))
            if back.binary_blob() is None or len(back.binary_blob()) < len(blob) or len(back.nodes) != len(doc.nodes):
                raise DyntexError(f"export: {tmp} did not read back whole")
        else:
            text = json.dumps(json.loads(doc.to_json()), separators=(",", ":"), sort_keys=True)
            files[out] = text.encode()
            for p, data in files.items():
                tmp = folder / f".{p.name}{tag}"
                tmps[p] = tmp
                tmp.write_bytes(data)
                if tmp.read_bytes() != data:
                    raise DyntexError(f"export: {tmp} did not read back whole")
            g.GLTF2.from_json(tmps[out].read_text())
        return _replace_set(out, tmps, folder / f".{out.name}.old{tag}")
    except BaseException:
        for tmp in tmps.values():
            Path(tmp).unlink(missing_ok=True)
        raise


def _replace_set(out: Path, tmps: dict, aside: Path) -> dict:
    """Rename the written files (``final -> temp``) into place as one asset: an old ``.gltf`` leaves
    first (moved aside), the side files come in, the new ``.gltf`` last. Stopped anywhere (kill -9
    included), no ``.gltf`` names a side file of another export: there is the old set, no ``.gltf``,
    or the new set. Returns each final path's size."""
    moved = False
    if len(tmps) > 1 and os.path.lexists(out):
        os.replace(out, aside)
        moved = True
    replaced = False
    try:
        for p in sorted(tmps, key=lambda p: p == out):   # the .gltf last: what it names is in place
            os.replace(tmps[p], p)
            replaced = True
    except BaseException:
        if moved and not replaced:
            os.replace(aside, out)                # nothing of the old set changed: it stays whole
        raise
    finally:
        if os.path.lexists(aside):
            Path(aside).unlink(missing_ok=True)
    return {p: p.stat().st_size for p in tmps}
