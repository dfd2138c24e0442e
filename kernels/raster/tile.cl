/* tile.cl: third stage of the rasterizer (METHOD.md sections 7 and 8).
 *
 * raster_tiles: one work group per DT_TILE_SIZE^2 screen tile and frame. The
 *   group sorts its bin back into drawing order (layer, then triangle: the
 *   binning atomics scrambled it), then every work item walks the sorted
 *   triangles over its own DT_RASTER_ITEM_W x DT_RASTER_ITEM_H block of pixels:
 *   for each pixel centre a triangle covers (exact fixed-point edge functions
 *   with the top-left rule, so shared edges are watertight), narrowed to the
 *   pixels whose samples can be non-zero (the triangle's sample window), it
 *   takes the rest position u = M p + c, the bilinear sample of the layer
 *   texture there, and composites it "over" the accumulated colour, which
 *   starts as the background. Walking triangles in drawing order composites
 *   layers back to front; at rest exactly one triangle of a layer covers each
 *   pixel, and where a deformation folds a layer over itself both triangles
 *   composite. Two ways to do it, chosen by DT_TILE_ALGO, give the same frames
 *   bit for bit (tests/test_raster.py):
 *
 *   DT_TILE_SPANS (0): triangle by triangle, row by row: each row's covered run
 *     found by exact integer division (dt_span), narrowed by the window
 *     (dt_window), and each pixel of the run sampled and composited at once.
 *     The GPU default (a pixel per work item: there is no row to speak of).
 *   DT_TILE_FRAGMENTS (1): the CPU default, in two passes over a private list
 *     of fragments (DT_FRAG_CAP of them; a full list is flushed, so any bin
 *     length works). Pass 1, per triangle and row: DT_LANES pixels at once in
 *     vector registers (edge functions as long vectors, the window as float
 *     compares: the same tests as dt_span and dt_window, so the same pixels),
 *     the run's first pixel and length from two reductions, and for the run
 *     the tap index and the weights of dt_sample computed lane by lane with
 *     its very operations, appended with unaligned vector stores: no branch
 *     per pixel, no division. Pass 2 composites the list in order. With
 *     DT_SKIP (asked for with Rasterizer(skip=True), off by default: on PoCL it
 *     costs what it saves; and only where raster/occlusion.py proves it exact
 *     for the scene) a pass in between reads each fragment's two-bit tap class (class8 /
 *     classf): a fragment whose four taps are all zero is dropped (it would
 *     composite as a no-op), and a fragment whose four taps all have alpha 1
 *     starts its pixel afresh: the fragments of that pixel before it are
 *     skipped (they are hidden: src + (1 - 1) dst = src). About half the
 *     samples of the 20,000-skeleton demo go that way.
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
 *   DT_TILE_ALGO  DT_TILE_SPANS or DT_TILE_FRAGMENTS (above); DT_SKIP 0 or 1,
 *       DT_FRAG_CAP and DT_SLOT_CAP (fragments and triangles a flush holds)
 *       for DT_TILE_FRAGMENTS; DT_VCOMP 1 (only with DT_ONLY8): pass 2 as
 *       dt_composite_v, the samples of a chunk of fragments in a loop the
 *       compiler can vectorise, then "over" in order (the same frames bit for bit).
 *   DT_PROF (bench/ab_tile.py, never the renderer): 1 builds the fragments
 *       and classifies them but composites nothing, 2 only builds them (the
 *       cost of pass 1), 3 also counts them per tile: pixel 0 of the tile gets
 *       (fragments, all-zero ones, hidden ones, triangles), pixel 1 (pass-1
 *       chunks, box pixels, 0, 0), in a float frame; 3 needs DT_SKIP's tables.
 *
 * Buffers: the setup records and textures of raster.h; tri_window float4 (T)
 * (u_x0, u_y0, u_x1, u_y1) per triangle, the rest positions in layer pixels
 * outside which its samples are zero; bins as in bin.cl; frames
 * (F, H, W) pixels of the DT_OUTPUT type; class8, classf the two-bit tap
 * classes of the tex8 and tex texels (raster/occlusion.py tap_classes: texel
 * i in bits 2 (i % 4) of byte i / 4; 1: the 2x2 taps from i all zero, 2: all
 * alpha 1), read only with DT_SKIP;
 * composite_bare writes float4 (H, W).
 */
#ifndef DT_PROF
#define DT_PROF 0              /* profiling builds only (bench/ab_tile.py; see the top of the file) */
#endif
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
#define DT_TILE_SPANS 0
#define DT_TILE_FRAGMENTS 1
#if !defined(DT_TILE_ALGO) || !defined(DT_SKIP)
#error "DT_TILE_ALGO and DT_SKIP must be defined by the host (raster/rasterizer.py)"
#endif
#ifndef DT_VCOMP
#define DT_VCOMP 0
#endif
#if DT_VCOMP && (!DT_ONLY8 || !defined(__ENDIAN_LITTLE__))
#error "DT_VCOMP needs DT_ONLY8 (every layer 8-bit) and a little-endian device"
#endif
#if DT_TILE_ALGO == DT_TILE_FRAGMENTS && (!defined(DT_FRAG_CAP) || !defined(DT_SLOT_CAP))
#error "DT_FRAG_CAP and DT_SLOT_CAP must be defined by the host for DT_TILE_FRAGMENTS"
#endif
#if !defined(DT_CELLS) || !defined(DT_COMPRESS)
#error "DT_CELLS and DT_COMPRESS must be defined by the host (raster/rasterizer.py)"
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

