/* raster_bin.cl: second stage of the rasterizer (METHOD.md section 8, "bin
 * triangles to screen tiles").
 *
 * bin_triangles: one work item per (triangle, frame) appends the triangle's
 *   index to the bin of every DT_TILE_SIZE^2 screen tile its pixel bounding box
 *   touches. Bins have a fixed capacity per tile, planned by the host from the
 *   rest pose; the count keeps growing past the capacity and the overflow flag
 *   is raised, so the host learns exactly how much room each tile needed,
 *   re-sizes and reruns the batch: nothing is ever dropped (cudaraster's
 *   habit). Atomics scramble the order inside a bin; the tile stage sorts it
 *   back into drawing order.
 *
 * Buffers:
 *   tri_bbox    int4 (F, T): inclusive pixel boxes from setup_triangles
 *               (x0 > x1 = culled)
 *   bin_offset  int (tiles + 1): bin of tile k is [bin_offset[k], bin_offset[k+1])
 *               inside a frame's slice of bin_total entries
 *   bin_count   int (F, tiles): zeroed by the host before the launch
 *   bins        int (F, bin_total): triangle indices
 *   overflow    int (1): set to 1 when any bin was too small
 */
#include "raster.h"

__kernel void bin_triangles(const dt_raster_params P, __global const int4 *tri_bbox,
                            __global const int *bin_offset, __global int *bin_count, __global int *bins,
                            __global int *overflow)
{
    const int tri_count = P.tri_count, tiles_x = P.tiles_x, tile_count = P.tile_count, bin_total = P.bin_total;
    const int t = get_global_id(0);
    const int f = get_global_id(1);
    if (t >= tri_count)
        return;
    const int4 box = tri_bbox[(size_t)f * tri_count + t];
    if (box.x > box.z || box.y > box.w)
        return;
    /* Boxes are clipped to the frame, so the coordinates are >= 0. */
    const int tx0 = box.x >> DT_TILE_LOG2, tx1 = box.z >> DT_TILE_LOG2;
    const int ty0 = box.y >> DT_TILE_LOG2, ty1 = box.w >> DT_TILE_LOG2;
    __global int *count = bin_count + (size_t)f * tile_count;
    __global int *frame_bins = bins + (size_t)f * bin_total;
    for (int ty = ty0; ty <= ty1; ++ty) {
        for (int tx = tx0; tx <= tx1; ++tx) {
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
