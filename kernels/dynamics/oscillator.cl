/* oscillator.cl: the modal oscillators of every skeleton, integrated exactly
 * (METHOD.md eq. 2, section 4), and the base excitation of child skeletons
 * (section 5).
 *
 * integrate: one work item = DT_VEC_WIDTH skeletons (the lanes of floatV) x
 * all R_MAX modes, looping over time; get_global_id(1) picks a job (a run of
 * frames from a stored state). Per step of h = 1 / (fps * SUBSTEPS) seconds,
 * with the modal force F linear between the nodes k and k + 1:
 *
 *     y_{k+1} = P y_k + g0 F_k + g1 F_{k+1}          (exact for that force)
 *     q = m . y      q'' = ma . y + beta F           (eq. 2 solved for q'')
 *
 * P, g0, g1, m, ma come from the host (dyntex_cl/mechanics.py, float64, then
 * rounded) in a basis that keeps float32 error small: a scaled rotation for
 * underdamped modes, the diagonal eigenbasis for overdamped ones.
 * The force of skeleton s at node k (units: normalised drag, see wind.py):
 *
 *     F = gw_s (f_s(k) - mean_s) + gb_s a_s(k)
 *     f_s = |V| (n.d u + n.d_perp v),  u = 1 + I g,  v = I_v h,  |V| = sqrt(u^2 + v^2)
 *
 * g, h read from the wind table at node k - delay_s (integer part shift_s,
 * interpolation weight w_s); a_s is the base acceleration (px/s^2) of a child's
 * root on the parent, from the base_excitation kernel below (HAS_BASE).
 * Skeletons with fewer modes, and padding lanes, have all coefficients 0.
 *
 * Launch constants: dt_integrate_params p (dynamics.h). Buffers (s_pad = skeletons of the level
 * rounded up to DT_VEC_WIDTH; float unless noted; "[a][b]" = row-major, last index fastest):
 *   coef      [NCOEF][R_MAX][s_pad]   rows C_*, in the order of oscillator.py COEF_ROWS (-D)
 *   par       [NPAR][s_pad]           P_WEIGHT, P_ALONG (n.d), P_ACROSS (n.d_perp), P_MEAN
 *   shift     [s_pad] int             delay in whole steps, 0 <= shift < table_len
 *   drive     [3 + R_MAX][s_pad]      gw, gb, out_gain, qbar[r] (px)
 *   wind_tab  [W] float4              (g[j-1], g[j], h[j-1], h[j]), node j = p.tab_off + row
 *                                     (mod table_len) at t = j h; table_len = F * SUBSTEPS, jobs
 *                                     lie within frames [0, F]; W = table_len with tab_off = 0, or
 *                                     a window holding every node the launch's jobs read
 *   jobs      [n_jobs][4] int         first frame (a multiple of CKPT_FRAMES), frames to
 *                                     step, source checkpoint (-1: state_in), first buffer block
 *   state_in, state_out [2][R_MAX][s_pad]   y (px)
 *   ckpt      [n_ckpt][2][R_MAX][s_pad]     y at every CKPT_FRAMES-th frame
 *   base      [n_blk][KNODES][s_pad]        a_s at the nodes of each block (px/s^2)
 *   moments   [n_blk][NMOM][s_pad]          per block, sums over its frames of the linearised
 *                                           posed-tip displacement d = out_gain sum_r e_r (m . y)
 *                                           (px, 2-D, e_r from mechanics.tip_vectors): d_x, d_y
 *                                           and |d|^2 = d_x^2 + d_y^2 (px^2)
 *   rec_off   [n_jobs + 1] int, rec_list [n][2] int: (frame within the job, output row), sorted
 *   modal     [rows][s_total][R_MAX]        q = out_gain m.y + qbar (px), lanes scattered by skel_index
 *   acc       [n_blk][KNODES][n_slots][R_MAX]  q'' (px/s^2) of the lanes with acc_slot >= 0
 * KNODES = CKPT_FRAMES * SUBSTEPS + 1: a block's nodes, both ends included, so
 * that a block's force never depends on the block before (chunking invariance).
 * p.flags (runtime, uniform): F_WRITE_CKPT, F_WRITE_MOMENTS, F_RECORD_MODAL,
 * F_WRITE_STATE select the outputs; -D HAS_BASE and RECORD_ACCEL the inner loop's.
 *
 * Every quantity a frame gets is computed from the checkpoint at or before it
 * with the same operations whatever else is requested: that is what makes a
 * frame bit-identical in any chunking of a range.
 */
