"""The rasterizer stages (setup.cl, bin.cl, tile.cl, resolve.cl) against plain
float64 NumPy references, and the invariants of METHOD.md section 7: watertight shared edges (a mesh
that tiles the frame at alpha 0.5 gives exactly uniform alpha) and a rest pose that reproduces the
still composite.

Every device output a test reads is pre-filled with NaN (or a sentinel) so an unwritten element fails.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from conftest import scene_of

from dyntex_cl.errors import InputError
from dyntex_cl.color import code_buckets, code_tables
from dyntex_cl.device.arrays import data, empty, to_device
from dyntex_cl.io.images import encode_for_file, linear_to_srgb
from dyntex_cl.io.writer import write_image
from dyntex_cl.io.layered import load_background
from dyntex_cl.mesh.meshes import LayerMesh, build_meshes
from dyntex_cl.raster.atlas import TextureAtlas, build_atlas, support_box
from dyntex_cl.raster.encode import encoding_for
from dyntex_cl.raster.params import CODE_SHIFT, LUT8_ALPHA, PARAMS_DTYPE, raster_defines
from dyntex_cl.raster.rasterizer import Rasterizer
from dyntex_cl.raster.reference import composite_reference
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.device.runtime import Runtime

cl = pytest.importorskip("pyopencl")

HALF_REL = 2.0 ** -11          # relative rounding error of a half float (round to nearest)


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


# ---------------------------------------------------------------- helpers

def make_scene(width, height, offsets, background=(0.0, 0.0, 0.0, 0.0)):
    """A scene of layers at ``offsets`` without skeletons (images are passed to the stages directly)."""
    return scene_of(width, height, [(o, []) for o in offsets], background)


def plain_mesh(index, rest, triangles) -> LayerMesh:
    """A LayerMesh with the given geometry and no skeleton bindings."""
    V = len(rest)
    z2i = np.full((V, 2), -1, np.int32)
    z2f = np.zeros((V, 2), np.float32)
    return LayerMesh(layer_index=index, offset=(0.0, 0.0), triangles=np.asarray(triangles, np.int32).reshape(-1, 3),
                     rest=np.asarray(rest, np.float32).reshape(-1, 2), sprite=np.ones(V, np.int32), skeleton=z2i,
                     segment=np.zeros((V, 2), np.int32), along_px=z2f, normal_px=z2f, weight=z2f, cell_px=8,
                     margin_px=2)


def grid_mesh(x0, y0, nx, ny, step):
    """Vertices (ny+1)*(nx+1) of a grid from (x0, y0) and two triangles per cell, alternating diagonals."""
    gx, gy = np.meshgrid(np.arange(nx + 1) * step + x0, np.arange(ny + 1) * step + y0)
    verts = np.column_stack([gx.ravel(), gy.ravel()]).astype(np.float64)
    tris = []
    for j in range(ny):
        for i in range(nx):
            a, b = j * (nx + 1) + i, j * (nx + 1) + i + 1
            c, d = b + nx + 1, a + nx + 1
            tris += [(a, b, c), (a, c, d)] if (i + j) % 2 == 0 else [(a, b, d), (b, c, d)]
    return verts, np.array(tris, np.int32)


def blob_texture(rng, h, w, n=3):
    """Premultiplied linear RGBA: a few antialiased ellipses of smooth colour over transparency."""
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    tex = np.zeros((h, w, 4))
    for _ in range(n):
        cx, cy = rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h
        rx, ry = rng.uniform(0.15, 0.4) * w, rng.uniform(0.15, 0.4) * h
        d = np.sqrt(((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2)
        cov = np.clip((1.0 - d) * min(rx, ry) + 0.5, 0.0, 1.0) * rng.uniform(0.6, 1.0)
        colour = rng.uniform(0.05, 1.0, 3) * (1.0 + 0.3 * np.sin(xx[..., None] * 0.7 + yy[..., None] * 0.4))
        src = np.concatenate([np.clip(colour, 0, 1) * cov[..., None], cov[..., None]], axis=-1)
        tex = src + (1.0 - src[..., 3:4]) * tex
    return tex.astype(np.float32)


def make_rasterizer(rt, scene, textures, meshes, *, texture_precision="auto", coded=None, **kwargs):
    """The rasterizer of ``scene`` as the pipeline builds it: its atlas (``coded``: the reads of 8-bit and
    16-bit layers, stored from their codes), its background loaded."""
    atlas = build_atlas(scene, textures, meshes, precision=texture_precision, memory_bytes=rt.memory_bytes(),
                        coded=coded, fp64=rt.has_fp64)
    return Rasterizer(rt, scene, atlas, meshes, load_background(scene), **kwargs)


def half_rasterizer(*args, **kwargs):
    """The rasterizer with half-float textures (the compact storage for scenes past the float
    budget): these tests compare it with references built from half-rounded textures."""
    kwargs.setdefault("texture_precision", "half")
    return make_rasterizer(*args, **kwargs)


def as_half(textures):
    return [np.asarray(t, np.float32).astype(np.float16).astype(np.float64) for t in textures]


def upload(rt, array):
    return to_device(rt, array, np.float32)


def run_stages(ra, vertices_dev, nframes, encoding="float"):
    """setup -> bin -> tile into a batch whose outputs are pre-filled with NaN / sentinels."""
    batch = ra.new_batch(nframes)
    q = ra.queue
    for arr in (batch.frame, batch.tri_map):
        if arr.size:
            cl.enqueue_fill_buffer(q, data(arr), np.float32(np.nan), 0, arr.nbytes)
    for arr in (batch.tri_edge, batch.tri_c, batch.tri_bbox):
        if arr.size:
            cl.enqueue_fill_buffer(q, data(arr), np.int32(-0x55555556), 0, arr.nbytes)
    ra.setup(batch, vertices_dev, 0, nframes)
    ra.bin(batch, nframes)
    ra.tile(batch, nframes, encoding)
    return batch, ra.download(batch.frame, nframes, encoding)


def bilinear(tex, u):
    """float64 bilinear sample of ``tex`` (h, w, 4) at layer positions ``u`` (N, 2); zero outside."""
    h, w = tex.shape[:2]
    fx, fy = u[:, 0] - 0.5, u[:, 1] - 0.5
    x0, y0 = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    wx, wy = (fx - x0)[:, None], (fy - y0)[:, None]

    def tap(yy, xx):
        ok = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
        return np.where(ok[:, None], tex[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)], 0.0)

    return ((1 - wy) * ((1 - wx) * tap(y0, x0) + wx * tap(y0, x0 + 1))
            + wy * ((1 - wx) * tap(y0 + 1, x0) + wx * tap(y0 + 1, x0 + 1)))


def snap(v):
    """The device's fixed-point snap (setup.cl dt_snap), mirrored in float32."""
    s = np.clip(np.nan_to_num(np.asarray(v, np.float32)) * np.float32(256), np.float32(-2 ** 23), np.float32(2 ** 23))
    return np.trunc(s + np.where(s >= 0, np.float32(0.5), np.float32(-0.5)).astype(np.float32)).astype(np.int64)


def reference_raster(width, height, background, layers):
    """Plain float64 rasterizer: for each triangle in order (layer, then triangle), the pixel centres it
    covers by exact integer edge functions with the top-left rule, the rest position by barycentric
    interpolation, a bilinear sample and "over".

    ``layers``: list of (texture float64 (h, w, 4), vertices (V, 2) output px, rest (V, 2) layer px, triangles).
    """
    out = np.broadcast_to(np.asarray(background, np.float64), (height, width, 4)).copy()
    px = (np.arange(width) * 256 + 128)[None, :].astype(object)
    py = (np.arange(height) * 256 + 128)[:, None].astype(object)
    pcx, pcy = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    for tex, verts, rest, tris in layers:
        q = snap(verts)
        for tri in tris:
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
                E = (dx * (py - ay) - dy * (px - ax)).astype(np.int64)
                top_left = dy < 0 or (dy == 0 and dx > 0)
                covered &= (E > 0) | ((E == 0) & top_left)
            if not covered.any():
                continue
            P = np.asarray([verts[i] for i in order], np.float64)
            R = np.asarray([rest[i] for i in order], np.float64)
            pts = np.column_stack([pcx[covered], pcy[covered]])
            T = np.array([P[1] - P[0], P[2] - P[0]]).T
            lam = np.linalg.solve(T, (pts - P[0]).T).T
            u = R[0] + lam[:, :1] * (R[1] - R[0]) + lam[:, 1:] * (R[2] - R[0])
            src = bilinear(tex, u)
            out[covered] = src + (1.0 - src[:, 3:4]) * out[covered]
    return out


