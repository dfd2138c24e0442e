/* raster.h: geometry constants and helpers shared by the rasterizer stages
 * (setup.cl -> bin.cl -> tile.cl -> resolve.cl), in the
 * shape of cudaraster (Laine & Karras 2011): one header holds the geometry
 * constants as log2 values with derived sizes.
 *
 * METHOD.md section 7: deformed triangles map back to rest positions affinely;
 * each output pixel takes, layer by layer, the bilinear sample of the layer
 * texture at the rest position of the triangle covering it and composites it
 * "over" the pixels behind, on premultiplied colour in linear light.
 *
 * Units and conventions (the same in every stage and in the NumPy references):
 *   - positions are in pixels; pixel (x, y) covers [x, x+1) x [y, y+1) and is
 *     sampled at its centre (x + 0.5, y + 0.5). Layer texels likewise.
 *   - screen positions are snapped to fixed point with DT_SUBPIXEL_LOG2
 *     fractional bits; edge functions are evaluated exactly in 64-bit
 *     integers, so a pixel on an edge shared by two triangles belongs to
 *     exactly one of them (top-left rule): the raster is watertight.
 *   - colours are float4 premultiplied linear RGBA.
 *
 * Per-triangle setup records (one per triangle and frame, index f * T + t):
 *   tri_edge  int8   (A0, A1, A2, B0, B1, B2, layer, 0): edge i is
 *                    E_i(p) = A_i px + B_i py + C_i with p in subpixels;
 *                    the pixel is covered when E_0, E_1, E_2 are all >= 0.
 *   tri_c     long4  (C0, C1, C2, 0), top-left bias already applied.
 *   tri_map   float8 (m00, m01, m10, m11, c0, c1, 1/m00, 1/m10): rest position
 *                    in layer pixels u = M p + c for a screen point p in pixels,
 *                    and the reciprocals of m00 and m10 (0 where they are 0).
 *   tri_bbox  int4   (x0, y0, x1, y1) inclusive pixel range whose centres the
 *                    triangle may cover, clipped to the frame; x0 > x1 means
 *                    the triangle covers nothing (culled) and is not binned.
 *
 * Layer textures live in one packed buffer of DT_TEX_T x 4 texels (premultiplied
 * linear RGBA): float4 when DT_TEX_FLOAT is 1 (exact; the default while the
 * textures fit the host's budget), half4 when 0 (half the memory, relative
 * rounding error 2^-11); layer l is described by tex_info[l] = int8
 *   (base texel index, crop x0, crop y0, crop width, crop height, 0, 0, 0)
 * with the crop in layer pixels. A layer whose texels are all exactly 8-bit
 * values (raster/atlas.py, srgb8_texels) lives in the uchar4 buffer tex8 instead,
 * flagged by tex_info[l].s5 = 1 (s0 then indexes tex8): colour codes x, y, z
 * and an alpha code w, decoded by lut8[(w << 8) + code] (premultiplied linear
 * colour) and lut8[DT_LUT8_ALPHA + w] (alpha), the float32 values the host
 * reader gives, bit for bit, before any filtering: frames are identical to
 * float4 texels at a quarter of the bytes. A 16-bit sRGB straight-alpha layer
 * (tex_info[l].s5 = 2, s0 indexing the ushort4 buffer tex16; only built with
 * DT_TEX16 = 1, on a device with cl_khr_fp64) holds straight colour codes x, y, z
 * and an alpha code w, decoded in double precision by two float64 tables:
 * colour (float)(lut16[code] * lut16[DT_LUT16_ALPHA + w]), alpha
 * (float)lut16[DT_LUT16_ALPHA + w], the host reader's float32 texels bit for bit
 * (it rounds the same float64 product once) at half the bytes of float4. Each crop is the layer's non-transparent
 * box plus a DT_TEX_BORDER-texel border of zeros, so clamping a bilinear tap
 * to the crop reads zeros: the texture is transparent outside its crop.
 */
#ifndef DYNTEX_RASTER_H
#define DYNTEX_RASTER_H

#include "common.h"

