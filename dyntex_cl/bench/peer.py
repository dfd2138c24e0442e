"""The llvmpipe peer of the benchmarks: the same meshes drawn by OpenGL on Mesa's llvmpipe.

Used by ``dyntex bench`` (its peer row, where ``moderngl`` is installed) and ``bench/bench_peers.py``
(which documents the peer's three paths). Each layer is drawn back to front with premultiplied "over"
blending (``ONE, ONE_MINUS_SRC_ALPHA``) onto the scene's background image on a headless EGL context;
per frame: the frame's vertices uploaded, the background blitted, one indexed draw per layer, the frame
read back into host memory (``fbo.read``, which waits for the draws).
"""

from __future__ import annotations

import os
import statistics
import time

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




def peer_inputs(renderer, frames: int) -> tuple:
    """(layer textures, background, mesh arrays of ``frames`` frames) of ``renderer``'s scene: what
    :class:`Peer` draws, the meshes ``dyntex simulate --with-mesh`` would export."""
    from ..io.layered import load_background, read_layer
    from ..mesh.meshes import mesh_arrays

    scene = renderer.scene
    textures = [read_layer(layer.image, layer.subimage) for layer in scene.layers]
    bg = load_background(scene)
    background = (np.broadcast_to(np.float32(scene.background), (scene.height, scene.width, 4)).copy()
                  if bg is None else bg.astype(np.float32))
    points = renderer.poser.points_dev(renderer.motion, np.arange(frames, dtype=np.int64))
    cache = mesh_arrays(renderer.meshes, renderer.skinner.vertices(points))
    return textures, background, cache


def create_context():
    """A headless moderngl context on llvmpipe, or None (with the reason) where there is none."""
    try:
        import moderngl
    except ImportError:
        return None, "moderngl is not installed (pip install moderngl)"
    try:
        ctx = moderngl.create_context(standalone=True, backend="egl")
    except Exception as exc:          # noqa: BLE001 - no EGL / no Mesa: the row is left out, with why
        return None, f"no EGL context: {exc}"
    return ctx, None
