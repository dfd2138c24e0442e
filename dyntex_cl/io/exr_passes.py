"""Compositing passes in the EXR beside the beauty: channel names, Cryptomatte IDs and metadata, encoding.

One EXR per frame, one part, many channels, by the OpenEXR naming conventions compositors read
(``layer.channel``; docs/CONTRACT.md lists them):

- ``R G B A``: the beauty (premultiplied linear, half or float as the render asks);
- ``layers``: ``<layer>.R/G/B/A`` per scene layer, its own premultiplied linear RGBA as it is
  composited (same type as the beauty); the layers composited in scene order (the metadata
  ``dyntex/layers``, a JSON list back to front: EXR sorts channels by name) "over" the
  background give the beauty;
- ``cryptomatte``: two Cryptomatte layers by the Cryptomatte specification 1.2: ``CryptoLayer``
  (an ID per scene layer) and ``CryptoSkeleton`` (an ID per skeleton: the triangles it owns), each
  ``<name>00.R/G/B/A`` .. ``<name>NN.R/G/B/A``: ranked (ID, coverage) pairs, two per channel set, 32-bit
  float, with the metadata ``cryptomatte/<key>/name``, ``hash`` (MurmurHash3_32), ``conversion``
  (uint32_to_float32) and ``manifest`` (JSON: name -> 8 hex digits of the ID's bits);
- ``motion``: ``forward.u forward.v backward.u backward.v`` (the beauty's type), Nuke's convention:
  pixels per frame from where a pixel's content is now to where it is in the next (forward) or
  previous (backward) frame, u to the right, v upwards (Nuke's y axis: minus the row change).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field

import numpy as np

PASSES = ("layers", "cryptomatte", "motion")
CRYPTO_LAYER, CRYPTO_SKELETON = "CryptoLayer", "CryptoSkeleton"
MOTION_CHANNELS = ("forward.u", "forward.v", "backward.u", "backward.v")
LAYER_ORDER_KEY = "dyntex/layers"       # JSON list of the layer channel prefixes, back to front


def parse_passes(text) -> tuple:
    """``--passes`` as a tuple of pass names; InputError naming the option and what is accepted."""
    from ..errors import InputError

    if text is None:
        return ()
    names = [p.strip() for p in str(text).split(",")]
    bad = [p for p in names if p not in PASSES]
    if bad or not names:
        raise InputError(f"--passes: got {text!r}; expected a comma-separated subset of {', '.join(PASSES)}")
    return tuple(p for p in PASSES if p in names)


def murmur3_32(data: bytes, seed: int = 0) -> int:
    """MurmurHash3_x86_32 of ``data`` (the Cryptomatte hash)."""
    c1, c2, m = 0xCC9E2D51, 0x1B873593, 0xFFFFFFFF
    h = seed & m
    n = len(data) // 4
    for (k,) in struct.iter_unpack("<I", data[:4 * n]):
        k = (k * c1) & m
        k = ((k << 15) | (k >> 17)) & m
        k = (k * c2) & m
        h ^= k
        h = ((h << 13) | (h >> 19)) & m
        h = (h * 5 + 0xE6546B64) & m
    tail = data[4 * n:]
    k = 0
    for i, b in enumerate(tail):
        k |= b << (8 * i)
    if tail:
        k = (k * c1) & m
        k = ((k << 15) | (k >> 17)) & m
        k = (k * c2) & m
        h ^= k
    h ^= len(data)
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & m
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & m
    h ^= h >> 16
    return h


def crypto_id(name: str) -> int:
    """The 32 bits of ``name``'s Cryptomatte ID: MurmurHash3_32 of its UTF-8, with the specification's
    exponent fix (an exponent of all zeros or all ones flips bit 23: no denormal, inf or NaN)."""
    h = murmur3_32(name.encode("utf-8"))
    exp = (h >> 23) & 0xFF
    return h ^ (1 << 23) if exp in (0, 255) else h


def id_float(bits: int) -> float:
    """The float32 whose bits are ``bits`` (the ID stored in the ID channels)."""
    return float(np.uint32(bits).view(np.float32))


def manifest(names) -> str:
    """The Cryptomatte manifest: JSON ``{name: "%08x" % id}``."""
    return json.dumps({n: f"{crypto_id(n):08x}" for n in names}, sort_keys=True)


def crypto_key(name: str) -> str:
    """The metadata key of a Cryptomatte layer: the first 7 hex digits of its name's hash (as the spec)."""
    return f"{murmur3_32(name.encode('utf-8')):08x}"[:7]


def channel_safe(name: str) -> str:
    """A layer name usable as an EXR channel prefix: no '.' (the separator) and no control character."""
    return "".join("_" if (c == "." or ord(c) < 32) else c for c in name) or "_"


def layer_channel_names(layer_names) -> list:
    """``<layer>.R/G/B/A`` per layer; a name that repeats gets ``_2``, ``_3`` ... (channels must differ)."""
    out, seen = [], set()
    for n in layer_names:
        base = channel_safe(n)
        name, i = base, 1
        while name in seen:
            i += 1
            name = f"{base}_{i}"
        seen.add(name)
        out.append(name)
    return out