/* Exactness of the rest pose relies on products and sums being rounded one
 * by one: R adj(D) must equal det(D) bit for bit when R == D, which a fused
 * multiply-add would break. */
#pragma OPENCL FP_CONTRACT OFF

/* Constants shared with the host: dyntex_cl/raster/params.py is their one source and passes them
 * with -D (raster_defines); a build without one fails here, never falls back to a default. */
#ifndef DT_SUBPIXEL_LOG2
#error "DT_SUBPIXEL_LOG2 must be defined by the host (raster/params.py)"
#endif
#ifndef DT_TEX_BORDER
#error "DT_TEX_BORDER must be defined by the host (raster/params.py)"
#endif
#ifndef DT_CODE_SHIFT
#error "DT_CODE_SHIFT must be defined by the host (raster/params.py)"
#endif
#ifndef DT_LUT8_ALPHA
#error "DT_LUT8_ALPHA must be defined by the host (raster/params.py)"
#endif
#if !defined(DT_LUT16_ALPHA) || !defined(DT_TEX16)
#error "DT_LUT16_ALPHA and DT_TEX16 must be defined by the host (raster/params.py, raster/rasterizer.py)"
#endif
#if DT_TEX16
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define DT_LUT16_T double
#else
#define DT_LUT16_T float            /* unused: no layer is 16-bit */
#endif
#if !defined(DT_OUT_FLOAT) || !defined(DT_OUT_SRGB8) || !defined(DT_OUT_HALF)
#error "DT_OUT_FLOAT, DT_OUT_SRGB8 and DT_OUT_HALF must be defined by the host (raster/params.py)"
#endif

/* Launch constants of the raster kernels, passed by value to each of them (as cudaraster's
 * CRParams); mirrored by raster/params.py PARAMS_DTYPE, field for field (tests/test_raster.py
 * checks the layout). bg_colour: premultiplied linear background colour when the background is
 * not an image; bin_total: entries of one frame's bins; frame0: first frame of the launch in the
 * vertex array. */
typedef struct {
    float4 bg_colour;
    int width, height;
    int tiles_x, tiles_y, tile_count;
    int tri_count, vertex_count, layer_count;
    int bin_total;
    int frame0;
} dt_raster_params;

#define DT_SUBPIXEL (1 << DT_SUBPIXEL_LOG2)
#define DT_HALF_SUBPIXEL (DT_SUBPIXEL >> 1)

/* Snapped coordinates are clamped to +-2^DT_COORD_LIMIT_LOG2 subpixels
 * (+-32768 px), so edge coefficients fit in 25 bits and A px + B py + C
 * stays far inside 64 bits. A vertex beyond that is moved to the limit: only
 * a deformation gone far outside any frame (at most 16384 px wide) does it. */
#define DT_COORD_LIMIT_LOG2 23
#define DT_COORD_LIMIT ((float)(1 << DT_COORD_LIMIT_LOG2))

#ifndef DT_TEX_FLOAT
#error "DT_TEX_FLOAT must be defined by the host (1: float4 texels, 0: half4 texels)"
#endif
#if DT_TEX_FLOAT
#define DT_TEX_T float
#define DT_TEX_LOAD(i, p) (((__global const float4 *)(p))[i])   /* aligned: PoCL's vload4 is a call */
#define DT_TEX_STORE(v, i, p) vstore4((v), (i), (p))
#else
#define DT_TEX_T half
#define DT_TEX_LOAD(i, p) vload_half4((i), (p))
#define DT_TEX_STORE(v, i, p) vstore_half4_rte((v), (i), (p))   /* round to nearest even, as NumPy */
#endif

/* The hot paths avoid calls: PoCL links its builtins (clamp, min, max) as
 * functions it does not inline, which costs about 15% in the tile raster. */
#define DT_INLINE inline __attribute__((always_inline))
#define DT_MIN(a, b) ((a) < (b) ? (a) : (b))
#define DT_MAX(a, b) ((a) > (b) ? (a) : (b))
#define DT_CLAMP(x, lo, hi) DT_MIN(DT_MAX((x), (lo)), (hi))
#define DT_LABS(v) ((v) < 0 ? -(v) : (v))               /* abs of a long (PoCL's abs(long) is a call) */

