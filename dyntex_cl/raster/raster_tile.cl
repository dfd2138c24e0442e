/* raster_tile.cl: third stage of the rasterizer (METHOD.md sections 7 and 8).
 *
 * raster_tiles: one work group per DT_TILE_SIZE^2 screen tile and frame. The
 *   group sorts its bin back into drawing order (layer, then triangle: the
 *   binning atomics scrambled it), then every work item walks the sorted
 *   triangles over its own DT_RASTER_ITEM_W x DT_RASTER_ITEM_H block of pixels:
 *   for each pixel centre a triangle covers (exact fixed-point edge functions
 *   with the top-left rule, so shared edges are watertight; each row's covered
 *   run is found by exact integer division, dt_span, and narrowed to the
 *   pixels whose samples can be non-zero, dt_window) it takes the rest
 *   position u = M p + c, the bilinear sample of the layer texture there, and
 *   composites it "over" the accumulated colour, which starts as the
 *   background. Walking triangles in drawing order composites layers back to
 *   front; at rest exactly one triangle of a layer covers each pixel, and
 *   where a deformation folds a layer over itself both triangles composite.
 *
 * composite_bare: the same layers without any mesh: every pixel samples every
 *   layer at its undeformed position p - offset and composites. It is the rest
 *   pose without geometry, the floor against which bench/bench_raster.py
 *   measures the rasterizer, and a second reference for the still composite.
 *
 * Compile-time constants (from dyntex_cl/raster/rasterizer.py; params.py for the shared ones):
 *   DT_RASTER_ITEM_W, DT_RASTER_ITEM_H  pixel block of one work item, dividing
 *       DT_TILE_SIZE: the whole tile on a CPU (one item walks each triangle's
 *       box once), one pixel on a GPU (one item per pixel).
 *   DT_BG_IMAGE  1 when the background is an image (bg_image, float4 H x W
 *       premultiplied linear), 0 for the constant colour bg_colour.
 *   DT_OUTPUT    what raster_tiles writes, encoded as each tile is done (the
 *       encodings of resolve.cl, so no float frame is stored for nothing):
 *       DT_OUT_FLOAT float4 premultiplied linear RGBA, DT_OUT_SRGB8 uchar4
 *       straight sRGB RGBA (dt_encode_srgb8 with the code_lut / code_thr
 *       tables), DT_OUT_HALF half4 premultiplied linear RGBA.
 *
 * Buffers: the setup records and textures of raster.h; tri_window float4 (T)
 * (u_x0, u_y0, u_x1, u_y1) per triangle, the rest positions in layer pixels
 * outside which its samples are zero; bins as in raster_bin.cl; frames
 * (F, H, W) pixels of the DT_OUTPUT type;
 * composite_bare writes float4 (H, W).
 */
#include "raster.h"

#ifndef DT_RASTER_ITEM_W
#error "DT_RASTER_ITEM_W must be defined by the host"
#endif
#ifndef DT_RASTER_ITEM_H
#error "DT_RASTER_ITEM_H must be defined by the host"
#endif
#ifndef DT_BG_IMAGE
#error "DT_BG_IMAGE must be defined by the host (0 or 1)"
#endif
#if (DT_TILE_SIZE % DT_RASTER_ITEM_W) || (DT_TILE_SIZE % DT_RASTER_ITEM_H)
#error "DT_RASTER_ITEM_W and DT_RASTER_ITEM_H must divide DT_TILE_SIZE"
#endif
#ifndef DT_OUTPUT
#error "DT_OUTPUT must be defined by the host (DT_OUT_FLOAT, DT_OUT_SRGB8 or DT_OUT_HALF)"
#endif

#if DT_OUTPUT == DT_OUT_FLOAT
#define DT_OUT_T float4
#define DT_STORE(frames, i, v) ((frames)[i] = (v))
#elif DT_OUTPUT == DT_OUT_SRGB8
#define DT_OUT_T uchar4
#define DT_STORE(frames, i, v) ((frames)[i] = dt_encode_srgb8((v), code_lut, code_thr))
#elif DT_OUTPUT == DT_OUT_HALF
#define DT_OUT_T half
#define DT_STORE(frames, i, v) vstore_half4_rte((v), (i), (frames))
#else
#error "DT_OUTPUT must be DT_OUT_FLOAT, DT_OUT_SRGB8 or DT_OUT_HALF"
#endif

#define DT_ITEMS_X (DT_TILE_SIZE / DT_RASTER_ITEM_W)
#define DT_ITEMS_PER_TILE (DT_ITEMS_X * (DT_TILE_SIZE / DT_RASTER_ITEM_H))
#define DT_ITEM_PIXELS (DT_RASTER_ITEM_W * DT_RASTER_ITEM_H)

DT_INLINE float4 dt_background(const float4 bg_colour, __global const float4 *bg_image, int x, int y, int width) {
#if DT_BG_IMAGE
    return bg_image[(size_t)y * width + x];
#else
    return bg_colour;
#endif
}

