/* bin.cl: second stage of the rasterizer (METHOD.md section 8, "bin
 * triangles to screen tiles").
 *
 * bin_triangles: one work item per (triangle, frame) appends the triangle's
 *   index to the bin of every DT_TILE_SIZE^2 screen tile its pixel bounding box
 *   touches, less the tiles it provably covers no pixel centre of: where one
 *   edge function is negative at all four corners of the box of the tile's
 *   pixel centres (a linear function peaks at a corner), no centre of the tile
 *   passes that edge (cudaraster's coarse raster does the same). The tile stage
 *   would find nothing to draw there; a thin slanted triangle's box touches
 *   many such tiles. Bins have a fixed capacity per tile, planned by the host from the
 *   rest pose; the count keeps growing past the capacity and the overflow flag
 *   is raised, so the host learns exactly how much room each tile needed,
 *   re-sizes and reruns the batch: nothing is ever dropped (cudaraster's
 *   habit). Atomics scramble the order inside a bin; the tile stage sorts it
 *   back into drawing order.
 *
 * Buffers:
 *   tri_edge, tri_c  the edge functions from setup_triangles (raster.h)
 *   tri_bbox    int4 (F, T): inclusive pixel boxes from setup_triangles
 *               (x0 > x1 = culled)
 *   bin_offset  int (tiles + 1): bin of tile k is [bin_offset[k], bin_offset[k+1])
 *               inside a frame's slice of bin_total entries
 *   bin_count   int (F, tiles): zeroed by the host before the launch
 *   bins        int (F, bin_total): triangle indices
 *   overflow    int (1): set to 1 when any bin was too small
 */
#include "raster.h"

/* Whether the edge E(p) = a px + b py + c (subpixels) is negative at all four corners of the box
 * [x0, x1] x [y0, y1] of pixel centres (pixels, inclusive): then no pixel centre of it is covered. */
DT_INLINE int dt_edge_misses(const long a, const long b, const long c, const int x0, const int x1,
                             const int y0, const int y1)
{
    const long px = (long)(a > 0 ? x1 : x0) * DT_SUBPIXEL + DT_HALF_SUBPIXEL;
    const long py = (long)(b > 0 ? y1 : y0) * DT_SUBPIXEL + DT_HALF_SUBPIXEL;
    return a * px + b * py + c < 0;
}

__kernel void bin_triangles(const dt_raster_params P, __global const int8 *tri_edge, __global const long4 *tri_c,
                            __global const int4 *tri_bbox,
                            __global const int *bin_offset, __global int *bin_count, __global int *bins,
                            __global int *overflow)
{
    const int tri_count = P.tri_count, tiles_x = P.tiles_x, tile_count = P.tile_count, bin_total = P.bin_total;
    const int t = get_global_id(0);
    const int f = get_global_id(1);
    if (t >= tri_count)
        return;
    const size_t rec = (size_t)f * tri_count + t;
    const int4 box = tri_bbox[rec];
    if (box.x > box.z || box.y > box.w)
        return;
    const int8 e = tri_edge[rec];
    const long4 c = tri_c[rec];
    /* Boxes are clipped to the frame, so the coordinates are >= 0. */
    const int tx0 = box.x >> DT_TILE_LOG2, tx1 = box.z >> DT_TILE_LOG2;
    const int ty0 = box.y >> DT_TILE_LOG2, ty1 = box.w >> DT_TILE_LOG2;
    __global int *count = bin_count + (size_t)f * tile_count;
    __global int *frame_bins = bins + (size_t)f * bin_total;
    for (int ty = ty0; ty <= ty1; ++ty) {
        for (int tx = tx0; tx <= tx1; ++tx) {
            /* The tile's pixel centres inside the box (the box is inside the frame). */
            const int x0 = DT_MAX(tx << DT_TILE_LOG2, box.x), x1 = DT_MIN(((tx + 1) << DT_TILE_LOG2) - 1, box.z);
            const int y0 = DT_MAX(ty << DT_TILE_LOG2, box.y), y1 = DT_MIN(((ty + 1) << DT_TILE_LOG2) - 1, box.w);
            if (dt_edge_misses(e.s0, e.s3, c.x, x0, x1, y0, y1) || dt_edge_misses(e.s1, e.s4, c.y, x0, x1, y0, y1)
                || dt_edge_misses(e.s2, e.s5, c.z, x0, x1, y0, y1))
                continue;
            const int tile = ty * tiles_x + tx;
            const int slot = atomic_inc(count + tile);
            const int start = bin_offset[tile];
            if (slot < bin_offset[tile + 1] - start)
                frame_bins[start + slot] = t;
            else
                *overflow = 1;   /* every writer stores the same value: no atomic needed */
        }
    }
}
