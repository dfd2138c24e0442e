"""The skin fitting of ``dyntex export``: a linear-blend skin (joints, weights, keyframes) that
reproduces the skinning kernel, and its check as a glTF client evaluates it.

The file it goes into is :mod:`dyntex_cl.export.gltf`; the frame conventions are written there.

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

``Plan(scene, rig, meshes, points, vertices)`` does the fitting; ``joint_matrices`` and
``evaluate_keys`` evaluate what is written; ``key_frames`` and ``key_motion`` give the keys and
the kernel's polylines and vertices at them (the input of the fitting and of its check).
"""

from __future__ import annotations

import numpy as np

from ..device.arrays import to_device
from ..mesh.meshes import skin_frame

TOLERANCE_PX = 0.3     # a window side is refined until its linear-blend error is below this (any frame)
LIMIT_PX = 0.5         # the contract's fidelity bound; an export above it fails
MAX_BINS = 64
FRAME_CHUNK = 24       # frames evaluated at once on the host


# ---------------------------------------------------------------------------
# small helpers


def quat_z(angle):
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


def inverse_apply(tr, v):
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
        local = inverse_apply(rest[JI], self.rest_gl[:, None, :])          # (V, n, 2) in each joint's rest frame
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
# the motion at the keys


def key_frames(frames, loop):
    """Absolute frames of the keys: the range, then the frame after its last, so the clip closes."""
    frames = np.asarray(frames, np.int64)
    step = int(frames[-1] - frames[-2]) if frames.size > 1 else 1
    return np.concatenate([frames, [frames[-1] + step]])


def key_motion(rt, scene, motion, poser, skinner, keys, loop, key_fps, chunk=64):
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