/* The three edge functions (raster.h) at the centre of pixel (xa, ya), in subpixels: both tile
 * algorithms start a triangle's rows from here. */
DT_INLINE void dt_edges_at(const int8 e, const long4 c, const int xa, const int ya, long *r0, long *r1, long *r2)
{
    const long px0 = (long)xa * DT_SUBPIXEL + DT_HALF_SUBPIXEL;
    const long py0 = (long)ya * DT_SUBPIXEL + DT_HALF_SUBPIXEL;
    *r0 = e.s0 * px0 + e.s3 * py0 + c.x;
    *r1 = e.s1 * px0 + e.s4 * py0 + c.y;
    *r2 = e.s2 * px0 + e.s5 * py0 + c.z;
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

/* The launch constants and buffers every tile pass reads, gathered so the passes take one argument. */
typedef struct {
    __global const int8 *tri_edge;
    __global const long4 *tri_c;
    __global const float8 *tri_map;
    __global const int4 *tri_bbox;
    __global const float4 *tri_window;
    __global const DT_TEX_T *tex;
    __global const int8 *tex_info;
    __global const uchar4 *tex8;
    __global const float *lut8;
    __global const ushort4 *tex16;
    __global const DT_LUT16_T *lut16;
    __global const uchar *class8, *classf;
    __global const uint4 *tri_cells;
    __global const int *bin;      /* this tile's sorted bin, n entries */
    int n;
    size_t rec0;                  /* f * tri_count: this frame's setup records */
    int rx0, ry0, rx1, ry1;       /* the item's pixel block, inclusive, inside the frame */
} dt_tile_args;

#if DT_TILE_ALGO == DT_TILE_SPANS

/* Triangle by triangle, row by row, pixel by pixel (see the top of the file). */
DT_INLINE void dt_tile_spans(const dt_tile_args *A, float4 *acc)
{
    const int rx0 = A->rx0, ry0 = A->ry0, rx1 = A->rx1, ry1 = A->ry1;
    for (int k = 0; k < A->n; ++k) {
        const int t = A->bin[k];
        const size_t rec = A->rec0 + t;
        const int4 box = A->tri_bbox[rec];
        const int xa = DT_MAX(box.x, rx0), xb = DT_MIN(box.z, rx1);   /* box clipped to the block */
        const int ya = DT_MAX(box.y, ry0), yb = DT_MIN(box.w, ry1);
        if (xa > xb || ya > yb)
            continue;                                        /* binned by box, misses this block */
        const int8 e = A->tri_edge[rec];
        const long4 c = A->tri_c[rec];
        const float8 m = A->tri_map[rec];
        const int8 info = A->tex_info[e.s6];
        const float4 win = A->tri_window[t];                /* rest positions of non-zero samples */
        const float inv_x = m.s6, inv_y = m.s7;                  /* 1 / m.s0, 1 / m.s2 (setup) */
        /* Edge functions at the first pixel centre of the box, stepped a row at a time. */
        long row0, row1, row2;
        dt_edges_at(e, c, xa, ya, &row0, &row1, &row2);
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
                acc[i] = dt_over(dt_sample(A->tex, A->tex8, A->lut8, A->tex16, A->lut16, info, u), acc[i]);   /* back to front */
            }
            row0 += sy0; row1 += sy1; row2 += sy2;
        }
    }
}

#else /* DT_TILE_FRAGMENTS */

/* Pass 1 works on DT_LANES pixels of a row at a time. */
#define DT_LANES 8
typedef long8 dt_longv;
typedef int8 dt_intv;
typedef float8 dt_floatv;
/* Unaligned vector stores: clang (PoCL) takes a typedef with a lowered alignment and emits one store
 * (its vstore8 is a library call); other compilers get the portable vstore8. */
#ifdef __clang__
typedef int8 dt_intv_u __attribute__((aligned(4)));
typedef float8 dt_floatv_u __attribute__((aligned(4)));
#define DT_STOREV_I(v, p) (*(dt_intv_u *)(p) = (v))
#define DT_STOREV_F(v, p) (*(dt_floatv_u *)(p) = (v))
#define DT_PREFETCH(p) __builtin_prefetch(p)
#else
#define DT_STOREV_I(v, p) vstore8((v), 0, (p))
#define DT_STOREV_F(v, p) vstore8((v), 0, (p))
#define DT_PREFETCH(p) prefetch((p), 1)
#endif
#define DT_LANE_IDS ((int8)(0, 1, 2, 3, 4, 5, 6, 7))
#define dt_convert_intv convert_int8
#define dt_convert_floatv convert_float8
#define dt_convert_longv convert_long8
/* The cells path of pass 1 (DT_CELLS) works on two rows of DT_LANES pixels at once, DT_LANES2 lanes,
 * and appends the lanes of a mask (bit l: lane l) to the fragment list in lane order: with AVX-512 on
 * clang (PoCL on such a CPU) one compress-store per array, else lane by lane (every lane stored at
 * the list's end, which moves on only for the lanes of the mask). */
