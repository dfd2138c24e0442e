/* passes.cl: the compositing passes beside the beauty (docs/DESIGN.md "Passes"; raster/passes.py).
 *
 * They read the records of the rasterizer's own first two stages (setup.cl, bin.cl) for the same
 * batch, so every pixel sees exactly the triangles, in exactly the order, the beauty composites:
 *
 * sort_bins: one work item per tile and frame sorts its bin into drawing order (layer, then
 *   triangle), in place, as raster_tiles does (already sorted: a linear pass).
 *
 * raster_passes: one work item per pixel and frame walks its part of its tile's sorted bin (split_bins,
 *   below: the bins and counts it takes are split_bins' sub-bins); for each triangle
 *   covering the pixel centre (the exact fixed-point edge test of raster.h, the top-left rule
 *   included) it takes the same sample (dt_sample at u = M p + c) and
 *   - DT_PASS_LAYERS: composites it "over" the layer's own accumulator, which starts transparent:
 *     layer l's premultiplied RGBA as composited, written to layers[f][l] (the host zeroes the
 *     layers a pixel does not touch);
 *   - DT_PASS_CRYPTO: the visible coverage of each ID (Cryptomatte): a sample of alpha a scales
 *     every coverage so far by (1 - a) and adds a to its own ID's, so the coverages of a pixel sum
 *     to its alpha over the background, antialiased by the texture's alpha. Two ID sets: the
 *     layer, and the skeleton owning the triangle (tri_skel, -1 for none: it only hides). Up to
 *     DT_CRYPTO_CAP IDs a pixel (a full list drops its smallest coverage for a larger one); the
 *     DT_CRYPTO_DEPTH largest, by coverage (ties: lower ID first), are written as pairs
 *     (as_float(hash), coverage), empty ranks (0, 0): crypto[f][set][y][x][2 DT_CRYPTO_DEPTH];
 *   - DT_PASS_MOTION: the sample of largest visible coverage is what the pixel shows; its
 *     barycentric coordinates in the triangle (from its rest position, the map being affine) give
 *     where the same point of the painting is in the previous and next frame's vertices:
 *     motion[f][y][x] = (next - now, prev - now) in frame pixels (x right, y down), 0 where
 *     nothing is drawn.
 *
 * Buffers: the setup records and textures of raster.h, bins as bin.cl; triangles int4 (T) and rest
 * float2 (V) as setup.cl; v_now, v_prev, v_next float2 (F_all, V), read from frame P.frame0 + f;
 * tri_skel int (T); layers float4 (F, L, H, W); crypto float (F, 2, H, W, 2 DT_CRYPTO_DEPTH);
 * motion float4 (F, H, W).
 */
#include "raster.h"

#if !defined(DT_PASS_LAYERS) || !defined(DT_PASS_CRYPTO) || !defined(DT_PASS_MOTION)
#error "DT_PASS_LAYERS, DT_PASS_CRYPTO and DT_PASS_MOTION must be defined by the host (raster/passes.py)"
#endif
#if !defined(DT_CRYPTO_CAP) || !defined(DT_CRYPTO_DEPTH)
#error "DT_CRYPTO_CAP and DT_CRYPTO_DEPTH must be defined by the host (raster/passes.py)"
#endif

__kernel void sort_bins(const dt_raster_params P, __global int *bins, __global const int *bin_offset,
                        __global const int *bin_count)
{
    const int tile = get_global_id(0), f = get_global_id(1);
    if (tile >= P.tile_count)
        return;
    const int n = bin_count[(size_t)f * P.tile_count + tile];
    __global int *bin = bins + (size_t)f * P.bin_total + bin_offset[tile];
    for (int i = 1; i < n; ++i) {
        const int key = bin[i];
        int j = i - 1;
        while (j >= 0 && bin[j] > key) {
            bin[j + 1] = bin[j];
            --j;
        }
        bin[j + 1] = key;
    }
}

/* split_bins: one work item per 4x4th of a tile (DT_SUB x DT_SUB pixels, 16 a tile) and frame copies
 * the triangles of its tile's sorted bin whose box meets it, in order, to sub[f][16 bin_offset[t] +
 * s cap_t ..] (cap_t the tile's bin capacity) and their number to sub_count[f][16 t + s]: a pixel then
 * walks the triangles near it only. */
