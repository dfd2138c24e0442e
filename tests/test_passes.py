"""Compositing passes (layers, Cryptomatte, motion vectors) and true motion blur (issue 29), against
independent references: a MurmurHash3 written here, a float64 NumPy rasterizer of the passes, a known
affine motion, warping one frame onto the next, the Cryptomatte relations between passes, OpenImageIO's
``over`` and Blender's Cryptomatte node."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli, write_tiny_scene
from test_raster import as_half, bilinear, blob_texture, grid_mesh, half_rasterizer, make_scene, plain_mesh, snap

from dyntex_cl.device.arrays import to_device
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.io import exr_passes
from dyntex_cl.raster.passes import CRYPTO_DEPTH, PassRaster, merge_crypto, triangle_skeletons

oiio = pytest.importorskip("OpenImageIO")


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


# ---------------------------------------------------------------- the hash, by an independent reference

def ref_murmur3_32(key: bytes, seed: int = 0) -> int:
    """MurmurHash3_x86_32 written from Austin Appleby's reference (MurmurHash3.cpp), byte by byte."""
    def rotl(x, r):
        return ((x << r) | (x >> (32 - r))) & 0xFFFFFFFF

    h1 = seed
    nblocks = len(key) // 4
    for i in range(nblocks):
        k1 = key[4 * i] | key[4 * i + 1] << 8 | key[4 * i + 2] << 16 | key[4 * i + 3] << 24
        k1 = rotl((k1 * 0xCC9E2D51) & 0xFFFFFFFF, 15) * 0x1B873593 & 0xFFFFFFFF
        h1 = (rotl(h1 ^ k1, 13) * 5 + 0xE6546B64) & 0xFFFFFFFF
    tail = key[4 * nblocks:]
    k1 = 0
    if len(tail) >= 3:
        k1 ^= tail[2] << 16
    if len(tail) >= 2:
        k1 ^= tail[1] << 8
    if len(tail) >= 1:
        k1 ^= tail[0]
        k1 = rotl((k1 * 0xCC9E2D51) & 0xFFFFFFFF, 15) * 0x1B873593 & 0xFFFFFFFF
        h1 ^= k1
    h1 ^= len(key)
    h1 ^= h1 >> 16
    h1 = (h1 * 0x85EBCA6B) & 0xFFFFFFFF
    h1 ^= h1 >> 13
    h1 = (h1 * 0xC2B2AE35) & 0xFFFFFFFF
    return h1 ^ (h1 >> 16)


def test_murmur3_matches_the_reference_and_published_values():
    # published MurmurHash3_x86_32 values (seed 0)
    assert ref_murmur3_32(b"") == 0
    assert ref_murmur3_32(b"hello") == 0x248BFA47
    assert ref_murmur3_32(b"The quick brown fox jumps over the lazy dog") == 0x2E4FF723
    names = ["", "a", "ab", "abc", "abcd", "stem-b", "bamboo stalk 12", "Ünïcødé", "x" * 37]
    for n in names:
        assert exr_passes.murmur3_32(n.encode()) == ref_murmur3_32(n.encode()), n


def test_cryptomatte_ids_follow_the_float_conversion_rule():
    """The ID is the hash unless its float exponent is 0 or 255 (denormal, inf, NaN): then bit 23 flips."""
    hit = {0: 0, 255: 0}
    for i in range(4000):
        name = f"name{i}"
        h = ref_murmur3_32(name.encode())
        exp = (h >> 23) & 0xFF
        expect = h ^ (1 << 23) if exp in (0, 255) else h
        assert exr_passes.crypto_id(name) == expect
        f = np.uint32(expect).view(np.float32)
        assert np.isfinite(f) and (f == 0 or abs(f) >= np.finfo(np.float32).tiny)
        if exp in hit:
            hit[exp] += 1
    assert hit[0] and hit[255]               # both fixes exercised


