"""The peer a CPU farm node would pick: the same meshes drawn by OpenGL on Mesa's llvmpipe, beside ours.

User scenario: rendering frames of the procedural demo (``dyntex demo``) on a CPU node, 1,000
skeletons at 1280x720 and 20,000 at 1920x1080. The meshes and their vertices per frame are the ones
``dyntex simulate --with-mesh`` exports (``mesh{i}_triangles``, ``mesh{i}_rest``, ``mesh{i}_vertices``),
the textures are the scene's layer images; the peer draws them through moderngl on a headless EGL
context on llvmpipe (multithreaded, LLVM JIT), each layer back to front with premultiplied "over"
blending (``ONE, ONE_MINUS_SRC_ALPHA``) onto the scene's background image, in two ways:

* ``llvmpipe 8-bit``: ``SRGB8_ALPHA8`` textures holding the premultiplied linear colour sRGB-encoded
  (the sampler decodes before filtering, so bilinear filtering is of premultiplied linear values,
  like ours) and an ``SRGB8_ALPHA8`` target with ``GL_FRAMEBUFFER_SRGB`` (blending in linear);
  the frame read back as 8-bit codes;
* ``llvmpipe 8-bit UNORM``: the common shortcut and llvmpipe's fastest path: ``RGBA8`` textures holding
  the 8-bit sRGB codes premultiplied by alpha in sRGB space, an ``RGBA8`` target, blending on the sRGB
  codes as if they were linear (so edges and semi-transparent layers come out darker than they are);
* ``llvmpipe half``: ``RGBA16F`` premultiplied linear textures and an ``RGBA16F`` target, the frame
  read back as half floats.

Per peer frame: the frame's vertices uploaded (one buffer for all layers), the background blitted
into the target, one indexed draw per layer with its texture, and the frame read back into host
memory (``fbo.read``, which waits for the draws: the work is really done). Ours: the project's
renderer (``Renderer.render(frames, encoding)``: dynamics, skinning, rasterizing, encoding on the
device and the frames copied to host arrays; no file encoding), in batches of
``Renderer.batch_size()`` frames. Both include the read back of every frame. Times are marginal
milliseconds per frame: the median over ``--repeats`` timed runs of ``--frames`` frames (ours) or
over the timed frames (peer), after a warm-up run that absorbs kernel builds and shader JIT.

Image quality: the 8-bit peer frame against ours (8-bit straight sRGB), max and mean absolute
difference in 8-bit codes over the RGBA of frame 0, and the half peer against ours in half floats
encoded to 8-bit the same way.

With ``--spans`` ours is also timed with the tile stage's older algorithm (``Rasterizer.use_tile_algo
("spans")``, the same frames bit for bit) in the same run, a column "ours 8-bit, spans ms": the A/B of
the fragment-list tile stage (tile.cl) against the walk it replaced.

    python bench/bench_peers.py [--cases 1000:1280x720,20000:1920x1080] [--frames 16] [--repeats 3] [--spans]

Needs ``moderngl`` (``pip install -e .[bench]``) and Mesa's EGL + llvmpipe
(``apt-get install libegl1 libgl1-mesa-dri``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# Mesa: software rendering on llvmpipe even where a GPU driver is present.
os.environ.setdefault("LIBGL_ALWAYS_SOFTWARE", "1")
os.environ.setdefault("GALLIUM_DRIVER", "llvmpipe")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

GL_SRGB8_ALPHA8 = 0x8C43
GL_FRAMEBUFFER_SRGB = 0x8DB9

VERTEX_SHADER = """
#version 330
uniform vec2 size;            // output pixels
in vec2 in_pos;               // output-frame pixels, y down
in vec2 in_uv;                // normalized layer texture coordinates
out vec2 uv;
void main() {
    uv = in_uv;
    // GL's window y goes up; map y = 0 to the first row fbo.read returns, so frames need no flip.
    gl_Position = vec4(2.0 * in_pos / size - 1.0, 0.0, 1.0);
}
"""

FRAGMENT_SHADER = """
#version 330
uniform sampler2D tex;        // premultiplied linear RGBA (sRGB-decoded by the sampler if 8-bit)
in vec2 uv;
out vec4 colour;
void main() { colour = texture(tex, uv); }
"""


def srgb_codes(linear: np.ndarray) -> np.ndarray:
    from dyntex_cl.io.images import linear_to_srgb

    return np.round(np.clip(linear_to_srgb(np.clip(linear, 0.0, 1.0)), 0, 1) * 255).astype(np.uint8)


def premultiplied_to_straight8(rgba: np.ndarray) -> np.ndarray:
    """Premultiplied linear float RGBA -> straight sRGB 8-bit RGBA (what ours writes for PNG/TIFF)."""
    rgba = np.asarray(rgba, np.float64)
    a = rgba[..., 3:4]
    straight = np.where(a > 0, rgba[..., :3] / np.where(a > 0, a, 1), 0.0)
    return np.concatenate([srgb_codes(straight), np.round(np.clip(a, 0, 1) * 255).astype(np.uint8)], axis=-1)


class Peer:
    """The meshes of one motion cache drawn with moderngl on one headless llvmpipe context."""

    def __init__(self, ctx, scene, textures, background, cache, precision: str):
        import moderngl

        self.ctx = ctx
        self.W, self.H = scene.width, scene.height
        self.precision = precision
        layers = len(scene.layers)
        self.prog = ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=FRAGMENT_SHADER)
        self.prog["size"].value = (float(self.W), float(self.H))
        self.prog["tex"].value = 0

        def texture(img):
            h, w = img.shape[:2]
            if precision == "8u":
                a = np.clip(img[..., 3:4].astype(np.float64), 0, 1)
                straight = np.where(a > 0, img[..., :3] / np.where(a > 0, a, 1), 0.0)
                from dyntex_cl.io.images import linear_to_srgb

                data = np.round(np.concatenate([np.clip(linear_to_srgb(straight), 0, 1) * a, a], -1) * 255)
                t = ctx.texture((w, h), 4, np.ascontiguousarray(data.astype(np.uint8)).tobytes(), dtype="f1")
            elif precision == "8":
                # Premultiplied linear, sRGB-encoded per channel; alpha is stored linearly by SRGB8_ALPHA8.
                data = np.concatenate([srgb_codes(img[..., :3]),
                                       np.round(np.clip(img[..., 3:4], 0, 1) * 255).astype(np.uint8)], axis=-1)
                t = ctx.texture((w, h), 4, np.ascontiguousarray(data).tobytes(), dtype="f1",
                                internal_format=GL_SRGB8_ALPHA8)
            else:
                t = ctx.texture((w, h), 4, np.ascontiguousarray(img, np.float16).tobytes(), dtype="f2")
            t.filter = (moderngl.LINEAR, moderngl.LINEAR)
            t.repeat_x = t.repeat_y = False
            return t

        self.textures = [texture(t) for t in textures]
        self.vertices = []                     # (F, V_i, 2) per layer, output pixels
        uv, index = [], []
        self.draws = []                        # (layer, first index, index count)
        base = 0
        first = 0
        for i in range(layers):
            tri = cache[f"mesh{i}_triangles"].astype(np.int64)
            rest = cache[f"mesh{i}_rest"].astype(np.float32)
            verts = cache[f"mesh{i}_vertices"].astype(np.float32)
            self.vertices.append(verts)
            if len(tri) == 0:
                continue
            h, w = textures[i].shape[:2]
            uv.append(rest / np.float32([w, h]))
            index.append((tri + base).astype(np.int32).ravel())
            self.draws.append((i, first, tri.size))
            first += tri.size
            base += len(rest)
        self.vertex_count = base
        self.triangles = first // 3
        self.frames = self.vertices[0].shape[0] if self.vertices else 0
        self.pos = np.ascontiguousarray(np.concatenate(
            [v for i, v in enumerate(self.vertices) if cache[f"mesh{i}_triangles"].size], axis=1))
        self.uv_buf = ctx.buffer(np.ascontiguousarray(np.concatenate(uv), np.float32).tobytes())
        self.pos_buf = ctx.buffer(reserve=8 * max(base, 1), dynamic=True)
        self.ibo = ctx.buffer(np.concatenate(index).tobytes())
        self.vao = ctx.vertex_array(self.prog, [(self.pos_buf, "2f", "in_pos"), (self.uv_buf, "2f", "in_uv")],
                                    index_buffer=self.ibo, index_element_size=4)
        if precision == "8u":
            make = lambda: ctx.texture((self.W, self.H), 4, dtype="f1")  # noqa: E731
            bg_data = premultiplied_to_straight8(background)       # opaque background: codes as they are
        elif precision == "8":
            make = lambda: ctx.texture((self.W, self.H), 4, dtype="f1", internal_format=GL_SRGB8_ALPHA8)  # noqa: E731
            bg_data = np.concatenate([srgb_codes(background[..., :3]),
                                      np.round(np.clip(background[..., 3:4], 0, 1) * 255).astype(np.uint8)], -1)
        else:
            make = lambda: ctx.texture((self.W, self.H), 4, dtype="f2")  # noqa: E731
            bg_data = background.astype(np.float16)
        self.target = make()
        self.fbo = ctx.framebuffer(color_attachments=[self.target])
        self.bg_tex = make()
        self.bg_tex.write(np.ascontiguousarray(bg_data).tobytes())
        self.bg_fbo = ctx.framebuffer(color_attachments=[self.bg_tex])

    def draw(self, f: int) -> np.ndarray:
        """Frame ``f``: upload vertices, background, the layers back to front, read back."""
        import moderngl

        ctx = self.ctx
        self.pos_buf.write(np.ascontiguousarray(self.pos[f]).tobytes())
        ctx.copy_framebuffer(self.fbo, self.bg_fbo)
        self.fbo.use()
        ctx.viewport = (0, 0, self.W, self.H)
        ctx.enable(moderngl.BLEND)
        ctx.blend_func = moderngl.ONE, moderngl.ONE_MINUS_SRC_ALPHA
        if self.precision == "8":
            ctx.enable_direct(GL_FRAMEBUFFER_SRGB)      # blend in linear, store sRGB codes
        for layer, first, count in self.draws:
            self.textures[layer].use(0)
            self.vao.render(moderngl.TRIANGLES, vertices=count, first=first)
        if self.precision in ("8", "8u"):
            raw = self.fbo.read(components=4, dtype="f1")
            if self.precision == "8":
                ctx.disable_direct(GL_FRAMEBUFFER_SRGB)
            return np.frombuffer(raw, np.uint8).reshape(self.H, self.W, 4)
        raw = self.fbo.read(components=4, dtype="f2")
        return np.frombuffer(raw, np.float16).reshape(self.H, self.W, 4)

    def release(self):
        for obj in (*self.textures, self.uv_buf, self.pos_buf, self.ibo, self.vao, self.prog, self.fbo,
                    self.target, self.bg_fbo, self.bg_tex):
            obj.release()

    def time(self, frames: int):
        self.draw(0)                                        # warm-up: shader JIT
        runs = []
        for k in range(frames):
            t0 = time.perf_counter()
            self.draw((k + 1) % self.frames)
            runs.append(time.perf_counter() - t0)
        return statistics.median(runs)


def peer_frame_to_straight8(frame: np.ndarray, precision: str) -> np.ndarray:
    if precision == "8u":           # premultiplied sRGB codes: divide by alpha in code space
        a = frame[..., 3:4] / 255.0
        rgb = np.where(a > 0, frame[..., :3] / np.where(a > 0, a, 1), 0.0)
        return np.concatenate([np.round(np.clip(rgb, 0, 255)), frame[..., 3:4]], -1).astype(np.uint8)
    if precision == "8":
        from dyntex_cl.io.images import srgb_to_linear

        rgb = srgb_to_linear(frame[..., :3] / 255.0)
        lin = np.concatenate([rgb, frame[..., 3:4] / 255.0], axis=-1)
        if (frame[..., 3] == 255).all():                # opaque: the codes are ours already
            return frame.copy()
        return premultiplied_to_straight8(lin)
    return premultiplied_to_straight8(frame.astype(np.float64))


def time_ours(renderer, frames: np.ndarray, encoding: str, repeats: int):
    batch = renderer.batch_size()
    runs = []
    out = None
    for r in range(repeats + 1):                    # run 0 is the warm-up (kernel builds)
        t0 = time.perf_counter()
        for i in range(0, len(frames), batch):
            res = renderer.render(frames[i:i + batch], encoding)
            if out is None:
                out = np.asarray(res[0]).copy()
        if r:
            runs.append((time.perf_counter() - t0) / len(frames))
    return statistics.median(runs), out


def peer_textures(scene, scene_path: Path, tmp: Path, nframes: int) -> tuple:
    """What a :class:`Peer` of ``scene`` draws from: (layer textures, background, motion cache of
    ``nframes`` frames with meshes from ``dyntex simulate --with-mesh``)."""
    from dyntex_cl.io.layered import load_background, read_layer

    cache_path = tmp / f"motion-{os.getpid()}-{len(scene.layers)}-{scene.width}x{scene.height}.npz"
    subprocess.run([sys.executable, "-m", "dyntex_cl", "simulate", str(scene_path), "-o", str(cache_path),
                    "--with-mesh", "--frames", f"0-{nframes - 1}", "--quiet"], check=True)
    textures = [read_layer(layer.image, layer.subimage) for layer in scene.layers]
    bg = load_background(scene)
    background = (np.broadcast_to(np.float32(scene.background), (scene.height, scene.width, 4)).copy()
                  if bg is None else bg.astype(np.float32))
    cache = dict(np.load(cache_path))
    os.unlink(cache_path)
    return textures, background, cache


def run_case(rt, ctx, tmp: Path, skeletons: int, size, nframes: int, repeats: int, spans: bool = False):
    from dyntex_cl import Renderer, load_scene

    folder = tmp / f"demo-{skeletons}"
    py = [sys.executable, "-m", "dyntex_cl"]
    subprocess.run(py + ["demo", str(folder), "--skeletons", str(skeletons), "--size", f"{size[0]}x{size[1]}"],
                   check=True, stdout=subprocess.DEVNULL)
    scene = load_scene(folder / "scene.toml")
    textures, background, cache = peer_textures(scene, folder / "scene.toml", tmp, nframes)

    renderer = Renderer(rt, scene)
    frames = np.arange(nframes)
    ours8, frame8 = time_ours(renderer, frames, "srgb8", repeats)
    oursh, frameh = time_ours(renderer, frames, "half", repeats)
    row = dict(case=f"{skeletons:,} skeletons, {size[0]}x{size[1]}", ours8=ours8, oursh=oursh)
    if spans:
        algo = renderer.raster.tile_algo
        renderer.raster.use_tile_algo("spans")
        row["ours8_spans"], frame_spans = time_ours(renderer, frames, "srgb8", repeats)
        renderer.raster.use_tile_algo(algo)
        assert np.array_equal(np.asarray(frame_spans), np.asarray(frame8)), "tile algorithms disagree"
    ours_codes = np.asarray(frame8)
    for precision in ("8", "8u", "half"):
        peer = Peer(ctx, scene, textures, background, cache, precision)
        t = peer.time(nframes)
        codes = peer_frame_to_straight8(peer.draw(0), precision)
        d = np.abs(codes.astype(np.int16) - ours_codes.astype(np.int16))
        row[f"peer{precision}"] = t
        row[f"dmax{precision}"] = int(d.max())
        row[f"dmean{precision}"] = float(d.mean())
        row["triangles"] = peer.triangles
        peer.release()
    oh = premultiplied_to_straight8(np.asarray(frameh, np.float64))
    row["dmax_ours_half"] = int(np.abs(oh.astype(np.int16) - ours_codes.astype(np.int16)).max())
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="1000:1280x720,20000:1920x1080", help="SKELETONS:WxH,...")
    ap.add_argument("--frames", type=int, default=16, help="frames per timed run (ours) / timed frames (peer)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of ours")
    ap.add_argument("--device", default=None, help="OpenCL device of ours, as dyntex's --device (default: "
                    "dyntex's choice; 'dyntex devices' lists them)")
    ap.add_argument("--spans", action="store_true", help="also time ours with the 'spans' tile algorithm")
    args = ap.parse_args()

    import moderngl

    from dyntex_cl import Runtime

    ctx = moderngl.create_context(standalone=True, backend="egl")
    renderer = ctx.info["GL_RENDERER"]
    rt = Runtime.get(args.device)
    print(f"ours: {rt.description}, {rt.implementation}")
    print(f"peer: moderngl {moderngl.__version__}, GL_RENDERER {renderer}, GL_VERSION {ctx.info['GL_VERSION']}")
    if "llvmpipe" not in renderer:
        print(f"warning: the GL renderer is {renderer!r}, not llvmpipe", file=sys.stderr)
    tmp = Path(tempfile.mkdtemp(prefix="dyntex-bench-peers-"))
    rows = []
    try:
        for spec in args.cases.split(","):
            n, wh = spec.split(":")
            size = tuple(int(v) for v in wh.split("x"))
            rows.append(run_case(rt, ctx, tmp, int(n), size, args.frames, args.repeats, args.spans))
            r = rows[-1]
            print(f"  {r['case']}: ours 8-bit {r['ours8'] * 1e3:.1f} ms, ours half {r['oursh'] * 1e3:.1f} ms, "
                  f"llvmpipe 8-bit {r['peer8'] * 1e3:.1f} ms, 8-bit UNORM {r['peer8u'] * 1e3:.1f} ms, half {r['peerhalf'] * 1e3:.1f} ms", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.spans:
        print("\nours 8-bit with the tile stage's 'spans' algorithm, same run:")
        for r in rows:
            print(f"  {r['case']}: spans {r['ours8_spans'] * 1e3:.1f} ms, fragments {r['ours8'] * 1e3:.1f} ms "
                  f"(x{r['ours8_spans'] / r['ours8']:.2f})")
        print()
    print(f"\nmarginal ms per frame, readback included in every column; ours: median of {args.repeats} runs of "
          f"{args.frames} frames; llvmpipe: median of {args.frames} frames; |d|: 8-bit codes vs ours 8-bit, frame 0")
    print("| case | ours on | triangles | ours 8-bit ms | ours half ms | llvmpipe 8-bit sRGB ms (/ ours 8-bit) "
          "| llvmpipe 8-bit UNORM ms (/ ours 8-bit) | llvmpipe half ms (/ ours half) "
          "| \\|d\\| max / mean: 8-bit sRGB | 8-bit UNORM | half |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['case']} | {rt.short_implementation} | {r['triangles'] / 1e3:.1f}k | {r['ours8'] * 1e3:.1f} | {r['oursh'] * 1e3:.1f} "
              f"| {r['peer8'] * 1e3:.1f} ({r['peer8'] / r['ours8']:.2f}x) "
              f"| {r['peer8u'] * 1e3:.1f} ({r['peer8u'] / r['ours8']:.2f}x) "
              f"| {r['peerhalf'] * 1e3:.1f} ({r['peerhalf'] / r['oursh']:.2f}x) "
              f"| {r['dmax8']} / {r['dmean8']:.3f} | {r['dmax8u']} / {r['dmean8u']:.3f} "
              f"| {r['dmaxhalf']} / {r['dmeanhalf']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