#define DT_SUB (DT_TILE_SIZE / 4)
__kernel void split_bins(const dt_raster_params P, __global const int *bins, __global const int *bin_offset,
                         __global const int *bin_count, __global const int4 *tri_bbox, __global int *sub,
                         __global int *sub_count)
{
    const int k = get_global_id(0), f = get_global_id(1);
    if (k >= P.tile_count * 16)
        return;
    const int tile = k >> 4, s = k & 15;
    const int n = bin_count[(size_t)f * P.tile_count + tile];
    const int cap = bin_offset[tile + 1] - bin_offset[tile];
    __global const int *bin = bins + (size_t)f * P.bin_total + bin_offset[tile];
    __global int *out = sub + (size_t)f * P.bin_total * 16 + (size_t)bin_offset[tile] * 16 + (size_t)s * cap;
    const int x0 = (tile % P.tiles_x) * DT_TILE_SIZE + (s & 3) * DT_SUB, y0 = (tile / P.tiles_x) * DT_TILE_SIZE + (s >> 2) * DT_SUB;
    const int x1 = x0 + DT_SUB - 1, y1 = y0 + DT_SUB - 1;
    const size_t rec0 = (size_t)f * P.tri_count;
    int m = 0;
    for (int i = 0; i < n; ++i) {
        const int t = bin[i];
        const int4 box = tri_bbox[rec0 + t];
        if (box.x <= x1 && box.z >= x0 && box.y <= y1 && box.w >= y0)
            out[m++] = t;
    }
    sub_count[(size_t)f * P.tile_count * 16 + k] = m;
}

/* Add coverage a to ID id of a list of *n (id, cov) pairs. */
DT_INLINE void dt_crypto_add(int *ids, float *cov, int *n, const int id, const float a)
{
    for (int i = 0; i < *n; ++i) {
        if (ids[i] == id) {
            cov[i] += a;
            return;
        }
    }
    if (*n < DT_CRYPTO_CAP) {
        ids[*n] = id;
        cov[*n] = a;
        ++*n;
        return;
    }
    int lo = 0;
    for (int i = 1; i < *n; ++i)
        lo = cov[i] < cov[lo] ? i : lo;
    if (a > cov[lo]) {
        ids[lo] = id;
        cov[lo] = a;
    }
}

/* The DT_CRYPTO_DEPTH largest coverages of a list, as (as_float(hash[id]), coverage) pairs. */
DT_INLINE void dt_crypto_write(int *ids, float *cov, const int n, __global const uint *hash, __global float *out)
{
    for (int r = 0; r < DT_CRYPTO_DEPTH; ++r) {
        int best = -1;
        for (int i = 0; i < n; ++i) {
            if (cov[i] <= 0.0f)
                continue;
            if (best < 0 || cov[i] > cov[best] || (cov[i] == cov[best] && ids[i] < ids[best]))
                best = i;
        }
        if (best < 0) {
            out[2 * r] = 0.0f;
            out[2 * r + 1] = 0.0f;
        } else {
            out[2 * r] = as_float(hash[ids[best]]);
            out[2 * r + 1] = cov[best];
            cov[best] = -1.0f;                              /* taken */
        }
    }
}

DT_INLINE float dt_cross2(const float2 a, const float2 b) { return a.x * b.y - a.y * b.x; }

