"""The rasterizer: deformed layer meshes composited into frames (METHOD.md sections 7 and 8).

Stage order (docs/DESIGN.md): scene -> rig -> dynamics -> pose -> skin -> **raster** -> output.

The device work is a column of stages in the shape of cudaraster, one kernel
file each, beside this module:

1. ``setup.cl``  per triangle and frame: fixed-point edge functions with
   the top-left fill rule, pixel bounding box, inverse-affine map to the rest
   position in the layer texture;
2. ``bin.cl``    per triangle and frame: append to the bin of every screen
   tile its box touches (:mod:`.binner`: fixed capacity per tile, planned from the
   rest pose; an overflow is detected, the bins enlarged and the batch binned
   again: nothing is dropped);
3. ``tile.cl``   per tile and frame: sort the bin into drawing order
   (layer, then triangle), then for each covered pixel the bilinear sample of
   the layer texture composited "over" the pixels behind, and the pixel
   encoded for the output format as the tile is written. Two ways
   (``tile_algo``), the same frames bit for bit: ``"spans"``, pixel by pixel
   as each row's run is found (the GPU default), and ``"fragments"``, a
   private list of fragments built with vector instructions and then
   composited (the CPU default), optionally (``skip``) dropping the samples
   that :mod:`.occlusion` proves transparent or hidden;
4. ``resolve.cl``       the same encodings for a float frame already in memory (:mod:`.encode`).

The textures and the drawing list come prepared as a :class:`~.atlas.TextureAtlas`, the
background as pixels or a colour: the rasterizer reads no file. Every kernel takes the launch
constants as one ``dt_raster_params`` struct (:mod:`.params`). Frames are batched on the second
NDRange dimension of every stage, as many per launch as ``batch_bytes`` allows
(:meth:`Rasterizer.batch_frames_for`, which the pipeline asks too).

A rasterizer has two lifetimes: its :class:`RasterTextures` (the textures and background on the
device and the kernels they decide: per scene) and the rest (drawing list, bins, launches: per
geometry). :meth:`Rasterizer.with_geometry` makes one for new meshes over the same textures.

Examples
--------
>>> atlas = build_atlas(scene, textures, meshes, memory_bytes=rt.memory_bytes())   # doctest: +SKIP
>>> rast = Rasterizer(rt, scene, atlas, meshes, load_background(scene))            # doctest: +SKIP
>>> frames = rast.render(vertices, 4, "srgb8")               # doctest: +SKIP
>>> frames.shape, frames.dtype                               # doctest: +SKIP
((4, 720, 1280, 4), dtype('uint8'))
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..device.arrays import empty, to_device
from ..device.kernels import F32, I32, I64, U8, U16, U32, Buf, KernelArgs
from .binner import Binner
from .encode import DTYPES, Encoder, check_encoding
from .occlusion import skip_is_exact, tap_classes
from .params import OUTPUT_CODES, PARAMS_DTYPE, new_params, raster_defines

SETUP_TRIANGLES = KernelArgs("raster/setup.cl", "setup_triangles", P=PARAMS_DTYPE, vertices=F32, triangles=I32,
                             rest=F32, tri_edge=I32, tri_c=I64, tri_map=F32, tri_bbox=I32)
RASTER_TILES = KernelArgs(
    "raster/tile.cl", "raster_tiles", P=PARAMS_DTYPE, tri_edge=I32, tri_c=I64, tri_map=F32, tri_bbox=I32,
    tri_window=F32, bins=I32, bin_offset=I32, bin_count=I32, tex=Buf(), tex_info=I32, tex8=U8, lut8=F32, tex16=U16,
    lut16=Buf(), bg_image=F32, code_lut=U8, code_thr=F32, frames=Buf(), class8=U8, classf=U8, tri_cells=U32)
COMPOSITE_BARE = KernelArgs(
    "raster/tile.cl", "composite_bare", P=PARAMS_DTYPE, tex=Buf(), tex_info=I32, tex8=U8, lut8=F32, tex16=U16,
    lut16=Buf(), layer_offset=F32, bg_image=F32, frame=F32)

DEFAULT_BATCH_BYTES = 256 * 2**20
TILE_ALGOS = {"spans": 0, "fragments": 1}    # tile.cl DT_TILE_ALGO
TILE_ALGO_ENV = "DYNTEX_RASTER_TILE"       # overrides the default tile_algo (A/B timing)
FRAG_CAP = 2048                            # fragments one flush of "fragments" holds (per work item)
SLOT_CAP = 512                             # triangles one flush holds
MAX_BATCH_FRAMES = 16
# Device bytes per triangle and frame of a batch: the setup records of raster.h
# (tri_edge 32, tri_c 32, tri_map 32, tri_bbox 16) with room for their bins.
_TRI_RECORD_BYTES = 112


@dataclass
class RasterBatch:
    """Device arrays of one batch of frames (see ``raster.h`` for the layouts)."""

    frames: int                  # frames this batch holds room for
    tri_edge: object             # int32 (F, T, 8)
    tri_c: object                # int64 (F, T, 4)
    tri_map: object              # float32 (F, T, 8)
    tri_bbox: object             # int32 (F, T, 4)
    bin_count: object            # int32 (F, tiles)
    bins: object                 # int32 (F, bins_total)
    bins_total: int              # the binner's total the bins were sized for
    overflow: object             # int32 (1,)
    frame: object                # float32 (F, H, W, 4): room for the encoded pixels


def _frame_size(scene_or_size) -> tuple[int, int]:
    if hasattr(scene_or_size, "width"):
        return int(scene_or_size.width), int(scene_or_size.height)
    w, h = scene_or_size
    return int(w), int(h)


def _background(scene_or_size, background, width, height):
    """``(colour (4,) float32, image (H, W, 4) float32 or None)`` of the background handed over."""
    if background is None:
        bg = getattr(scene_or_size, "background", (0.0, 0.0, 0.0, 0.0))
        if isinstance(bg, Path):
            raise ValueError(f"the scene's background is the image {bg}: pass its pixels "
                             "(io.images.load_background); the rasterizer reads no file")
        background = bg
    arr = np.asarray(background, np.float32)
    if arr.shape == (4,):
        return arr, None
    if arr.shape != (height, width, 4):
        raise ValueError(f"background is {arr.shape}; expected a colour (4,) or pixels {(height, width, 4)}")
    return np.zeros(4, np.float32), arr


class RasterTextures:
    """The per-scene half of a :class:`Rasterizer`: what lives as long as the scene's textures.

    The atlas's texels and decode tables and the background on the device, and the kernels whose
    compile definitions they decide (the texels' kinds, a background image, the work item's size):
    ``encoder``, ``k_setup``, ``k_bare`` and the tile kernels built so far (:meth:`tile_kernel`).
    A rasterizer builds one; a rasterizer for new geometry of the same scene takes it
    (``Rasterizer(..., textures=old.textures)`` or :meth:`Rasterizer.with_geometry`), so nothing of
    it is uploaded or compiled again.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    atlas : raster.atlas.TextureAtlas
        Its textures are read (without 16-bit layers on a device without double precision).
    bg_colour : ndarray (4,) float32
    bg_image : ndarray (H, W, 4) float32 or None
    size : (width, height)
    item_px : int or None
        See :class:`Rasterizer`.
    """

    def __init__(self, runtime, atlas, bg_colour, bg_image, size, item_px=None):
        self.rt, self.atlas, self.size = runtime, atlas, (int(size[0]), int(size[1]))
        self.bg_colour, self.bg_image = bg_colour, bg_image
        self.tile_size = 1 << runtime.tunables.tile_log2
        rt = runtime
        # Every texel 8-bit: the tile stage's taps need no branch on the texel kind (raster.h DT_ONLY8).
        self.only8 = len(atlas.texels8) > 0 and len(atlas.texels) == 0 and len(atlas.texels16) == 0
        self.tex_dev = to_device(rt, atlas.texels)
        self.tex8_dev = to_device(rt, atlas.texels8, np.uint8)
        self.lut8_dev = to_device(rt, atlas.lut8, np.float32)
        self.tex16_dev = to_device(rt, atlas.texels16, np.uint16)
        self.lut16_dev = to_device(rt, atlas.lut16 if len(atlas.texels16) else np.zeros(1), np.float64
                                   if len(atlas.texels16) else np.float32)
        self.tex_info_dev = to_device(rt, atlas.tex_info, np.int32)
        self.bg_dev = to_device(rt, bg_image if bg_image is not None else np.zeros((0, 4)), np.float32)
        self._build_kernels(item_px)

    def _build_kernels(self, item_px):
        if item_px is None:
            item_px = self.tile_size if self.rt.is_cpu else 1
        if item_px < 1 or self.tile_size % item_px:
            raise ValueError(f"item_px {item_px} must divide the tile side {self.tile_size}")
        self.item_w = self.item_h = int(item_px)
        self.items_per_tile = (self.tile_size // self.item_w) * (self.tile_size // self.item_h)
        #: the compile definitions the textures' kinds decide (every raster kernel's)
        self.defines = raster_defines(DT_TEX_FLOAT=int(self.atlas.precision == "float"),
                                      DT_TEX16=int(len(self.atlas.texels16) > 0))
        self.encoder = Encoder(self.rt, **self.defines)
        self.k_setup = self.rt.kernel(SETUP_TRIANGLES, **self.defines)
        #: with the work item's size and the background's kind: the tile stage's
        self.item_defines = dict(DT_RASTER_ITEM_W=self.item_w, DT_RASTER_ITEM_H=self.item_h,
                                 DT_BG_IMAGE=int(self.bg_image is not None), **self.defines)
        self.k_bare = self.rt.kernel(COMPOSITE_BARE, DT_OUTPUT=OUTPUT_CODES["float"], DT_TILE_ALGO=0, DT_SKIP=0, DT_CELLS=0,
                                     DT_COMPRESS=0, **self.item_defines)
        self._tile_kernels = {}

    def with_item_px(self, item_px: int | None) -> "RasterTextures":
        """These textures (the same device buffers) with kernels for work items ``item_px`` square;
        itself when they are its own."""
        px = item_px if item_px is not None else (self.tile_size if self.rt.is_cpu else 1)
        if px == self.item_w:
            return self
        other = copy.copy(self)
        other._build_kernels(px)
        return other

    def check_serves(self, runtime, atlas, size, item_px=None) -> None:
        """ValueError unless these textures serve a rasterizer of ``atlas`` at ``size`` on ``runtime``."""
        px = item_px if item_px is not None else (self.tile_size if self.rt.is_cpu else 1)
        if runtime is not self.rt or tuple(size) != self.size or px != self.item_w:
            raise ValueError(f"these textures are for {self.size[0]}x{self.size[1]} with {self.item_w}-pixel "
                             f"work items on {self.rt.description}; asked for {size[0]}x{size[1]} with {px}")
        if atlas.layer_count != self.atlas.layer_count or len(atlas.tex_info) != len(self.atlas.tex_info):
            raise ValueError(f"these textures hold {self.atlas.layer_count} layers; the atlas has "
                             f"{atlas.layer_count}")

    def tile_kernel(self, encoding: str, tile_defines: dict):
        """``raster_tiles`` for ``encoding`` and the tile stage's ``tile_defines`` (built once, kept)."""
        key = (encoding, tuple(sorted(tile_defines.items())))
        knl = self._tile_kernels.get(key)
        if knl is None:
            knl = self.rt.kernel(RASTER_TILES, DT_OUTPUT=OUTPUT_CODES[encoding], **tile_defines)
            self._tile_kernels[key] = knl
        return knl


