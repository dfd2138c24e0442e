/* periodic.cl: the T-periodic initial state of every oscillator (METHOD.md eq. 3, section 4).
 *
 * Let p(t) be the response from rest to the force applied only for 0 <= t < T,
 * and x(T) = p(T) its state at the end of the period. For n >= 1 every shifted
 * term of eq. 3 is a free decay, p(t + n T) = Phi(t) Phi_T^(n-1) x(T), so the
 * periodic solution P(t) = sum_{n>=0} p(t + n T) starts from
 *
 *     x0 = P(0) = sum_{n=1..N} Phi_T^(n-1) x(T)        the sketch's sum of N shifts
 *        -> (I - Phi_T)^-1 x(T)                         as N -> infinity (closed form)
 *
 * and continues as P(t) = p(t) + Phi(t) x0, which the oscillator kernel
 * integrates from x0. periodic_truncated is the sum (the sketch's method),
 * periodic_closed the closed form; the tests check one against the other.
 *
 * Phi_T is the transition over one period of the float32 recurrence that
 * oscillator.cl runs (computed on the host in float64), and Minv = (I - Phi_T)^-1.
 *
 * One work item per oscillator i (all modes of all skeletons of a level, flat);
 * n oscillators; states in the oscillator kernel's layout:
 *   y_end, y0   [2][n]    component, oscillator (px)
 *   minv, phi_t [4][n]    row-major 2x2: (0,0), (0,1), (1,0), (1,1)
 * Launch constants: dt_periodic_params p (dynamics.h): n, n_shifts.
 */
#include "dynamics.h"

__kernel void periodic_closed(const dt_periodic_params p, __global const float *minv, __global const float *y_end,
                              __global float *y0)
{
    const int n = p.n;
    const int i = get_global_id(0);
    if (i >= n)
        return;
    const float a = y_end[i], b = y_end[n + i];
    y0[i] = minv[i] * a + minv[n + i] * b;
    y0[n + i] = minv[2 * n + i] * a + minv[3 * n + i] * b;
}

__kernel void periodic_truncated(const dt_periodic_params p, __global const float *phi_t,
                                 __global const float *y_end, __global float *y0)
{
    const int n = p.n, n_shifts = p.n_shifts;
    const int i = get_global_id(0);
    if (i >= n)
        return;
    const float p00 = phi_t[i], p01 = phi_t[n + i], p10 = phi_t[2 * n + i], p11 = phi_t[3 * n + i];
    float cur0 = y_end[i], cur1 = y_end[n + i];      /* Phi_T^(k-1) x(T), the k-th shifted term at t = 0 */
    float sum0 = 0.0f, sum1 = 0.0f;
    for (int k = 0; k < n_shifts; ++k) {
        sum0 += cur0;
        sum1 += cur1;
        const float next0 = p00 * cur0 + p01 * cur1;
        cur1 = p10 * cur0 + p11 * cur1;
        cur0 = next0;
    }
    y0[i] = sum0;
    y0[n + i] = sum1;
}