# ---------------------------------------------------------------- watertight raster

@pytest.mark.parametrize("item_px", [None, 1, 4])
@pytest.mark.parametrize("kind", ["centres", "jitter-fixed-point", "jitter-float"])
def test_mesh_tiling_the_frame_at_alpha_half_gives_exactly_uniform_alpha(rt, kind, item_px):
    """Every pixel of a frame tiled by triangles is covered exactly once: a second cover would give
    alpha 0.75, a hole 0. Vertices on pixel centres put edges through pixel centres (the fill rule
    decides); jittered meshes test arbitrary shared edges. Three frames batched on one launch.
    item_px 1 is the GPU configuration (a work item per pixel), run here on the CPU."""
    W, H, step = 61, 47, 5
    rng = np.random.default_rng({"centres": 1, "jitter-fixed-point": 2, "jitter-float": 3}[kind])
    verts, tris = grid_mesh(-2.5, -2.5, 14, 11, step)            # covers [-2.5, 67.5] x [-2.5, 52.5]
    frames = []
    for f in range(3):
        v = verts.copy()
        inner = (np.abs(v[:, 0] - verts[:, 0].mean()) < 30) & (np.abs(v[:, 1] - verts[:, 1].mean()) < 24)
        if kind == "jitter-fixed-point":
            v[inner] += rng.integers(-200, 201, (inner.sum(), 2)) / 256.0
        elif kind == "jitter-float":
            v[inner] += rng.uniform(-0.8, 0.8, (inner.sum(), 2))
        else:
            v[inner] += rng.integers(-1, 2, (inner.sum(), 2))       # still on pixel centres
        frames.append(v)
    value = np.array([0.25, 0.1, 0.05, 0.5], np.float32)
    tex = np.broadcast_to(value, (90, 100, 4)).copy()            # far larger than the sampled area
    offset = (-20, -15)
    scene = make_scene(W, H, [offset])
    rest = verts - np.asarray(offset)                            # rest positions well inside the texture
    ra = half_rasterizer(rt, scene, [tex], [plain_mesh(0, rest, tris)], item_px=item_px)
    _, out = run_stages(ra, upload(rt, np.stack(frames)), 3)
    expect = value.astype(np.float16).astype(np.float32)
    bad = np.argwhere(np.any(out != expect, axis=-1))
    assert bad.size == 0, f"{len(bad)} pixels not covered exactly once, first {bad[:5].tolist()}: " \
                          f"{out[tuple(bad[0])].tolist() if len(bad) else ''}"


@pytest.mark.parametrize("item_px", [None, 1])
def test_deformed_layers_match_the_plain_reference_rasterizer(rt, item_px):
    """Two layers of a deformed mesh (one layer partly outside the frame, folded triangles included)
    against reference_raster. Coverage is exact integer arithmetic in both; the samples differ by
    float32 rounding of the rest position, |du| < 1e-4 px, times the texture gradient (< 1 per px),
    plus float32 compositing: tolerance 2e-4."""
    W, H = 40, 33
    rng = np.random.default_rng(7)
    scene = make_scene(W, H, [(0, 0), (-6, 5)], background=(0.1, 0.2, 0.3, 1.0))
    textures = [blob_texture(rng, 40, 44), blob_texture(rng, 36, 52)]
    textures_h = as_half(textures)
    layers = []
    meshes = []
    for li, off in enumerate([(0, 0), (-6, 5)]):
        rest, tris = grid_mesh(0, 0, 7, 6, 6)
        v = (rest + np.asarray(off) + rng.uniform(-1.6, 1.6, rest.shape)).astype(np.float32).astype(np.float64)
        v[3] = v[4] + (0.3, 0.2)                       # a fold: triangles at vertex 3 flip or thin out
        layers.append((textures_h[li], v, rest, tris))
        meshes.append(plain_mesh(li, rest, tris))
    ra = half_rasterizer(rt, scene, textures, meshes, item_px=item_px)
    verts = np.concatenate([lay[1] for lay in layers])[None]
    batch, out = run_stages(ra, upload(rt, verts), 1)
    ref = reference_raster(W, H, scene.background, layers)
    err = np.abs(out[0] - ref).max()
    assert err < 2e-4, f"max error {err:.3g} / tolerance 2e-4"


