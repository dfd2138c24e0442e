"""``dyntex export``: the loop as a glTF 2.0 skinned, animated asset (docs/CONTRACT.md, "glTF frame conventions").

Frame: 1 unit = 1 output pixel, x right, y up; output pixel (x, y) lies at glTF
(x, H - y); layer k (back to front) at z = 0.01 k; the background, when the
scene has one, is a still quad at z = -0.01; an orthographic camera "frame"
shows exactly the W x H output frame.

Skin. The skinning kernel (kernels/mesh/skin.cl) moves a vertex bound to segment j
of a skeleton at arc length ``along`` and signed normal offset ``d`` to
``C'(along) + d N'(along)``: ``C'`` rides rigidly on the deformed segment
(the pose keeps segment lengths, pose.cl), and ``N'`` is the segment's normal
except inside a joint window, where it is the normalised blend of the two
neighbouring tangents. So

* outside the windows a vertex follows one rigid transform per segment: one
  joint per segment, at the segment's root, chained from the skeleton's root
  (a child skeleton's root joint under its parent's segment joint), reproduces
  it exactly;
* the root fade and the blend of two skeletons are linear blends of rigid
  transforms with the still root joint and with each other: exactly linear
  blend skinning;
* inside a window the map is not rigid. Each window side is first skinned as a
  linear blend of the two segment joints (no extra joint); where that misses
  the kernel by more than ``TOLERANCE_PX`` in some frame, the side is cut into
  K bins of arc length, each bin a baked leaf joint (child of its segment
  joint) that follows the kernel's frame C', N' at the bin's centre, K doubling
  until the side is within tolerance.

The result is checked as a client evaluates it (float32 node TRS through the
hierarchy, joint matrix = global * inverse bind matrix, weighted sum) against
the vertices of ``dyntex simulate --with-mesh`` for every frame; the maximum
error is printed and the export fails (exit 1) above ``LIMIT_PX``.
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
from ..device.arrays import to_device
from ..io.writer import check_output_folder, refuse_folder, refuse_inputs
from ..errors import DyntexError, InputError
from ..io.layered import load_background
from ..mesh.meshes import skin_frame

TOLERANCE_PX = 0.3     # a window side is refined until its linear-blend error is below this (any frame)
LIMIT_PX = 0.5         # the contract's fidelity bound; an export above it fails
MAX_BINS = 64
STILL_TRANSLATION_PX = 1e-3   # a local translation that moves less than this is written without a channel
STILL_ROTATION = 1e-7         # quaternion components, likewise
LAYER_DZ = 0.01
FRAME_CHUNK = 24       # frames evaluated at once on the host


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


def _quat_z(angle):
    """Unit quaternions (x, y, z, w) of rotations by ``angle`` about +z, kept in one hemisphere along axis 0."""
    q = np.zeros(np.shape(angle) + (4,))
    q[..., 2] = np.sin(0.5 * angle)
    q[..., 3] = np.cos(0.5 * angle)
    # neighbouring keys on one side of the sphere, so a slerp takes the short way
    for n in range(1, q.shape[0]):
        flip = np.sum(q[n] * q[n - 1], axis=-1) < 0
        q[n][flip] *= -1
    return q


def _rot(angle):
    c, s = np.cos(angle), np.sin(angle)
    return c, s


# ---------------------------------------------------------------------------
# the rig as joints


class _Joints:
    """Joints with their parent, rest frame and per-frame global rigid transforms (glTF coordinates).

    A rigid transform is (angle, tx, ty): rotation about +z then translation.
    """

    def __init__(self, F):
        self.F = F
        self.names, self.parent = ["root"], [-1]
        self.rest = [np.zeros(3)]
        self.glob = [np.zeros((F, 3))]
        self.baked = [False]

    def add(self, name, parent, rest, glob, baked=False) -> int:
        self.baked.append(baked)
        self.names.append(name)
        self.parent.append(parent)
        self.rest.append(np.asarray(rest, np.float64))
        self.glob.append(np.asarray(glob, np.float64))
        return len(self.names) - 1

    def arrays(self):
        return np.array(self.parent), np.stack(self.rest), np.stack(self.glob, axis=1)   # (J,), (J,3), (F,J,3)


def _gl(p, H):
    p = np.asarray(p, np.float64)
    return np.stack([p[..., 0], H - p[..., 1]], axis=-1)


def _apply(tr, v):
    """Rigid transforms tr (..., 3) applied to points v (..., 2)."""
    c, s = _rot(tr[..., 0])
    return np.stack([c * v[..., 0] - s * v[..., 1] + tr[..., 1], s * v[..., 0] + c * v[..., 1] + tr[..., 2]], -1)


def _inverse_apply(tr, v):
    c, s = _rot(tr[..., 0])
    x, y = v[..., 0] - tr[..., 1], v[..., 1] - tr[..., 2]
    return np.stack([c * x + s * y, -s * x + c * y], -1)


class Plan:
    """Joints, per-vertex influences and the keyframes of one export (everything but the file)."""

    def __init__(self, scene, rig, meshes, points, vertices):
        from ..mesh.meshes import skeleton_geometry

        self.scene, self.rig, self.meshes = scene, rig, meshes
        H = float(scene.height)
        self.H = H
        F = points.shape[0]
        self.F = F
        self.target = _gl(vertices, H)                           # (F, V, 2) the kernel's vertices, glTF xy
        rest_v = np.concatenate([m.rest.astype(np.float32) + np.asarray(m.offset, np.float32) for m in meshes]) \
            if meshes else np.zeros((0, 2), np.float32)
        self.rest_px = rest_v.astype(np.float64)
        self.rest_gl = _gl(self.rest_px, H)
        J = _Joints(F)
        self.J = J
        self.seg_joint = {}
        self.geom = geom = skeleton_geometry(rig) if rig.count else None
        if rig.count:
            rp_gl = _gl(geom.points, H)
            dp_gl = _gl(points, H)                               # (F, P, 2)
            for level in rig.levels:
                for s in level.tolist():
                    a, b = int(rig.offsets[s]), int(rig.offsets[s + 1])
                    for j in range(b - a - 1):
                        g = a + j
                        e0 = rp_gl[g + 1] - rp_gl[g]
                        e1 = dp_gl[:, g + 1] - dp_gl[:, g]
                        rest = np.array([np.arctan2(e0[1], e0[0]), *rp_gl[g]])
                        ang = np.unwrap(np.arctan2(e1[:, 1], e1[:, 0]))
                        glob = np.column_stack([ang, dp_gl[:, g]])
                        if j > 0:
                            parent = self.seg_joint[(s, j - 1)]
                        elif rig.parent[s] >= 0:
                            parent = self.seg_joint[(int(rig.parent[s]), int(rig.attach_segment[s]))]
                        else:
                            parent = 0
                        self.seg_joint[(s, j)] = J.add(f"{rig.names[s]}/{j}", parent, rest, glob)
        self.dp_px = points.astype(np.float64)
        self._bindings()
        self.bins = {}                                           # window side -> K
        self._refine()

    # -- bindings -----------------------------------------------------------

    def _bindings(self):
        """Flat list of the kernel's bindings: vertex, skeleton, segment, along, weight, fade, window side."""
        ms = self.meshes
        geom = self.geom
        empty_i, empty_f = np.zeros(0, np.int64), np.zeros(0)
        self.bind = dict(v=empty_i, s=empty_i, j=empty_i, g=empty_i, nseg=empty_i, a=empty_f, w=empty_f,
                         fade=empty_f, side=empty_i)
        if not ms or geom is None:
            return                                                # nothing is bound: every vertex is still
        skel = np.concatenate([m.skeleton for m in ms])
        seg = np.concatenate([m.segment for m in ms])
        along = np.concatenate([m.along_px for m in ms]).astype(np.float32)
        weight = np.concatenate([m.weight for m in ms]).astype(np.float32)
        vv, kk = np.nonzero(skel >= 0)
        if vv.size == 0:
            return
        s, j = skel[vv, kk].astype(np.int64), seg[vv, kk].astype(np.int64)
        # the kernel's inputs are float32: evaluate its conditions on the same numbers
        a = along[vv, kk].astype(np.float64)
        w = weight[vv, kk].astype(np.float64)
        offsets = np.asarray(geom.offsets)
        g = offsets[s] + j
        nseg = offsets[s + 1] - offsets[s] - 1
        fade_w = geom.root_fade_px.astype(np.float32).astype(np.float64)[s]
        fade = np.ones_like(a)
        m = (j == 0) & (a < 0) & (fade_w > 0)
        fade[m] = np.clip(1.0 + a[m] / fade_w[m], 0.0, 1.0)
        side = np.zeros_like(s)                                   # 0 none, 1 start window, 2 end window
        sl = geom.seg_len.astype(np.float32).astype(np.float64)
        hw = geom.half_window.astype(np.float32).astype(np.float64)
        start = (j > 0) & (a < hw[g])
        end = ~start & (j < nseg - 1) & (a > sl[g] - hw[np.minimum(g + 1, len(hw) - 1)])
        side[start], side[end] = 1, 2
        self.bind = dict(v=vv, s=s, j=j, g=g, nseg=nseg, a=a, w=w, fade=fade, side=side)

    # -- influences ---------------------------------------------------------

    def _influences(self):
        """(V, n) joint indices and weights for the current bins (adds the bin joints it needs)."""
        B = self.bind
        V = len(self.rest_gl)
        rows, joints, weights = [], [], []

        def add(r, jt, w):
            rows.append(r)
            joints.append(np.broadcast_to(jt, np.shape(r)))
            weights.append(w)

        n = len(B["s"])
        geom = self.geom
        if n:
            # a skeleton's segment joints are consecutive: joint (s, j) = base[s] + j
            base = np.zeros(self.rig.count, np.int64)
            for (s_, j_), jt in self.seg_joint.items():
                if j_ == 0:
                    base[s_] = jt
            seg_j = base[B["s"]] + B["j"]
            wf = B["w"] * B["fade"]
            plain = B["side"] == 0
            add(B["v"][plain], seg_j[plain], wf[plain])
            sl = geom.seg_len.astype(np.float32).astype(np.float64)
            hw = geom.half_window.astype(np.float32).astype(np.float64)
            win = np.flatnonzero(~plain)
            code = (B["s"][win] * (int(B["j"].max(initial=0)) + 2) + B["j"][win]) * 3 + B["side"][win]
            order = np.argsort(code, kind="stable")
            ucode, first = np.unique(code[order], return_index=True)
            for idx in np.split(win[order], first[1:]) if win.size else []:
                s, j, sd = int(B["s"][idx[0]]), int(B["j"][idx[0]]), int(B["side"][idx[0]])
                key = (s, j, sd)
                K = self.bins.get(key, 0)
                a, g = B["a"][idx], B["g"][idx]
                if K == 0:
                    if sd == 1:
                        beta = np.clip(0.5 + 0.5 * a / hw[g], 0.0, 1.0)
                        other = self.seg_joint[(s, j - 1)]
                        pairs = ((other, 1 - beta), (self.seg_joint[(s, j)], beta))
                    else:
                        h1 = hw[g + 1]
                        beta = np.clip(0.5 * (a - (sl[g] - h1)) / h1, 0.0, 1.0)
                        pairs = ((self.seg_joint[(s, j)], 1 - beta), (self.seg_joint[(s, j + 1)], beta))
                    for jt, bw in pairs:
                        add(B["v"][idx], jt, wf[idx] * bw)
                    continue
                lo, hi = float(a.min()), float(a.max())
                width = max(hi - lo, 1e-9)
                b = np.clip(np.floor((a - lo) / width * K).astype(np.int64), 0, K - 1)
                for bb in np.unique(b).tolist():
                    jt = self._bin_joint(s, j, sd, K, bb, lo + (bb + 0.5) * width / K, int(g[0]))
                    sel = idx[b == bb]
                    add(B["v"][sel], jt, wf[sel])
        rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        joints = np.concatenate(joints) if joints else np.zeros(0, np.int64)
        weights = np.concatenate(weights) if weights else np.zeros(0)
        # the still root joint takes what the skeletons leave (root fade, vertices no skeleton owns)
        owned = np.bincount(rows, weights=weights, minlength=V)
        rows = np.concatenate([rows, np.arange(V)])
        joints = np.concatenate([joints, np.zeros(V, np.int64)])
        weights = np.concatenate([weights, np.clip(1.0 - owned, 0.0, None)])
        # merge duplicates, drop zeros, pad per vertex
        key = rows * (len(self.J.names) + 1) + joints
        uk, inv = np.unique(key, return_inverse=True)
        w = np.bincount(inv, weights=weights)
        r, jt = uk // (len(self.J.names) + 1), uk % (len(self.J.names) + 1)
        keep = w > 1e-7
        r, jt, w = r[keep], jt[keep], w[keep]
        order = np.lexsort((-w, r))
        r, jt, w = r[order], jt[order], w[order]
        counts = np.bincount(r, minlength=V)
        width = max(4, -(-int(counts.max(initial=1)) // 4) * 4)
        pos = np.arange(r.size) - np.repeat(np.cumsum(counts) - counts, counts)
        JI = np.zeros((V, width), np.int64)
        JW = np.zeros((V, width))
        JI[r, pos], JW[r, pos] = jt, w
        JW /= np.maximum(JW.sum(axis=1, keepdims=True), 1e-300)
        return JI, JW

    def _bin_joint(self, s, j, sd, K, b, a_c, g):
        name = f"{self.rig.names[s]}/{j}/{'in' if sd == 1 else 'out'}{K}.{b}"
        if name in self._bin_index:
            return self._bin_index[name]
        geom = self.geom
        sl = geom.seg_len.astype(np.float32).astype(np.float64)
        hw = geom.half_window.astype(np.float32).astype(np.float64)
        nseg = int(geom.offsets[s + 1] - geom.offsets[s] - 1)
        # the skinning frame of mesh/skin.cl on the host (float64), on the device's float32 rest figures
        args = (sl, hw, np.array([g]), np.array([j]), np.array([nseg]), np.array([a_c]))
        C0, T0 = skin_frame(geom.points.astype(np.float32).astype(np.float64), *args)
        C1, T1 = skin_frame(self.dp_px, *args)
        C0, C1 = _gl(C0[0], self.H), _gl(C1[:, 0], self.H)
        T0 = np.array([T0[0, 0], -T0[0, 1]])
        T1 = np.stack([T1[:, 0, 0], -T1[:, 0, 1]], -1)
        rest = np.array([np.arctan2(T0[1], T0[0]), *C0])
        glob = np.column_stack([np.unwrap(np.arctan2(T1[:, 1], T1[:, 0])), C1])
        jt = self.J.add(name, self.seg_joint[(s, j)], rest, glob, baked=True)
        self._bin_index[name] = jt
        return jt

    # -- refinement ---------------------------------------------------------

    def _skin(self, JI, JW, glob, rest):
        """Linear blend skinning with host float64 rigid transforms: (F, V, 2)."""
        out = np.zeros((glob.shape[0], len(JI), 2))
        local = _inverse_apply(rest[JI], self.rest_gl[:, None, :])          # (V, n, 2) in each joint's rest frame
        for k in range(JI.shape[1]):
            m = JW[:, k] > 0
            if not m.any():
                continue
            out[:, m] += JW[m, k][None, :, None] * _apply(glob[:, JI[m, k]], local[None, m, k])
        return out

    def _refine(self):
        """Bin the window sides whose linear blend misses the kernel, doubling K until all are within tolerance.

        Ends with the influences of the last binning evaluated (K stops at MAX_BINS; the export's own check
        then decides against LIMIT_PX).
        """
        self._bin_index = {}
        B = self.bind
        sides = B["side"] > 0
        while True:
            self.JI, self.JW = self._influences()
            parent, rest, glob = self.J.arrays()
            err = np.zeros(len(self.rest_gl))
            for i in range(0, self.F, FRAME_CHUNK):
                pos = self._skin(self.JI, self.JW, glob[i:i + FRAME_CHUNK], rest)
                err = np.maximum(err, np.linalg.norm(pos - self.target[i:i + FRAME_CHUNK], axis=-1).max(axis=0))
            bad_v = err > TOLERANCE_PX
            hit = sides & bad_v[B["v"]]
            keys = set(zip(B["s"][hit].tolist(), B["j"][hit].tolist(), B["side"][hit].tolist()))
            keys = {k for k in keys if self.bins.get(k, 0) < MAX_BINS}
            if not keys:
                break
            for k in keys:
                self.bins[k] = 1 if self.bins.get(k, 0) == 0 else 2 * self.bins[k]
            self._drop_unused_bins()
        self.host_error = float(err.max(initial=0.0))

    def _drop_unused_bins(self):
        """Forget the bin joints of a coarser K: they are rebuilt on demand for the new one."""
        keep = [i for i, b in enumerate(self.J.baked) if not b]
        remap = {old: new for new, old in enumerate(keep)}
        J = self.J
        J.names = [J.names[i] for i in keep]
        J.parent = [J.parent[i] if J.parent[i] < 0 else remap[J.parent[i]] for i in keep]
        J.rest = [J.rest[i] for i in keep]
        J.glob = [J.glob[i] for i in keep]
        J.baked = [False] * len(keep)
        self.seg_joint = {k: remap[v] for k, v in self.seg_joint.items()}
        self._bin_index = {}


# ---------------------------------------------------------------------------
# client-side evaluation (the glTF 2.0 spec's skinning) of what is written


def _trs_matrices(t, q):
    """4x4 matrices T * R from translations (..., 3) and unit quaternions (..., 4) (x, y, z, w)."""
    x, y, z, w = (q[..., i] for i in range(4))
    M = np.zeros(q.shape[:-1] + (4, 4))
    M[..., 0, 0] = 1 - 2 * (y * y + z * z)
    M[..., 0, 1] = 2 * (x * y - z * w)
    M[..., 0, 2] = 2 * (x * z + y * w)
    M[..., 1, 0] = 2 * (x * y + z * w)
    M[..., 1, 1] = 1 - 2 * (x * x + z * z)
    M[..., 1, 2] = 2 * (y * z - x * w)
    M[..., 2, 0] = 2 * (x * z - y * w)
    M[..., 2, 1] = 2 * (y * z + x * w)
    M[..., 2, 2] = 1 - 2 * (x * x + y * y)
    M[..., :3, 3] = t
    M[..., 3, 3] = 1
    return M


def joint_matrices(parent, local_t, local_q, ibm):
    """Joint matrices global(joint) * inverseBindMatrix (F, J, 4, 4) from node TRS at each key.

    parent (J,) with parents before children; local_t (F, J, 3), local_q (F, J, 4); ibm (J, 4, 4).
    """
    L = _trs_matrices(local_t.astype(np.float64), local_q.astype(np.float64))
    G = np.empty_like(L)
    for i, p in enumerate(parent):
        G[:, i] = L[:, i] if p < 0 else G[:, p] @ L[:, i]
    return G @ ibm.astype(np.float64)[None]


def evaluate_keys(Mj, JI, JW, rest_pos):
    """Skinned positions (F, V, 3) per the glTF 2.0 spec at the keyframes: sum_k w_k Mj[j_k] v."""
    v = np.concatenate([rest_pos.astype(np.float64), np.ones((len(rest_pos), 1))], axis=1)
    out = np.zeros((Mj.shape[0], len(rest_pos), 3))
    for i in range(0, Mj.shape[0], FRAME_CHUNK):
        M = Mj[i:i + FRAME_CHUNK, :, :3, :]
        for k in range(JI.shape[1]):
            m = np.flatnonzero(JW[:, k] > 0)
            if m.size:
                out[i:i + FRAME_CHUNK, m] += JW[m, k].astype(np.float64)[None, :, None] * np.einsum(
                    "fvij,vj->fvi", M[:, JI[m, k]], v[m])
    return out


# ---------------------------------------------------------------------------
# the command


def _keyframes(frames, loop):
    """Absolute frames of the keys: the range, then the frame after its last, so the clip closes."""
    frames = np.asarray(frames, np.int64)
    step = int(frames[-1] - frames[-2]) if frames.size > 1 else 1
    return np.concatenate([frames, [frames[-1] + step]])


def _key_motion(rt, scene, motion, poser, skinner, keys, loop, key_fps, chunk=64):
    """Deformed polylines (n, P, 2) and the skinning kernel's vertices (n, V, 2) of the keys, float64.

    At the scene's rate a key is a frame: exactly what ``simulate --with-mesh`` computes (the kernel on
    ``Poser.points_dev``). At another rate key n shows the loop at time n / key_fps: the modal
    coordinates of the loop's frames are a periodic, band-limited sequence (every mode's frequency is
    below the scene's Nyquist rate, mechanics.check_frequencies), so their trigonometric interpolation
    gives the motion between frames (and the frames themselves where a key falls on one); the pose
    and skinning kernels then run on those modal rows.
    """
    same_rate = abs(key_fps - float(scene.fps)) < 1e-9
    if not same_rate:
        F = scene.loop_frames
        q = motion.modal(np.arange(F)).astype(np.float64)               # (F, S, R)
        X = np.fft.rfft(q, axis=0)
        k = np.arange(X.shape[0])
        amp = np.where((k == 0) | ((F % 2 == 0) & (k == F // 2)), 1.0, 2.0) / F
    pts_out, verts_out = [], []
    for i in range(0, keys.size, chunk):
        part = keys[i:i + chunk]
        if same_rate:
            points = poser.points_dev(motion, part)
        else:
            u = np.mod(part, loop) * (float(scene.fps) / key_fps)       # time in scene frames
            phase = np.exp(2j * np.pi * np.outer(u, k) / F)              # (n, K)
            rows = np.einsum("nk,ksr->nsr", phase * amp, X).real.astype(np.float32)
            points, _ = poser.pose(to_device(rt, rows), np.arange(part.size))
        pts_out.append(points.get().astype(np.float64))
        verts_out.append(skinner.vertices(points).astype(np.float64))
    return np.concatenate(pts_out), np.concatenate(verts_out)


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
    keys = _keyframes(frames, loop)
    skinner = Skinner(rt, rig, meshes)
    if rig.count:
        pts, verts = _key_motion(rt, scene, motion, poser, skinner, keys, loop, key_fps)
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
            loc_t[:, i] = _inverse_apply(glob[:, p], glob[:, i, 1:])
    q = _quat_z(loc_ang).astype(np.float32)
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