#define DT_LANES2 16
typedef long16 dt_longw;
typedef int16 dt_intw;
typedef float16 dt_floatw;
#define DT_COL_IDS ((int16)(0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3, 4, 5, 6, 7))
#define DT_ROW_IDS ((int16)(0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1))
#if DT_COMPRESS && defined(__clang__) && defined(__AVX512F__) && defined(__AVX512DQ__)
typedef int dt_iv16 __attribute__((ext_vector_type(16)));
typedef float dt_fv16 __attribute__((ext_vector_type(16)));
#define DT_LANE_MASK(ok) ((uint)(ushort)__builtin_ia32_cvtd2mask512((dt_iv16)(ok)))
/* Compressed in a register, then stored whole (the list has room past its end): the store form of
 * vpcompressd is several times slower on Intel cores. */
typedef int dt_iv16_u __attribute__((ext_vector_type(16), aligned(4)));
typedef float dt_fv16_u __attribute__((ext_vector_type(16), aligned(4)));
#define DT_APPEND_I(v, mk, p) \
    (*(dt_iv16_u *)(p) = __builtin_ia32_compresssi512_mask((dt_iv16)(v), (dt_iv16)(0), (ushort)(mk)))
#define DT_APPEND_F(v, mk, p) \
    (*(dt_fv16_u *)(p) = __builtin_ia32_compresssf512_mask((dt_fv16)(v), (dt_fv16)(0.0f), (ushort)(mk)))
#define DT_POPCOUNT(mk) __builtin_popcount(mk)
#define DT_APPEND4(vwx, vwy, vi, vp, mk, F, n)                                         \
    {                                                                                  \
        DT_APPEND_F((vwx), (mk), (F)->wx + (n));                                       \
        DT_APPEND_F((vwy), (mk), (F)->wy + (n));                                       \
        DT_APPEND_I((vi), (mk), (F)->i00 + (n));                                       \
        DT_APPEND_I((vp), (mk), (F)->pix + (n));                                       \
    }
#else
DT_INLINE uint dt_lane_mask(const int16 ok) {
    const int16 b = ok & (int16)(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384, 32768);
    const int8 c = b.lo | b.hi;
    const int4 d = c.lo | c.hi;
    const int2 e = d.lo | d.hi;
    return (uint)(e.x | e.y);
}
#define DT_LANE_MASK(ok) dt_lane_mask(ok)
/* The four arrays of a chunk in one loop: the list's end is stepped once for all of them (measured
 * 1.07x the tile stage's CPU time on Intel's runtime against a loop per array). */
#define DT_APPEND4(vwx, vwy, vi, vp, mk, F, n)                                         \
    {                                                                                  \
        float a_[DT_LANES2], b_[DT_LANES2];                                            \
        int c_[DT_LANES2], d_[DT_LANES2];                                              \
        vstore16((vwx), 0, a_); vstore16((vwy), 0, b_);                                \
        vstore16((vi), 0, c_); vstore16((vp), 0, d_);                                  \
        int k_ = (n);                                                                  \
        for (int l_ = 0; l_ < DT_LANES2; ++l_) {                                       \
            (F)->wx[k_] = a_[l_]; (F)->wy[k_] = b_[l_];                                \
            (F)->i00[k_] = c_[l_]; (F)->pix[k_] = d_[l_];                              \
            k_ += ((mk) >> l_) & 1;                                                    \
        }                                                                              \
    }
#define DT_POPCOUNT(mk) popcount(mk)
#endif

/* Sum and minimum of the lanes (written out: PoCL's vector builtins are calls). */
DT_INLINE int dt_hsum(const int8 a) { const int4 b = a.lo + a.hi; const int2 c = b.lo + b.hi; return c.x + c.y; }
DT_INLINE int dt_hmin(const int8 a) {
    const int4 b = DT_MIN(a.lo, a.hi);
    const int2 c = DT_MIN(b.lo, b.hi);
    return DT_MIN(c.x, c.y);
}

/* The fragment list: per fragment the tap index i00 and weights of dt_sample, the texel row stride
 * of its layer, and (slot << 16) | pixel, slot indexing the triangles of the flush. */
typedef struct {
    int i00[DT_FRAG_CAP + DT_LANES2];     /* room for a whole chunk's stores past the last fragment */
    float wx[DT_FRAG_CAP + DT_LANES2];
    float wy[DT_FRAG_CAP + DT_LANES2];
    int pix[DT_FRAG_CAP + DT_LANES2];
} dt_frags;

/* dt_window's bounds before it rounds them: pixel x of the row passes iff lo <= x <= hi, the same
 * pixels dt_window keeps (it clamps the bounds to the row and takes ceil / floor, which selects the
 * same integers; NaN bounds, from a NaN map, keep no pixel in both). */
