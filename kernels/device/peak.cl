/* peak.cl: the calibration kernel of `dyntex bench` (dyntex_cl/device/peak.py).
 *
 * The per-fragment work of the tile stage with nothing else: each work item owns one pixel and
 * composites DEPTH fragments onto it front to back in the usual "over" of premultiplied colour,
 * each fragment a bilinear sample of four 8-bit RGBA texels of a small texture (a few hundred KiB:
 * it stays in the caches, so the kernel measures arithmetic and cache bandwidth, not memory). The
 * fragments per second it reaches bound what the renderer could do per fragment on the device.
 */

__kernel void peak_fragments(__global const uchar4 *tex, const int side, const int depth,
                             const float step_x, const float step_y, __global uchar4 *out)
{
    const int x = get_global_id(0), y = get_global_id(1), w = get_global_size(0);
    const int mask = side - 1;                 /* side is a power of two: the texture wraps */
    float4 acc = (float4)(0.0f);
    for (int k = 0; k < depth; ++k) {
        const float px = 0.5f * (float)x + step_x * (float)k + 0.25f;
        const float py = 0.5f * (float)y + step_y * (float)k + 0.25f;
        const float fx0 = floor(px), fy0 = floor(py);
        const int ix = (int)fx0 & mask, iy = (int)fy0 & mask;
        const int ix1 = (ix + 1) & mask, iy1 = (iy + 1) & mask;
        const float fx = px - fx0, fy = py - fy0;
        const int i = iy * side, j = iy1 * side;
        const float4 t00 = convert_float4(tex[i + ix]), t10 = convert_float4(tex[i + ix1]);
        const float4 t01 = convert_float4(tex[j + ix]), t11 = convert_float4(tex[j + ix1]);
        const float4 top = t00 + (t10 - t00) * fx, bottom = t01 + (t11 - t01) * fx;
        const float4 c = (top + (bottom - top) * fy) * (1.0f / 255.0f);
        acc = c + acc * (1.0f - c.w);
    }
    out[y * w + x] = convert_uchar4_sat_rte(acc * 255.0f);
}