/* 8-bit encoding (dt_encode_srgb8): a value x in [0, 1] falls in bucket
 * as_uint(x) >> DT_CODE_SHIFT; the host builds the tables so that a bucket
 * holds at most one decision threshold. */
#define DT_CODE_BUCKETS ((0x3F800000 >> DT_CODE_SHIFT) + 1)

#define DT_TILES_X(width) (((width) + DT_TILE_SIZE - 1) >> DT_TILE_LOG2)
#define DT_TILES_Y(height) (((height) + DT_TILE_SIZE - 1) >> DT_TILE_LOG2)

/* x / y, exactly 1 when x == y: OpenCL allows 2.5 ulp for a float division,
 * and the rest pose needs M = I exactly (setup.cl). */
DT_INLINE float dt_exact_div(float x, float y) { return x == y ? 1.0f : x / y; }

/* Premultiplied "over": src in front of dst. */
DT_INLINE float4 dt_over(float4 src, float4 dst) { return src + (1.0f - src.w) * dst; }

/* Bilinear sample of layer texture `info` at layer position u (pixels),
 * transparent outside the crop.
 *
 * The taps are the texel pair (x0, x0 + 1) x (y0, y0 + 1) with x0 clamped to
 * [0, w - 2]: outside that range the true sample only involves border texels
 * (zero) and texels beyond the crop (zero), and the clamped pair with the
 * weight clamped to [0, 1] reads border texels only, so it is zero too; that
 * spares clamping each tap. floor() is written as truncation plus a
 * correction: PoCL's floor is a library call, several times slower here. The lerps are written out instead of mix(), whose precision OpenCL
 * leaves to the implementation. */
/* The exact float texel of an 8-bit texel (see the layout above). */
DT_INLINE float4 dt_texel8(__global const uchar4 *tex8, __global const float *lut8, int i) {
    const uchar4 t = tex8[i];
    const int row = (int)t.w << 8;
    return (float4)(lut8[row + t.x], lut8[row + t.y], lut8[row + t.z], lut8[DT_LUT8_ALPHA + t.w]);
}

#if DT_TEX16
/* The exact float texel of a 16-bit texel: one float64 product per colour channel, rounded once. */
DT_INLINE float4 dt_texel16(__global const ushort4 *tex16, __global const double *lut16, int i) {
    const ushort4 t = tex16[i];
    const double a = lut16[DT_LUT16_ALPHA + t.w];
    return (float4)((float)(lut16[t.x] * a), (float)(lut16[t.y] * a), (float)(lut16[t.z] * a), (float)a);
}
#define DT_TAPS16(tex16, lut16, info, i00, w, t00, t10, t01, t11)                       \
    if ((info).s5 == 2) {                                                               \
        t00 = dt_texel16((tex16), (lut16), (i00));                                      \
        t10 = dt_texel16((tex16), (lut16), (i00) + 1);                                  \
        t01 = dt_texel16((tex16), (lut16), (i00) + (w));                                \
        t11 = dt_texel16((tex16), (lut16), (i00) + (w) + 1);                            \
    } else
#else
#define DT_TAPS16(tex16, lut16, info, i00, w, t00, t10, t01, t11)
#endif

/* DT_ONLY8 1: every layer the tile stage samples is 8-bit (the host passes it for raster_tiles when
 * the atlas has no other texels), so the taps skip the branch on the texel kind. */
#ifndef DT_ONLY8
#define DT_ONLY8 0
#endif

/* The four taps of a sample from tap index i00 in a crop of width w, of any texel kind. */
#define DT_TAPS(tex, tex8, lut8, tex16, lut16, info, i00, w, t00, t10, t01, t11)        \
    DT_TAPS16(tex16, lut16, info, i00, w, t00, t10, t01, t11)                           \
    if (DT_ONLY8 || (info).s5) {                /* same for every pixel of a triangle */ \
        t00 = dt_texel8((tex8), (lut8), (i00));                                         \
        t10 = dt_texel8((tex8), (lut8), (i00) + 1);                                     \
        t01 = dt_texel8((tex8), (lut8), (i00) + (w));                                   \
        t11 = dt_texel8((tex8), (lut8), (i00) + (w) + 1);                               \
    } else {                                                                            \
        t00 = DT_TEX_LOAD((i00), (tex));                                                \
        t10 = DT_TEX_LOAD((i00) + 1, (tex));                                            \
        t01 = DT_TEX_LOAD((i00) + (w), (tex));                                          \
        t11 = DT_TEX_LOAD((i00) + (w) + 1, (tex));                                      \
    }