__kernel void raster_passes(const dt_raster_params P, __global const int8 *tri_edge, __global const long4 *tri_c,
                            __global const float8 *tri_map, __global const int4 *tri_bbox,
                            __global const int *bins, __global const int *bin_offset,
                            __global const int *bin_count,
                            __global const DT_TEX_T *tex, __global const int8 *tex_info,
                            __global const uchar4 *tex8, __global const float *lut8,
                            __global const ushort4 *tex16, __global const DT_LUT16_T *lut16,
                            __global const int4 *triangles, __global const float2 *rest,
                            __global const float2 *v_now, __global const float2 *v_prev,
                            __global const float2 *v_next, __global const int *tri_skel,
                            __global const uint *layer_hash, __global const uint *skel_hash,
                            __global float4 *layers, __global float *crypto, __global float4 *motion)
{
    const int width = P.width, height = P.height, tri_count = P.tri_count;
    const int x = get_global_id(0), y = get_global_id(1), f = get_global_id(2);
    if (x >= width || y >= height)
        return;
    const int tile = (y >> DT_TILE_LOG2) * P.tiles_x + (x >> DT_TILE_LOG2);
    const int sb = (((y & (DT_TILE_SIZE - 1)) / DT_SUB) << 2) + (x & (DT_TILE_SIZE - 1)) / DT_SUB;
    const int n = bin_count[(size_t)f * P.tile_count * 16 + tile * 16 + sb];     /* split_bins' sub-bins */
    __global const int *bin = bins + (size_t)f * P.bin_total * 16 + (size_t)bin_offset[tile] * 16
                              + (size_t)sb * (bin_offset[tile + 1] - bin_offset[tile]);
    const size_t rec0 = (size_t)f * tri_count;
    const size_t pix = (size_t)y * width + x;
    const size_t frame_px = (size_t)width * height;
    const long pxs = (long)x * DT_SUBPIXEL + DT_HALF_SUBPIXEL, pys = (long)y * DT_SUBPIXEL + DT_HALF_SUBPIXEL;
    const float px = (float)x + 0.5f, py = (float)y + 0.5f;
    float4 acc = (float4)(0.0f);
    int cur = -1;
    int lid[DT_CRYPTO_CAP], sid[DT_CRYPTO_CAP];
    float lcov[DT_CRYPTO_CAP], scov[DT_CRYPTO_CAP];
    int nl = 0, ns = 0;
    float best_cov = 0.0f;
    int best_t = -1;
    float2 best_u = (float2)(0.0f);
    for (int k = 0; k < n; ++k) {
        const int t = bin[k];
        const size_t rec = rec0 + t;
        const int4 box = tri_bbox[rec];
        if (x < box.x || x > box.z || y < box.y || y > box.w)
            continue;
        const int8 e = tri_edge[rec];
        const long4 c = tri_c[rec];
        if (e.s0 * pxs + e.s3 * pys + c.x < 0 || e.s1 * pxs + e.s4 * pys + c.y < 0 ||
            e.s2 * pxs + e.s5 * pys + c.z < 0)
            continue;
        const float8 m = tri_map[rec];
        const float2 u = (float2)(m.s0 * px + m.s1 * py + m.s4, m.s2 * px + m.s3 * py + m.s5);
        const float4 s = dt_sample(tex, tex8, lut8, tex16, lut16, tex_info[e.s6], u);
#if DT_PASS_LAYERS
        if (e.s6 != cur) {
            if (cur >= 0)
                layers[((size_t)f * P.layer_count + cur) * frame_px + pix] = acc;
            acc = (float4)(0.0f);
        }
        acc = dt_over(s, acc);
#endif
        cur = e.s6;
        const float a = s.w;
        if (!(a > 0.0f))
            continue;
        const float keep = 1.0f - a;
#if DT_PASS_CRYPTO
        for (int i = 0; i < nl; ++i)
            lcov[i] *= keep;
        dt_crypto_add(lid, lcov, &nl, e.s6, a);
        for (int i = 0; i < ns; ++i)
            scov[i] *= keep;
        const int sk = tri_skel[t];
        if (sk >= 0)
            dt_crypto_add(sid, scov, &ns, sk, a);
#endif
#if DT_PASS_MOTION
        best_cov *= keep;
        if (a > best_cov) {
            best_cov = a;
            best_t = t;
            best_u = u;
        }
#endif
    }
#if DT_PASS_LAYERS
    if (cur >= 0)
        layers[((size_t)f * P.layer_count + cur) * frame_px + pix] = acc;
#endif
#if DT_PASS_CRYPTO
    __global float *cr = crypto + ((size_t)f * 2 * frame_px + pix) * (2 * DT_CRYPTO_DEPTH);
    dt_crypto_write(lid, lcov, nl, layer_hash, cr);
    dt_crypto_write(sid, scov, ns, skel_hash, cr + frame_px * (2 * DT_CRYPTO_DEPTH));
#endif
#if DT_PASS_MOTION
    float4 mv = (float4)(0.0f);
    if (best_t >= 0) {
        const int4 tri = triangles[best_t];
        const float2 r0 = rest[tri.x], r1 = rest[tri.y], r2 = rest[tri.z];
        const float d = dt_cross2(r1 - r0, r2 - r0);
        if (d != 0.0f) {
            const float l1 = dt_cross2(best_u - r0, r2 - r0) / d;
            const float l2 = dt_cross2(r1 - r0, best_u - r0) / d;
            const float l0 = 1.0f - l1 - l2;
            const size_t base = (size_t)(P.frame0 + f) * P.vertex_count;
            const float2 n0 = v_now[base + tri.x], n1 = v_now[base + tri.y], n2 = v_now[base + tri.z];
            const float2 fw = l0 * (v_next[base + tri.x] - n0) + l1 * (v_next[base + tri.y] - n1)
                              + l2 * (v_next[base + tri.z] - n2);
            const float2 bw = l0 * (v_prev[base + tri.x] - n0) + l1 * (v_prev[base + tri.y] - n1)
                              + l2 * (v_prev[base + tri.z] - n2);
            mv = (float4)(fw, bw);
        }
    }
    motion[(size_t)f * frame_px + pix] = mv;
#endif
}

