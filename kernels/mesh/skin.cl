/* skin.cl: skinning of the layer meshes (METHOD.md section 7, "each vertex is
 * bound to the skeleton(s) that own the pixels around it: a point on a
 * segment plus an offset in that segment's frame, blended across joints and
 * between nearby skeletons").
 *
 * skin_vertices: one work item per (vertex, frame). Binding k of a vertex is
 *   (skeleton, segment j, along, normal, weight). On a polyline P the frame is
 *     C = P_j + (along / l_j) (P_{j+1} - P_j)      l_j: rest segment length
 *     T = t_j, or within a joint window of half-width h (rest pixels) the
 *         normalised blend of the two segments' unit tangents, weight
 *         1/2 +- along' / (2h) (linear through the joint, continuous)
 *     N = (-T.y, T.x)
 *   and the bound point is C + normal N. The vertex moves by
 *     sum_k weight_k [ (C'_k - C_k) + normal_k (N'_k - N_k) ]
 *   (primed: on the deformed polyline, unprimed: on the rest polyline, both
 *   evaluated by the same code), which is sum_k w_k (C'_k + d_k N'_k) - v for a
 *   vertex owned by skeletons (the weights sum to 1), written as a
 *   displacement so that an undeformed pose returns the rest position bit for
 *   bit, and a vertex no skeleton owns (weights 0) stays exactly where it is.
 *   Below the root of a skeleton without parent (segment 0, along < 0) the
 *   displacement fades linearly to zero over root_fade pixels: the ground
 *   stays still.
 *
 * Buffers (output-frame pixels throughout):
 *   rest_points  float2 (P)      rest polylines, rig layout (offsets)
 *   points       float2 (F, P)   deformed polylines of the frames
 *   offsets      int (S+1)       skeleton s has points offsets[s] .. offsets[s+1]-1
 *   seg_len      float (P)       rest length of the segment starting at a point
 *   half_window  float (P)       joint window half-width at a point (0 at ends)
 *   root_fade    float (S)       fade width below the root, 0 for a child skeleton
 *   vertex_rest  float2 (V)      rest vertex positions
 *   bind_skel, bind_seg  int2 (V); bind_along, bind_normal, bind_weight float2 (V)
 *   out          float2 (F, V)   deformed vertex positions
 */
#include "common.h"

/* Curve point and normal of the skinning frame on polyline pts. */
inline void dt_frame(__global const float2 *pts, const int g, const int seg, const int nseg, const float along,
                     __global const float *seg_len, __global const float *half_window,
                     float2 *C, float2 *N)
{
    const float2 a = pts[g], b = pts[g + 1];
    const float l = seg_len[g];
    *C = a + (along / l) * (b - a);
    const float2 t = normalize(b - a);
    float2 T = t;
    const float h0 = half_window[g], h1 = half_window[g + 1];
    if (seg > 0 && along < h0) {                       /* window of the joint at the segment's start */
        const float2 tp = normalize(a - pts[g - 1]);
        const float beta = clamp(0.5f + 0.5f * along / h0, 0.0f, 1.0f);
        T = normalize((1.0f - beta) * tp + beta * t);
    } else if (seg < nseg - 1 && along > l - h1) {     /* window of the joint at its end */
        const float2 tn = normalize(pts[g + 2] - b);
        const float beta = clamp(0.5f * (along - (l - h1)) / h1, 0.0f, 1.0f);
        T = normalize((1.0f - beta) * t + beta * tn);
    }
    *N = (float2)(-T.y, T.x);
}

__kernel void skin_vertices(__global const float2 *rest_points, __global const float2 *points, const int point_count,
                            __global const int *offsets, __global const float *seg_len,
                            __global const float *half_window, __global const float *root_fade,
                            __global const float2 *vertex_rest, __global const int2 *bind_skel,
                            __global const int2 *bind_seg, __global const float2 *bind_along,
                            __global const float2 *bind_normal, __global const float2 *bind_weight,
                            const int vertex_count, __global float2 *out)
{
    const int v = get_global_id(0);
    const int f = get_global_id(1);
    if (v >= vertex_count)
        return;
    __global const float2 *def = points + (size_t)f * point_count;
    const int2 skel = bind_skel[v];
    const int2 segs = bind_seg[v];
    const float2 along = bind_along[v], normal = bind_normal[v], weight = bind_weight[v];
    float2 disp = (float2)(0.0f);
    for (int k = 0; k < 2; ++k) {
        const int s = k == 0 ? skel.x : skel.y;
        if (s < 0)
            continue;
        const int seg = k == 0 ? segs.x : segs.y;
        const float al = k == 0 ? along.x : along.y;
        const float d = k == 0 ? normal.x : normal.y;
        const float w = k == 0 ? weight.x : weight.y;
        const int first = offsets[s];
        const int nseg = offsets[s + 1] - first - 1;
        const int g = first + seg;
        float2 C0, N0, C1, N1;
        dt_frame(rest_points, g, seg, nseg, al, seg_len, half_window, &C0, &N0);
        dt_frame(def, g, seg, nseg, al, seg_len, half_window, &C1, &N1);
        float2 dk = (C1 - C0) + d * (N1 - N0);
        const float fade = root_fade[s];
        if (seg == 0 && al < 0.0f && fade > 0.0f)
            dk *= clamp(1.0f + al / fade, 0.0f, 1.0f);
        disp += w * dk;
    }
    out[(size_t)f * vertex_count + v] = vertex_rest[v] + disp;
}
