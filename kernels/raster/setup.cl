/* setup.cl: first stage of the rasterizer (METHOD.md sections 7 and 8).
 *
 * setup_triangles: per triangle and frame, snaps the deformed vertices to
 *   fixed point, orients the triangle, and writes
 *   - the three edge functions with the top-left fill rule folded into C,
 *   - the inclusive pixel bounding box clipped to the frame (empty = culled),
 *   - the inverse-affine map from screen pixels to rest layer pixels
 *     (METHOD.md section 7, "deformed triangles map back to rest positions
 *     affinely"): u = M p + c with M = R adj(D) / det(D), D the screen edge
 *     matrix and R the rest edge matrix. Computed in that order an
 *     undeformed triangle (R == D) gets M = I exactly, so a rest-pose render
 *     reproduces the layer composite.
 *   Record layouts are documented in raster.h.
 *
 * Buffers:
 *   vertices   float2 (F_all, V): deformed vertices, output-frame pixels;
 *              this launch reads frames frame0 .. frame0 + get_global_size(1) - 1
 *   triangles  int4 (T): (i0, i1, i2, layer), global vertex indices, in the
 *              global drawing order (layer, then triangle)
 *   rest       float2 (V): rest vertex positions in their layer's pixels
 */
#include "raster.h"

/* Top-left rule for the edge a -> b of a triangle with positive area (y down):
 * a pixel centre exactly on the edge is covered when the edge is a top edge
 * (horizontal, pointing +x) or a left edge (pointing -y). The neighbour that
 * shares the edge runs it the other way, so exactly one of the two covers it.
 * Returns the bias added to C: E >= 0 then means E > 0, or E == 0 on a
 * top-left edge. */
DT_INLINE long dt_edge_bias(const int dx, const int dy) { return (dy < 0 || (dy == 0 && dx > 0)) ? 0 : -1; }

/* Fixed-point snap, round half away from zero. Any deterministic rounding is
 * watertight (a shared vertex snaps to the same point in every triangle); this
 * one avoids PoCL's library call for convert_int_rte. */
DT_INLINE int dt_snap(const float x) {
    const float s = DT_CLAMP(x * (float)DT_SUBPIXEL, -DT_COORD_LIMIT, DT_COORD_LIMIT);
    return (int)(s + (s >= 0.0f ? 0.5f : -0.5f));
}

/* One edge, a -> b: E(p) = (b - a) x (p - a) = A px + B py + C. */
#define DT_EDGE(i, ax, ay, bx, by)                                              \
    const int A##i = -((by) - (ay)), B##i = (bx) - (ax);                        \
    const long C##i = -((long)A##i * (ax) + (long)B##i * (ay)) + dt_edge_bias(B##i, -A##i)

