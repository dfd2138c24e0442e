/* resolve.cl: last stage of the rasterizer: frames in the working format
 * (float4 premultiplied linear RGBA) encoded for the file format on the
 * device, so the host only writes files. The host reference is
 * dyntex_cl/color.py encode_srgb8.
 *
 * tile.cl applies the same encodings (raster.h) as it writes each
 * tile, so a render never stores float frames it does not need; these kernels
 * encode a float frame that is already in memory (the bare composite of
 * bench/bench_raster.py, tests).
 *
 * resolve_srgb8: for 8-bit formats (png, jpg, tif): un-premultiply by the
 *   alpha clamped to [0, 1], clamp colour to [0, 1], then
 *   round(255 * srgb(c)) with the IEC 61966-2-1 curve, and round(255 * a).
 *   Rather than evaluating the curve (pow is slow on PoCL and only accurate to
 *   a few ulp) each code comes from a table lookup and one comparison with a
 *   decision threshold computed by the host in float64 (dt_code8): the exact
 *   rounding of the exact curve for every float input, so the result equals
 *   encode_for_file's on the same pixel except where the float32 division by
 *   alpha lands on the other side of a threshold than the float64 one.
 *   Output uchar4 straight (unassociated) sRGB RGBA.
 * resolve_half: for EXR stored as half: premultiplied linear RGBA rounded to
 *   half (nearest even). Float32 EXR needs no resolve.
 *
 * Buffers: src float4 (count); dst uchar4 (count) or half4 (count);
 * code_lut uchar (2 x DT_CODE_BUCKETS) and code_thr float (2 x 257): the sRGB
 * then the alpha tables of dt_code8.
 */
#include "raster.h"

__kernel void resolve_srgb8(const int count, __global const float4 *src, __global uchar4 *dst,
                            __global const uchar *code_lut, __global const float *code_thr)
{
    const int i = get_global_id(0);
    if (i >= count)
        return;
    dst[i] = dt_encode_srgb8(src[i], code_lut, code_thr);
}

__kernel void resolve_half(const int count, __global const float4 *src, __global half *dst)
{
    const int i = get_global_id(0);
    if (i >= count)
        return;
    vstore_half4_rte(src[i], i, dst);
}