#include "common.h"
#include "dynamics.h"

#ifndef R_MAX
#error "R_MAX (modes per skeleton, 1 to 4) must be defined by the host"
#endif
#ifndef SUBSTEPS
#error "SUBSTEPS (integration steps per frame) must be defined by the host"
#endif
#ifndef CKPT_FRAMES
#error "CKPT_FRAMES (frames between checkpoints) must be defined by the host"
#endif
#ifndef HAS_BASE
#error "HAS_BASE (0 or 1: read the base acceleration buffer) must be defined by the host"
#endif
#ifndef RECORD_ACCEL
#error "RECORD_ACCEL (0 or 1: write q'' at every node) must be defined by the host"
#endif

#if !defined(G_D) || !defined(G_C) || !defined(G_LEVER_P) || !defined(G_LEVER_C) || !defined(G_NORMAL) || !defined(NGEO)
#error "the geometry rows (G_*, NGEO) must be defined by the host (dynamics/oscillator.py geo_defines)"
#endif

#define KNODES (CKPT_FRAMES * SUBSTEPS + 1)

/* Whole-vector loads and stores through vector pointers. Every offset used
 * here is a multiple of DT_VEC_WIDTH floats (s_pad is, and s0 is) and OpenCL
 * buffers are aligned far beyond that, so these are aligned accesses. They
 * replace vloadV/vstoreV in the loop because PoCL 3.0 does not inline those
 * builtins: each became a function call that spilled every vector register,
 * and the step ran 2x slower. */
#define LDV(p) (*(__global const floatV *)(p))
#define LDI(p) (*(__global const intV *)(p))
#define STV(v, p) (*(__global floatV *)(p) = (v))

/* The gather of wind_drag: lane i reads wind_tab[j_i]. Spelled out per width
 * (a loop through a private array cost 25% more on PoCL). */
#if DT_VEC_WIDTH == 1
#define DT_GATHER const float4 e0 = wind_tab[j];
#define DT_PICK(c) (e0.c)
#elif DT_VEC_WIDTH == 2
#define DT_GATHER const float4 e0 = wind_tab[j.s0], e1 = wind_tab[j.s1];
#define DT_PICK(c) ((float2)(e0.c, e1.c))
#elif DT_VEC_WIDTH == 4
#define DT_GATHER const float4 e0 = wind_tab[j.s0], e1 = wind_tab[j.s1], e2 = wind_tab[j.s2], e3 = wind_tab[j.s3];
#define DT_PICK(c) ((float4)(e0.c, e1.c, e2.c, e3.c))
#elif DT_VEC_WIDTH == 8
#define DT_GATHER const float4 e0 = wind_tab[j.s0], e1 = wind_tab[j.s1], e2 = wind_tab[j.s2], e3 = wind_tab[j.s3], \
                               e4 = wind_tab[j.s4], e5 = wind_tab[j.s5], e6 = wind_tab[j.s6], e7 = wind_tab[j.s7];
#define DT_PICK(c) ((float8)(e0.c, e1.c, e2.c, e3.c, e4.c, e5.c, e6.c, e7.c))
#elif DT_VEC_WIDTH == 16
#define DT_GATHER const float4 e0 = wind_tab[j.s0], e1 = wind_tab[j.s1], e2 = wind_tab[j.s2], e3 = wind_tab[j.s3], \
                               e4 = wind_tab[j.s4], e5 = wind_tab[j.s5], e6 = wind_tab[j.s6], e7 = wind_tab[j.s7], \
                               e8 = wind_tab[j.s8], e9 = wind_tab[j.s9], ea = wind_tab[j.sa], eb = wind_tab[j.sb], \
                               ec = wind_tab[j.sc], ed = wind_tab[j.sd], ee = wind_tab[j.se], ef = wind_tab[j.sf];