DT_INLINE float2 dt_window_bounds(const float a, const float inv_a, const float b, const float wlo, const float whi)
{
    if (a == 0.0f) {                                          /* u constant along the row */
        const int inside = b >= wlo && b <= whi;
        return (float2)(inside ? -INFINITY : INFINITY, INFINITY);
    }
    const float p0 = (wlo - b) * inv_a, p1 = (whi - b) * inv_a;
    return (float2)(DT_MIN(p0, p1) - 0.5f - DT_WINDOW_SLACK, DT_MAX(p0, p1) - 0.5f + DT_WINDOW_SLACK);
}

DT_INLINE float4 dt_bilerp(const float4 t00, const float4 t10, const float4 t01, const float4 t11,
                           const float wx, const float wy)
{
    const float4 top = t00 + (t10 - t00) * wx;               /* dt_sample's lerps */
    const float4 bottom = t01 + (t11 - t01) * wx;
    return top + (bottom - top) * wy;
}

/* DT_SKIP: drop the fragments whose taps are all zero and note in start[] each pixel's last fragment
 * whose taps all have alpha 1 (its index counted over the whole tile, from gbase); the texels of
 * the kept ones are prefetched for pass 2. Returns how many are kept (compacted in place). */
DT_INLINE int dt_classify(const dt_tile_args *A, const int nf, const int gbase, dt_frags *F,
                          const int8 *sinfo, int *start)
{
    int nc = 0;
    for (int j = 0; j < nf; ++j) {
        const int i00 = F->i00[j], r = F->pix[j];
        const float wx = F->wx[j], wy = F->wy[j];
        const int8 info = sinfo[r >> 16];
        const uchar bits = (info.s5 ? A->class8 : A->classf)[i00 >> 2];
        const int cls = (bits >> ((i00 & 3) * 2)) & 3;
        if (cls == 2)
            start[r & 0xFFFF] = gbase + nc;
        if (info.s5) {
            DT_PREFETCH(A->tex8 + i00);
            DT_PREFETCH(A->tex8 + i00 + info.s3);
        }
        F->i00[nc] = i00; F->wx[nc] = wx; F->wy[nc] = wy; F->pix[nc] = r;
        nc += cls != 1;
    }
    return nc;
}

/* Pass 2: the fragments' samples composited in order (those hidden by a later opaque one skipped). */
DT_INLINE void dt_composite(const dt_tile_args *A, const int nc, const int gbase, const dt_frags *F,
                            const int8 *sinfo, const int *start, float4 *acc)
{
    for (int j = 0; j < nc; ++j) {
        const int r = F->pix[j];
        const int i = r & 0xFFFF;
#if DT_SKIP
        if (gbase + j < start[i])
            continue;
#endif
        const int8 info = sinfo[r >> 16];
        const int i00 = F->i00[j], w = info.s3;
        float4 t00, t10, t01, t11;
        DT_TAPS(A->tex, A->tex8, A->lut8, A->tex16, A->lut16, info, i00, w, t00, t10, t01, t11)   /* as dt_sample */
        acc[i] = dt_over(dt_bilerp(t00, t10, t01, t11, F->wx[j], F->wy[j]), acc[i]);   /* back to front */
    }
}

#if DT_VCOMP
/* Pass 2 for 8-bit layers only (DT_ONLY8), in two loops per chunk of DT_VCHUNK fragments: the samples
 * (four taps decoded by lut8 and the lerps of dt_bilerp, channel by channel: the same operations in
 * the same order, so the same floats) into private arrays, in a loop without a dependence from one
 * fragment to the next, which PoCL's compiler vectorises (gathers of the taps and of the table: with
 * DT_SKIP x1.05 the tile stage's CPU time at 20,000 skeletons; Intel's runtime gains nothing,
 * docs/DESIGN.md); then
 * "over" fragment by fragment in order, as dt_composite (with DT_SKIP, the hidden ones are sampled but
 * not composited). sw: the crop width of each slot. The taps are read as little-endian uints. */
#ifndef DT_VCHUNK
#define DT_VCHUNK 64                   /* fragments a chunk of dt_composite_v samples at once */
#endif
#define DT_DEC8(c, sh) lut[(((c) >> 24) << 8) + (((c) >> (sh)) & 255u)]
#define DT_LERP8(sh, out)                                                                      \
    {                                                                                          \
        const float a00 = DT_DEC8(c00, sh), a10 = DT_DEC8(c10, sh);                            \
        const float a01 = DT_DEC8(c01, sh), a11 = DT_DEC8(c11, sh);                            \
        const float top = a00 + (a10 - a00) * wx, bottom = a01 + (a11 - a01) * wx;             \
        out = top + (bottom - top) * wy;                                                       \
    }
