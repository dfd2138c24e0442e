/* dynamics.h: what the dynamics kernels (oscillator.cl, periodic.cl) share with the host.
 *
 * The constants come from dyntex_cl/dynamics/oscillator.py (shared_defines), passed with -D: the
 * order of the coefficient, parameter and drive rows, the moments per block and the output flags.
 * They have no default here, so a host that forgets one fails the build instead of disagreeing with it.
 *
 * Each kernel takes its launch constants as one struct, by value; oscillator.py declares the same
 * layout as a NumPy dtype (INTEGRATE_PARAMS, BASE_PARAMS, PERIODIC_PARAMS) and
 * tests/test_oscillator.py checks sizeof and every offset against it. Fields are 4-byte ints and
 * floats only, so the layout has no padding on any device.
 */
#ifndef DT_DYNAMICS_H
#define DT_DYNAMICS_H

#if !defined(NCOEF) || !defined(C_P00) || !defined(C_P01) || !defined(C_P10) || !defined(C_P11) \
    || !defined(C_G00) || !defined(C_G01) || !defined(C_G10) || !defined(C_G11) || !defined(C_M0) \
    || !defined(C_M1) || !defined(C_A0) || !defined(C_A1) || !defined(C_BETA) || !defined(C_EX) || !defined(C_EY)
#error "the coefficient rows (NCOEF, C_*) must be defined by the host (dynamics/oscillator.py shared_defines)"
#endif
#if !defined(NPAR) || !defined(P_WEIGHT) || !defined(P_ALONG) || !defined(P_ACROSS) || !defined(P_MEAN)
#error "the parameter rows (NPAR, P_*) must be defined by the host (dynamics/oscillator.py shared_defines)"
#endif
#if !defined(D_GW) || !defined(D_GB) || !defined(D_OUT) || !defined(D_QBAR)
#error "the drive rows (D_*) must be defined by the host (dynamics/oscillator.py shared_defines)"
#endif
#if !defined(NMOM) || !defined(F_WRITE_CKPT) || !defined(F_WRITE_MOMENTS) || !defined(F_RECORD_MODAL) \
    || !defined(F_WRITE_STATE)
#error "NMOM and the flags (F_*) must be defined by the host (dynamics/oscillator.py shared_defines)"
#endif

/* integrate (oscillator.cl) */
typedef struct {
    int s_pad;          /* skeletons of the level, padded to DT_VEC_WIDTH */
    int table_len;      /* nodes of the wind table, F * SUBSTEPS */
    float turb;         /* turbulence intensity I of the along-wind component */
    float turb_v;       /* intensity of the cross-wind component */
    int flags;          /* F_* outputs of this launch */
    int s_total;        /* skeletons of the scene: the modal output's row length */
    int n_slots;        /* parent slots of this level in the acc buffer (at least 1) */
    int tab_off;        /* node of wind_tab's row 0 (mod table_len): 0 for a whole table, else a window's */
} dt_integrate_params;

/* base_excitation (oscillator.cl) */
typedef struct {
    int s_pad;          /* the child level's padded skeleton count */
    int n_child;        /* its skeletons */
    int n_slots;        /* parent slots in the acc buffer (at least 1) */
    int s_pad_prev;     /* the parent level's padded skeleton count */
    int write_frame;    /* 1: write this level's frame motion for a deeper level */
} dt_base_params;

/* periodic_closed, periodic_truncated (periodic.cl) */
typedef struct {
    int n;              /* oscillators, R_MAX * s_pad */
    int n_shifts;       /* terms of the truncated sum (periodic_truncated only) */
} dt_periodic_params;

#endif