#define DT_PICK(c) ((float16)(e0.c, e1.c, e2.c, e3.c, e4.c, e5.c, e6.c, e7.c, \
                              e8.c, e9.c, ea.c, eb.c, ec.c, ed.c, ee.c, ef.c))
#else
#error "DT_VEC_WIDTH must be 1, 2, 4, 8 or 16"
#endif

#define COEF(c, r) LDV(coef + ((size_t)((c) * R_MAX + (r))) * s_pad + s0)

/* Normalised fluctuating drag of the lanes at wind-table index j (node k - shift). */
inline floatV wind_drag(const intV j, __global const float4 *wind_tab, const floatV weight, const floatV along,
                        const floatV across, const floatV mean, const float turb, const float turb_v)
{
    DT_GATHER                                                            /* each lane has its own delay */
    const floatV gv = weight * DT_PICK(x) + (1.0f - weight) * DT_PICK(y);   /* g(t_k - delay) */
    const floatV hv = weight * DT_PICK(z) + (1.0f - weight) * DT_PICK(w);   /* h: components z, w */
    const floatV u = 1.0f + turb * gv;                                   /* along-wind, units of U */
    const floatV v = turb_v * hv;                                        /* cross-wind */
    return sqrt(u * u + v * v) * (u * along + v * across) - mean;        /* n . |V| V, mean removed */
}

#if RECORD_ACCEL
/* q'' = out_gain (ma . y + beta F) at one node, scattered to the slots of the
 * lanes that have one (parents of base-excited children): acc_node[slot][R_MAX]. */
inline void write_accel(__global float *acc_node, const int *slot, const floatV *y0, const floatV *y1,
                        const floatV fk, const floatV out_gain, __global const float *coef, const int s_pad,
                        const int s0)
{
    for (int r = 0; r < R_MAX; ++r) {
        const floatV av = out_gain * (COEF(C_A0, r) * y0[r] + COEF(C_A1, r) * y1[r] + COEF(C_BETA, r) * fk);
        const float *qa = (const float *)&av;           /* the lanes, to scatter */
        for (int i = 0; i < DT_VEC_WIDTH; ++i)
            if (slot[i] >= 0)
                acc_node[slot[i] * R_MAX + r] = qa[i];
    }
}
#endif