DT_INLINE void dt_composite_v(const dt_tile_args *A, const int nc, const int gbase, const dt_frags *F,
                              const int *sw, const int *start, float4 *acc)
{
    __global const uint *t8 = (__global const uint *)A->tex8;     /* uchar4 (x, y, z, w): x lowest */
    __global const float *lut = A->lut8;
    __global const float *alut = A->lut8 + DT_LUT8_ALPHA;
    float sr[DT_VCHUNK], sg[DT_VCHUNK], sb[DT_VCHUNK], sa[DT_VCHUNK];
    for (int j0 = 0; j0 < nc; j0 += DT_VCHUNK) {
        const int m = DT_MIN(DT_VCHUNK, nc - j0);
        for (int l = 0; l < m; ++l) {
            const int j = j0 + l;
            const int i00 = F->i00[j], w = sw[F->pix[j] >> 16];
            const float wx = F->wx[j], wy = F->wy[j];
            const uint c00 = t8[i00], c10 = t8[i00 + 1], c01 = t8[i00 + w], c11 = t8[i00 + w + 1];
            DT_LERP8(0, sr[l])
            DT_LERP8(8, sg[l])
            DT_LERP8(16, sb[l])
            const float a00 = alut[c00 >> 24], a10 = alut[c10 >> 24], a01 = alut[c01 >> 24], a11 = alut[c11 >> 24];
            const float top = a00 + (a10 - a00) * wx, bottom = a01 + (a11 - a01) * wx;
            sa[l] = top + (bottom - top) * wy;
        }
        for (int l = 0; l < m; ++l) {
            const int i = F->pix[j0 + l] & 0xFFFF;
#if DT_SKIP
            if (gbase + j0 + l < start[i])
                continue;
#endif
            acc[i] = dt_over((float4)(sr[l], sg[l], sb[l], sa[l]), acc[i]);   /* back to front */
        }
    }
}
#endif

/* dt_sample's tap index i00 and weights wx, wy for the lanes' rest positions (ux, uy), vectors of
 * float type VF and int type VI (8 or 16 lanes), converted by CVT_I / CVT_F: its operations, in its
 * order, lane by lane. */
#define DT_LANE_TAPS(VF, VI, CVT_I, CVT_F, ux, uy, ox, oy, twf, thf, tw, th, base, wx, wy, i00)         \
    {                                                                                              \
        const VF fx_ = DT_CLAMP((ux) - (ox) - 0.5f, (VF)(-1.0f), (VF)(twf));                        \
        const VF fy_ = DT_CLAMP((uy) - (oy) - 0.5f, (VF)(-1.0f), (VF)(thf));                        \
        VI x0_ = CVT_I(fx_), y0_ = CVT_I(fy_);                  /* truncates towards zero */        \
        x0_ = fx_ < CVT_F(x0_) ? x0_ - 1 : x0_;                  /* ... so this is floor */          \
        y0_ = fy_ < CVT_F(y0_) ? y0_ - 1 : y0_;                                                    \
        x0_ = DT_CLAMP(x0_, (VI)(0), (VI)((tw) - 2));                                              \
        y0_ = DT_CLAMP(y0_, (VI)(0), (VI)((th) - 2));                                              \
        wx = DT_CLAMP(fx_ - CVT_F(x0_), (VF)(0.0f), (VF)(1.0f));                                   \
        wy = DT_CLAMP(fy_ - CVT_F(y0_), (VF)(0.0f), (VF)(1.0f));                                   \
        i00 = (base) + y0_ * (tw) + x0_;                                                           \
    }

#if DT_CELLS
/* Pass 1 for one triangle over the block, with its window cells (raster/atlas.py support_cells):
 * rows y and y + 1 at once, DT_LANES columns each, every lane at its own pixel; a lane is kept where
 * the edges accept its pixel (the same test as dt_span), and its rest position lies in the window and
 * in a cell that can sample a visible texel (the samples dropped are zero: exact where cells are on).
 * The kept lanes need not be one run: they are appended by mask. */
