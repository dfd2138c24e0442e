"""Texture morphing speed: per-frame rendering of the demo meadow, against three baselines.

User scenario: rendering the frames of a loop of the procedural demo (``dyntex demo``) at 1280x720,
with 100, 1,000 and 10,000 skeletons. Timed per frame: skinning the layer meshes to the frame's
skeleton poses, rasterizing every layer and encoding on the device, and copying the frame to a host
array; no file encoding (bench_batch.py times that). The poses are smooth length-preserving sways
(METHOD.md section 6's way of bending), already on the device as the dynamics would leave them, so the
dynamics' cost is not in the numbers.

Baselines, measured in the same run on the same meshes and vertices:

* ``opencv-warpAffine``: per triangle, ``cv2.warpAffine`` of its bounding box and a filled-triangle
  mask, written into the layer, layers composited "over" in NumPy (float32 premultiplied);
* ``skimage-PWA``: per layer, ``skimage.transform.PiecewiseAffineTransform`` from the deformed to the
  rest vertices and ``warp`` (bilinear) over the layer's bounding box, composited "over";
* ``bare-pass``: ``composite_bare`` (kernels/raster/tile.cl): every pixel samples every layer at its
  rest position and composites, then the same 8-bit resolve and copy to the host: no geometry at all,
  the floor of sample-and-composite on this device.

Each line: case, device, method, median milliseconds per frame over N timed runs after a warm-up run
(that absorbs the kernel builds), frames per second, and the ratio ``method time / dyntex time`` of
the same case (so > 1 means dyntex is faster); baselines also print the mean absolute difference of
their frame from dyntex's (linear premultiplied RGBA), to show they draw the same picture. Slow
baselines time ``--baseline-frames`` frames after a warm-up frame, or just that first frame when it took
longer than ``--slow-s``; scikit-image is skipped above ``--skimage-max`` skeletons (minutes a frame).

    python bench/bench_raster.py [--skeletons 100,1000,10000] [--size 1280x720] [--repeats 10]
                                 [--batch 8] [--baselines opencv,skimage,bare] [--baseline-frames 3]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def sway_poses(rig, nframes: int, seed: int = 1) -> np.ndarray:
    """(nframes, P, 2) float32 deformed polylines: each skeleton bends smoothly, segment j turning by
    theta * (j + 1/2) / n about its start (lengths kept), theta ~ 2 A / L times a per-skeleton phase."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, rig.count)
    theta_max = np.clip(2.0 * rig.amplitude_px / np.maximum(rig.length_px, 1.0), 0.0, 1.2)
    out = np.empty((nframes, rig.point_count, 2), np.float32)
    for f in range(nframes):
        theta = theta_max * np.sin(2 * np.pi * f / max(nframes, 1) + phase)
        pts = np.asarray(rig.rest_points, np.float64).copy()
        for s in range(rig.count):
            a, b = int(rig.offsets[s]), int(rig.offsets[s + 1])
            d = np.diff(rig.rest_points[a:b], axis=0)
            n = len(d)
            ang = theta[s] * (np.arange(n) + 0.5) / n
            c, si = np.cos(ang), np.sin(ang)
            rot = np.column_stack([c * d[:, 0] - si * d[:, 1], si * d[:, 0] + c * d[:, 1]])
            pts[a + 1:b] = pts[a] + np.cumsum(rot, axis=0)
        out[f] = pts
    return out


class Case:
    """One demo scene with every stage built and the poses on the device."""

    def __init__(self, rt, folder: Path, skeletons: int, size, frames: int):
        from dyntex_cl.demo.painter import write_demo
        from dyntex_cl.io.layered import load_background, read_layer
        from dyntex_cl.mesh.meshes import build_meshes
        from dyntex_cl.raster.atlas import build_atlas
        from dyntex_cl.raster.rasterizer import Rasterizer
        from dyntex_cl.scene.rig import build_rig
        from dyntex_cl.scene.parse import load_scene
        from dyntex_cl.mesh.skin import Skinner

        path = write_demo(folder / f"demo-{skeletons}", skeletons=skeletons, size=size, seed=1)
        self.scene = load_scene(path)
        self.rig = build_rig(self.scene)
        self.textures = [read_layer(layer.image, layer.subimage) for layer in self.scene.layers]
        t0 = time.perf_counter()
        self.meshes = build_meshes(self.scene, self.rig, self.textures)
        self.mesh_s = time.perf_counter() - t0
        self.skinner = Skinner(rt, self.rig, self.meshes)
        bg = load_background(self.scene)
        atlas = build_atlas(self.scene, self.textures, self.meshes, memory_bytes=rt.memory_bytes())
        self.raster = Rasterizer(rt, self.scene, atlas, self.meshes, bg)
        self.poses = sway_poses(self.rig, frames)
        self.vertices = self.skinner.vertices(self.poses).astype(np.float64)
        self._pose_bufs = {}
        self.background = (np.broadcast_to(np.float32(self.scene.background), (size[1], size[0], 4)).copy()
                           if bg is None else bg.astype(np.float32))
        self.triangles = sum(m.triangle_count for m in self.meshes)
        self.rt = rt

    def points_dev(self, f0, batch):
        """Device poses of frames f0 .. f0 + batch - 1, uploaded once (as the dynamics leaves them)."""
        from dyntex_cl.device.arrays import to_device

        key = (f0, batch)
        if key not in self._pose_bufs:
            self._pose_bufs[key] = to_device(self.rt, self.poses[f0:f0 + batch], np.float32)
        return self._pose_bufs[key]

    def layer_vertices(self, f, i):
        a, b = self.skinner.vertex_offsets[i], self.skinner.vertex_offsets[i + 1]
        return self.vertices[f, a:b]