def crypto_channel_names(name: str, depth: int) -> list:
    """``<name>00.R`` .. : ``depth`` ranks, two per channel set (ID in R / B, coverage in G / A)."""
    return [f"{name}{i:02d}.{c}" for i in range(-(-depth // 2)) for c in "RGBA"]


@dataclass
class PassFrame:
    """One frame's beauty and passes, encoded as one EXR (:meth:`encode`); the frame writer takes it
    wherever it takes pixels (``io/writer.py``)."""

    beauty: np.ndarray                        # (H, W, 4) float16 or float32
    channels: list = field(default_factory=list)   # (names, (H, W, C) array) after the beauty
    metadata: dict = field(default_factory=dict)

    @property
    def shape(self):
        return self.beauty.shape

    def planes(self):
        """``(names, formats, (H, W, C) float32 pixels)`` of every channel, the beauty first.

        One type for every channel: float32 where any channel needs it (the Cryptomatte IDs), else
        the beauty's. (OpenImageIO 3.2's ImageBuf misplaces channels of a part whose channels have
        different types: ``ImageBufAlgo.channels`` of such a file read other channels' values.)"""
        names, arrays = ["R", "G", "B", "A"], [self.beauty]
        for chans, arr in self.channels:
            names += list(chans)
            arrays.append(arr)
        wide = any(np.dtype(a.dtype) == np.float32 for a in arrays)
        fmts = [np.dtype(np.float32 if wide else self.beauty.dtype)] * len(names)
        pixels = np.concatenate([np.asarray(a, np.float32) for a in arrays], axis=-1)
        return names, fmts, pixels

    def encode(self, options: dict | None = None) -> bytes:
        """The EXR file's bytes (written to a scratch file by OpenImageIO, its header read back)."""
        names, fmts, pixels = self.planes()
        return encode_with_spec(pixels, names, fmts, self.metadata, options)


def crypto_metadata(name: str, names) -> dict:
    """The ``cryptomatte/<key>/...`` attributes of Cryptomatte layer ``name`` whose IDs are ``names``."""
    key = crypto_key(name)
    return {f"cryptomatte/{key}/name": name, f"cryptomatte/{key}/hash": "MurmurHash3_32",
            f"cryptomatte/{key}/conversion": "uint32_to_float32", f"cryptomatte/{key}/manifest": manifest(names)}


def encode_with_spec(pixels, names, formats, metadata: dict, options: dict | None) -> bytes:
    """Encode float32 ``pixels`` (H, W, C) as one EXR part of channels ``names`` stored as ``formats``
    (float16 / float32 each), with string ``metadata``; the header is read back before the bytes are used."""
    from .images import _oiio, date_time_attribute, encode_with_oiio

    oiio = _oiio()
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, oiio.FLOAT)
    spec.channelnames = tuple(names)
    spec.channelformats = tuple(oiio.HALF if np.dtype(f) == np.float16 else oiio.FLOAT for f in formats)
    spec.alpha_channel = 3
    spec.attribute("oiio:ColorSpace", "lin_rec709_scene")
    spec.attribute("DateTime", date_time_attribute())
    for k, v in (options or {}).items():
        spec.attribute(k, v)
    for k, v in metadata.items():
        spec.attribute(k, str(v))
    return encode_with_oiio(oiio, spec, np.ascontiguousarray(pixels, np.float32), ".exr", what="the passes",
                            prefix="dyntex-passes")


def pass_frame(beauty, *, layers=None, crypto=None, motion=None, layer_names=(), skeleton_names=()) -> PassFrame:
    """One frame's :class:`PassFrame` from the rasterizer's arrays (``raster/passes.py``).

    ``beauty`` (H, W, 4) float16 / float32; ``layers`` (L, H, W, 4) float32 (stored as the beauty's
    type); ``crypto`` (2, H, W, 2 depth) (ID bits as float, coverage) pairs, set 0 the layers, set 1
    the skeletons; ``motion`` (H, W, 4) forward x, y and backward x, y in frame pixels, y down.
    """
    frame = PassFrame(beauty=np.asarray(beauty))
    dtype = frame.beauty.dtype
    if layers is not None:
        # EXR stores channels sorted by name: the compositing order (back to front) is metadata
        frame.metadata[LAYER_ORDER_KEY] = json.dumps(layer_channel_names(layer_names))
        # with Cryptomatte every channel is float32 (planes): the layers then keep their float32
        ltype = np.float32 if crypto is not None else dtype
        for name, img in zip(layer_channel_names(layer_names), layers):
            frame.channels.append(([f"{name}.{c}" for c in "RGBA"], np.asarray(img).astype(ltype, copy=False)))
    if crypto is not None:
        for s, (cname, names) in enumerate(((CRYPTO_LAYER, layer_names), (CRYPTO_SKELETON, skeleton_names))):
            depth = crypto.shape[-1] // 2
            frame.channels.append((crypto_channel_names(cname, depth), np.asarray(crypto[s], np.float32)))
            frame.metadata.update(crypto_metadata(cname, names))
    if motion is not None:
        m = np.asarray(motion, np.float32)
        uv = np.stack([m[..., 0], -m[..., 1], m[..., 2], -m[..., 3]], -1)   # v upwards (Nuke)
        frame.channels.append((list(MOTION_CHANNELS), (uv + np.float32(0.0)).astype(dtype)))  # -0 -> +0
    return frame