/* Motion blur's Cryptomatte: the coverage of each ID summed over the samples of a shutter, per pixel
 * and ID set. crypto_accumulate adds one sample's ranked pairs (count rows of 2 DT_CRYPTO_DEPTH:
 * raster_passes's output) to a list of up to DT_CRYPTO_CAP (ID bits, coverage sum) per row, kept
 * compact (the empty entries, coverage 0, last), rows from row0, from empty when first != 0; a full list drops its
 * smallest sum for a larger one, as raster_passes does. crypto_finish writes the DT_CRYPTO_DEPTH
 * largest sums (ties: the lower ID bits first) times scale (1 / samples) as ranked pairs. */
DT_INLINE void dt_crypto_add_u(uint *ids, float *cov, int *n, const uint id, const float a)
{
    for (int i = 0; i < *n; ++i) {
        if (ids[i] == id) {
            cov[i] += a;
            return;
        }
    }
    if (*n < DT_CRYPTO_CAP) {
        ids[*n] = id;
        cov[*n] = a;
        ++*n;
        return;
    }
    int lo = 0;
    for (int i = 1; i < *n; ++i)
        lo = cov[i] < cov[lo] ? i : lo;
    if (a > cov[lo]) {
        ids[lo] = id;
        cov[lo] = a;
    }
}

__kernel void crypto_accumulate(const int count, const int first, const int row0, __global const float *sample,
                                __global uint *acc_id, __global float *acc_cov)
{
    const int i = get_global_id(0);
    if (i >= count)
        return;
    uint ids[DT_CRYPTO_CAP];
    float cov[DT_CRYPTO_CAP];
    int n = 0;
    __global uint *ai = acc_id + (size_t)(row0 + i) * DT_CRYPTO_CAP;
    __global float *ac = acc_cov + (size_t)(row0 + i) * DT_CRYPTO_CAP;
    if (!first) {
        for (int k = 0; k < DT_CRYPTO_CAP; ++k) {
            if (ac[k] > 0.0f) {
                ids[n] = ai[k];
                cov[n] = ac[k];
                ++n;
            }
        }
    }
    __global const float *s = sample + (size_t)i * (2 * DT_CRYPTO_DEPTH);
    for (int r = 0; r < DT_CRYPTO_DEPTH; ++r) {
        const float c = s[2 * r + 1];
        if (c > 0.0f)
            dt_crypto_add_u(ids, cov, &n, as_uint(s[2 * r]), c);
    }
    for (int k = 0; k < DT_CRYPTO_CAP; ++k) {
        ai[k] = k < n ? ids[k] : 0u;
        ac[k] = k < n ? cov[k] : 0.0f;
    }
}

__kernel void crypto_finish(const int count, const float scale, __global const uint *acc_id,
                            __global const float *acc_cov, __global float *out)
{
    const int i = get_global_id(0);
    if (i >= count)
        return;
    uint ids[DT_CRYPTO_CAP];
    float cov[DT_CRYPTO_CAP];
    for (int k = 0; k < DT_CRYPTO_CAP; ++k) {
        ids[k] = acc_id[(size_t)i * DT_CRYPTO_CAP + k];
        cov[k] = acc_cov[(size_t)i * DT_CRYPTO_CAP + k];
    }
    __global float *o = out + (size_t)i * (2 * DT_CRYPTO_DEPTH);
    for (int r = 0; r < DT_CRYPTO_DEPTH; ++r) {
        int best = -1;
        for (int k = 0; k < DT_CRYPTO_CAP; ++k) {
            if (!(cov[k] > 0.0f))
                continue;
            if (best < 0 || cov[k] > cov[best] || (cov[k] == cov[best] && ids[k] < ids[best]))
                best = k;
        }
        o[2 * r] = best < 0 ? 0.0f : as_float(ids[best]);
        o[2 * r + 1] = best < 0 ? 0.0f : cov[best] * scale;
        if (best >= 0)
            cov[best] = -1.0f;
    }
}