def test_merge_crypto_against_a_dictionary_reference():
    rng = np.random.default_rng(3)
    ids = np.array([exr_passes.crypto_id(f"n{i}") for i in range(5)], np.uint32).view(np.float32)
    depth, pixels, n = 3, 50, 4
    samples = []
    for _ in range(n):
        a = np.zeros((pixels, 2 * depth), np.float32)
        for p in range(pixels):
            k = rng.integers(0, depth + 1)
            pick = rng.choice(5, k, replace=False)
            a[p, 0:2 * k:2] = ids[pick]
            a[p, 1:2 * k:2] = rng.uniform(0.01, 0.4, k)
        samples.append(a)
    for a in samples[1:]:                       # half the pixels: the same IDs in every sample, as inside shapes
        a[:pixels // 2, 0::2] = samples[0][:pixels // 2, 0::2]
        a[:pixels // 2, 1::2] = np.where(samples[0][:pixels // 2, 1::2] > 0, a[:pixels // 2, 1::2] + 0.01, 0)
    out = merge_crypto(samples)
    for p in range(pixels):
        tot = {}
        for a in samples:
            for r in range(depth):
                if a[p, 2 * r + 1] > 0:
                    key = int(a[p, 2 * r:2 * r + 1].view(np.uint32)[0])
                    tot[key] = tot.get(key, 0.0) + float(a[p, 2 * r + 1]) / n
        want = sorted(tot.items(), key=lambda kv: (-kv[1], kv[0]))[:depth]
        got = [(int(out[p, 2 * r:2 * r + 1].view(np.uint32)[0]), float(out[p, 2 * r + 1])) for r in range(depth)
               if out[p, 2 * r + 1] > 0]
        assert [k for k, _ in got] == [k for k, _ in want]
        assert np.allclose([c for _, c in got], [c for _, c in want], atol=1e-7)


def test_device_crypto_accumulation_matches_merge_crypto(rt, tmp_path):
    """crypto_accumulate / crypto_finish (motion blur's Cryptomatte, on the device) against the host
    merge_crypto (itself checked against a dictionary above) on random ranked samples of a frame."""
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    r = Renderer(rt, load_scene(write_tiny_scene(tmp_path / "s", width=20, height=12)))
    pr = r.pass_raster()
    H, W, D = 12, 20, CRYPTO_DEPTH
    rng = np.random.default_rng(9)
    names = np.array([exr_passes.crypto_id(f"id{i}") for i in range(12)], np.uint32).view(np.float32)
    samples = []
    for s in range(5):
        a = np.zeros((1, 2, H, W, 2 * D), np.float32)
        k = rng.integers(0, 5, (1, 2, H, W))
        for idx in np.ndindex(k.shape):
            pick = rng.choice(12, k[idx], replace=False)
            cov = np.sort(rng.uniform(0.01, 0.3, k[idx]))[::-1]
            a[idx][0:2 * k[idx]:2] = names[pick]
            a[idx][1:2 * k[idx]:2] = cov
        samples.append(a)
    acc = pr.crypto_accumulator(1)
    rows = 2 * H * W
    for i, a in enumerate(samples):
        dev = to_device(rt, a.reshape(rows, 2 * D), np.float32)
        pr.k_acc(rt.queue, (256 * -(-rows // 256),), None, count=rows, first=int(i == 0), row0=0, sample=dev,
                 acc_id=acc[0], acc_cov=acc[1])
    got = pr.crypto_finish(acc, 1, len(samples))
    want = merge_crypto(samples)
    gid, wid = got[..., 0::2].view(np.uint32), want[..., 0::2].view(np.uint32)
    gc, wc = got[..., 1::2], want[..., 1::2]
    assert np.abs(gc - wc).max() < 1e-6
    gaps = np.where((wc[..., 1:] > 0), np.abs(np.diff(wc, axis=-1)), 1.0)
    clear = gaps.min(axis=-1) > 1e-6                  # no near-tie between ranks to reorder
    assert clear.mean() > 0.9
    assert (gid == wid)[clear].all()
    assert ((gc > 0) == (wc > 0)).all()


def test_sort_bins_and_split_bins_against_numpy(rt, tmp_path):
    """sort_bins on freshly binned triangles (before the tile stage sorts them): each tile's bin is
    np.sort of what the binner wrote."""
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    r = Renderer(rt, load_scene(write_tiny_scene(tmp_path / "s", amplitude=6.0)))
    ra, pr = r.raster, r.pass_raster()
    verts = r.vertices_at([0, 5])
    batch = ra.new_batch(2)
    ra.setup(batch, verts, 0, 2)
    ra.bin(batch, 2)
    # scramble every bin so the sort has work (the binner's runs are often in order already)
    bins, counts = batch.bins.get(), batch.bin_count.get()
    offsets = ra.binner.offsets
    rng = np.random.default_rng(2)
    for f in range(2):
        for t in range(ra.tile_count):
            seg = bins[f, offsets[t]:offsets[t] + counts[f, t]]
            rng.shuffle(seg)
    batch.bins.set(bins)
    params = ra.params(0)
    params["bin_total"] = batch.bins_total
    pr.k_sort(rt.queue, (8 * -(-ra.tile_count // 8), 2), None, P=params, bins=batch.bins,
              bin_offset=ra.binner.offsets_dev, bin_count=batch.bin_count)
    got = batch.bins.get()
    assert counts.sum() > 20
    for f in range(2):
        for t in range(ra.tile_count):
            a, n = offsets[t], counts[f, t]
            assert np.array_equal(got[f, a:a + n], np.sort(bins[f, a:a + n]))
    # split_bins: each 4x4th of a tile gets the sorted bin's triangles whose box meets it, in order
    sub, sub_count = pr._sub_bins(batch)
    pr.k_split(rt.queue, (64 * -(-ra.tile_count * 16 // 64), 2), None, P=params, bins=batch.bins,
               bin_offset=ra.binner.offsets_dev, bin_count=batch.bin_count, tri_bbox=batch.tri_bbox, sub=sub,
               sub_count=sub_count)
    sub, sub_count, box = sub.get(), sub_count.get(), batch.tri_bbox.get().reshape(2, -1, 4)
    T, q = ra.tile_size, ra.tile_size // 4
    split = 0
    for f in range(2):
        for t in range(ra.tile_count):
            a, n, cap = offsets[t], counts[f, t], offsets[t + 1] - offsets[t]
            tri = got[f, a:a + n]
            for k in range(16):
                x0 = (t % ra.tiles_x) * T + (k % 4) * q
                y0 = (t // ra.tiles_x) * T + (k // 4) * q
                b = box[f, tri]
                meet = (b[:, 0] <= x0 + q - 1) & (b[:, 2] >= x0) & (b[:, 1] <= y0 + q - 1) & (b[:, 3] >= y0)
                m = sub_count[f, 16 * t + k]
                assert np.array_equal(sub[f, 16 * a + k * cap:16 * a + k * cap + m], tri[meet])
                split += n - m
    assert split > 0                                  # the sub-bins are shorter than the bins


def test_triangle_skeletons_by_weight_majority():
    rng = np.random.default_rng(5)
    V, T = 30, 40
    tris = rng.integers(0, V, (T, 3))
    skel = rng.integers(-1, 3, (V, 2)).astype(np.int32)
    wt = rng.uniform(0, 1, (V, 2)).astype(np.float32)
    wt[skel < 0] = 0
    m = plain_mesh(0, np.zeros((V, 2)), tris)
    m = type(m)(**{**m.__dict__, "skeleton": skel, "weight": wt})
    got = triangle_skeletons([m], np.column_stack([tris, np.zeros(T, int)]))
    for t in range(T):
        score = {}
        for v in tris[t]:
            for j in range(2):
                if skel[v, j] >= 0:
                    score[int(skel[v, j])] = score.get(int(skel[v, j]), 0.0) + float(wt[v, j])
        best = max(score.values(), default=0.0)
        want = min(s for s, w in score.items() if w == best) if best > 0 else -1
        assert got[t] == want


# ---------------------------------------------------------------- the kernel against a NumPy reference

def reference_passes(width, height, layers, tri_skel, v_next):
    """float64: per pixel the covered triangles in drawing order (exact edge functions, top-left rule),
    their bilinear samples; layers composited alone, visible coverage per layer and skeleton ID, and
    the forward motion of the sample of largest visible coverage (barycentric in the triangle)."""
    L = len(layers)
    lay = np.zeros((L, height, width, 4))
    cov = [dict() for _ in range(height * width)], [dict() for _ in range(height * width)]
    best = np.zeros((height, width))
    fwd = np.zeros((height, width, 2))
    px = (np.arange(width) * 256 + 128)[None, :]
    py = (np.arange(height) * 256 + 128)[:, None]
    pcx, pcy = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    t_global = 0
    for li, (tex, verts, rest, tris, vn) in enumerate(layers):
        q = snap(verts)
        for tri in tris:
            t = t_global
            t_global += 1
            i0, i1, i2 = (int(i) for i in tri)
            a = [(int(q[i, 0]), int(q[i, 1])) for i in (i0, i1, i2)]
            area = (a[1][0] - a[0][0]) * (a[2][1] - a[0][1]) - (a[1][1] - a[0][1]) * (a[2][0] - a[0][0])
            if area == 0:
                continue
            order = (i0, i1, i2) if area > 0 else (i0, i2, i1)
            a = [(int(q[i, 0]), int(q[i, 1])) for i in order]
            covered = np.ones((height, width), bool)
            for e in range(3):
                (ax, ay), (bx, by) = a[(e + 1) % 3], a[(e + 2) % 3]
                dx, dy = bx - ax, by - ay
                E = dx * (py - ay) - dy * (px - ax)
                covered &= (E > 0) | ((E == 0) & (dy < 0 or (dy == 0 and dx > 0)))
            ys, xs = np.nonzero(covered)
            if not len(ys):
                continue
            P = np.asarray([verts[i] for i in order], np.float64)
            R = np.asarray([rest[i] for i in order], np.float64)
            N = np.asarray([vn[i] for i in order], np.float64)
            pts = np.column_stack([pcx[covered], pcy[covered]])
            lam = np.linalg.solve(np.array([P[1] - P[0], P[2] - P[0]]).T, (pts - P[0]).T).T
            u = R[0] + lam[:, :1] * (R[1] - R[0]) + lam[:, 1:] * (R[2] - R[0])
            src = bilinear(tex, u)
            motion = (N[0] - P[0]) + lam[:, :1] * (N[1] - N[0] - P[1] + P[0]) + lam[:, 1:] * (N[2] - N[0] - P[2] + P[0])
            for k, (y, x) in enumerate(zip(ys, xs)):
                s = src[k]
                lay[li, y, x] = s + (1 - s[3]) * lay[li, y, x]
                al = s[3]
                if al <= 0:
                    continue
                for sset, key in ((0, li), (1, int(tri_skel[t]))):
                    d = cov[sset][y * width + x]
                    for kk in d:
                        d[kk] *= 1 - al
                    if key >= 0:
                        d[key] = d.get(key, 0.0) + al
                best[y, x] *= 1 - al
                if al > best[y, x]:
                    best[y, x] = al
                    fwd[y, x] = motion[k]
    return lay, cov, fwd


def decode_mattes(crypto, hashes):
    """Per ID index, the coverage map of ranked (ID bits, coverage) pairs (H, W, 2 D)."""
    ids = crypto[..., 0::2].view(np.uint32)
    c = crypto[..., 1::2]
    return [np.where(ids == h, c, 0).sum(-1) for h in hashes]


def test_pass_kernel_matches_the_numpy_reference(rt):
    """Two overlapping deformed layers with soft alpha, three skeletons (vertex weights), and a known
    affine motion to the next frame. Layers: float32 against float64 (rest position rounding times
    the texture gradient, as the beauty's test): 2e-4. Coverages the same; forward motion of an
    affine map is the same whichever sample a pixel shows: 1e-3 px."""
    W, H = 36, 30
    rng = np.random.default_rng(11)
    scene = make_scene(W, H, [(0, 0), (-5, 4)], background=(0.1, 0.2, 0.3, 1.0))
    textures = [blob_texture(rng, 40, 44), blob_texture(rng, 36, 50)]
    th = as_half(textures)
    A = np.array([[1.02, 0.03], [-0.02, 0.99]])
    b = np.array([1.3, -0.7])
    layers, meshes = [], []
    for li, off in enumerate([(0, 0), (-5, 4)]):
        rest, tris = grid_mesh(0, 0, 7, 6, 6)
        v = (rest + np.asarray(off) + rng.uniform(-1.5, 1.5, rest.shape)).astype(np.float32).astype(np.float64)
        vn = (v @ A.T + b).astype(np.float32).astype(np.float64)
        m = plain_mesh(li, rest, tris)
        skel = np.full((len(rest), 2), -1, np.int32)
        wt = np.zeros((len(rest), 2), np.float32)
        skel[:, 0] = np.where(rest[:, 0] < 20, li, 2)            # layer 0: 0 / 2, layer 1: 1 / 2
        wt[:, 0] = 1.0
        m = type(m)(**{**m.__dict__, "skeleton": skel, "weight": wt})
        meshes.append(m)
        layers.append((th[li], v, rest, tris, vn))
    ra = half_rasterizer(rt, scene, textures, meshes)
    pr = PassRaster(ra, meshes, ["back", "front"], ["s0", "s1", "s2"])
    tri_skel = triangle_skeletons(meshes, ra.triangles)
    # the drawing list keeps only triangles that can draw: map the reference's triangle order to it
    full = np.concatenate([np.asarray(m.triangles) + o for m, o in zip(meshes, [0, len(layers[0][1])])])
    keep = {tuple(t): i for i, t in enumerate(np.asarray(ra.triangles)[:, :3])}
    ref_skel = np.array([tri_skel[keep[tuple(t)]] if tuple(t) in keep else -1 for t in full])
    now = to_device(rt, np.concatenate([l[1] for l in layers])[None], np.float32)
    nxt = to_device(rt, np.concatenate([l[4] for l in layers])[None], np.float32)
    out = pr.render(now, 1, {"layers", "cryptomatte", "motion"}, "float", v_prev=now, v_next=nxt)
    lay, cov, fwd = reference_passes(W, H, layers, ref_skel, [l[4] for l in layers])
    assert np.abs(out["layers"][0] - lay).max() < 2e-4
    # the beauty is the layers composited over the background
    acc = np.broadcast_to(np.asarray(scene.background, np.float64), (H, W, 4))
    for li in range(2):
        acc = out["layers"][0, li] + (1 - out["layers"][0, li, ..., 3:4]) * acc
    assert np.abs(acc - out["beauty"][0]).max() < 1e-6
    for sset, hashes in ((0, pr.layer_hash), (1, pr.skel_hash)):
        mattes = decode_mattes(out["cryptomatte"][0, sset], hashes)
        for k, mat in enumerate(mattes):
            ref = np.array([d.get(k, 0.0) for d in cov[sset]]).reshape(H, W)
            assert np.abs(mat - ref).max() < 2e-4, (sset, k)
    drawn = out["layers"][0, ..., 3].sum(0) > 0
    expect = np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5), -1) @ (A - np.eye(2)).T + b
    assert drawn.sum() > 100
    assert np.abs(out["motion"][0][drawn][:, :2] - expect[drawn]).max() < 1e-3
    assert np.abs(out["motion"][0][drawn][:, :2] - fwd[drawn]).max() < 1e-3
    assert np.abs(out["motion"][0][drawn][:, 2:]).max() < 1e-5              # v_prev = now: no motion back
    assert not out["motion"][0][~drawn].any()


# ---------------------------------------------------------------- the files, and their clients

def read_exr(path):
    buf = oiio.ImageBuf(str(path))
    spec = buf.spec()
    px = buf.get_pixels(oiio.FLOAT)
    return spec, list(spec.channelnames), px


def crypto_layers(spec):
    """name -> (key, manifest dict) of every Cryptomatte layer in the metadata."""
    out = {}
    for a in spec.extra_attribs:
        if a.name.startswith("cryptomatte/") and a.name.endswith("/name"):
            key = a.name.split("/")[1]
            out[a.value] = (key, json.loads(spec.getattribute(f"cryptomatte/{key}/manifest")))
            assert spec.getattribute(f"cryptomatte/{key}/hash") == "MurmurHash3_32"
            assert spec.getattribute(f"cryptomatte/{key}/conversion") == "uint32_to_float32"
    return out


def matte(names, px, cname, hexid):
    """The matte of manifest ID ``hexid`` in Cryptomatte layer ``cname``, as the spec reads it."""
    want = np.uint32(int(hexid, 16)).view(np.float32)
    out = np.zeros(px.shape[:2])
    r = 0
    while f"{cname}{r:02d}.R" in names:
        for ci, cc in (("R", "G"), ("B", "A")):
            i, c = names.index(f"{cname}{r:02d}.{ci}"), names.index(f"{cname}{r:02d}.{cc}")
            out += np.where(px[..., i] == want, px[..., c], 0.0)
        r += 1
    return out


@pytest.fixture(scope="module")
def pass_frames(tmp_path_factory):
    folder = tmp_path_factory.mktemp("passes")
    scene = write_tiny_scene(folder / "scene", amplitude=6.0)
    out = folder / "out"
    run_cli("render", scene, "-o", out / "f.####.exr", "--frames", "0-2", "--passes",
            "layers,cryptomatte,motion", "--quiet", check=True)
    plain = folder / "plain"
    run_cli("render", scene, "-o", plain / "f.####.exr", "--frames", "0-2", "--quiet", check=True)
    return scene, out, plain


def test_openimageio_lists_the_passes_and_over_gives_the_beauty(pass_frames):
    scene, out, plain = pass_frames
    spec, names, px = read_exr(out / "f.0001.exr")
    for n in ["R", "G", "B", "A", "back.A", "front.R", "CryptoLayer00.R", "CryptoSkeleton03.A", "forward.u",
              "forward.v", "backward.u", "backward.v"]:
        assert n in names, n
    assert spec.channelformat(names.index("CryptoLayer00.R")) == oiio.FLOAT
    order = json.loads(spec.getattribute("dyntex/layers"))
    assert order == ["back", "front"]
    # the beauty channels are the plain render's
    _, pnames, ppx = read_exr(plain / "f.0001.exr")
    assert np.array_equal(px[..., :4], ppx[..., :4])
    # OpenImageIO's over: the layers in order over the background colour give the beauty
    bg = np.broadcast_to(np.array([0.2, 0.3, 0.5, 1.0], np.float32), px.shape[:2] + (4,)).copy()
    acc = oiio.ImageBuf(oiio.ImageSpec(px.shape[1], px.shape[0], 4, oiio.FLOAT))
    acc.set_pixels(oiio.ROI(), bg)
    for layer in order:
        lay = oiio.ImageBufAlgo.channels(oiio.ImageBuf(str(out / "f.0001.exr")),
                                         tuple(f"{layer}.{c}" for c in "RGBA"), newchannelnames=("R", "G", "B", "A"))
        acc = oiio.ImageBufAlgo.over(lay, acc)
        assert not acc.has_error, acc.geterror()
    err = np.abs(acc.get_pixels(oiio.FLOAT) - px[..., :4]).max()
    assert err < 2 ** -10, err                 # the layers and the beauty rounded to half each


def test_manifest_and_mattes_agree_with_the_layer_passes(pass_frames):
    scene, out, _ = pass_frames
    spec, names, px = read_exr(out / "f.0002.exr")
    crypto = crypto_layers(spec)
    assert set(crypto) == {"CryptoLayer", "CryptoSkeleton"}
    key, man = crypto["CryptoLayer"]
    assert key == f"{ref_murmur3_32(b'CryptoLayer'):08x}"[:7]
    assert set(man) == {"back", "front"}
    assert set(crypto["CryptoSkeleton"][1]) == {"stem-a", "stem-b", "twig"}
    for n, hexid in list(man.items()) + list(crypto["CryptoSkeleton"][1].items()):
        h = ref_murmur3_32(n.encode())
        exp = (h >> 23) & 0xFF
        assert int(hexid, 16) == (h ^ (1 << 23) if exp in (0, 255) else h)
    # a layer's coverage is what shows of it: its alpha times the transparency of the layers in front
    a_back, a_front = px[..., names.index("back.A")], px[..., names.index("front.A")]
    m_back = matte(names, px, "CryptoLayer", man["back"])
    m_front = matte(names, px, "CryptoLayer", man["front"])
    assert np.abs(m_front - a_front).max() < 2e-3             # half-rounded alpha against float coverage
    assert np.abs(m_back - a_back * (1 - a_front)).max() < 2e-3
    assert m_back.max() > 0.99 and m_front.max() > 0.99
    # skeleton mattes: each within its layer's, together the layers' coverage
    sk = crypto["CryptoSkeleton"][1]
    ms = {n: matte(names, px, "CryptoSkeleton", h) for n, h in sk.items()}
    assert np.abs(ms["stem-b"] + ms["twig"] - m_front).max() < 1e-5 + 1e-3 * 0
    assert ms["stem-a"].max() > 0.99 and ms["twig"].max() > 0.5
    assert (ms["stem-a"] <= m_back + 1e-6).all()


def test_motion_vectors_warp_a_frame_onto_the_next(tmp_path, rt):
    """Frame n sampled where its forward vectors point in frame n + 1 matches it far better than
    with no motion (brightness constancy), on a scene swaying several pixels a frame; and at the seam
    frame F - 1's vectors point at frame 0's positions."""
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    scene = load_scene(write_tiny_scene(tmp_path / "s", amplitude=10.0, fps=8))
    r = Renderer(rt, scene)
    F = scene.loop_frames
    plain = r.render(np.arange(F), "float")
    r.set_output(("motion",))
    frames = r.render(np.arange(F), "float")
    worse, seam = [], None
    for n in range(F):
        names, _, px = frames[n].planes()
        fu, fv = px[..., names.index("forward.u")], px[..., names.index("forward.v")]
        img0, img1 = plain[n].astype(np.float64), plain[(n + 1) % F].astype(np.float64)
        H, W = fu.shape
        yy, xx = np.mgrid[0:H, 0:W] + 0.5
        shown = img0[..., 3] > 0   # the background is opaque: judge where the layers move
        moving = np.hypot(fu, fv) > 0.5
        sel = moving
        if sel.sum() < 10:
            continue
        u = np.column_stack([(xx + fu)[sel], (yy - fv)[sel]])        # v is upwards (Nuke)
        warped = bilinear(img1, u)
        err_warp = np.abs(warped - img0[sel]).mean()
        err_zero = np.abs(img1[sel] - img0[sel]).mean()
        worse.append(err_warp / err_zero)
        assert shown[sel].all()
        if n == F - 1:
            seam = err_warp / err_zero                 # onto frame 0: the loop's next frame
    assert len(worse) >= F // 2
    assert np.median(worse) < 0.35, worse
    assert seam < 0.5, seam


def test_motion_blur_static_scene_equals_sharp_and_one_sample_is_sharp(tmp_path, rt):
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    r = Renderer(rt, load_scene(write_tiny_scene(tmp_path / "still", strength=0.0)))
    sharp = np.array(r.render([0, 5], "srgb8"))
    r.set_output((), 1.0, 8)
    assert np.array_equal(np.array(r.render([0, 5], "srgb8")), sharp)
    r2 = Renderer(rt, load_scene(write_tiny_scene(tmp_path / "moving", amplitude=6.0)))
    sharp = np.array(r2.render([1, 4], "half"))
    r2.set_output((), 0.5, 1)                      # one sample at the frame's centre: the sharp frame
    assert np.array_equal(np.array(r2.render([1, 4], "half")), sharp)
    r2.set_output((), 0.5, 8)
    blurred = np.array(r2.render([1, 4], "half"))
    assert not np.array_equal(blurred, sharp)      # it moves: the blur changes pixels


@pytest.mark.slow
def test_blurred_loop_is_seamless_and_chunks_give_the_same_bytes(tmp_path):
    scene = write_tiny_scene(tmp_path / "s", amplitude=6.0)            # 12 frames a loop
    a, b = tmp_path / "a", tmp_path / "b"
    blur = ["--motion-blur", "0.5", "--motion-samples", "4", "--quiet"]
    run_cli("render", scene, "-o", a / "f.####.png", "--frames", "0-12", *blur, check=True)
    run_cli("render", scene, "-o", b / "f.####.png", "--frames", "0-5", "--batch", "2", *blur, check=True)
    run_cli("render", scene, "-o", b / "f.####.png", "--frames", "6-12", "--batch", "3", *blur, check=True)
    fa, fb = {p.name: p.read_bytes() for p in a.iterdir()}, {p.name: p.read_bytes() for p in b.iterdir()}
    assert fa == fb and len(fa) == 13
    assert fa["f.0012.png"] == fa["f.0000.png"]
    assert fa["f.0003.png"] != fa["f.0004.png"]


def test_blurred_passes_average_layers_and_coverage(tmp_path):
    scene = write_tiny_scene(tmp_path / "s", amplitude=6.0)
    out = tmp_path / "o"
    run_cli("render", scene, "-o", out / "f.####.exr", "--frames", "3", "--exr-float", "--passes",
            "layers,cryptomatte,motion", "--motion-blur", "1", "--motion-samples", "6", "--quiet", check=True)
    spec, names, px = read_exr(out / "f.0003.exr")
    bg = np.array([0.2, 0.3, 0.5, 1.0])
    acc = np.broadcast_to(bg, px.shape[:2] + (4,))
    for layer in json.loads(spec.getattribute("dyntex/layers")):
        lay = px[..., [names.index(f"{layer}.{c}") for c in "RGBA"]]
        acc = lay + (1 - lay[..., 3:4]) * acc
    # the mean of "over" is not "over" of the means: equal where one layer shows, close elsewhere
    assert np.abs(acc - px[..., :4]).mean() < 2e-3
    man = crypto_layers(spec)["CryptoLayer"][1]
    total = sum(matte(names, px, "CryptoLayer", h) for h in man.values())
    assert total.max() <= 1 + 1e-5 and total.max() > 0.99
    soft = (total > 0.05) & (total < 0.95)
    assert soft.sum() > 20                        # motion-blurred edges: partial coverage


@pytest.mark.parametrize("args, says", [
    (["--passes", "layers,depth"], "--passes"),
    (["--passes", ""], "--passes"),
    (["--passes", "layers", "-o", "OUT/f.####.png"], "--passes"),
    (["--passes", "motion", "-o", "OUT/loop.mp4"], "--passes"),
    (["--motion-blur", "0"], "--motion-blur"),
    (["--motion-blur", "1.01"], "--motion-blur"),
    (["--motion-blur", "nan"], "--motion-blur"),
    (["--motion-blur", "0.5", "--motion-samples", "0"], "--motion-samples"),
    (["--motion-blur", "0.5", "--motion-samples", "257"], "--motion-samples"),
    (["--motion-blur", "0.5", "--motion-samples", "2.5"], "--motion-samples"),
])
def test_bad_pass_and_blur_options_are_refused_naming_the_option(tmp_path, args, says):
    from dyntex_cl.cli import build_parser
    from dyntex_cl.commands.output_options import check_output_options
    from dyntex_cl.errors import InputError

    out = tmp_path / "out"
    args = [str(a).replace("OUT", str(out)) for a in args]
    parsed = build_parser().parse_args(["render", "-o", str(out / "f.####.exr"), *args])
    with pytest.raises(InputError) as err:
        check_output_options(parsed)
    assert says in str(err.value)


@pytest.mark.parametrize("args", [["--passes", "layers,depth"], ["--motion-blur", "2"],
                                  ["--passes", "layers", "-o", "OUT/f.####.png"]])
def test_bad_pass_and_blur_options_exit_2_before_any_work(tmp_path, args):
    out = tmp_path / "out"
    args = [str(a).replace("OUT", str(out)) for a in args]
    proc = run_cli("render", "-o", out / "f.####.exr", *args)     # no scene: not even the demo is made
    assert proc.returncode == 2, proc.stderr
    assert args[0] in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()


BLENDER_SCRIPT = r"""
import sys, bpy
path, layer, name, out, w, h = sys.argv[1:7]
scene = bpy.context.scene
scene.use_nodes = True
tree = scene.node_tree
for n in list(tree.nodes):
    tree.nodes.remove(n)
img = bpy.data.images.load(path)
node = tree.nodes.new("CompositorNodeCryptomatteV2")
node.source = 'IMAGE'
node.image = img
node.layer_name = layer
node.matte_id = name
comp = tree.nodes.new("CompositorNodeComposite")
tree.links.new(node.outputs["Matte"], comp.inputs[0])
r = scene.render
r.resolution_x, r.resolution_y, r.resolution_percentage = int(w), int(h), 100
r.image_settings.file_format = 'OPEN_EXR'
r.image_settings.color_depth = '32'
r.filepath = out
bpy.ops.render.render(write_still=True)
"""


@pytest.mark.slow
def test_blender_cryptomatte_node_gives_our_mattes(pass_frames, tmp_path):
    pytest.importorskip("bpy")
    scene, out, _ = pass_frames
    frame = out / "f.0001.exr"
    spec, names, px = read_exr(frame)
    crypto = crypto_layers(spec)
    script = tmp_path / "matte.py"
    script.write_text(BLENDER_SCRIPT)
    for cname, name in (("CryptoLayer", "front"), ("CryptoLayer", "back"), ("CryptoSkeleton", "stem-a"),
                        ("CryptoSkeleton", "twig")):
        result = tmp_path / f"{cname}-{name}.exr"
        proc = subprocess.run([sys.executable, "-c", f"import sys; sys.argv = ['x'] + sys.argv[1:]; "
                               f"exec(open({str(script)!r}).read())", str(frame), cname, name, str(result),
                               str(spec.width), str(spec.height)], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        blender = oiio.ImageBuf(str(result)).get_pixels(oiio.FLOAT)[..., 0]
        ours = matte(names, px, cname, crypto[cname][1][name])
        assert ours.max() > 0.5
        assert np.abs(blender - ours).max() <= 1 / 255, (cname, name)


@pytest.mark.slow
def test_loop_file_is_motion_blurred_like_the_image_sequence(tmp_path):
    """A lossless loop file (FFV1 .mkv, alpha kept) with --motion-blur holds the blurred PNG frames."""
    from test_loopfiles import decode

    scene = write_tiny_scene(tmp_path / "s", amplitude=6.0)
    blur = ["--motion-blur", "0.75", "--motion-samples", "3", "--quiet"]
    run_cli("render", scene, "-o", tmp_path / "loop.mkv", *blur, check=True)
    run_cli("render", scene, "-o", tmp_path / "png" / "f.####.png", "--frames", "0-11", *blur, check=True)
    run_cli("render", scene, "-o", tmp_path / "sharp" / "f.####.png", "--frames", "0-11", "--quiet", check=True)
    movie = decode(tmp_path / "loop.mkv", alpha=True)
    pngs = np.stack([oiio.ImageBuf(str(tmp_path / "png" / f"f.{i:04d}.png")).get_pixels(oiio.UINT8)
                     for i in range(12)])
    sharp = np.stack([oiio.ImageBuf(str(tmp_path / "sharp" / f"f.{i:04d}.png")).get_pixels(oiio.UINT8)
                      for i in range(12)])
    assert movie.shape == pngs.shape
    assert np.array_equal(movie, pngs)
    assert not np.array_equal(pngs, sharp)