DT_INLINE void dt_fragments_of(const dt_tile_args *A, const int t, const int xa, const int xb, const int ya,
                               const int yb, const int slot, const int8 info, dt_frags *F, int *nf)
{
    const size_t rec = A->rec0 + t;
    const int8 e = A->tri_edge[rec];
    const long4 c = A->tri_c[rec];
    const float8 m = A->tri_map[rec];
    const float4 win = A->tri_window[t];
    const uint4 cr = A->tri_cells[t];
    const float cell_sx = as_float(cr.z), cell_sy = as_float(cr.w);
    long row0, row1, row2;
    dt_edges_at(e, c, xa, ya, &row0, &row1, &row2);
    const dt_intw col = DT_COL_IDS, rowi = DT_ROW_IDS;
    const dt_floatw colf = convert_float16(col);
    const dt_longw coll = convert_long16(col), rowl = convert_long16(rowi);
    const long sy0 = (long)e.s3 * DT_SUBPIXEL, sy1 = (long)e.s4 * DT_SUBPIXEL, sy2 = (long)e.s5 * DT_SUBPIXEL;
    /* Each lane's edge offsets from the first pixel of its chunk (column, then row). */
    const dt_longw o0 = coll * ((long)e.s0 * DT_SUBPIXEL) + rowl * sy0;
    const dt_longw o1 = coll * ((long)e.s1 * DT_SUBPIXEL) + rowl * sy1;
    const dt_longw o2 = coll * ((long)e.s2 * DT_SUBPIXEL) + rowl * sy2;
    const long cs0 = (long)e.s0 * (DT_SUBPIXEL * DT_LANES), cs1 = (long)e.s1 * (DT_SUBPIXEL * DT_LANES);
    const long cs2 = (long)e.s2 * (DT_SUBPIXEL * DT_LANES);
    /* Where every edge value the lanes can meet (columns xa .. xb + DT_LANES - 1, rows ya .. yb + 1) fits
     * in 32 bits, the edges are tested in int lanes (half the vector work of long lanes): a small
     * triangle's always do. */
    const long span_x = (long)(xb - xa + DT_LANES) * DT_SUBPIXEL, span_y = (long)(yb - ya + 2) * DT_SUBPIXEL;
    const long reach = DT_MAX(DT_MAX(DT_LABS(row0) + DT_LABS((long)e.s0) * span_x + DT_LABS((long)e.s3) * span_y,
                                     DT_LABS(row1) + DT_LABS((long)e.s1) * span_x + DT_LABS((long)e.s4) * span_y),
                              DT_LABS(row2) + DT_LABS((long)e.s2) * span_x + DT_LABS((long)e.s5) * span_y);
    const int narrow = reach < 0x7FFFFFFFL;
    const dt_intw n0 = convert_int16(o0), n1 = convert_int16(o1), n2 = convert_int16(o2);
    const int tw = info.s3, th = info.s4;
    const float ox = (float)info.s1, oy = (float)info.s2, twf = (float)tw, thf = (float)th;
    const dt_intw pix0 = col + rowi * DT_RASTER_ITEM_W + ((slot << 16) - A->rx0 - A->ry0 * DT_RASTER_ITEM_W);
    int n = *nf;
    for (int y = ya; y <= yb; y += 2) {
        const float py0 = (float)y + 0.5f, py1 = (float)(y + 1) + 0.5f;
        /* Lanes 0-7: row y; lanes 8-15: row y + 1 (none past the box). */
        const dt_floatw py = (dt_floatw)((float8)(py0), (float8)(py1));
        const dt_intw rows_in = rowi <= yb - y;
        const int pixy = y * DT_RASTER_ITEM_W;
        long c0 = row0, c1 = row1, c2 = row2;
        row0 += 2 * sy0; row1 += 2 * sy1; row2 += 2 * sy2;
        for (int cx = xa; cx <= xb; cx += DT_LANES) {
            dt_intw edges_in;                                               /* all three edges >= 0 */
            if (narrow) {
                edges_in = (((int)c0 + n0) | ((int)c1 + n1) | ((int)c2 + n2)) >= 0;
            } else {
                const dt_longw ev = (c0 + o0) | (c1 + o1) | (c2 + o2);       /* sign bit: some edge < 0 */
                edges_in = convert_int16(ev >= 0);
            }
            c0 += cs0; c1 += cs1; c2 += cs2;
            const dt_floatw xf = (float)cx + colf;
            const dt_floatw px = xf + 0.5f;
            const dt_floatw ux = m.s0 * px + m.s1 * py + m.s4, uy = m.s2 * px + m.s3 * py + m.s5;
            const dt_intw ccx = DT_CLAMP(convert_int16((ux - win.x) * cell_sx), (dt_intw)(0), (dt_intw)(7));
            const dt_intw ccy = DT_CLAMP(convert_int16((uy - win.y) * cell_sy), (dt_intw)(0), (dt_intw)(7));
            const dt_intw cell = ccy * 8 + ccx;                              /* bit of the 64 */
            const uint16 cell_word = cell < 32 ? (uint16)(cr.x) : (uint16)(cr.y);
            const dt_intw in_cell = as_int16((cell_word >> as_uint16(cell & 31)) & 1u);
            /* The window tested on each lane's own rest position: outside it the sample is zero,
             * so this drops no more than cells may (dt_window's pixel bounds need a setup per row). */
            const dt_intw ok = rows_in & (col <= xb - cx) & edges_in & (ux >= win.x) & (ux <= win.z)
                               & (uy >= win.y) & (uy <= win.w) & (in_cell != 0);
            /* No branch on an empty mask (half the chunks, unpredictably): appending none is a no-op. */
            const uint mk = DT_LANE_MASK(ok);
            dt_floatw wx, wy;
            dt_intw i00;
            DT_LANE_TAPS(dt_floatw, dt_intw, convert_int16, convert_float16, ux, uy, ox, oy, twf, thf, tw, th,
                         info.s0, wx, wy, i00)
            DT_APPEND4(wx, wy, i00, pix0 + (pixy + cx), mk, F, n)
            n += DT_POPCOUNT(mk);
        }
    }
    *nf = n;
}

#else /* !DT_CELLS */

/* Pass 1 for one triangle over the block: its fragments appended to F from F[*nf], tagged with
 * slot. The covered pixels of a row are one run (each edge bounds it on one side, and so does each
 * window bound); a chunk of DT_LANES pixels holds a part of it, found from the lanes that pass. */