def test_setup_records_match_numpy(rt):
    """Edge functions (exact), pixel boxes (exact) and the inverse-affine map of setup_triangles."""
    W, H = 30, 20
    rng = np.random.default_rng(11)
    rest, tris = grid_mesh(0, 0, 4, 3, 7)
    v = rest + rng.uniform(-2, 2, rest.shape) + (-5, 2)
    v[0] = (np.nan, 1.0)                                        # culled: touches a NaN vertex
    scene = make_scene(W, H, [(0, 0)])
    tex = np.ones((24, 30, 4), np.float32)                     # every triangle draws
    ra = half_rasterizer(rt, scene, [tex], [plain_mesh(0, rest, tris)])
    assert ra.tri_count == len(tris)
    batch, _ = run_stages(ra, upload(rt, v[None]), 1)
    T = ra.tri_count
    edge = np.empty((T, 8), np.int32)
    cc = np.empty((T, 4), np.int64)
    mp = np.empty((T, 8), np.float32)
    box = np.empty((T, 4), np.int32)
    for host, dev in ((edge, batch.tri_edge), (cc, batch.tri_c), (mp, batch.tri_map), (box, batch.tri_bbox)):
        cl.enqueue_copy(ra.queue, host, dev.data)
    q = snap(v)
    assert 0 < T <= len(tris)
    for t, (i0, i1, i2) in enumerate(ra.triangles[:, :3]):     # the triangles that can draw, in order
        if np.isnan(v[[i0, i1, i2]]).any():
            assert box[t, 0] > box[t, 2], f"triangle {t} with a NaN vertex was not culled: {box[t]}"
            continue
        a = [tuple(int(c) for c in q[i]) for i in (i0, i1, i2)]
        area = (a[1][0] - a[0][0]) * (a[2][1] - a[0][1]) - (a[1][1] - a[0][1]) * (a[2][0] - a[0][0])
        if area == 0:
            assert box[t, 0] > box[t, 2], f"degenerate triangle {t} was not culled"
            continue
        order = (i0, i1, i2) if area > 0 else (i0, i2, i1)
        a = [tuple(int(c) for c in q[i]) for i in order]
        for e in range(3):
            (ax, ay), (bx, by) = a[(e + 1) % 3], a[(e + 2) % 3]
            A, B = -(by - ay), bx - ax
            bias = 0 if (by - ay < 0 or (by == ay and bx > ax)) else -1
            assert (edge[t, e], edge[t, 3 + e]) == (A, B), f"triangle {t} edge {e}"
            assert cc[t, e] == -(A * ax + B * ay) + bias, f"triangle {t} edge {e} constant"
        xs = [c[0] for c in a]
        ys = [c[1] for c in a]
        expect_box = (max(-((128 - min(xs)) // 256), 0), max(-((128 - min(ys)) // 256), 0),
                      min((max(xs) - 128) // 256, W - 1), min((max(ys) - 128) // 256, H - 1))
        if expect_box[0] > expect_box[2] or expect_box[1] > expect_box[3]:
            assert box[t, 0] > box[t, 2] or box[t, 1] > box[t, 3]
            continue
        assert tuple(box[t]) == expect_box, f"triangle {t}: box {box[t]} expected {expect_box}"
        assert edge[t, 6] == 0
        # The map sends each vertex onto its rest position: float32 rounding of positions ~30 px
        # (ulp 2e-6) through M (entries ~1): tolerance 1e-4 px.
        M = mp[t, :4].astype(np.float64).reshape(2, 2)
        c = mp[t, 4:6].astype(np.float64)
        for i in order:
            err = np.abs(M @ v[i].astype(np.float32) + c - rest[i]).max()
            tol = 1e-4
            assert err < tol, f"triangle {t} vertex {i}: map error {err:.3g} / tolerance {tol:.3g}"
        # The reciprocals of m00 and m10 the tile stage's row windows use (0 for 0), in float32.
        with np.errstate(divide="ignore"):
            inv = np.where(mp[t, [0, 2]] != 0, np.float32(1) / mp[t, [0, 2]], np.float32(0))
        assert np.allclose(mp[t, 6:8], inv, rtol=3e-7, atol=0), f"triangle {t}: reciprocals {mp[t, 6:8]}"


def covered_centres(edge, c, x0, x1, y0, y1):
    """Whether the triangle of setup record (edge int8, c long4) covers a pixel centre of the inclusive box,
    brute force in Python integers."""
    xs = np.arange(x0, x1 + 1, dtype=object) * 256 + 128
    ys = np.arange(y0, y1 + 1, dtype=object)[:, None] * 256 + 128
    ok = np.ones((len(ys), len(xs)), bool)
    for i in range(3):
        ok &= (int(edge[i]) * xs + int(edge[3 + i]) * ys + int(c[i])) >= 0
    return bool(ok.any())


def edge_misses_box(edge, c, x0, x1, y0, y1):
    """bin.cl's test: some edge function negative at all four corners of the box of pixel centres."""
    for i in range(3):
        a, b = int(edge[i]), int(edge[3 + i])
        if max(a * (x * 256 + 128) + b * (y * 256 + 128) + int(c[i]) for x in (x0, x1) for y in (y0, y1)) < 0:
            return True
    return False


def test_bins_hold_every_overlapping_triangle_sorted_and_overflow_is_retried(rt):
    """After the tile stage each bin lists, ascending, the triangles whose box touches the tile less those
    with an edge negative at all four corners of the tile's pixel centres in the box; every triangle
    covering a pixel centre of the tile is there (brute force). With bins far too small the host detects
    the overflow, re-sizes and bins again: same frame."""
    W, H = 70, 50
    rng = np.random.default_rng(5)
    rest, tris = grid_mesh(0, 0, 9, 6, 8)
    frames = np.stack([rest + rng.uniform(-3, 3, rest.shape) for _ in range(2)])
    frames[1, :, 0] += 0.6 * frames[1, :, 1]                     # sheared: slanted boxes miss tiles
    scene = make_scene(W, H, [(0, 0)], background=(0.0, 0.0, 0.0, 1.0))
    tex = blob_texture(rng, 48, 72)
    ra = half_rasterizer(rt, scene, [tex], [plain_mesh(0, rest, tris)])
    batch, out_ok = run_stages(ra, upload(rt, frames), 2)
    counts = np.empty((2, ra.tile_count), np.int32)
    bins = np.empty((2, ra.binner.total), np.int32)
    box = np.empty((2, ra.tri_count, 4), np.int32)
    edge = np.empty((2, ra.tri_count, 8), np.int32)
    cc = np.empty((2, ra.tri_count, 4), np.int64)
    for dst, src in ((counts, batch.bin_count), (bins, batch.bins), (box, batch.tri_bbox), (edge, batch.tri_edge),
                     (cc, batch.tri_c)):
        cl.enqueue_copy(ra.queue, dst, src.data)
    ts = ra.tile_size
    culled = 0
    for f in range(2):
        for tile in range(ra.tile_count):
            tx, ty = tile % ra.tiles_x, tile // ra.tiles_x
            b = box[f]
            hit = ((b[:, 0] <= b[:, 2]) & (b[:, 1] <= b[:, 3]) & (b[:, 0] // ts <= tx) & (b[:, 2] // ts >= tx)
                   & (b[:, 1] // ts <= ty) & (b[:, 3] // ts >= ty))
            want = []
            for t in np.flatnonzero(hit):
                x0, x1 = max(b[t, 0], tx * ts), min(b[t, 2], tx * ts + ts - 1)
                y0, y1 = max(b[t, 1], ty * ts), min(b[t, 3], ty * ts + ts - 1)
                if edge_misses_box(edge[f, t], cc[f, t], x0, x1, y0, y1):
                    assert not covered_centres(edge[f, t], cc[f, t], x0, x1, y0, y1), f"frame {f} tile {tile} tri {t}"
                    culled += 1
                else:
                    want.append(int(t))
            got = bins[f, ra.binner.offsets[tile]:ra.binner.offsets[tile] + counts[f, tile]]
            assert got.tolist() == want, f"frame {f} tile {tile}"
    assert culled > 0, "the test should exercise the tile-overlap cull"
    ra.binner.set_capacity(np.ones(ra.tile_count, np.int64))     # force an overflow
    retries = ra.binner.retries
    _, out_retry = run_stages(ra, upload(rt, frames), 2)
    assert ra.binner.retries > retries, "a bin overflow went unnoticed"
    np.testing.assert_array_equal(out_retry, out_ok)


# ---------------------------------------------------------------- still composite

def still_scene(rt, tmp_path=None, background=(0.2, 0.3, 0.5, 1.0)):
    """Layers: blobs, one partly outside the frame, a fully transparent one, a 1x1 one."""
    rng = np.random.default_rng(3)
    offsets = [(0, 0), (-9, 20), (5, 5), (30, -30), (17, 11), (44, 3)]
    textures = [blob_texture(rng, 40, 50), blob_texture(rng, 30, 36), np.zeros((12, 9, 4), np.float32),
                blob_texture(rng, 50, 40), np.array([[[0.3, 0.2, 0.1, 0.6]]], np.float32),
                blob_texture(rng, 20, 30)]
    textures[5][..., :3] *= 3.0                       # premultiplied colour above 1 (HDR) is kept
    return make_scene(56, 44, offsets, background=background), textures


def test_rest_pose_reproduces_the_still_composite_float(rt):
    """float output of a rest pose against composite_reference: with half-rounded textures only float32
    compositing differs (tolerance 1e-5); against the exact textures the half storage adds at most
    2^-11 relative per texel and layer (tolerance layers * 2 * 2^-11 * max value)."""
    scene, textures = still_scene(rt)
    rig = build_rig(scene)
    meshes = build_meshes(scene, rig, textures)
    ra = half_rasterizer(rt, scene, textures, meshes)
    _, out = run_stages(ra, upload(rt, ra.rest_vertices()[None]), 1)
    ref_h = composite_reference(scene, as_half(textures))
    err = np.abs(out[0] - ref_h).max()
    assert err < 1e-5, f"max error vs half-rounded reference {err:.3g} / tolerance 1e-5"
    ref = composite_reference(scene, textures)
    tol = len(textures) * 2 * HALF_REL * max(float(np.abs(t).max()) for t in textures)
    err = np.abs(out[0] - ref).max()
    assert err < tol, f"max error vs exact reference {err:.3g} / tolerance {tol:.3g}"
    bare = ra.render_bare()
    err = np.abs(bare - ref_h).max()
    assert err < 1e-5, f"composite_bare: max error {err:.3g} / tolerance 1e-5"


def srgb8_mismatches_explained(dev, ref_float):
    """8-bit codes equal encode_for_file's, except by one where the float64 value sits within float32
    rounding of a decision threshold. Returns the unexplained mismatches."""
    ref8, _ = encode_for_file(ref_float, "x.png")
    diff = np.abs(dev.astype(np.int64) - ref8.astype(np.int64))
    a = np.clip(ref_float[..., 3:4], 0, 1)
    straight = np.where(a > 0, ref_float[..., :3] / np.where(a > 0, a, 1), 0)
    pre = np.concatenate([np.clip(linear_to_srgb(np.clip(straight, 0, 1)), 0, 1) * 255, a * 255], axis=-1)
    # float32 composite error ~5e-7, divided by alpha, times the steepest slope 255 * 12.92 of the code
    near = np.abs(pre - np.floor(pre) - 0.5) < 2e-3 + 2e-3 / np.maximum(a, 1e-3)
    return (diff > 1) | ((diff == 1) & ~near)


def test_rest_pose_reproduces_the_still_composite_srgb8_and_half(rt):
    scene, textures = still_scene(rt)
    rig = build_rig(scene)
    ra = half_rasterizer(rt, scene, textures, build_meshes(scene, rig, textures))
    vd = upload(rt, ra.rest_vertices()[None])
    ref_h = composite_reference(scene, as_half(textures))
    out8 = ra.render(vd, 1, "srgb8")
    assert out8.dtype == np.uint8 and out8.shape == (1, 44, 56, 4)
    bad = srgb8_mismatches_explained(out8[0], ref_h)
    assert not bad.any(), f"{bad.sum()} unexplained 8-bit mismatches at {np.argwhere(bad)[:5].tolist()}"
    outh = ra.render(vd, 1, "half")
    assert outh.dtype == np.float16
    err = np.abs(outh[0].astype(np.float64) - ref_h)
    tol = HALF_REL * np.abs(ref_h) + 1e-5
    assert np.all(err <= tol), f"half output: max error/tolerance {np.max(err / tol):.3g}"
    bare8 = ra.render_bare("srgb8")
    assert not srgb8_mismatches_explained(bare8, ref_h).any()


def test_background_image_and_its_size_check(rt, tmp_path):
    scene, textures = still_scene(rt)
    rng = np.random.default_rng(9)
    bg = (rng.uniform(0, 255, (44, 56, 4))).astype(np.uint8)
    bg[..., 3] = 255
    write_image(tmp_path / "bg.png", bg, unassociated=True)
    scene_img = make_scene(56, 44, [lay.offset for lay in scene.layers], background=tmp_path / "bg.png")
    rig = build_rig(scene_img)
    meshes = build_meshes(scene_img, rig, textures)
    ra = half_rasterizer(rt, scene_img, textures, meshes)
    _, out = run_stages(ra, upload(rt, ra.rest_vertices()[None]), 1)
    ref = composite_reference(scene_img, as_half(textures), load_background(scene_img))
    err = np.abs(out[0] - ref).max()
    assert err < 1e-5, f"max error {err:.3g} / tolerance 1e-5"
    wrong = make_scene(57, 44, [lay.offset for lay in scene.layers], background=tmp_path / "bg.png")
    with pytest.raises(InputError, match=r"bg.png is 56x44 pixels; expected the output size 57x44"):
        half_rasterizer(rt, wrong, textures, meshes)


def test_fractional_offsets_and_batches(rt):
    """A layer at a fractional offset samples between texels; float32 rounding of the rest position
    (ulp of ~50 px) bounds the error by 1e-4 px times the texture gradient (< 1): tolerance 2e-4.
    Several frames per launch and one frame per launch give the same frames."""
    rng = np.random.default_rng(4)
    scene = make_scene(40, 30, [(0.375, -0.25), (3.3, 2.7)], background=(0.0, 0.0, 0.0, 0.0))
    textures = [blob_texture(rng, 32, 40), blob_texture(rng, 20, 24)]
    meshes = build_meshes(scene, build_rig(scene), textures)
    ra = half_rasterizer(rt, scene, textures, meshes)
    rest = ra.rest_vertices()
    frames = np.stack([rest, rest + 0.5, rest + rng.uniform(-0.4, 0.4, rest.shape)])
    out = ra.render(upload(rt, frames), 3, "float")
    ref = composite_reference(scene, as_half(textures))
    err = np.abs(out[0] - ref).max()
    assert err < 2e-4, f"max error {err:.3g} / tolerance 2e-4"
    one = half_rasterizer(rt, scene, textures, meshes, batch_bytes=1)
    assert one.batch_frames == 1
    np.testing.assert_array_equal(one.render(upload(rt, frames), 3, "float"), out)


# ---------------------------------------------------------------- resolve

def test_resolve_srgb8_matches_encode_for_file(rt):
    """resolve_srgb8 on awkward pixels: alpha 0, above 1 and negative, colour above alpha, values on the
    decision thresholds and one float either side of them."""
    rng = np.random.default_rng(2)
    lut, thr = code_tables(CODE_SHIFT)
    a = rng.uniform(0, 1, 4000)
    a[:50] = 0.0
    a[50:100] = 1.0
    a[100:120] = 1.5
    a[120:140] = -0.2
    rgb = rng.uniform(-0.1, 1.2, (4000, 3)) * np.clip(a, 0, None)[:, None]
    t = thr[1:256].astype(np.float32)
    edge = np.concatenate([t, np.nextafter(t, np.float32(0)), np.nextafter(t, np.float32(2))])
    edge_px = np.column_stack([edge, edge[::-1], edge, np.ones_like(edge)])
    px = np.concatenate([np.column_stack([rgb, a]), edge_px]).astype(np.float32)
    scene = make_scene(8, 8, [])
    ra = half_rasterizer(rt, scene, [], [])
    src = upload(rt, px)
    dst = empty(rt, (len(px), 4), np.uint8, fill=0xAB)
    ra.encoder.encode(src, len(px), "srgb8", dst)
    out = dst.get()
    bad = srgb8_mismatches_explained(out[None], px.astype(np.float64)[None])[0]
    assert not bad.any(), f"{bad.sum()} mismatches, first pixel {px[np.argwhere(bad)[0][0]].tolist()}"
    # Pixels exactly on a threshold (alpha 1: no division) match exactly.
    ref8, _ = encode_for_file(px[None], "x.png")
    np.testing.assert_array_equal(out[-len(edge):], ref8[0, -len(edge):])
    assert lut.shape == (2 * code_buckets(CODE_SHIFT),)


def test_resolve_half_rounds_to_nearest(rt):
    px = np.random.default_rng(1).normal(0, 3, (999, 4)).astype(np.float32)
    ra = half_rasterizer(rt, make_scene(8, 8, []), [], [])
    dst = empty(rt, px.shape, np.float16)
    cl.enqueue_fill_buffer(rt.queue, dst.data, np.uint16(0x7e00), 0, dst.nbytes)   # half NaN sentinel
    ra.encoder.encode(upload(rt, px), len(px), "half", dst)
    out = dst.get()
    np.testing.assert_array_equal(out, px.astype(np.float16))


def test_empty_scene_renders_the_background(rt):
    scene = make_scene(20, 17, [(0, 0)], background=(0.1, 0.2, 0.3, 0.5))
    ra = half_rasterizer(rt, scene, [np.zeros((4, 4, 4), np.float32)], [plain_mesh(0, np.zeros((0, 2)), [])])
    out = ra.render(empty(rt, (2, 0, 2), np.float32), 2, "float")
    np.testing.assert_array_equal(out, np.broadcast_to(np.float32([0.1, 0.2, 0.3, 0.5]), out.shape))


def test_support_windows_bound_the_texels_a_triangle_can_sample():
    """support_windows gives the tight box of the non-zero texels in a triangle's footprint (its rest
    box widened by the bilinear reach: one texel before, none after), or -1 when there are none.
    That skipping the pixels outside it is exact is checked by the reference comparisons above
    (test_deformed_layers_match_the_plain_reference_rasterizer draws every pixel of every triangle)."""
    from dyntex_cl.raster.atlas import support_windows

    tex = np.zeros((20, 20, 4), np.float32)
    tex[10, 10, 3] = 1.0                                        # texel [10, 11) x [10, 11)
    tex[12, 14, 0] = 0.5                                        # colour without alpha still counts
    rest = np.array([[0, 0], [4, 0], [0, 4], [11, 11], [15, 11], [11, 15], [5, 5], [9, 5], [5, 9],
                     [13, 13], [17, 13], [13, 17], [6, 6], [10, 6], [6, 10], [8, 8], [16, 8], [8, 16]], float)
    tris = np.arange(18).reshape(6, 3)
    boxes = support_windows(rest, tris, tex).tolist()
    assert boxes == [[-1] * 4,                  # far away
                     [10, 10, 14, 12],          # box from 11: taps from texel 10, both texels
                     [-1] * 4,                  # box to 9: taps up to texel 9
                     [14, 12, 14, 12],          # box from 13: taps from texel 12, the second texel only
                     [10, 10, 10, 10],          # box to 10 reaches texel 10
                     [10, 10, 14, 12]]


def test_support_box_and_encoding_for():
    tex = np.zeros((5, 7, 4), np.float32)
    assert support_box(tex) is None
    tex[1, 2, 0] = 0.1                     # premultiplied colour with zero alpha still counts
    tex[3, 5, 3] = 1.0
    assert support_box(tex) == (2, 1, 6, 4)
    assert encoding_for("out/f.####.exr") == "float" and encoding_for("a.PNG") == "srgb8"


@pytest.mark.parametrize("item_px", [None, 1])
def test_float_textures_reproduce_the_still_composite_exactly(rt, item_px):
    """With float4 texture storage (the default while textures fit the budget) a rest pose equals
    the float64 composite of the exact textures to float32 compositing rounding (tolerance 1e-5),
    and 8-bit output equals encode_for_file of that composite code for code."""
    rng = np.random.default_rng(11)
    scene = make_scene(40, 30, [(0, 0), (-5, 3)], background=(0.2, 0.3, 0.4, 1.0))
    textures = [blob_texture(rng, 30, 40), blob_texture(rng, 28, 44)]
    meshes = []
    verts = []
    for li, off in enumerate([(0, 0), (-5, 3)]):
        rest, tris = grid_mesh(-1, -1, 8, 6, 6)
        meshes.append(plain_mesh(li, rest, tris))
        verts.append(rest + np.asarray(off))
    ra = make_rasterizer(rt, scene, textures, meshes, item_px=item_px, texture_precision="float")
    assert ra.atlas.precision == "float" and ra.atlas.texture_bytes == 16 * ra.atlas.texel_count
    ref = composite_reference(scene, textures)
    _, out = run_stages(ra, upload(rt, np.concatenate(verts)[None]), 1)
    err = np.abs(out[0] - ref).max()
    assert err < 1e-5, f"max error vs exact float64 composite {err:.3g} / tolerance 1e-5"
    _, out8 = run_stages(ra, upload(rt, np.concatenate(verts)[None]), 1, "srgb8")
    codes, _ = encode_for_file(ref.astype(np.float32), "x.png")
    assert np.abs(out8[0].astype(int) - codes.astype(int)).max() <= 1


def test_texture_precision_auto_picks_float_within_budget(rt):
    import dyntex_cl.raster.atlas as raster

    rng = np.random.default_rng(3)
    scene = make_scene(20, 20, [(0, 0)])
    rest, tris = grid_mesh(-1, -1, 4, 4, 6)
    args = (rt, scene, [blob_texture(rng, 20, 20)], [plain_mesh(0, rest, tris)])
    assert make_rasterizer(*args).atlas.precision == "float"
    old = raster.TEXTURE_FLOAT_BUDGET_BYTES
    try:
        raster.TEXTURE_FLOAT_BUDGET_BYTES = 16
        assert make_rasterizer(*args).atlas.precision == "half"
    finally:
        raster.TEXTURE_FLOAT_BUDGET_BYTES = old
    with pytest.raises(ValueError, match="texture_precision"):
        make_rasterizer(*args, texture_precision="double")


def test_launch_params_struct_matches_its_numpy_dtype(rt):
    """raster.h's dt_raster_params and params.PARAMS_DTYPE agree field for field: a tiny kernel
    including raster.h writes sizeof and every offsetof, compared with the dtype's."""
    names = PARAMS_DTYPE.names
    body = "\n".join(f"    out[{i + 1}] = (int)offsetof(dt_raster_params, {n});" for i, n in enumerate(names))
    src = ('#include "raster.h"\n#define offsetof(t, f) ((size_t)&(((t *)0)->f))\n'
           "__kernel void layout(__global int *out) {\n"
           f"    out[0] = (int)sizeof(dt_raster_params);\n{body}\n}}\n")
    from dyntex_cl.device.runtime import DEVICE_DIR, KERNEL_DIR

    defs = dict(rt.tunables.defines())
    defs.update(raster_defines(DT_TEX_FLOAT=1))
    opts = [f"-I{DEVICE_DIR}", f"-I{KERNEL_DIR / 'raster'}"] + [f"-D{k}={v}" for k, v in defs.items()]
    prg = cl.Program(rt.ctx, src).build(options=opts)
    out = empty(rt, (len(names) + 1,), np.int32, fill=-1)
    prg.layout(rt.queue, (1,), None, out.data)
    got = out.get()
    assert got[0] == PARAMS_DTYPE.itemsize, f"sizeof {got[0]} vs dtype itemsize {PARAMS_DTYPE.itemsize}"
    for i, n in enumerate(names):
        assert got[i + 1] == PARAMS_DTYPE.fields[n][1], f"offsetof {n}: {got[i + 1]} vs {PARAMS_DTYPE.fields[n][1]}"


def test_raster_h_refuses_a_build_without_a_shared_constant(rt):
    from dyntex_cl.device.runtime import DEVICE_DIR, KERNEL_DIR

    defs = dict(rt.tunables.defines())
    defs.update(raster_defines(DT_TEX_FLOAT=1))
    del defs["DT_CODE_SHIFT"]
    opts = [f"-I{DEVICE_DIR}", f"-I{KERNEL_DIR / 'raster'}"] + [f"-D{k}={v}" for k, v in defs.items()]
    with pytest.raises(cl.RuntimeError, match="DT_CODE_SHIFT"):
        cl.Program(rt.ctx, '#include "raster.h"\n__kernel void k(void) {}\n').build(options=opts)


@pytest.mark.parametrize("precision", ["auto", "half"])
def test_atlas_stored_and_memory_mapped_gives_identical_frames(rt, tmp_path, precision):
    """TextureAtlas.to_arrays / from_arrays through .npy files loaded memory-mapped: the same frames,
    bit for bit, as the atlas built in memory (8-bit, float and half texels)."""
    scene, textures = still_scene(rt)
    textures.append(np.round(blob_texture(np.random.default_rng(8), 16, 16) * 255) / 255)   # not 8-bit sRGB
    scene = make_scene(56, 44, [lay.offset for lay in scene.layers] + [(3, 4)], background=scene.background)
    meshes = build_meshes(scene, build_rig(scene), textures)
    atlas = build_atlas(scene, textures, meshes, precision=precision)
    arrays, fields = atlas.to_arrays()
    for name, arr in arrays.items():
        np.save(tmp_path / f"{name}.npy", arr)
    loaded = TextureAtlas.from_arrays({n: np.load(tmp_path / f"{n}.npy", mmap_mode="r") for n in arrays}, fields)
    assert isinstance(loaded.texels, np.memmap) or loaded.texels.size == 0
    a = Rasterizer(rt, scene, atlas, meshes)
    b = Rasterizer(rt, scene, loaded, meshes)
    rest = a.rest_vertices()
    frames = upload(rt, np.stack([rest, rest + 0.3]))
    for enc in ("float", "srgb8"):
        np.testing.assert_array_equal(a.render(frames, 2, enc), b.render(frames, 2, enc))


def test_rasterizer_is_handed_its_background(rt):
    """An image background must come as pixels (the rasterizer reads no file); a colour or a size works."""
    scene = make_scene(8, 6, [], background=Path("/nonexistent/bg.png"))
    atlas = build_atlas(scene, [], [])
    with pytest.raises(ValueError, match="reads no file"):
        Rasterizer(rt, scene, atlas, [])
    px = np.random.default_rng(0).uniform(0, 1, (6, 8, 4)).astype(np.float32)
    out = Rasterizer(rt, scene, atlas, [], px).render(empty(rt, (1, 0, 2), np.float32), 1)
    np.testing.assert_array_equal(out[0], px)
    out = Rasterizer(rt, (8, 6), atlas, [], (0.5, 0.25, 0.0, 1.0)).render(empty(rt, (1, 0, 2), np.float32), 1)
    np.testing.assert_array_equal(out[0], np.broadcast_to(np.float32([0.5, 0.25, 0.0, 1.0]), (6, 8, 4)))


# ---------------------------------------------------------------- tile algorithms and skipping

def png8_layer(tmp_path, rng, h, w, name, hole=False):
    """An 8-bit straight sRGB PNG read back as the renderer reads layers: an opaque interior (alpha 255),
    a soft rim, transparent outside; ``hole``: a transparent disc in the middle too."""
    from dyntex_cl.io.images import read_image

    write_image(tmp_path / name, _rim_layer(rng, h, w, hole, np.uint8), unassociated=True)
    return read_image(tmp_path / name)


def _rim_layer(rng, h, w, hole, dtype):
    """Straight sRGB codes of ``dtype``: random colour, an opaque interior, a soft rim, transparent outside
    (colour 0 there), and with ``hole`` a transparent disc in the middle."""
    top = np.iinfo(dtype).max
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    d = np.hypot((xx - w / 2) / (0.45 * w), (yy - h / 2) / (0.45 * h))
    alpha = np.clip((1.0 - d) * 4.0, 0.0, 1.0)
    if hole:
        alpha = np.where(d < 0.25, 0.0, alpha)
    img = np.zeros((h, w, 4), dtype)
    img[..., :3] = rng.integers(0, top + 1, (h, w, 3))
    img[..., 3] = np.round(alpha * top)
    img[img[..., 3] == 0] = 0
    return img


def png16_layer(tmp_path, rng, h, w, name, hole=False, channels=4):
    """A 16-bit straight sRGB PNG (``png8_layer``'s shape, 16-bit codes: every alpha level of a soft rim)
    read back as the renderer reads layers (``io.images.ImageTexels`` with its 16-bit codes)."""
    from dyntex_cl.io.images import read_image_texels

    img = _rim_layer(rng, h, w, hole, np.uint16)
    write_image(tmp_path / name, np.ascontiguousarray(img[..., :channels]), unassociated=True)
    read = read_image_texels(tmp_path / name)
    assert read.bits == 16
    return read


def overlapping_layers(rng, textures, W, H, nframes=3):
    """Deformed meshes of ``textures`` over the frame, each with a fold; (meshes, vertices (F, V, 2), layers
    for reference_raster of frame 0). Fine grids on some layers put more triangles in a tile than one flush
    of the "fragments" algorithm holds."""
    meshes, per_frame, layers = [], [[] for _ in range(nframes)], []
    for li, tex in enumerate(textures):
        h, w = tex.shape[:2]
        step = 2 if li % 3 == 0 else 6
        rest, tris = grid_mesh(0, 0, -(-w // step), -(-h // step), step)
        off = np.array([(W - w) / 2 + rng.integers(-3, 4), (H - h) / 2 + rng.integers(-3, 4)])
        meshes.append(plain_mesh(li, rest, tris))
        for f in range(nframes):
            v = rest + off + (rng.uniform(-1.2, 1.2, rest.shape) if f else 0.0)
            if f:
                v[5] = v[6] + (0.3, 0.2)                        # a fold
            v = v.astype(np.float32).astype(np.float64)
            per_frame[f].append(v)
            if f == 1:
                layers.append((np.asarray(tex, np.float64), v, rest, tris))
    verts = np.stack([np.concatenate(vs) for vs in per_frame])
    return meshes, verts, layers


def frames_of(rt, scene, textures, meshes, verts, **kwargs):
    ra = make_rasterizer(rt, scene, textures, meshes, **kwargs)
    return ra, run_stages(ra, upload(rt, verts), len(verts))[1]


@pytest.mark.parametrize("item_px", [None, 1, 4])
@pytest.mark.parametrize("texels", ["8-bit", "16-bit", "float"])
def test_tile_algorithms_give_bit_identical_frames(rt, tmp_path, item_px, texels):
    """"spans", "fragments" and "fragments" skipping transparent and hidden samples render the same frames,
    bit for bit, in both work layouts (item_px 1 is the GPU one) and within tolerance of reference_raster:
    ten overlapping deformed layers with opaque interiors and folds, more fragments and triangles per tile
    than one flush holds, partial tiles at the frame's edges."""
    W, H = 45, 37
    rng = np.random.default_rng(17)
    coded = None
    if texels == "8-bit":
        textures = [png8_layer(tmp_path, rng, 28 + 2 * i, 34 - i, f"l{i}.png", hole=i == 4) for i in range(10)]
    elif texels == "16-bit":
        coded = [png16_layer(tmp_path, rng, 28 + 2 * i, 34 - i, f"l{i}.png", hole=i == 4) for i in range(10)]
        textures = [r.texels for r in coded]
    else:
        textures = [blob_texture(rng, 28 + 2 * i, 34 - i) for i in range(10)]
    meshes, verts, layers = overlapping_layers(rng, textures, W, H)
    scene = make_scene(W, H, [(0, 0)] * len(textures), background=(0.1, 0.2, 0.3, 1.0))
    outs = {}
    for algo, skip, cells, compress, vcomp in (
            ("spans", False, True, True, True), ("fragments", False, False, True, True),
            ("fragments", False, True, True, True), ("fragments", False, True, False, True),
            ("fragments", True, True, True, True), ("fragments", False, True, True, False),
            ("fragments", True, True, True, False)):
        ra, outs[algo, skip, cells, compress, vcomp] = frames_of(
            rt, scene, textures, meshes, verts, item_px=item_px, tile_algo=algo, skip=skip, cells=cells,
            compress=compress, vcomp=vcomp, texture_precision="auto", coded=coded)
        assert ra.vcomp == (algo == "fragments" and vcomp and texels == "8-bit")
        assert ra.tile_algo == algo and ra.skip == (algo == "fragments" and skip and texels != "16-bit")
        assert ra.cells == (algo == "fragments" and cells and texels != "16-bit")
        assert ra._tile_defs["DT_ONLY8"] == int(texels == "8-bit")
        assert (ra.atlas.layer_texels[0] == "srgb8") == (texels == "8-bit")
        assert (ra.atlas.layer_texels[0] == "srgb16") == (texels == "16-bit" and rt.has_fp64)
    if texels == "16-bit":            # and the same bits as float4 texels of the reader's floats
        _, outs["float4"] = frames_of(rt, scene, textures, meshes, verts, item_px=item_px, texture_precision="float")
    base = outs["spans", False, True, True, True]
    for key, out in outs.items():
        assert np.array_equal(out.view(np.uint32), base.view(np.uint32)), f"{key} differs from spans"
    ref = reference_raster(W, H, scene.background, layers)
    err = np.abs(base[1] - ref).max()
    assert err < 2e-4, f"max error {err:.3g} against reference_raster"


def test_a_rasterizer_for_new_geometry_keeps_the_textures_and_gives_fresh_frames(rt, tmp_path):
    """``with_geometry`` (the preview's re-meshed layers): a rasterizer of new meshes and drawing list over
    the old one's textures, background and kernels (the same device objects, nothing uploaded or built
    again) renders the frames, bit for bit, of a rasterizer built afresh for the new geometry; textures
    of another size or work item are refused."""
    W, H = 31, 27
    rng = np.random.default_rng(5)
    textures = [png8_layer(tmp_path, rng, 20 + 2 * i, 24 - i, f"g{i}.png", hole=i == 1) for i in range(3)]
    textures[2] = blob_texture(rng, 22, 20)                # a float layer beside the 8-bit ones
    scene = make_scene(W, H, [(0, 0)] * len(textures), background=(0.1, 0.2, 0.3, 1.0))
    meshes, _, _ = overlapping_layers(rng, textures, W, H)
    old = make_rasterizer(rt, scene, textures, meshes)
    old.render(upload(rt, np.zeros((1, old.vertex_count, 2))), 1, "srgb8")   # builds a tile kernel
    new_meshes, per_frame = [], [[], []]
    for li, tex in enumerate(textures):                     # coarser grids: other triangles, other bins
        h, w = tex.shape[:2]
        rest, tris = grid_mesh(0, 0, -(-w // 5), -(-h // 5), 5)
        new_meshes.append(plain_mesh(li, rest, tris))
        for f in range(2):
            per_frame[f].append(rest + (W - w) / 2 + (rng.uniform(-1.5, 1.5, rest.shape) if f else 0.0))
    verts = upload(rt, np.stack([np.concatenate(v) for v in per_frame]))
    fresh = make_rasterizer(rt, scene, textures, new_meshes)
    reused = old.with_geometry(fresh.atlas, new_meshes)
    assert reused.textures is old.textures and reused.tex_dev is old.tex_dev and reused.k_setup is old.k_setup
    assert reused.tile_kernel("srgb8") is old.tile_kernel("srgb8")
    assert reused.tri_count == fresh.tri_count != old.tri_count
    for encoding in ("float", "srgb8"):
        a, b = fresh.render(verts, 2, encoding), reused.render(verts, 2, encoding)
        assert np.array_equal(a.view(np.uint8), b.view(np.uint8)), encoding
    with pytest.raises(ValueError, match="textures are for 31x27"):
        Rasterizer(rt, (W + 1, H), fresh.atlas, new_meshes, textures=old.textures)
    other_px = 1 if old.item_w != 1 else 2
    with pytest.raises(ValueError, match="work items"):
        Rasterizer(rt, scene, fresh.atlas, new_meshes, textures=old.textures, item_px=other_px)


def test_window_cells_drop_only_zero_samples(rt, tmp_path):
    """support_cells clears the cells of a window whose samples are all zero (here: layers with a hole
    and soft rims, so some cells are clear), and the fragments dropped there change no pixel, with the
    compress-store path and the portable one; the kernel reads the cells: clearing them all blanks
    the layers, so the comparison above could fail."""
    W, H = 40, 34
    rng = np.random.default_rng(29)
    textures = [png8_layer(tmp_path, rng, 30 + 2 * i, 30 - i, f"c{i}.png", hole=True) for i in range(4)]
    meshes, verts, _ = overlapping_layers(rng, textures, W, H, nframes=2)
    scene = make_scene(W, H, [(0, 0)] * len(textures), background=(0.1, 0.2, 0.3, 1.0))
    _, spans = frames_of(rt, scene, textures, meshes, verts, tile_algo="spans")
    ra, frags = frames_of(rt, scene, textures, meshes, verts, tile_algo="fragments")
    assert ra.cells
    bits = ra.atlas.tri_cells[:, 0].astype(np.uint64) | (ra.atlas.tri_cells[:, 1].astype(np.uint64) << np.uint64(32))
    assert (bits != np.uint64(2**64 - 1)).any(), "no clear cell: the test would not exercise them"
    assert np.array_equal(frags.view(np.uint32), spans.view(np.uint32))
    for compress in (True, False):
        ra.use_tile_algo("fragments", cells=True, compress=compress)
        cleared = dataclasses.replace(ra.atlas, tri_cells=ra.atlas.tri_cells * np.array([0, 0, 1, 1], np.uint32))
        ra2 = Rasterizer(rt, scene, cleared, meshes, load_background(scene), tile_algo="fragments",
                         compress=compress)
        blank = run_stages(ra2, upload(rt, verts), len(verts))[1]
        background = np.broadcast_to(np.float32(ra2.bg_colour), blank.shape)
        assert np.array_equal(blank, background)


def test_huge_triangles_give_the_same_frames(rt, tmp_path):
    """Triangles blown up 400x about the frame's centre (edge values far past 32 bits inside the frame,
    so "fragments" tests their edges in long lanes) render the same frames by "spans" and "fragments",
    with cells and without."""
    W, H = 40, 34
    rng = np.random.default_rng(37)
    textures = [png8_layer(tmp_path, rng, 30, 28, "h.png", hole=True), blob_texture(rng, 26, 30)]
    meshes, verts, _ = overlapping_layers(rng, textures, W, H, nframes=2)
    centre = np.array([W / 2, H / 2], np.float32)
    verts = (centre + (verts - centre) * 400.0).astype(np.float32)
    scene = make_scene(W, H, [(0, 0)] * len(textures), background=(0.1, 0.2, 0.3, 1.0))
    _, spans = frames_of(rt, scene, textures, meshes, verts, tile_algo="spans")
    assert not np.array_equal(spans, np.broadcast_to(np.float32([0.1, 0.2, 0.3, 1.0]), spans.shape))
    for cells in (True, False):
        ra, frags = frames_of(rt, scene, textures, meshes, verts, tile_algo="fragments", cells=cells)
        assert ra.cells == cells
        assert np.array_equal(frags.view(np.uint32), spans.view(np.uint32))


def test_support_cells_are_conservative():
    """Every rest position the kernel would put in a clear cell (its float32 cell index, emulated here)
    has four transparent taps; and cells are clear where the window holds no visible texel."""
    from dyntex_cl.raster.atlas import CELLS, support_cells

    rng = np.random.default_rng(31)
    h, w = 60, 70
    mask = np.zeros((h, w), bool)
    for _ in range(6):                                       # thin diagonal strokes: mostly empty boxes
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        d = rng.uniform(-1, 1, 2)
        for t in np.linspace(0, 25, 200):
            xi, yi = int(x + d[0] * t), int(y + d[1] * t)
            if 0 <= xi < w and 0 <= yi < h:
                mask[yi, xi] = True
    vy, vx = np.nonzero(mask)
    pick = rng.integers(0, len(vx), 300)                   # windows about visible texels, and at the edges
    size = rng.uniform(0.3, 14, (300, 2))
    lo = np.column_stack([vx[pick], vy[pick]]) + 0.5 - size * rng.uniform(0, 1, (300, 2))
    lo[:40] = rng.uniform(-3, 3, (40, 2))
    window = np.column_stack([lo, lo + size]).astype(np.float32)
    cells, scale = support_cells(window, mask)
    assert cells.dtype == np.uint64 and scale.dtype == np.float32
    padded = np.zeros((h + 4, w + 4), bool)                 # two transparent texels around the layer
    padded[2:-2, 2:-2] = mask
    clear = 0
    for t in range(len(window)):
        wx0, wy0, wx1, wy1 = window[t]
        u = np.column_stack([rng.uniform(wx0, wx1, 6000), rng.uniform(wy0, wy1, 6000)]).astype(np.float32)
        # The kernel: clamp((int)((u - w0) * scale), 0, CELLS - 1) in float32.
        cx = np.clip(((u[:, 0] - wx0) * scale[t, 0]).astype(np.int64), 0, CELLS - 1)
        cy = np.clip(((u[:, 1] - wy0) * scale[t, 1]).astype(np.int64), 0, CELLS - 1)
        on = (cells[t] >> (cy * CELLS + cx).astype(np.uint64)) & np.uint64(1)
        tx = np.clip(np.floor(u[:, 0].astype(np.float64) - 0.5).astype(np.int64), -2, w) + 2   # taps tx, tx + 1
        ty = np.clip(np.floor(u[:, 1].astype(np.float64) - 0.5).astype(np.int64), -2, h) + 2
        taps = padded[ty, tx] | padded[ty, tx + 1] | padded[ty + 1, tx] | padded[ty + 1, tx + 1]
        assert not (taps & (on == 0)).any(), f"triangle {t}: a clear cell holds a visible tap"
        clear += int((on == 0).sum())
        x0, y0 = max(int(np.floor(wx0 - 0.5)), 0), max(int(np.floor(wy0 - 0.5)), 0)
        x1, y1 = int(np.floor(wx1 - 0.5)) + 2, int(np.floor(wy1 - 0.5)) + 2
        if not mask[y0:y1, x0:x1].any():
            assert cells[t] == 0
    assert clear > 10000, "the windows should have clear cells"


@pytest.mark.parametrize("vcomp", [True, False])
def test_skipping_behind_an_opaque_front_layer_is_exact(rt, tmp_path, vcomp):
    """Behind an opaque front layer the skipping tile stage really skips (its counting build finds the
    hidden and the all-zero fragments it drops: fragment_counts) and its frames are those of the full
    walk, bit for bit: "fragments" without skipping and "spans". Six deformed 8-bit layers with holes and
    soft rims, the last one larger, opaque over most of the frame (only its rim lets anything show)."""
    from dyntex_cl.raster.rasterizer import fragment_counts

    W, H = 70, 50
    rng = np.random.default_rng(29)
    textures = [png8_layer(tmp_path, rng, 30 + 2 * i, 40 - i, f"l{i}.png", hole=i % 2 == 1) for i in range(5)]
    textures.append(png8_layer(tmp_path, rng, 46, 62, "front.png"))
    meshes, verts, _ = overlapping_layers(rng, textures, W, H, nframes=2)
    scene = make_scene(W, H, [(0, 0)] * len(textures), background=(0.3, 0.2, 0.1, 1.0))
    _, spans = frames_of(rt, scene, textures, meshes, verts, tile_algo="spans")
    _, full = frames_of(rt, scene, textures, meshes, verts, tile_algo="fragments", skip=False, vcomp=vcomp)
    ra = make_rasterizer(rt, scene, textures, meshes, tile_algo="fragments", skip=True, vcomp=vcomp)
    assert ra.skip and ra.vcomp == vcomp
    batch, skipped = run_stages(ra, upload(rt, verts), len(verts))
    for out in (full, skipped):
        assert np.array_equal(out.view(np.uint32), spans.view(np.uint32))
    counts = fragment_counts(ra, batch, len(verts))
    assert (counts["hidden"] > 0.2 * counts["fragments"]).all(), counts      # behind the front layer
    assert (counts["zero"] > 0).all() and (counts["fragments"] > counts["hidden"] + counts["zero"]).all()
    assert (counts["box_pixels"] >= counts["fragments"]).all() and (counts["triangles"] > 0).all()


def test_skip_and_vcomp_default_to_on_for_pocl_only(rt, tmp_path):
    """skip and vcomp None (the defaults) mean auto_on: on PoCL, off elsewhere; the 8-bit demo-like
    scene then gets them exactly where auto_on says (skipping being exact there)."""
    from types import SimpleNamespace

    from dyntex_cl.raster.rasterizer import auto_on

    def fake(name):
        return SimpleNamespace(platform=SimpleNamespace(name=name))

    assert auto_on(fake("Portable Computing Language")) and not auto_on(fake("Intel(R) OpenCL"))
    assert not auto_on(SimpleNamespace())
    W, H = 30, 26
    rng = np.random.default_rng(31)
    textures = [png8_layer(tmp_path, rng, 24, 26, "a.png")]
    meshes, _, _ = overlapping_layers(rng, textures, W, H, nframes=1)
    ra = make_rasterizer(rt, make_scene(W, H, [(0, 0)], background=(0.1, 0.2, 0.3, 1.0)), textures, meshes,
                         tile_algo="fragments")
    assert ra.skip == ra.vcomp == auto_on(rt)
    ra.use_tile_algo("fragments", skip=False, vcomp=False)
    assert not ra.skip and not ra.vcomp


def test_skipping_only_where_it_is_exact(rt, tmp_path, monkeypatch):
    """A -0 in the background (or a NaN, a negative or an alpha above 1 in a texel) turns skipping off
    (asked for: it is off by default),
    and the frames stay those of "spans" bit for bit; forced on there anyway, a dropped transparent
    sample would leave the -0 where "over" makes it +0: the check is what keeps frames exact."""
    from dyntex_cl.raster import occlusion, rasterizer

    W, H = 30, 26
    rng = np.random.default_rng(23)
    textures = [png8_layer(tmp_path, rng, 24, 26, "a.png", hole=True)]
    meshes, verts, _ = overlapping_layers(rng, textures, W, H, nframes=2)
    neg0 = make_scene(W, H, [(0, 0)], background=(-0.0, 0.2, 0.3, 1.0))
    ra, spans = frames_of(rt, neg0, textures, meshes, verts, tile_algo="spans")
    ra, frags = frames_of(rt, neg0, textures, meshes, verts, tile_algo="fragments", skip=True)
    assert not ra.skip
    assert np.array_equal(frags.view(np.uint32), spans.view(np.uint32))
    monkeypatch.setattr(rasterizer, "skip_is_exact", lambda *a, **k: True)
    ra, forced = frames_of(rt, neg0, textures, meshes, verts, tile_algo="fragments", skip=True)
    assert ra.skip and not np.array_equal(forced.view(np.uint32), spans.view(np.uint32))
    assert np.array_equal(forced, spans)                           # equal as numbers: only the sign of 0
    monkeypatch.undo()
    atlas = ra.atlas
    ok = dict(bg_colour=np.array([0.0, 0.2, 0.3, 1.0], np.float32), bg_image=None, tri_count=ra.tri_count)
    assert occlusion.skip_is_exact(atlas, **ok)
    assert not occlusion.skip_is_exact(atlas, **{**ok, "bg_colour": np.array([np.nan, 0, 0, 1], np.float32)})
    assert not occlusion.skip_is_exact(atlas, **{**ok, "bg_image": np.full((H, W, 4), -0.0, np.float32)})
    fl = make_rasterizer(rt, make_scene(W, H, [(0, 0)]), [blob_texture(rng, 20, 20)],
                         [plain_mesh(0, *grid_mesh(0, 0, 4, 4, 5))]).atlas
    assert occlusion.skip_is_exact(fl, **ok)
    for bad in (np.nan, -0.5, -0.0):
        tex = fl.texels.copy()
        tex[3, 0] = bad
        assert not occlusion.skip_is_exact(TextureAtlas(**{**fl.__dict__, "texels": tex}), **ok), bad
    tex = fl.texels.copy()
    tex[3, 3] = 1.5
    assert not occlusion.skip_is_exact(TextureAtlas(**{**fl.__dict__, "texels": tex}), **ok)


def test_tap_classes_against_the_four_taps(tmp_path):
    """Two bits per possible i00: 1 when the 2x2 texels from it are all zero (decoded), 2 when all have
    alpha 1, else 0; positions a sample never starts at (last row and column of a crop) 0."""
    from dyntex_cl.raster.occlusion import OPAQUE, ZERO, tap_classes

    rng = np.random.default_rng(29)
    textures = [png8_layer(tmp_path, rng, 19, 23, "p.png", hole=True), blob_texture(rng, 17, 15),
                png8_layer(tmp_path, rng, 9, 12, "q.png")]
    meshes = [plain_mesh(i, *grid_mesh(0, 0, 3, 3, 6)) for i in range(3)]
    scene = make_scene(40, 40, [(0, 0)] * 3)
    atlas = build_atlas(scene, textures, meshes)
    class8, classf = tap_classes(atlas)
    lut = atlas.lut8

    def decoded8(i):
        t = atlas.texels8[i].astype(np.int64)
        return np.array([lut[(t[3] << 8) + t[0]], lut[(t[3] << 8) + t[1]], lut[(t[3] << 8) + t[2]],
                         lut[LUT8_ALPHA + t[3]]])

    seen = {ZERO: 0, OPAQUE: 0}
    for info in atlas.tex_info:
        base, w, h, is8 = int(info[0]), int(info[3]), int(info[4]), int(info[5])
        packed = class8 if is8 else classf
        for y in range(h):
            for x in range(w):
                i = base + y * w + x
                got = (int(packed[i >> 2]) >> (2 * (i & 3))) & 3
                want = 0
                if x <= w - 2 and y <= h - 2:
                    taps = [i, i + 1, i + w, i + w + 1]
                    vals = np.array([decoded8(j) if is8 else atlas.texels[j].astype(np.float64) for j in taps])
                    want = ZERO if (vals == 0).all() else OPAQUE if (vals[:, 3] == 1).all() else 0
                assert got == want, (base, x, y)
                seen[want] = seen.get(want, 0) + 1
    assert seen[ZERO] and seen[OPAQUE]


def test_tile_algo_is_chosen_by_argument_environment_or_device(rt, monkeypatch):
    from dyntex_cl.raster.rasterizer import TILE_ALGO_ENV

    scene = make_scene(20, 20, [(0, 0)])
    args = (rt, scene, [np.ones((8, 8, 4), np.float32)], [plain_mesh(0, *grid_mesh(0, 0, 2, 2, 4))])
    monkeypatch.delenv(TILE_ALGO_ENV, raising=False)
    assert make_rasterizer(*args).tile_algo == ("fragments" if rt.is_cpu else "spans")
    monkeypatch.setenv(TILE_ALGO_ENV, "spans")
    assert make_rasterizer(*args).tile_algo == "spans"
    assert make_rasterizer(*args, tile_algo="fragments").tile_algo == "fragments"
    with pytest.raises(ValueError, match="tile_algo"):
        make_rasterizer(*args, tile_algo="scanline")


def test_profile_raster_tile_algo_names():
    """bench/profile_raster.py's --tile-algos names map onto use_tile_algo (and a typo is refused)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("profile_raster", Path(__file__).parents[1] / "bench" / "profile_raster.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    calls = []

    class Fake:
        def use_tile_algo(self, name, skip=False, cells=True):
            calls.append((name, skip, cells))

    for algo in ("spans", "fragments", "fragments-skip", "fragments-nocells", "fragments-skip-nocells"):
        mod.use(Fake(), algo)
    assert calls == [("spans", False, True), ("fragments", False, True), ("fragments", True, True),
                     ("fragments", False, False), ("fragments", True, False)]
    with pytest.raises(SystemExit, match="nocell"):
        mod.use(Fake(), "fragments-nocell")