__kernel void integrate(const dt_integrate_params p, __global const float *coef, __global const float *par, __global const int *shift,
                        __global const float *drive, __global const float4 *wind_tab,
                        __global const int *jobs, __global const float *state_in, __global float *state_out,
                        __global float *ckpt, __global const float *base, __global float *moments,
                        __global const int *rec_off, __global const int *rec_list, __global float *modal,
                        __global const int *skel_index, __global float *acc, __global const int *acc_slot)
{
    const int s_pad = p.s_pad, table_len = p.table_len, flags = p.flags, s_total = p.s_total, n_slots = p.n_slots;
    const float turb = p.turb, turb_v = p.turb_v;
    const int s0 = get_global_id(0) * DT_VEC_WIDTH;
    const int job = get_global_id(1);
    const int first_frame = jobs[4 * job];
    const int n_int = jobs[4 * job + 1];
    const int src = jobs[4 * job + 2];
    const int blk0 = jobs[4 * job + 3];

    const floatV weight = LDV(par + P_WEIGHT * s_pad + s0);
    const floatV along = LDV(par + P_ALONG * s_pad + s0);
    const floatV across = LDV(par + P_ACROSS * s_pad + s0);
    const floatV mean = LDV(par + P_MEAN * s_pad + s0);
    const intV shift_v = LDI(shift + s0);
    const floatV gw = LDV(drive + D_GW * s_pad + s0);
#if HAS_BASE
    const floatV gb = LDV(drive + D_GB * s_pad + s0);
#endif
    const floatV out_gain = LDV(drive + D_OUT * s_pad + s0);

    floatV y0[R_MAX], y1[R_MAX];
    {
        __global const float *st = src < 0 ? state_in : ckpt + (size_t)src * 2 * R_MAX * s_pad;
        for (int r = 0; r < R_MAX; ++r) {
            y0[r] = LDV(st + (size_t)r * s_pad + s0);
            y1[r] = LDV(st + (size_t)(R_MAX + r) * s_pad + s0);
        }
    }

#if RECORD_ACCEL
    int slot[DT_VEC_WIDTH];
    int any_slot = 0;
    for (int i = 0; i < DT_VEC_WIDTH; ++i) {
        slot[i] = acc_slot[s0 + i];
        any_slot |= slot[i] >= 0;
    }
#endif

    /* moment sums of d_x, d_y, |d|^2 and their Kahan compensations */
    floatV sx = (floatV)(0.0f), sy = (floatV)(0.0f), s2 = (floatV)(0.0f);
    floatV cx = (floatV)(0.0f), cy = (floatV)(0.0f), c2 = (floatV)(0.0f);
    int rec = rec_off[job];
    const int rec_end = rec_off[job + 1];
    intV j = (intV)(0);
    floatV fk = (floatV)(0.0f);

    for (int fl = 0;; ++fl) {
        const int frame = first_frame + fl;
        const int in_blk = fl % CKPT_FRAMES;
        const int blk = blk0 + fl / CKPT_FRAMES;

        if (in_blk == 0 && fl < n_int) {
            /* A block starts: store the state, and take F_k from this block's own
             * nodes (the previous block's last node is the same time, but a block
             * must not depend on the one before). */
            if (flags & F_WRITE_CKPT) {
                __global float *ck = ckpt + (size_t)(frame / CKPT_FRAMES) * 2 * R_MAX * s_pad;
                for (int r = 0; r < R_MAX; ++r) {
                    STV(y0[r], ck + (size_t)r * s_pad + s0);
                    STV(y1[r], ck + (size_t)(R_MAX + r) * s_pad + s0);
                }
            }
            j = (intV)(frame * SUBSTEPS) - shift_v;                 /* in (-table_len, table_len] */
            j = j < 0 ? j + table_len : j;
            j = j >= table_len ? j - table_len : j;
            j -= p.tab_off;                                         /* the row of the window */
            j = j < 0 ? j + table_len : j;
            fk = gw * wind_drag(j, wind_tab, weight, along, across, mean, turb, turb_v);
#if HAS_BASE
            fk += gb * LDV(base + ((size_t)blk * KNODES) * s_pad + s0);
#endif
        }

        if ((flags & F_RECORD_MODAL) && rec < rec_end && rec_list[2 * rec] == fl) {
            const int row = rec_list[2 * rec + 1];
            ++rec;
            for (int r = 0; r < R_MAX; ++r) {
                const floatV qv = out_gain * (COEF(C_M0, r) * y0[r] + COEF(C_M1, r) * y1[r])
                                + LDV(drive + (size_t)(D_QBAR + r) * s_pad + s0);
                const float *qa = (const float *)&qv;           /* the lanes, to scatter */
                for (int i = 0; i < DT_VEC_WIDTH; ++i) {
                    const int s = skel_index[s0 + i];
                    if (s >= 0)
                        modal[((size_t)row * s_total + s) * R_MAX + r] = qa[i];
                }
            }
        }
        if ((flags & F_WRITE_MOMENTS) && fl < n_int) {
            /* The 2-D posed tip, not the scalar V_r(1) q_r: a curved skeleton's
             * segments turn about their own directions (mechanics.tip_vectors). */
            floatV dx = (floatV)(0.0f), dy = (floatV)(0.0f);
            for (int r = 0; r < R_MAX; ++r) {
                const floatV qr = COEF(C_M0, r) * y0[r] + COEF(C_M1, r) * y1[r];
                dx += COEF(C_EX, r) * qr;
                dy += COEF(C_EY, r) * qr;
            }
            dx *= out_gain;
            dy *= out_gain;
            /* Kahan-compensated: the host sums the blocks in float64, and the gains
             * must match the sway to float rounding (the amplitude is exact). */
            const floatV ax = dx - cx, tx = sx + ax;
            cx = (tx - sx) - ax;
            sx = tx;
            const floatV ay = dy - cy, ty = sy + ay;
            cy = (ty - sy) - ay;
            sy = ty;
            const floatV a2 = (dx * dx + dy * dy) - c2, t2 = s2 + a2;
            c2 = (t2 - s2) - a2;
            s2 = t2;
            if (in_blk == CKPT_FRAMES - 1 || fl + 1 == n_int) {
                STV(sx, moments + ((size_t)blk * NMOM) * s_pad + s0);
                STV(sy, moments + ((size_t)blk * NMOM + 1) * s_pad + s0);
                STV(s2, moments + ((size_t)blk * NMOM + 2) * s_pad + s0);
                sx = sy = s2 = cx = cy = c2 = (floatV)(0.0f);
            }
        }
        if (fl == n_int)
            break;

        for (int sub = 0; sub < SUBSTEPS; ++sub) {
            const int node = in_blk * SUBSTEPS + sub;
#if RECORD_ACCEL
            if (any_slot)
                write_accel(acc + ((size_t)blk * KNODES + node) * n_slots * R_MAX, slot, y0, y1, fk, out_gain,
                            coef, s_pad, s0);
#endif
            j += 1;
            j = j >= table_len ? j - table_len : j;
            floatV fk1 = gw * wind_drag(j, wind_tab, weight, along, across, mean, turb, turb_v);
#if HAS_BASE
            fk1 += gb * LDV(base + ((size_t)blk * KNODES + node + 1) * s_pad + s0);
#endif
            for (int r = 0; r < R_MAX; ++r) {
                const floatV n0 = COEF(C_P00, r) * y0[r] + COEF(C_P01, r) * y1[r]
                                + COEF(C_G00, r) * fk + COEF(C_G10, r) * fk1;
                const floatV n1 = COEF(C_P10, r) * y0[r] + COEF(C_P11, r) * y1[r]
                                + COEF(C_G01, r) * fk + COEF(C_G11, r) * fk1;
                y0[r] = n0;
                y1[r] = n1;
            }
            fk = fk1;
        }
#if RECORD_ACCEL
        /* the block's (or the job's) last node, with the force of this block */
        if (any_slot && (in_blk == CKPT_FRAMES - 1 || fl + 1 == n_int))
            write_accel(acc + ((size_t)blk * KNODES + (in_blk + 1) * SUBSTEPS) * n_slots * R_MAX, slot, y0, y1, fk,
                        out_gain, coef, s_pad, s0);
#endif
    }

    if (flags & F_WRITE_STATE) {
        for (int r = 0; r < R_MAX; ++r) {
            STV(y0[r], state_out + (size_t)r * s_pad + s0);
            STV(y1[r], state_out + (size_t)(R_MAX + r) * s_pad + s0);
        }
    }
}