DT_INLINE void dt_fragments_of(const dt_tile_args *A, const int t, const int xa, const int xb, const int ya,
                               const int yb, const int slot, const int8 info, dt_frags *F, int *nf)
{
    const size_t rec = A->rec0 + t;
    const int8 e = A->tri_edge[rec];
    const long4 c = A->tri_c[rec];
    const float8 m = A->tri_map[rec];
    const float4 win = A->tri_window[t];
    const float inv_x = m.s6, inv_y = m.s7;                  /* 1 / m.s0, 1 / m.s2 (setup) */
    long row0, row1, row2;
    dt_edges_at(e, c, xa, ya, &row0, &row1, &row2);
    const dt_intv lane = DT_LANE_IDS;
    const dt_longv lanel = dt_convert_longv(lane);
    const dt_floatv lanef = dt_convert_floatv(lane);
    const dt_longv sx0 = lanel * ((long)e.s0 * DT_SUBPIXEL), sx1 = lanel * ((long)e.s1 * DT_SUBPIXEL);
    const dt_longv sx2 = lanel * ((long)e.s2 * DT_SUBPIXEL);
    const long cs0 = (long)e.s0 * (DT_SUBPIXEL * DT_LANES), cs1 = (long)e.s1 * (DT_SUBPIXEL * DT_LANES);
    const long cs2 = (long)e.s2 * (DT_SUBPIXEL * DT_LANES);
    const long sy0 = (long)e.s3 * DT_SUBPIXEL, sy1 = (long)e.s4 * DT_SUBPIXEL, sy2 = (long)e.s5 * DT_SUBPIXEL;
    const int tw = info.s3, th = info.s4;
    const float ox = (float)info.s1, oy = (float)info.s2, twf = (float)tw, thf = (float)th;
    const int tag = (slot << 16) - A->rx0 - A->ry0 * DT_RASTER_ITEM_W;
    int n = *nf;
    for (int y = ya; y <= yb; ++y) {
        const float py = (float)y + 0.5f;
        const float2 bx = dt_window_bounds(m.s0, inv_x, m.s1 * py + m.s4, win.x, win.z);
        const float2 by = dt_window_bounds(m.s2, inv_y, m.s3 * py + m.s5, win.y, win.w);
        long c0 = row0, c1 = row1, c2 = row2;
        row0 += sy0; row1 += sy1; row2 += sy2;
        for (int cx = xa; cx <= xb; cx += DT_LANES) {
            const dt_longv ev = (c0 + sx0) | (c1 + sx1) | (c2 + sx2);      /* sign bit: some edge < 0 */
            c0 += cs0; c1 += cs1; c2 += cs2;
            const dt_floatv xf = (float)cx + lanef;
            const dt_intv ok = (lane <= xb - cx) & dt_convert_intv(ev >= 0) & (xf >= bx.x) & (xf <= bx.y)
                               & (xf >= by.x) & (xf <= by.y);
            const int count = -dt_hsum(ok);
            if (count == 0)
                continue;
            const int first = dt_hmin(ok ? lane : (dt_intv)(DT_LANES));
            /* Lane l for pixel cx + first + l, so the run's lanes are the first count: stored whole. */
            const dt_floatv px = ((float)(cx + first) + lanef) + 0.5f;
            const dt_floatv ux = m.s0 * px + m.s1 * py + m.s4, uy = m.s2 * px + m.s3 * py + m.s5;
            dt_floatv wx, wy;
            dt_intv i00;
            DT_LANE_TAPS(dt_floatv, dt_intv, dt_convert_intv, dt_convert_floatv, ux, uy, ox, oy, twf, thf, tw,
                         th, info.s0, wx, wy, i00)
            DT_STOREV_F(wx, F->wx + n);
            DT_STOREV_F(wy, F->wy + n);
            DT_STOREV_I(i00, F->i00 + n);
            DT_STOREV_I(lane + (tag + y * DT_RASTER_ITEM_W + cx + first), F->pix + n);
            n += count;
        }
    }
    *nf = n;
}

#endif /* DT_CELLS */

