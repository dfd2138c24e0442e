"""Output encodings of the rasterizer and the ``resolve.cl`` launches that apply them to a float frame.

``"float"`` / ``"half"``: float32 / float16 premultiplied linear RGBA (EXR); ``"srgb8"``: uint8
straight sRGB RGBA by the exact rule of :func:`dyntex_cl.color.encode_srgb8` (8-bit formats). The tile
stage applies the same encodings as it writes each tile (``tile.cl`` ``DT_OUTPUT``); the
:class:`Encoder` here encodes a float frame already in memory (the bare composite, tests).

Examples
--------
>>> encoding_for("out/frame_####.exr"), encoding_for("frame.png")
('float', 'srgb8')
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..color import code_tables
from ..device.arrays import empty, to_device
from ..device.kernels import F16, F32, U8, KernelArgs
from ..io.images import FLOAT_FORMATS
from .params import CODE_SHIFT, raster_defines

RESOLVE_SRGB8 = KernelArgs("raster/resolve.cl", "resolve_srgb8", count=np.int32, src=F32, dst=U8, code_lut=U8,
                           code_thr=F32)
RESOLVE_HALF = KernelArgs("raster/resolve.cl", "resolve_half", count=np.int32, src=F32, dst=F16)

ENCODINGS = ("float", "half", "srgb8")
DTYPES = {"float": np.float32, "srgb8": np.uint8, "half": np.float16}


def encoding_for(path) -> str:
    """The ``render`` encoding for an output file: ``"float"`` for float formats (EXR), else ``"srgb8"``.

    Parameters
    ----------
    path : str or Path
        Output file name or pattern; only its extension matters.

    Returns
    -------
    str
    """
    return "float" if Path(str(path)).suffix.lower() in FLOAT_FORMATS else "srgb8"


def check_encoding(encoding: str) -> str:
    """``encoding``, or ValueError when it is not one of :data:`ENCODINGS`."""
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding {encoding!r}; expected one of {ENCODINGS}")
    return encoding


class Encoder:
    """The device tables of the exact 8-bit encoder and the ``resolve.cl`` kernels of one runtime.

    Parameters
    ----------
    runtime : dyntex_cl.device.runtime.Runtime
    defines : dict
        Extra ``-D`` constants of the raster build (the texel type, which ``raster.h`` needs).
    """

    def __init__(self, runtime, **defines):
        self.rt = runtime
        lut, thr = code_tables(CODE_SHIFT)
        self.code_lut = to_device(runtime, lut)             # uchar (2 x DT_CODE_BUCKETS)
        self.code_thr = to_device(runtime, thr)             # float (2 x 257)
        defs = raster_defines(**defines)
        self.k_srgb8 = runtime.kernel(RESOLVE_SRGB8, **defs)
        self.k_half = runtime.kernel(RESOLVE_HALF, **defs)

    def encode(self, src, count: int, encoding: str, dst=None):
        """Encode ``count`` float4 premultiplied linear pixels of device array ``src``.

        Returns the destination array (``dst`` or a new one, (count, 4) of the encoding's dtype);
        ``"float"`` needs no work and returns ``src``.
        """
        if check_encoding(encoding) == "float":
            return src
        if dst is None:
            dst = empty(self.rt, (count, 4), DTYPES[encoding])
        gsize = (_round_up(count, 256),)
        if encoding == "srgb8":
            self.k_srgb8(self.rt.queue, gsize, None, count=count, src=src, dst=dst, code_lut=self.code_lut,
                         code_thr=self.code_thr)
        else:
            self.k_half(self.rt.queue, gsize, None, count=count, src=src, dst=dst)
        return dst


def _round_up(n: int, m: int) -> int:
    return max(m, -(-int(n) // m) * m)