/* base_excitation: the acceleration that drives each child skeleton (METHOD.md
 * section 5), at every node of every block, from its parent's q'' (the acc
 * buffer written by integrate with RECORD_ACCEL) and the parent's own frame
 * motion. Linearised kinematics of the pose (pose.cl): a child's frame
 * translates with its attachment point A on the parent and turns with the
 * parent's tangent there; its root sits at A + lever_c.
 *
 *     a_A     = a_P + alpha_P x (A - A_P) + sum_r q''_r D_r     attachment point (px/s^2)
 *     alpha_A = alpha_P + sum_r q''_r C_r                       tangent angle (rad/s^2)
 *     a_root  = a_A + alpha_A x lever_c,   base = n_child . a_root
 *
 * (a_P, alpha_P: the parent's own frame, zero for a root skeleton; "x" is the
 * planar cross product alpha x (x, y) = alpha (-y, x); D_r = the displacement
 * of A per unit q_r of the parent, C_r = the slope of the parent's segment at A.)
 *
 * Work item (c, node, blk): child c of the level, node of block blk. Launch constants:
 * dt_base_params p (dynamics.h). Buffers:
 *   acc        [n_blk][KNODES][n_slots][R_MAX]       parent q'' by parent slot
 *   frame_prev [n_blk][KNODES][3][s_pad_prev]        the parent level's (a_x, a_y, alpha)
 *   geo        [NGEO][s_pad]                          G_D (2 R_MAX rows: D_r x, y), G_C (R_MAX), lever_p (2),
 *                                                     lever_c (2), normal (2)
 *   link       [2][s_pad] int                         parent slot, parent index in its level (-1: root)
 *   frame_out  [n_blk][KNODES][3][s_pad]              this level's (a_x, a_y, alpha), if write_frame
 *   base_out   [n_blk][KNODES][s_pad]                 n . a_root, 0 in padding lanes
 */