DT_INLINE float4 dt_sample(__global const DT_TEX_T *tex, __global const uchar4 *tex8,
                           __global const float *lut8, __global const ushort4 *tex16,
                           __global const DT_LUT16_T *lut16, int8 info, float2 u) {
    const int w = info.s3, h = info.s4;
    /* Texel-centre coordinates in the crop, clamped so int conversion cannot overflow. */
    const float fx = DT_CLAMP(u.x - (float)info.s1 - 0.5f, -1.0f, (float)w);
    const float fy = DT_CLAMP(u.y - (float)info.s2 - 0.5f, -1.0f, (float)h);
    int x0 = (int)fx, y0 = (int)fy;                     /* truncates towards zero */
    x0 = fx < (float)x0 ? x0 - 1 : x0;                  /* ... so this is floor */
    y0 = fy < (float)y0 ? y0 - 1 : y0;
    x0 = DT_CLAMP(x0, 0, w - 2);
    y0 = DT_CLAMP(y0, 0, h - 2);
    const float wx = DT_CLAMP(fx - (float)x0, 0.0f, 1.0f);
    const float wy = DT_CLAMP(fy - (float)y0, 0.0f, 1.0f);
    const int i00 = info.s0 + y0 * w + x0;
    float4 t00, t10, t01, t11;
    DT_TAPS(tex, tex8, lut8, tex16, lut16, info, i00, w, t00, t10, t01, t11)
    const float4 top = t00 + (t10 - t00) * wx;
    const float4 bottom = t01 + (t11 - t01) * wx;
    return top + (bottom - top) * wy;
}

/* The 8-bit code of a monotone encoding of x (clamped to [0, 1], NaN -> 0):
 * lut[bucket] codes the bucket's first value, and the one threshold the
 * bucket may hold decides between that code and the next. thr[k] (k = 1..255)
 * is the smallest float whose code is >= k, thr[256] = +inf. Exact for every
 * float input (dyntex_cl/color.py, code_tables). */
DT_INLINE uint dt_code8(__global const uchar *lut, __global const float *thr, const float v) {
    const float x = v > 0.0f ? DT_MIN(v, 1.0f) : 0.0f;     /* also maps -0 and NaN to +0 */
    const uint k = lut[as_uint(x) >> DT_CODE_SHIFT];
    return k + (x >= thr[k + 1] ? 1u : 0u);
}

/* Premultiplied linear RGBA -> straight sRGB RGBA, 8 bits, as
 * dyntex_cl/color.py encode_srgb8: colour divided by the alpha clamped to
 * [0, 1], then round(255 * srgb(c)) and round(255 * a). The tables are
 * (srgb, alpha) concatenated: lut 2 x DT_CODE_BUCKETS, thr 2 x 257. */
DT_INLINE uchar4 dt_encode_srgb8(const float4 v, __global const uchar *lut, __global const float *thr) {
    const float a = v.w > 0.0f ? DT_MIN(v.w, 1.0f) : 0.0f;
    float3 c = (float3)(0.0f);
    if (a == 1.0f)
        c = v.xyz;                                           /* opaque: no division */
    else if (a > 0.0f)
        c = v.xyz / a;
    __global const uchar *alut = lut + DT_CODE_BUCKETS;
    __global const float *athr = thr + 257;
    return (uchar4)((uchar)dt_code8(lut, thr, c.x), (uchar)dt_code8(lut, thr, c.y),
                    (uchar)dt_code8(lut, thr, c.z), (uchar)dt_code8(alut, athr, a));
}

#endif /* DYNTEX_RASTER_H */
