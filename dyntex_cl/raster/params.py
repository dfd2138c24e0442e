"""Constants and launch parameters shared by the rasterizer's Python and its kernels (``raster.h``).

Every constant both sides use has its one source here: the host passes it to each build with ``-D``
(:func:`raster_defines`) and ``raster.h`` refuses to build without it. The launch constants of the
kernel family travel as one struct passed by value, ``dt_raster_params`` in ``raster.h`` (as
cudaraster's ``CRParams``), mirrored by :data:`PARAMS_DTYPE`; ``tests/test_raster.py`` checks every
field's offset and the size against the compiled struct.
"""

from __future__ import annotations

import numpy as np

TEX_BORDER = 1              # texels of zeros around each layer's crop (raster.h DT_TEX_BORDER)
SUBPIXEL_LOG2 = 8           # fractional bits of the fixed-point screen positions
SUBPIXEL = 1 << SUBPIXEL_LOG2
CODE_SHIFT = 15             # float32 bits dropped to find an 8-bit encoder bucket (dt_code8)
LUT8_ALPHA = 65536          # where the alpha entries start in the 8-bit texel decode table
LUT16_ALPHA = 65536         # where the alpha entries start in the 16-bit texel decode table (float64)
OUTPUT_CODES = {"float": 0, "srgb8": 1, "half": 2}   # tile.cl DT_OUTPUT per encoding

# The fields of dt_raster_params, in raster.h's order and with its C layout: the float4 first, so
# that the int fields follow without padding; the struct is padded to the float4's 16-byte alignment.
_INT_FIELDS = ("width", "height", "tiles_x", "tiles_y", "tile_count", "tri_count", "vertex_count",
               "layer_count", "bin_total", "frame0")
PARAMS_DTYPE = np.dtype({
    "names": ["bg_colour", *_INT_FIELDS],
    "formats": [(np.float32, 4)] + [np.int32] * len(_INT_FIELDS),
    "offsets": [0] + [16 + 4 * i for i in range(len(_INT_FIELDS))],
    "itemsize": -(-(16 + 4 * len(_INT_FIELDS)) // 16) * 16,
})


def raster_defines(**extra) -> dict:
    """The ``-D`` constants of every raster kernel build, plus ``extra``."""
    out = dict(DT_TEX_BORDER=TEX_BORDER, DT_SUBPIXEL_LOG2=SUBPIXEL_LOG2, DT_CODE_SHIFT=CODE_SHIFT,
               DT_LUT8_ALPHA=LUT8_ALPHA, DT_LUT16_ALPHA=LUT16_ALPHA, DT_TEX16=0, DT_OUT_FLOAT=OUTPUT_CODES["float"],
               DT_OUT_SRGB8=OUTPUT_CODES["srgb8"], DT_OUT_HALF=OUTPUT_CODES["half"])
    out.update(extra)
    return out


def new_params(**fields) -> np.ndarray:
    """A ``dt_raster_params`` value (a NumPy structured scalar, zero where not given)."""
    p = np.zeros((), PARAMS_DTYPE)
    for k, v in fields.items():
        p[k] = v
    return p