__kernel void base_excitation(const dt_base_params p, __global const float *acc, __global const float *frame_prev,
                              __global const float *geo, __global const int *link, __global float *frame_out,
                              __global float *base_out)
{
    const int s_pad = p.s_pad, n_child = p.n_child, n_slots = p.n_slots, s_pad_prev = p.s_pad_prev;
    const int write_frame = p.write_frame;
    const int c = get_global_id(0);
    const int node = get_global_id(1);
    const int blk = get_global_id(2);
    const size_t bn = (size_t)blk * KNODES + node;
    if (c >= n_child) {
        base_out[bn * s_pad + c] = 0.0f;
        if (write_frame)
            for (int k = 0; k < 3; ++k)
                frame_out[(bn * 3 + k) * s_pad + c] = 0.0f;
        return;
    }
    const int slot = link[c];
    const int pl = link[s_pad + c];
    float ax = 0.0f, ay = 0.0f, alpha = 0.0f;
    if (pl >= 0) {
        const float apx = frame_prev[(bn * 3 + 0) * s_pad_prev + pl];
        const float apy = frame_prev[(bn * 3 + 1) * s_pad_prev + pl];
        const float alp = frame_prev[(bn * 3 + 2) * s_pad_prev + pl];
        const float lx = geo[G_LEVER_P * s_pad + c], ly = geo[(G_LEVER_P + 1) * s_pad + c];
        ax = apx - alp * ly;                 /* the parent's frame turns about its own attachment */
        ay = apy + alp * lx;
        alpha = alp;
    }
    for (int r = 0; r < R_MAX; ++r) {
        const float qdd = acc[(bn * n_slots + slot) * R_MAX + r];
        ax += qdd * geo[(G_D + 2 * r) * s_pad + c];
        ay += qdd * geo[(G_D + 2 * r + 1) * s_pad + c];
        alpha += qdd * geo[(G_C + r) * s_pad + c];
    }
    if (write_frame) {                       /* only when a deeper level needs this level's frame */
        frame_out[(bn * 3 + 0) * s_pad + c] = ax;
        frame_out[(bn * 3 + 1) * s_pad + c] = ay;
        frame_out[(bn * 3 + 2) * s_pad + c] = alpha;
    }
    const float lx = geo[G_LEVER_C * s_pad + c], ly = geo[(G_LEVER_C + 1) * s_pad + c];
    const float rx = ax - alpha * ly;        /* the child's root, lever_c from the attachment */
    const float ry = ay + alpha * lx;
    base_out[bn * s_pad + c] = geo[G_NORMAL * s_pad + c] * rx + geo[(G_NORMAL + 1) * s_pad + c] * ry;
}