/* The two passes over the bin, flushing the fragment list whenever the next triangle might not fit. */
DT_INLINE void dt_tile_fragments(const dt_tile_args *A, float4 *acc)
{
    int start[DT_ITEM_PIXELS];                               /* DT_SKIP: where each pixel starts */
    for (int i = 0; i < DT_ITEM_PIXELS; ++i)
        start[i] = 0;
    dt_frags F;
    int8 sinfo[DT_SLOT_CAP];                                 /* the layer of each slot */
#if DT_VCOMP
    int sw[DT_SLOT_CAP];                                     /* ... and its crop width */
#endif
    int nf = 0, ns = 0, gbase = 0;
#if DT_PROF == 3
    int cnt[DT_ITEM_PIXELS], hid[DT_ITEM_PIXELS];           /* per pixel: non-zero fragments, hidden ones */
    for (int i = 0; i < DT_ITEM_PIXELS; ++i)
        cnt[i] = hid[i] = 0;
    int st_frag = 0, st_zero = 0, st_tri = 0, st_chunk = 0, st_box = 0;
#endif
    for (int k = 0; k <= A->n; ++k) {
        int t = 0, xa = 0, xb = -1, ya = 0, yb = -1;
        if (k < A->n) {
            t = A->bin[k];
            const int4 box = A->tri_bbox[A->rec0 + t];
            xa = DT_MAX(box.x, A->rx0); xb = DT_MIN(box.z, A->rx1);   /* box clipped to the block */
            ya = DT_MAX(box.y, A->ry0); yb = DT_MIN(box.w, A->ry1);
            if (xa > xb || ya > yb)
                continue;                                    /* binned by box, misses this block */
        }
        if (k == A->n || nf + (xb - xa + 1) * (yb - ya + 1) > DT_FRAG_CAP || ns == DT_SLOT_CAP) {
#if DT_SKIP && DT_PROF < 2
            const int nc = dt_classify(A, nf, gbase, &F, sinfo, start);
#else
            const int nc = nf;
#endif
#if DT_PROF == 3
            for (int j = 0; j < nf; ++j) {                   /* count them by tap class */
                const int i00 = F.i00[j], r = F.pix[j];
                const uchar bits = (sinfo[r >> 16].s5 ? A->class8 : A->classf)[i00 >> 2];
                const int cls = (bits >> ((i00 & 3) * 2)) & 3;
                if (cls == 2)
                    hid[r & 0xFFFF] = cnt[r & 0xFFFF];       /* the pixel's non-zero ones so far are hidden */
                cnt[r & 0xFFFF] += cls != 1;
                st_zero += cls == 1;
            }
            st_frag += nf;
#endif
#if DT_PROF
            acc[0].x += (float)nc;                           /* profiling: no compositing */
#elif DT_VCOMP
            dt_composite_v(A, nc, gbase, &F, sw, start, acc);
#else
            dt_composite(A, nc, gbase, &F, sinfo, start, acc);
#endif
            gbase += nc;
            nf = 0;
            ns = 0;
            if (k == A->n)
                break;
        }
        const int8 info = A->tex_info[A->tri_edge[A->rec0 + t].s6];
        const int nf0 = nf;
        dt_fragments_of(A, t, xa, xb, ya, yb, ns, info, &F, &nf);
        if (nf > nf0) {
#if DT_VCOMP
            sw[ns] = info.s3;
#endif
            sinfo[ns++] = info;
        }
#if DT_PROF == 3
        st_tri += 1;                                         /* triangles, pass-1 chunks, box pixels walked */
        st_chunk += ((yb - ya + 2) / 2) * ((xb - xa + DT_LANES) / DT_LANES);
        st_box += (xb - xa + 1) * (yb - ya + 1);
#endif
    }
#if DT_PROF == 3
    int st_hid = 0;
    for (int i = 0; i < DT_ITEM_PIXELS; ++i) st_hid += hid[i];
    acc[0] = (float4)((float)st_frag, (float)st_zero, (float)st_hid, (float)st_tri);
    acc[1] = (float4)((float)st_chunk, (float)st_box, 0.0f, 0.0f);
#endif
}

#endif /* DT_TILE_ALGO */

__kernel __attribute__((reqd_work_group_size(DT_ITEMS_PER_TILE, 1, 1)))
void raster_tiles(const dt_raster_params P, __global const int8 *tri_edge, __global const long4 *tri_c,
                  __global const float8 *tri_map, __global const int4 *tri_bbox,
                  __global const float4 *tri_window,
                  __global int *bins, __global const int *bin_offset, __global const int *bin_count,
                  __global const DT_TEX_T *tex, __global const int8 *tex_info,
                  __global const uchar4 *tex8, __global const float *lut8,
                  __global const ushort4 *tex16, __global const DT_LUT16_T *lut16,
                  __global const float4 *bg_image, __global const uchar *code_lut,
                  __global const float *code_thr, __global DT_OUT_T *frames,
                  __global const uchar *class8, __global const uchar *classf, __global const uint4 *tri_cells)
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
    const int rx1 = DT_MIN(rx0 + DT_RASTER_ITEM_W, width) - 1;   /* inclusive, inside the frame */
    const int ry1 = DT_MIN(ry0 + DT_RASTER_ITEM_H, height) - 1;
    if (rx0 > rx1 || ry0 > ry1)
        return;                                              /* block past the frame's edge */

    float4 acc[DT_ITEM_PIXELS];
    for (int y = ry0; y <= ry1; ++y)
        for (int x = rx0; x <= rx1; ++x)
            acc[(y - ry0) * DT_RASTER_ITEM_W + (x - rx0)] = dt_background(bg_colour, bg_image, x, y, width);

    const dt_tile_args A = {tri_edge, tri_c, tri_map, tri_bbox, tri_window, tex, tex_info, tex8, lut8,
                            tex16, lut16, class8, classf, tri_cells, bin, n, (size_t)f * tri_count,
                            rx0, ry0, rx1, ry1};
#if DT_TILE_ALGO == DT_TILE_SPANS
    dt_tile_spans(&A, acc);
#else
    dt_tile_fragments(&A, acc);
#endif

    const size_t frame0 = (size_t)f * width * height;
    for (int y = ry0; y <= ry1; ++y)
        for (int x = rx0; x <= rx1; ++x)
            DT_STORE(frames, frame0 + (size_t)y * width + x, acc[(y - ry0) * DT_RASTER_ITEM_W + (x - rx0)]);
}

__kernel void composite_bare(const dt_raster_params P, __global const DT_TEX_T *tex,
                             __global const int8 *tex_info, __global const uchar4 *tex8,
                             __global const float *lut8, __global const ushort4 *tex16,
                             __global const DT_LUT16_T *lut16, __global const float2 *layer_offset,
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
            acc = dt_over(dt_sample(tex, tex8, lut8, tex16, lut16, info, u), acc);
    }
    frame[(size_t)y * width + x] = acc;
}