__kernel void setup_triangles(const dt_raster_params P, __global const float2 *vertices,
                              __global const int4 *triangles, __global const float2 *rest,
                              __global int8 *tri_edge, __global long4 *tri_c,
                              __global float8 *tri_map, __global int4 *tri_bbox)
{
    const int vertex_count = P.vertex_count, frame0 = P.frame0, tri_count = P.tri_count;
    const int width = P.width, height = P.height;
    const int t = get_global_id(0);
    const int f = get_global_id(1);
    if (t >= tri_count)
        return;
    const size_t out = (size_t)f * tri_count + t;
    const int4 tri = triangles[t];
    __global const float2 *vf = vertices + (size_t)(frame0 + f) * vertex_count;
    float2 p0 = vf[tri.x], p1 = vf[tri.y], p2 = vf[tri.z];
    float2 r0 = rest[tri.x], r1 = rest[tri.y], r2 = rest[tri.z];

    const int4 culled = (int4)(1, 1, 0, 0);
    /* x != x: NaN. Nothing sensible to draw. */
    if (p0.x != p0.x || p0.y != p0.y || p1.x != p1.x || p1.y != p1.y || p2.x != p2.x || p2.y != p2.y) {
        tri_bbox[out] = culled;
        return;
    }
    int q0x = dt_snap(p0.x), q0y = dt_snap(p0.y);
    int q1x = dt_snap(p1.x), q1y = dt_snap(p1.y);
    int q2x = dt_snap(p2.x), q2y = dt_snap(p2.y);
    const long area2 = (long)(q1x - q0x) * (q2y - q0y) - (long)(q1y - q0y) * (q2x - q0x);
    if (area2 == 0) {                                       /* degenerate after snapping: covers no pixel */
        tri_bbox[out] = culled;
        return;
    }
    if (area2 < 0) {
        /* A triangle flipped by the deformation (a fold) is still drawn: make it
         * positive so the same edge tests apply. The affine map does not depend
         * on the vertex order, only on the vertex-to-rest correspondence. */
        int ti = q1x; q1x = q2x; q2x = ti;
        ti = q1y; q1y = q2y; q2y = ti;
        float2 tp = p1; p1 = p2; p2 = tp;
        float2 tr = r1; r1 = r2; r2 = tr;
    }

    /* Edge i is opposite vertex i, positive inside. */
    DT_EDGE(0, q1x, q1y, q2x, q2y);
    DT_EDGE(1, q2x, q2y, q0x, q0y);
    DT_EDGE(2, q0x, q0y, q1x, q1y);

    /* Pixels whose centres x * S + S/2 lie in [min, max] of the snapped box:
     * x from ceil((min - S/2) / S) to floor((max - S/2) / S); >> is an
     * arithmetic shift on signed ints in OpenCL C, so it floors. */
    const int minx = DT_MIN(q0x, DT_MIN(q1x, q2x)), maxx = DT_MAX(q0x, DT_MAX(q1x, q2x));
    const int miny = DT_MIN(q0y, DT_MIN(q1y, q2y)), maxy = DT_MAX(q0y, DT_MAX(q1y, q2y));
    int4 box;
    box.x = DT_MAX(-((DT_HALF_SUBPIXEL - minx) >> DT_SUBPIXEL_LOG2), 0);
    box.y = DT_MAX(-((DT_HALF_SUBPIXEL - miny) >> DT_SUBPIXEL_LOG2), 0);
    box.z = DT_MIN((maxx - DT_HALF_SUBPIXEL) >> DT_SUBPIXEL_LOG2, width - 1);
    box.w = DT_MIN((maxy - DT_HALF_SUBPIXEL) >> DT_SUBPIXEL_LOG2, height - 1);
    if (box.x > box.z || box.y > box.w)
        box = culled;

    /* Inverse-affine map, from the float vertices (not the snapped ones: the
     * map must send every vertex onto its rest position, so that neighbouring
     * triangles agree along their shared edge and the map is the piecewise-
     * affine one of the exported mesh). p1 - p0 is exact (Sterbenz) for nearby
     * vertices, so an undeformed triangle at an integer layer offset has
     * D == R bit for bit, and M = I exactly. */
    const float d00 = p1.x - p0.x, d01 = p2.x - p0.x;
    const float d10 = p1.y - p0.y, d11 = p2.y - p0.y;
    const float r00 = r1.x - r0.x, r01 = r2.x - r0.x;
    const float r10 = r1.y - r0.y, r11 = r2.y - r0.y;
    const float det = d00 * d11 - d01 * d10;
    if (det == 0.0f) {                                      /* degenerate in float: covers ~nothing */
        tri_bbox[out] = culled;
        return;
    }
    const float n00 = r00 * d11 - r01 * d10;   /* R adj(D), adj(D) = [[d11, -d01], [-d10, d00]] */
    const float n01 = r01 * d00 - r00 * d01;
    const float n10 = r10 * d11 - r11 * d10;
    const float n11 = r11 * d00 - r10 * d01;
    const float m00 = dt_exact_div(n00, det), m01 = n01 / det;
    const float m10 = n10 / det, m11 = dt_exact_div(n11, det);
    /* c maps the vertex p0 onto its rest position r0. */
    const float c0 = r0.x - (m00 * p0.x + m01 * p0.y);
    const float c1 = r0.y - (m10 * p0.x + m11 * p0.y);

    tri_edge[out] = (int8)(A0, A1, A2, B0, B1, B2, tri.w, 0);
    tri_c[out] = (long4)(C0, C1, C2, 0);
    /* 1 / m00 and 1 / m10 (0 for 0): the tile stage's window bounds along a row divide by them. */
    const float i00 = m00 != 0.0f ? 1.0f / m00 : 0.0f, i10 = m10 != 0.0f ? 1.0f / m10 : 0.0f;
    tri_map[out] = (float8)(m00, m01, m10, m11, c0, c1, i00, i10);
    tri_bbox[out] = box;
}
