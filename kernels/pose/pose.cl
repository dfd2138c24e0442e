/* pose.cl: modal coordinates -> deformed polylines, without stretching (METHOD.md section 6).
 *
 * Eq. 1 gives the lateral deflection v(x) = sum_r V_r(x / L) q_r. Each segment
 * k of the rest polyline is rotated by theta_k = atan(slope_k) towards its
 * normal (the rest tangent rotated by +90 degrees, (x, y) -> (-y, x) in
 * output pixels), and the segments are chained from the root, so every
 * segment keeps its length:
 *
 *     slope_k = sum_r q_r (V_r(s_{k+1}) - V_r(s_k)) / |e_k|       (slope_coef, from the host)
 *     d_{k+1} = d_k + (R(theta_k) - I) e_k,   d_0 = 0,   point_k = rest_k + d_k
 *
 * slope_k is dv/dx averaged over segment k (the secant), which equals the
 * midpoint slope to second order and makes the points reproduce eq. 1 exactly
 * for small deflections however coarse the polyline (the midpoint slope of a
 * one-segment skeleton would put mode 1's tip 16% too far, modes 2-4's wrong).
 *
 * A child skeleton (level >= 1) then moves rigidly with its parent: rotated by
 * the parent's world rotation at the attachment point A (segment attach_point,
 * fraction attach_t of the parent's rest polyline) about A, and translated by
 * the displacement of A:
 *
 *     point_k = rest_k + d_k + dA + (R_parent - I)(rest_k + d_k - A)
 *
 * Rotations are kept as (sin t, cos t - 1), never as angles: with m the slope,
 * sin t = m / sqrt(1 + m^2) and cos t - 1 = -m^2 / (sqrt(1 + m^2) (1 + sqrt(1 + m^2))),
 * exact and free of cancellation for small t, and composed as
 * (s, c)(s', c') = (s c' + s' c + s + s', c c' + c + c' - s s'). Displacements
 * are accumulated, not positions: at rest every term is exactly 0 and a point
 * is bit-identical to its rest position. Parents are posed before children
 * (one launch per level), so a child reads its parent's finished points.
 *
 * Work item (i, f): skeleton level_skels[i], output frame f.
 * Buffers:
 *   frame_row  [n_frames] int        modal row of each output frame
 *   modal      [rows][s_total][R_MAX] q (px)
 *   rest       [P] float2            rest points, output-frame pixels
 *   offsets    [S + 1] int           points of skeleton s: offsets[s] .. offsets[s+1]-1
 *   slope_coef [P][R_MAX]            slope of the segment starting at point k per unit q_r (1/px)
 *   parent, attach_point [S] int, attach_t [S]   attach_point = global index of the parent's segment start
 *   points     [n_frames][P] float2  deformed points (px)
 *   seg_rot    [n_frames][P] float2  world rotation (sin, cos - 1) of the segment starting at each point
 */
#include "common.h"

#ifndef R_MAX
#error "R_MAX (modes per skeleton, 1 to 4) must be defined by the host"
#endif

/* (R - I) e for the rotation rot = (sin t, cos t - 1) */
inline float2 rot_minus_identity(const float2 rot, const float2 e)
{
    return (float2)(rot.y * e.x - rot.x * e.y, rot.x * e.x + rot.y * e.y);
}

/* a after b, both as (sin, cos - 1) */
inline float2 compose(const float2 a, const float2 b)
{
    return (float2)(a.x * b.y + b.x * a.y + a.x + b.x, a.y * b.y + a.y + b.y - a.x * b.x);
}

__kernel void pose_level(const int s_total, const int n_points, __global const int *frame_row,
                         __global const float *modal, __global const float2 *rest, __global const int *offsets,
                         __global const float *slope_coef, __global const int *level_skels,
                         __global const int *parent, __global const int *attach_point,
                         __global const float *attach_t, __global float2 *points, __global float2 *seg_rot)
{
    const int s = level_skels[get_global_id(0)];
    const int f = get_global_id(1);
    const int first = offsets[s];
    const int last = offsets[s + 1] - 1;
    const size_t fp = (size_t)f * n_points;

    float q[R_MAX];
    for (int r = 0; r < R_MAX; ++r)
        q[r] = modal[((size_t)frame_row[f] * s_total + s) * R_MAX + r];

    /* the parent's frame at the attachment point */
    float2 dA = (float2)(0.0f);
    float2 A = (float2)(0.0f);
    float2 prot = (float2)(0.0f);             /* identity: sin 0, cos 0 - 1 */
    if (parent[s] >= 0) {
        const int ja = attach_point[s];
        const float t = attach_t[s];
        const float2 r0 = rest[ja], r1 = rest[ja + 1];
        const float2 d0 = points[fp + ja] - r0, d1 = points[fp + ja + 1] - r1;
        A = r0 + t * (r1 - r0);
        dA = d0 + t * (d1 - d0);
        prot = seg_rot[fp + ja];
    }

    float2 d = (float2)(0.0f);
    for (int k = first;; ++k) {
        const float2 rk = rest[k];
        points[fp + k] = rk + (d + dA + rot_minus_identity(prot, rk + d - A));
        if (k == last) {
            seg_rot[fp + k] = prot;           /* no segment starts here; keeps the buffer defined */
            break;
        }
        float m = 0.0f;
        for (int r = 0; r < R_MAX; ++r)
            m += q[r] * slope_coef[(size_t)k * R_MAX + r];
        const float root = sqrt(1.0f + m * m);
        const float2 rot = (float2)(m / root, -(m * m) / (root * (1.0f + root)));   /* theta = atan(m) */
        d += rot_minus_identity(rot, rest[k + 1] - rk);
        seg_rot[fp + k] = compose(prot, rot);
    }
}