def time_dyntex(case, encoding: str, batch: int, repeats: int):
    """Median seconds per frame of skin + raster + copy to host, batches of ``batch`` frames."""
    nframes = len(case.poses)
    runs = []
    for r in range(repeats + 1):                         # the first run is the warm-up
        t0 = time.perf_counter()
        for f0 in range(0, nframes - batch + 1, batch):
            vd = case.skinner.vertices_dev(case.points_dev(f0, batch))
            case.raster.render(vd, batch, encoding)
        if r:
            runs.append((time.perf_counter() - t0) / (nframes // batch * batch))
    return statistics.median(runs)


def time_bare(case, repeats: int):
    from dyntex_cl.device.arrays import empty

    ra = case.raster
    frame = empty(case.rt, (ra.height, ra.width, 4), np.float32)
    enc = empty(case.rt, (ra.width * ra.height, 4), np.uint8)
    runs = []
    for r in range(repeats + 1):
        t0 = time.perf_counter()
        ra.bare(frame)
        ra.encoder.encode(frame, ra.width * ra.height, "srgb8", enc)
        ra.download(enc, 1, "srgb8")
        if r:
            runs.append(time.perf_counter() - t0)
    ra.bare(frame)
    return statistics.median(runs), frame.get()


def render_opencv(case, f) -> np.ndarray:
    """Per-triangle cv2.warpAffine compositing of frame f (float32 premultiplied linear RGBA)."""
    import cv2

    H, W = case.scene.height, case.scene.width
    out = case.background.copy()
    for i, (mesh, tex) in enumerate(zip(case.meshes, case.textures)):
        if mesh.triangle_count == 0:
            continue
        verts = case.layer_vertices(f, i) - 0.5            # OpenCV: pixel centres at integers
        rest = mesh.rest.astype(np.float64) - 0.5
        layer = np.zeros((H, W, 4), np.float32)
        for tri in mesh.triangles:
            dst = verts[tri]
            x0, y0 = np.floor(dst.min(axis=0)).astype(int)
            x1, y1 = np.ceil(dst.max(axis=0)).astype(int) + 1
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
            if x0 >= x1 or y0 >= y1:
                continue
            M = cv2.getAffineTransform(rest[tri].astype(np.float32), (dst - (x0, y0)).astype(np.float32))
            warped = cv2.warpAffine(tex, M, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
            mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
            cv2.fillConvexPoly(mask, np.round((dst - (x0, y0)) * 256).astype(np.int32), 1, lineType=cv2.LINE_8,
                               shift=8)
            sel = mask.astype(bool)
            layer[y0:y1, x0:x1][sel] = warped.reshape(y1 - y0, x1 - x0, 4)[sel]
        out = layer + (1.0 - layer[..., 3:4]) * out
    return out


def render_skimage(case, f) -> np.ndarray:
    """Per-layer PiecewiseAffineTransform + warp of frame f over each layer's bounding box."""
    from skimage.transform import PiecewiseAffineTransform, warp

    H, W = case.scene.height, case.scene.width
    out = case.background.astype(np.float64)
    for i, (mesh, tex) in enumerate(zip(case.meshes, case.textures)):
        if mesh.triangle_count == 0:
            continue
        verts = case.layer_vertices(f, i) - 0.5
        rest = mesh.rest.astype(np.float64) - 0.5
        x0, y0 = np.maximum(np.floor(verts.min(axis=0)).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(verts.max(axis=0)).astype(int) + 1, (W, H))
        if x0 >= x1 or y0 >= y1:
            continue
        tform = PiecewiseAffineTransform.from_estimate(verts - (x0, y0), rest)
        if not tform:
            raise RuntimeError(f"layer {i}: {tform}")
        part = warp(tex, tform, output_shape=(y1 - y0, x1 - x0), order=1, mode="constant", cval=0.0,
                    preserve_range=True)
        layer = np.zeros((H, W, 4))
        layer[y0:y1, x0:x1] = part
        out = layer + (1.0 - layer[..., 3:4]) * out
    return out.astype(np.float32)


def time_baseline(render, case, nframes: int, slow_s: float):
    t0 = time.perf_counter()
    first = render(case, 0)
    first_s = time.perf_counter() - t0
    if first_s > slow_s:                                  # too slow to afford a warm-up or more frames
        return first_s, 1, first
    runs = []
    f = 1
    while len(runs) < nframes:
        t0 = time.perf_counter()
        render(case, f % len(case.poses))
        runs.append(time.perf_counter() - t0)
        f += 1
    return statistics.median(runs), len(runs), first


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skeletons", default="100,1000,10000")
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--repeats", type=int, default=10, help="timed runs of the dyntex and bare cases")
    ap.add_argument("--frames", type=int, default=16, help="frames per dyntex run")
    ap.add_argument("--batch", type=int, default=8, help="frames per launch")
    ap.add_argument("--baselines", default="opencv,skimage,bare")
    ap.add_argument("--baseline-frames", type=int, default=3)
    ap.add_argument("--slow-s", type=float, default=20.0)
    ap.add_argument("--skimage-max", type=int, default=1000,
                    help="skip scikit-image above this many skeletons (about 100 s a frame at 1,000)")
    ap.add_argument("--device", default=None, help="OpenCL device, as dyntex's --device (default: dyntex's "
                    "choice; 'dyntex devices' lists them)")
    args = ap.parse_args()

    from dyntex_cl.device.arrays import to_device
    from dyntex_cl.device.runtime import Runtime

    rt = Runtime.get(args.device)
    size = tuple(int(v) for v in args.size.split("x"))
    baselines = [b for b in args.baselines.split(",") if b]
    tmp = Path(tempfile.mkdtemp(prefix="dyntex-bench-raster-"))
    device = rt.short_implementation[:28]                  # the implementation column of the table
    print(f"device: {rt.description}, {rt.implementation}")
    print(f"{'case':28s} {'implementation':28s} {'method':18s} {'ms/frame':>10s} {'frames/s':>9s} {'N':>4s} "
          f"{'x dyntex':>9s} {'mean|d|':>9s}")
    try:
        for n in (int(v) for v in args.skeletons.split(",")):
            case = Case(rt, tmp, n, size, args.frames)
            label = f"{n} skel {size[0]}x{size[1]}"
            t8 = time_dyntex(case, "srgb8", args.batch, args.repeats)
            tf = time_dyntex(case, "float", args.batch, args.repeats)
            reps = args.repeats * (args.frames // args.batch)
            print(f"{label:28s} {device:28s} {'dyntex 8-bit':18s} {t8 * 1e3:10.2f} {1 / t8:9.1f} {reps:4d} "
                  f"{1.0:9.2f} {'':>9s}")
            print(f"{label:28s} {device:28s} {'dyntex float':18s} {tf * 1e3:10.2f} {1 / tf:9.1f} {reps:4d} "
                  f"{tf / t8:9.2f} {'':>9s}")
            ref = case.raster.render(case.skinner.vertices_dev(case.points_dev(0, 1)), 1, "float")[0]
            for name in baselines:
                if name == "bare":
                    tb, bare = time_bare(case, args.repeats)
                    rest_v = to_device(rt, case.raster.rest_vertices()[None], np.float32)
                    rest_ref = case.raster.render(rest_v, 1, "float")[0]
                    diff = float(np.abs(bare - rest_ref).mean())
                    print(f"{label:28s} {device:28s} {'bare-pass':18s} {tb * 1e3:10.2f} {1 / tb:9.1f} "
                          f"{args.repeats:4d} {tb / t8:9.2f} {diff:9.2e}")
                    continue
                if name == "skimage" and n > args.skimage_max:
                    print(f"{label:28s} {device:28s} {'skimage-PWA':18s} {'skipped':>10s} "
                          f"(--skimage-max {args.skimage_max})")
                    continue
                render = {"opencv": render_opencv, "skimage": render_skimage}[name]
                tb, count, frame0 = time_baseline(render, case, args.baseline_frames, args.slow_s)
                diff = float(np.abs(frame0 - ref).mean())
                method = {"opencv": "opencv-warpAffine", "skimage": "skimage-PWA"}[name]
                print(f"{label:28s} {device:28s} {method:18s} {tb * 1e3:10.2f} {1 / tb:9.2f} {count:4d} "
                      f"{tb / t8:9.1f} {diff:9.2e}")
            print(f"{'':28s} ({case.triangles} triangles, {case.skinner.vertex_count} vertices, "
                  f"{len(case.scene.layers)} layers, meshes built in {case.mesh_s:.1f} s, "
                  f"{case.raster.atlas.texture_bytes / 2**20:.1f} MiB of {case.raster.atlas.precision} textures)", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