class Rasterizer:
    """Renders deformed layer meshes of one scene into frames on the device.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    scene_or_size : Scene or (width, height)
        The output size (and, for a scene, its background colour when ``background`` is None).
    atlas : raster.atlas.TextureAtlas
        Packed textures and the drawing list (:func:`~.atlas.build_atlas`).
    meshes : list of mesh.LayerMesh
        One per layer; their vertices, concatenated in layer order, are what :meth:`render` reads.
    background : ndarray (H, W, 4) or (4,), optional
        Premultiplied linear float32 pixels of the output size, or a colour. None: the scene's
        colour (a scene whose background is an image needs its pixels), or transparent for a size.
    batch_bytes : int, optional
        Device memory one batch of frames may use; sets the frames per launch.
    item_px : int, optional
        Side of the pixel block one work item of the tile stage owns (divides the tile side). By
        default the whole tile on a CPU (one item walks each triangle's box once; measured 2x
        faster on PoCL than a row per item and 6x faster than a pixel per item) and one pixel on
        a GPU.
    tile_algo : {"spans", "fragments"}, optional
        How the tile stage walks its triangles (``tile.cl``; the same frames bit for bit).
        By default ``$DYNTEX_RASTER_TILE`` if set, else "fragments" on a CPU and "spans" on a GPU.
    skip : bool, optional
        Let "fragments" drop transparent and hidden samples; only honoured where
        :func:`.occlusion.skip_is_exact` holds for the scene (``self.skip`` tells). None (the
        default): on PoCL, off elsewhere (:func:`auto_on`): on Intel's runtime the pass that finds
        them costs what it saves, and its tables cost start-up time (~0.3-0.8 s at 20,000 skeletons);
        on PoCL 3.1 it pays (docs/DESIGN.md).
    cells, compress, vcomp : bool, optional
        See :meth:`use_tile_algo`; ``cells`` and ``compress`` on by default, ``vcomp`` None: as
        ``skip`` (``self.cells`` and ``self.vcomp`` tell whether they are used).
    textures : RasterTextures, optional
        The per-scene half of another rasterizer of this scene (its ``textures``), whose device
        buffers and kernels this one takes: ``atlas`` then gives only the drawing list and the layer
        offsets (its texels are those of ``textures``), ``background`` is ignored and ``item_px``
        must be the same (:meth:`with_geometry`). None: built here from ``atlas`` and ``background``.
    """

    def __init__(self, runtime, scene_or_size, atlas, meshes, background=None, *,
                 batch_bytes: int = DEFAULT_BATCH_BYTES, item_px: int | None = None,
                 tile_algo: str | None = None, skip: bool | None = None, cells: bool = True,
                 compress: bool = True, vcomp: bool | None = None, textures: RasterTextures | None = None):
        self.rt = runtime
        self.queue = runtime.queue
        self.width, self.height = _frame_size(scene_or_size)
        if len(meshes) != atlas.layer_count:
            raise ValueError(f"need one mesh per layer: {atlas.layer_count} layers, {len(meshes)} meshes")
        self.tile_size = 1 << runtime.tunables.tile_log2
        if textures is None:
            # A device without double precision cannot decode 16-bit texels exactly: they become floats.
            textures = RasterTextures(runtime, atlas if runtime.has_fp64 else atlas.without_srgb16(),
                                      *_background(scene_or_size, background, self.width, self.height),
                                      (self.width, self.height), item_px)
            atlas = textures.atlas
        else:
            textures.check_serves(runtime, atlas, (self.width, self.height), item_px)
            # the new drawing list and layer offsets over the textures already on the device
            atlas = dataclasses.replace(textures.atlas, triangles=atlas.triangles, tri_window=atlas.tri_window,
                                        tri_cells=atlas.tri_cells, layer_offset=atlas.layer_offset)
        self.textures = textures
        self.atlas = atlas
        self.tiles_x = -(-self.width // self.tile_size)
        self.tiles_y = -(-self.height // self.tile_size)
        self.tile_count = self.tiles_x * self.tiles_y
        self.vertex_offsets = np.concatenate([[0], np.cumsum([len(m.rest) for m in meshes], dtype=np.int64)])
        self.vertex_count = int(self.vertex_offsets[-1])
        self.rest = np.ascontiguousarray(
            np.concatenate([m.rest for m in meshes]) if meshes else np.zeros((0, 2)), np.float32).reshape(-1, 2)
        self.triangles = self.atlas.triangles
        self.tri_count = len(self.triangles)
        self.bg_colour, self._bg_image = textures.bg_colour, textures.bg_image
        self._upload_geometry()
        self.use_tile_algo(tile_algo, skip, cells, compress, vcomp)
        self.binner = Binner(runtime, self.width, self.height, self.tile_size, self.rest_vertices(),
                             self.triangles, self._defs)
        self.frame_bytes = (self.tri_count * _TRI_RECORD_BYTES + self.width * self.height * 16
                            + self.binner.total * 4 * 2 + self.tile_count * 4)
        self.batch_frames = self.batch_frames_for(batch_bytes)
        self._batch: RasterBatch | None = None

    def with_geometry(self, atlas, meshes, **kwargs) -> "Rasterizer":
        """A rasterizer for new meshes and drawing list (``atlas``'s triangles, windows, cells and layer
        offsets) over this one's textures, background and kernels, which stay on the device
        (:class:`RasterTextures`); ``kwargs`` as the constructor's (the tile stage's choice; the
        default ones, not this rasterizer's). The frames are those of a rasterizer built afresh."""
        return Rasterizer(self.rt, (self.width, self.height), atlas, meshes, textures=self.textures, **kwargs)

    def _upload_geometry(self):
        """The drawing list, the rest positions and the layer offsets on the device; the textures'
        buffers and kernels are the :class:`RasterTextures`' (named here as the stages read them)."""
        rt, atlas = self.rt, self.atlas
        self.triangles_dev = to_device(rt, self.triangles, np.int32)
        self.tri_window_dev = to_device(rt, atlas.tri_window, np.float32)
        cells = np.asarray(atlas.tri_cells, np.uint32).reshape(-1, 4)
        self._has_cells = len(cells) == len(atlas.triangles) and len(cells) > 0
        self._drop_exact = None                  # occlusion.skip_is_exact, on first use_tile_algo
        self.tri_cells_dev = to_device(rt, cells if self._has_cells else np.zeros((1, 4)), np.uint32)
        self.rest_dev = to_device(rt, self.rest, np.float32)
        self.layer_offset_dev = to_device(rt, atlas.layer_offset, np.float32)
        self._take_textures()

    def _take_textures(self):
        tx = self.textures
        for name in ("only8", "tex_dev", "tex8_dev", "lut8_dev", "tex16_dev", "lut16_dev", "tex_info_dev", "bg_dev",
                     "item_w", "item_h", "items_per_tile", "encoder", "k_setup", "k_bare"):
            setattr(self, name, getattr(tx, name))
        self._defs, self._item_defs = tx.defines, tx.item_defines

    def use_item_px(self, item_px: int | None) -> None:
        """Make the tile stage's work items ``item_px`` pixels square (see the class; the same frames),
        with kernels of their own (:meth:`RasterTextures.with_item_px`: the textures stay shared);
        call :meth:`use_tile_algo` after it. Benchmarks switch with it to time each in one process."""
        self.textures = self.textures.with_item_px(item_px)
        self._take_textures()

    def use_tile_algo(self, tile_algo: str | None = None, skip: bool | None = None, cells: bool = True,
                      compress: bool = True, vcomp: bool | None = None) -> None:
        """Set how the tile stage walks its triangles (see the class; frames stay the same bit for bit).

        Sets ``tile_algo``, ``skip`` and ``cells`` (both True only where
        :func:`.occlusion.skip_is_exact` holds, for "fragments"), uploads the tap classes skipping
        reads; benchmarks switch with it to time each in one process. ``cells``: drop the samples of
        a triangle's empty window cells (:func:`.atlas.support_cells`). ``compress``: let the kernel
        use the CPU's compress-store instructions where the OpenCL compiler offers them (AVX-512 on
        PoCL); False takes the portable lane-by-lane path (tests compare the two). ``vcomp``: with
        "fragments" and only 8-bit layers, composite each chunk of fragments in two loops, the samples
        in one the compiler can vectorise, then "over" in order (``tile.cl`` DT_VCOMP; the same
        frames bit for bit; ``self.vcomp`` tells whether it is used). ``skip`` or ``vcomp`` None:
        :func:`auto_on` for this device (on PoCL, off elsewhere).
        """
        auto = auto_on(self.rt)
        skip = auto if skip is None else skip
        vcomp = auto if vcomp is None else vcomp
        self.tile_algo = _tile_algo(tile_algo, self.rt.is_cpu)
        frags = self.tile_algo == "fragments"
        if frags and self._drop_exact is None:       # the atlas and background are fixed: check once
            self._drop_exact = skip_is_exact(self.atlas, self.bg_colour, self._bg_image, self.tri_count)
        exact = frags and bool(self._drop_exact)
        self.skip = bool(skip) and exact
        # Dropping the samples of a triangle's empty window cells is exact where skipping is.
        self.cells = bool(cells) and exact and self._has_cells
        class8, classf = tap_classes(self.atlas) if self.skip else (np.zeros(0), np.zeros(0))
        self.class8_dev = to_device(self.rt, class8, np.uint8)
        self.classf_dev = to_device(self.rt, classf, np.uint8)
        little = bool(getattr(self.rt.device, "endian_little", 1))         # DT_VCOMP reads taps as uints
        self.vcomp = bool(vcomp) and frags and self.only8 and little
        self._tile_defs = dict(DT_TILE_ALGO=TILE_ALGOS[self.tile_algo], DT_SKIP=int(self.skip),
                               DT_CELLS=int(self.cells), DT_COMPRESS=int(bool(compress)),
                               DT_ONLY8=int(self.only8), DT_VCOMP=int(self.vcomp), **self._item_defs)
        if self.tile_algo == "fragments":
            small = self.item_w * self.item_h < 64                   # the GPU layout: little private memory
            self._tile_defs.update(DT_FRAG_CAP=64 if small else FRAG_CAP, DT_SLOT_CAP=64 if small else SLOT_CAP)
        self._k_tile = {}                       # encoding -> raster_tiles, built on first use

    def batch_frames_for(self, budget_bytes: int) -> int:
        """Frames per batch that fit ``budget_bytes`` of device memory (1 to 16): the one batch policy."""
        return int(max(1, min(MAX_BATCH_FRAMES, int(budget_bytes) // max(self.frame_bytes, 1))))

    def params(self, frame0: int = 0) -> np.ndarray:
        """The ``dt_raster_params`` of a launch whose first frame is ``frame0``."""
        return new_params(bg_colour=self.bg_colour, width=self.width, height=self.height, tiles_x=self.tiles_x,
                          tiles_y=self.tiles_y, tile_count=self.tile_count, tri_count=self.tri_count,
                          vertex_count=self.vertex_count, layer_count=self.atlas.layer_count,
                          bin_total=self.binner.total, frame0=frame0)

    def rest_vertices(self) -> np.ndarray:
        """Rest positions of all vertices in output-frame pixels, (V, 2) float32: the undeformed pose."""
        out = np.empty((self.vertex_count, 2), np.float32)
        for i in range(self.atlas.layer_count):
            a, b = self.vertex_offsets[i], self.vertex_offsets[i + 1]
            out[a:b] = self.rest[a:b].astype(np.float64) + self.atlas.layer_offset[i]
        return out

    # ------------------------------------------------------------------ stages

    def new_batch(self, frames: int) -> RasterBatch:
        """Allocate the device arrays of a batch of ``frames`` frames."""
        rt, F, T = self.rt, int(frames), self.tri_count
        return RasterBatch(frames=F, tri_edge=empty(rt, (F, T, 8), np.int32), tri_c=empty(rt, (F, T, 4), np.int64),
                           tri_map=empty(rt, (F, T, 8), np.float32), tri_bbox=empty(rt, (F, T, 4), np.int32),
                           frame=empty(rt, (F, self.height, self.width, 4), np.float32),
                           **self.binner.new_buffers(F))

    def setup(self, batch: RasterBatch, vertices, frame0: int, frames: int):
        """Triangle setup of ``frames`` frames of ``vertices`` (F, V, 2) from frame ``frame0``."""
        if self.tri_count == 0:
            return
        self.k_setup(self.queue, (_round_up(self.tri_count, 64), frames), None, P=self.params(frame0),
                     vertices=vertices, triangles=self.triangles_dev, rest=self.rest_dev, tri_edge=batch.tri_edge,
                     tri_c=batch.tri_c, tri_map=batch.tri_map, tri_bbox=batch.tri_bbox)

    def bin(self, batch: RasterBatch, frames: int):
        """Bin the set-up triangles into tiles (:meth:`.Binner.bin`: an overflow is retried, never dropped)."""
        self.binner.bin(self.params(), batch, frames)

    def tile_kernel(self, encoding: str):
        """``raster_tiles`` specialised for ``encoding`` (built once, kept)."""
        knl = self._k_tile.get(encoding)
        if knl is None:
            knl = self.textures.tile_kernel(encoding, self._tile_defs)
            self._k_tile[encoding] = knl
        return knl

    def tile(self, batch: RasterBatch, frames: int, encoding: str = "float"):
        """Tile raster of a binned batch into ``batch.frame``, encoded as ``encoding``."""
        knl = self.tile_kernel(check_encoding(encoding))
        params = self.params()
        params["bin_total"] = batch.bins_total
        enc = self.encoder
        knl(self.queue, (self.tile_count * self.items_per_tile, frames), (self.items_per_tile, 1), P=params,
            tri_edge=batch.tri_edge, tri_c=batch.tri_c, tri_map=batch.tri_map, tri_bbox=batch.tri_bbox,
            tri_window=self.tri_window_dev, bins=batch.bins, bin_offset=self.binner.offsets_dev,
            bin_count=batch.bin_count, tex=self.tex_dev, tex_info=self.tex_info_dev, tex8=self.tex8_dev,
            lut8=self.lut8_dev, tex16=self.tex16_dev, lut16=self.lut16_dev, bg_image=self.bg_dev,
            code_lut=enc.code_lut, code_thr=enc.code_thr, frames=batch.frame, class8=self.class8_dev,
            classf=self.classf_dev, tri_cells=self.tri_cells_dev)

    def download(self, frame_dev, frames: int, encoding: str, out=None) -> np.ndarray:
        """Copy ``frames`` frames of encoded pixels from device array ``frame_dev`` into ``out`` (frames, H, W, 4)."""
        import pyopencl as cl

        if out is None:
            out = np.empty((frames, self.height, self.width, 4), DTYPES[check_encoding(encoding)])
        if out.size:
            cl.enqueue_copy(self.queue, out, frame_dev.data)
        return out

    def render(self, vertices, nframes: int, encoding: str = "float") -> np.ndarray:
        """Render ``nframes`` frames of deformed vertices.

        Parameters
        ----------
        vertices : pyopencl.array.Array (>= nframes, V, 2) float32
            Vertex positions in output-frame pixels, all layers' vertices concatenated in layer
            order (``mesh.skin.Skinner.vertices_dev``).
        nframes : int
        encoding : {"float", "half", "srgb8"}
            float32 / float16 premultiplied linear RGBA (EXR), or uint8 straight sRGB
            RGBA (8-bit formats); see :func:`.encode.encoding_for`. Encoded on the device.

        Returns
        -------
        ndarray (nframes, H, W, 4)
            One image per frame, float32, float16 or uint8.
        """
        check_encoding(encoding)
        nframes = int(nframes)
        if (vertices.dtype != np.float32 or tuple(vertices.shape[1:]) != (self.vertex_count, 2)
                or vertices.shape[0] < nframes):
            raise ValueError(f"vertices are {vertices.dtype}{tuple(vertices.shape)}; expected float32 "
                             f"({nframes}, {self.vertex_count}, 2)")
        if self._batch is None or self._batch.frames < min(nframes, self.batch_frames):
            self._batch = self.new_batch(min(max(nframes, 1), self.batch_frames))
        batch = self._batch
        out = np.empty((nframes, self.height, self.width, 4), DTYPES[encoding])
        for f0 in range(0, nframes, batch.frames):
            nb = min(batch.frames, nframes - f0)
            self.setup(batch, vertices, f0, nb)
            self.bin(batch, nb)
            self.tile(batch, nb, encoding)
            self.download(batch.frame, nb, encoding, out[f0:f0 + nb])
        return out

    def render_bare(self, encoding: str = "float") -> np.ndarray:
        """The layers at rest without any mesh (``composite_bare``), (H, W, 4) encoded as ``encoding``.

        The floor of the rasterizer's cost on this device (bench/bench_raster.py)
        and a second device path for the still composite.
        """
        frame = empty(self.rt, (self.height, self.width, 4), np.float32)
        self.bare(frame)
        enc = self.encoder.encode(frame, self.width * self.height, encoding)
        return self.download(enc, 1, encoding)[0]

    def bare(self, frame):
        """Enqueue ``composite_bare`` into device array ``frame`` (H, W, 4) float32."""
        self.k_bare(self.queue, (_round_up(self.width, 16), self.height), None, P=self.params(),
                    tex=self.tex_dev, tex_info=self.tex_info_dev, tex8=self.tex8_dev, lut8=self.lut8_dev,
                    tex16=self.tex16_dev, lut16=self.lut16_dev, layer_offset=self.layer_offset_dev,
                    bg_image=self.bg_dev, frame=frame)


def fragment_counts(ra: Rasterizer, batch: RasterBatch, frames: int) -> dict:
    """What the tile stage of ``ra`` meets in a set-up and binned batch, summed per frame (profiling).

    A counting build of ``raster_tiles`` (``tile.cl`` DT_PROF 3, never the one that renders) run on
    ``batch``: ``fragments`` pass 1 builds, ``zero`` of them with four all-zero taps, ``hidden``
    ones with a later fragment of all-opaque taps on their pixel (the two kinds skipping drops),
    ``triangles`` (triangle and tile pairs walked), ``chunks`` (pass-1 vectors) and ``box_pixels``
    (pixels of the clipped boxes). Needs "fragments" with skipping (its tap classes) and a work
    item per tile; overwrites ``batch.frame``. Returns {name: int64 array (frames,)}.
    """
    if not (ra.skip and ra.item_w == ra.tile_size and ra.item_h == ra.tile_size):
        raise ValueError("fragment_counts needs tile_algo 'fragments' with skip on and a work item per tile")
    if ra.width % ra.tile_size == 1:               # a last tile one pixel wide has no second pixel
        raise ValueError(f"fragment_counts: width {ra.width} leaves a tile one pixel wide")
    saved = ra._k_tile
    ra._k_tile = {"float": ra.rt.kernel(RASTER_TILES, DT_OUTPUT=OUTPUT_CODES["float"], **{**ra._tile_defs, "DT_PROF": 3})}
    try:
        ra.tile(batch, frames, "float")
    finally:
        ra._k_tile = saved
    out = ra.download(batch.frame, frames, "float")
    ts = ra.tile_size
    first = out[:, ::ts, ::ts].reshape(frames, -1, 4).astype(np.int64).sum(axis=1)
    second = out[:, ::ts, 1::ts].reshape(frames, -1, 4).astype(np.int64).sum(axis=1)
    names = ("fragments", "zero", "hidden", "triangles")
    counts = {name: first[:, i] for i, name in enumerate(names)}
    counts.update(chunks=second[:, 0], box_pixels=second[:, 1])
    return counts


def auto_on(runtime) -> bool:
    """Whether skipping and the vectorised composite are on by default on ``runtime``'s device: on PoCL.

    Measured on the 20,000-skeleton demo (docs/DESIGN.md, ``bench/ab_tile.py``), tile stage against
    neither, wall clock / CPU time: on PoCL 3.1 skipping x1.17 / x1.34, with the vectorised composite
    x1.26 / x1.41; on Intel's CPU runtime x1.01 / x1.00 and the vectorised composite alone x0.97 /
    x0.89; the frames are the same.
    """
    try:
        name = runtime.platform.name
    except AttributeError:
        return False
    return "Portable Computing Language" in str(name)


def _tile_algo(requested, is_cpu: bool) -> str:
    """The tile stage's algorithm: ``requested``, else ``$DYNTEX_RASTER_TILE``, else the device's default."""
    from ..env import get as env_get

    algo = requested or env_get(TILE_ALGO_ENV) or ("fragments" if is_cpu else "spans")
    if algo not in TILE_ALGOS:
        raise ValueError(f"tile_algo {algo!r}: expected one of {sorted(TILE_ALGOS)}")
    return algo


def _round_up(n: int, m: int) -> int:
    return max(m, -(-int(n) // m) * m)