/* Narrow [*lo, *hi] to the pixels x = xa + k of a row where the edge function
 * E = e + s k (e at x = xa, s per pixel) is >= 0: x >= xa + ceil(-e / s) for
 * s > 0, x <= xa + floor(e / -s) for s < 0, all or none for s = 0. Exact
 * integer division, so the run is exactly the pixels the edge test accepts
 * (no test per pixel, no mispredicted branch at each end); the quotient is
 * clamped to the row before it is narrowed to int. */
DT_INLINE void dt_span(const long e, const long s, const int xa, const int xb, int *lo, int *hi)
{
    const long width = (long)(xb - xa + 1);
    if (s > 0) {
        if (e < 0)
            *lo = DT_MAX(*lo, xa + (int)DT_MIN((-e + s - 1) / s, width));
    } else if (s < 0) {
        if (e < 0)
            *hi = xa - 1;
        else
            *hi = DT_MIN(*hi, xa + (int)DT_MIN(e / -s, width));
    } else if (e < 0) {
        *hi = xa - 1;
    }
}

/* Narrow [*lo, *hi] to the pixels x of a row whose rest coordinate
 * u = a px + b (px = x + 1/2) lies in [wlo, whi]: the triangle's sample
 * window (raster/atlas.py support_windows), outside which its samples are exactly
 * zero. inv_a = 1 / a (0 when a = 0) is hoisted out of the rows.
 * Conservative: DT_WINDOW_SLACK pixels either side absorb the rounding of
 * this computation against the u the sample computes. */
#define DT_WINDOW_SLACK 0.01f
DT_INLINE void dt_window(const float a, const float inv_a, const float b, const float wlo, const float whi,
                         int *lo, int *hi)
{
    if (a == 0.0f) {                                          /* u constant along the row */
        if (!(b >= wlo && b <= whi))
            *hi = *lo - 1;
        return;
    }
    const float p0 = (wlo - b) * inv_a, p1 = (whi - b) * inv_a;
    const float x0 = DT_CLAMP(DT_MIN(p0, p1) - 0.5f - DT_WINDOW_SLACK, (float)(*lo - 1), (float)(*hi + 1));
    const float x1 = DT_CLAMP(DT_MAX(p0, p1) - 0.5f + DT_WINDOW_SLACK, (float)(*lo - 1), (float)(*hi + 1));
    int i0 = (int)x0, i1 = (int)x1;                            /* truncation, then ceil and floor */
    i0 = x0 > (float)i0 ? i0 + 1 : i0;
    i1 = x1 < (float)i1 ? i1 - 1 : i1;
    *lo = DT_MAX(*lo, i0);
    *hi = DT_MIN(*hi, i1);
}

