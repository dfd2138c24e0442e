/* common.h: constants and helpers shared by every dyntex-cl kernel.
 *
 * The host (dyntex_cl/runtime.py) passes the per-device tunables as -D
 * constants; a missing one is a build error here, never a silent default
 * (docs/DESIGN.md, "Kernel interfaces").
 *
 *   DT_VEC_WIDTH   lanes of the explicit vector type used by the oscillator
 *                  recurrence (1, 2, 4, 8 or 16): 16/8 on CPUs, 1 on GPUs.
 *   DT_TILE_LOG2   log2 of the rasterizer's square screen tile side in pixels.
 */
#ifndef DYNTEX_COMMON_H
#define DYNTEX_COMMON_H

#ifndef DT_VEC_WIDTH
#error "DT_VEC_WIDTH must be defined by the host (-D DT_VEC_WIDTH=n)"
#endif
#ifndef DT_TILE_LOG2
#error "DT_TILE_LOG2 must be defined by the host (-D DT_TILE_LOG2=n)"
#endif

/* Test-only (DYNTEX_TEST_REFUSE_BUILD): a build that fails on purpose, as on a broken driver. */
#ifdef DT_REFUSE_BUILD
#error "DT_REFUSE_BUILD: this build is refused on purpose (DYNTEX_TEST_REFUSE_BUILD)"
#endif

#define DT_TILE_SIZE (1 << DT_TILE_LOG2)
#define DT_TILE_PIXELS (DT_TILE_SIZE * DT_TILE_SIZE)

/* floatN / intN with N = DT_VEC_WIDTH, and the matching vload/vstore. */
#define DT_CAT2(a, b) a##b
#define DT_CAT(a, b) DT_CAT2(a, b)
#if DT_VEC_WIDTH == 1
#define floatV float
#define intV int
#define vloadV(i, p) ((p)[(i)])
#define vstoreV(v, i, p) ((p)[(i)] = (v))
#else
#define floatV DT_CAT(float, DT_VEC_WIDTH)
#define intV DT_CAT(int, DT_VEC_WIDTH)
#define vloadV(i, p) DT_CAT(vload, DT_VEC_WIDTH)((i), (p))
#define vstoreV(v, i, p) DT_CAT(vstore, DT_VEC_WIDTH)((v), (i), (p))
#endif

#endif /* DYNTEX_COMMON_H */