__kernel __attribute__((reqd_work_group_size(DT_ITEMS_PER_TILE, 1, 1)))
void raster_tiles(const dt_raster_params P, __global const int8 *tri_edge, __global const long4 *tri_c,
                  __global const float8 *tri_map, __global const int4 *tri_bbox,
                  __global const float4 *tri_window,
                  __global int *bins, __global const int *bin_offset, __global const int *bin_count,
                  __global const DT_TEX_T *tex, __global const int8 *tex_info,
                  __global const uchar4 *tex8, __global const float *lut8,
                  __global const float4 *bg_image, __global const uchar *code_lut,
                  __global const float *code_thr, __global DT_OUT_T *frames)
{
    const int tri_count = P.tri_count, bin_total = P.bin_total, tiles_x = P.tiles_x, tile_count = P.tile_count;
    const int width = P.width, height = P.height;
    const float4 bg_colour = P.bg_colour;
    const int tile = get_group_id(0);
    const int f = get_global_id(1);
    const int lid = get_local_id(0);
    const int n = bin_count[(size_t)f * tile_count + tile];
    __global int *bin = bins + (size_t)f * bin_total + bin_offset[tile];

    /* Sort the bin in place (it belongs to this tile alone, and may be longer
     * than local memory). Binning appends in runs that are already ascending,
     * so insertion sort is close to linear here. */
    if (lid == 0) {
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
    barrier(CLK_GLOBAL_MEM_FENCE);

    /* This item's pixel block, in frame pixels. */
    const int rx0 = (tile % tiles_x) * DT_TILE_SIZE + (lid % DT_ITEMS_X) * DT_RASTER_ITEM_W;
    const int ry0 = (tile / tiles_x) * DT_TILE_SIZE + (lid / DT_ITEMS_X) * DT_RASTER_ITEM_H;
    const int rx1 = min(rx0 + DT_RASTER_ITEM_W, width) - 1;   /* inclusive, inside the frame */
    const int ry1 = min(ry0 + DT_RASTER_ITEM_H, height) - 1;
    if (rx0 > rx1 || ry0 > ry1)
        return;                                              /* block past the frame's edge */

    float4 acc[DT_ITEM_PIXELS];
    for (int y = ry0; y <= ry1; ++y)
        for (int x = rx0; x <= rx1; ++x)
            acc[(y - ry0) * DT_RASTER_ITEM_W + (x - rx0)] = dt_background(bg_colour, bg_image, x, y, width);

    const size_t rec0 = (size_t)f * tri_count;
    for (int k = 0; k < n; ++k) {
        const int t = bin[k];
        const size_t rec = rec0 + t;
        const int4 box = tri_bbox[rec];
        const int xa = DT_MAX(box.x, rx0), xb = DT_MIN(box.z, rx1);   /* box clipped to the block */
        const int ya = DT_MAX(box.y, ry0), yb = DT_MIN(box.w, ry1);
        if (xa > xb || ya > yb)
            continue;                                        /* binned by box, misses this block */
        const int8 e = tri_edge[rec];
        const long4 c = tri_c[rec];
        const float8 m = tri_map[rec];
        const int8 info = tex_info[e.s6];
        const float4 win = tri_window[t];                   /* rest positions of non-zero samples */
        const float inv_x = m.s0 != 0.0f ? 1.0f / m.s0 : 0.0f, inv_y = m.s2 != 0.0f ? 1.0f / m.s2 : 0.0f;
        /* Edge functions at the first pixel centre of the box, stepped a row at a time. */
        const long px0 = (long)xa * DT_SUBPIXEL + DT_HALF_SUBPIXEL;
        const long py0 = (long)ya * DT_SUBPIXEL + DT_HALF_SUBPIXEL;
        long row0 = e.s0 * px0 + e.s3 * py0 + c.x;
        long row1 = e.s1 * px0 + e.s4 * py0 + c.y;
        long row2 = e.s2 * px0 + e.s5 * py0 + c.z;
        const long sx0 = (long)e.s0 * DT_SUBPIXEL, sx1 = (long)e.s1 * DT_SUBPIXEL, sx2 = (long)e.s2 * DT_SUBPIXEL;
        const long sy0 = (long)e.s3 * DT_SUBPIXEL, sy1 = (long)e.s4 * DT_SUBPIXEL, sy2 = (long)e.s5 * DT_SUBPIXEL;
        for (int y = ya; y <= yb; ++y) {
            /* The covered pixels of a row are one run: each edge bounds it on one side. */
            int lo = xa, hi = xb;
            dt_span(row0, sx0, xa, xb, &lo, &hi);
            dt_span(row1, sx1, xa, xb, &lo, &hi);
            dt_span(row2, sx2, xa, xb, &lo, &hi);
            const float py = (float)y + 0.5f;
            dt_window(m.s0, inv_x, m.s1 * py + m.s4, win.x, win.z, &lo, &hi);   /* u.x in the window */
            dt_window(m.s2, inv_y, m.s3 * py + m.s5, win.y, win.w, &lo, &hi);   /* u.y in the window */
            for (int x = lo; x <= hi; ++x) {
                const float px = (float)x + 0.5f;
                const float2 u = (float2)(m.s0 * px + m.s1 * py + m.s4, m.s2 * px + m.s3 * py + m.s5);
                const int i = (y - ry0) * DT_RASTER_ITEM_W + (x - rx0);
                acc[i] = dt_over(dt_sample(tex, tex8, lut8, info, u), acc[i]);   /* back to front */
            }
            row0 += sy0; row1 += sy1; row2 += sy2;
        }
    }

    const size_t frame0 = (size_t)f * width * height;
    for (int y = ry0; y <= ry1; ++y)
        for (int x = rx0; x <= rx1; ++x)
            DT_STORE(frames, frame0 + (size_t)y * width + x, acc[(y - ry0) * DT_RASTER_ITEM_W + (x - rx0)]);
}

__kernel void composite_bare(const dt_raster_params P, __global const DT_TEX_T *tex,
                             __global const int8 *tex_info, __global const uchar4 *tex8,
                             __global const float *lut8, __global const float2 *layer_offset,
                             __global const float4 *bg_image, __global float4 *frame)
{
    const int layer_count = P.layer_count, width = P.width, height = P.height;
    const float4 bg_colour = P.bg_colour;
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= width || y >= height)
        return;
    float4 acc = dt_background(bg_colour, bg_image, x, y, width);
    const float2 p = (float2)((float)x + 0.5f, (float)y + 0.5f);
    for (int l = 0; l < layer_count; ++l) {
        const int8 info = tex_info[l];
        const float2 u = p - layer_offset[l];
        /* Outside its crop a layer is transparent (raster.h), so skip it. */
        if (u.x >= (float)info.s1 && u.x < (float)(info.s1 + info.s3) &&
            u.y >= (float)info.s2 && u.y < (float)(info.s2 + info.s4))
            acc = dt_over(dt_sample(tex, tex8, lut8, info, u), acc);
    }
    frame[(size_t)y * width + x] = acc;
}
