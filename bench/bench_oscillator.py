"""Oscillator throughput: the OpenCL recurrence against the same recurrence in vectorised NumPy.

User scenario timed: a meadow of S skeletons with 3 modes each swaying through
a 60 s loop at 30 fps (7,200 integration steps at 4 substeps per frame), the
unit-gain pass that the planner runs twice (METHOD.md sections 2-4). For each
S in 100, 1,000, 10,000 and 100,000:

* ``opencl``: one launch of ``integrate`` (kernels/dynamics/oscillator.cl) over the
  whole loop, the wind drag computed in the kernel;
* ``numpy``: the same recurrence, float32, vectorised over all oscillators
  with a Python loop over the steps (drag from the same tables and delays);
  timed over the first ``NUMPY_STEPS`` steps and scaled to the loop, since a
  step costs the same whatever its index;
* ``plan``: the whole planning of ``dynamics.plan.plan_motion`` (both passes, periodic
  state, gains), the figure the 1 s target is about.

Prints one line per case: device, median of N runs after a warm-up run that
absorbs PoCL's compilation, oscillator-steps per second, and the ratio to
NumPy measured in the same run; then how the cost grows with S.

Run: ``python bench/bench_oscillator.py [--repeat N] [--sizes 100,1000,...]``
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from dyntex_cl.device.arrays import empty, to_device
from dyntex_cl.dynamics.motion import Motion
from dyntex_cl.dynamics.oscillator import F_WRITE_STATE, drive_rows
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.scene.parse import Layer, Scene, Skeleton, Wind

PERIOD_S = 60.0
FPS = 30.0
MODES = 3
NUMPY_STEPS = 240


def meadow(n: int, seed: int = 1) -> Scene:
    """n grass stems of 3 points across a 1920 x 1080 frame, plant-like frequencies and damping."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1900, n)
    h = rng.uniform(80, 300, n)
    lean = rng.uniform(-20, 20, n)
    f = rng.uniform(0.4, 1.2, n)
    tau = rng.uniform(0.8, 2.5, n)
    skels = tuple(Skeleton(name=f"s{i}", points=((x[i], 1060.0), (x[i] + lean[i] / 4, 1060 - h[i] / 2),
                                                (x[i] + lean[i], 1060 - h[i])),
                           freq_hz=float(f[i]), amplitude_px=10.0, damping_time_s=float(tau[i]), lean_px=0.0,
                           modes=MODES, parent="", base_excitation=1.0, layer_index=0,
                           key=f"layers[0].skeletons[{i}]") for i in range(n))
    layer = Layer(name="meadow", image=Path("meadow.png"), subimage=None, offset=(0.0, 0.0), skeletons=skels,
                  width=1920, height=1080, key="layers[0]")
    return Scene(path=Path("bench.toml"), width=1920, height=1080, fps=FPS, period_s=PERIOD_S,
                 background=(0.0, 0.0, 0.0, 0.0), seed=seed, wind=Wind(), layers=(layer,), skeletons=skels)


def numpy_pass(motion: Motion, steps: int) -> float:
    """The recurrence of oscillator.cl in float32 NumPy, over ``steps`` steps; returns seconds."""
    lv = motion.plan.levels[0]
    wf = motion.windfield
    R, sp, N = motion.r_max, lv.s_pad, wf.table_len
    c = lv.coef.reshape(-1, R, sp)
    P00, P01, P10, P11, G00, G01, G10, G11 = (c[i] for i in range(8))
    skel = lv.skel
    pad = lambda a: np.r_[a, np.zeros(sp - skel.size)].astype(np.float32)  # noqa: E731
    w, along, across, mean = pad(wf.shift_weight[skel]), pad(wf.along[skel]), pad(wf.across[skel]), \
        pad(wf.mean_drag[skel])
    shift = np.r_[wf.shift_index[skel], np.zeros(sp - skel.size, np.int64)]
    g, h = wf.g_table.astype(np.float32), wf.h_table.astype(np.float32)
    turb, turb_v = np.float32(wf.turbulence), np.float32(wf.cross_turbulence)
    one = np.float32(1.0)

    def drag(k):
        j = (k - shift) % N
        gv = w * g[j - 1] + (one - w) * g[j]
        hv = w * h[j - 1] + (one - w) * h[j]
        u = one + turb * gv
        v = turb_v * hv
        return np.sqrt(u * u + v * v) * (u * along + v * across) - mean

    y0 = np.zeros((R, sp), np.float32)
    y1 = np.zeros((R, sp), np.float32)
    t0 = time.perf_counter()
    fk = drag(0)
    for k in range(steps):
        fk1 = drag(k + 1)
        n0 = P00 * y0 + P01 * y1 + G00 * fk + G10 * fk1
        y1 = P10 * y0 + P11 * y1 + G01 * fk + G11 * fk1
        y0 = n0
        fk = fk1
    return time.perf_counter() - t0


def opencl_pass(motion: Motion) -> float:
    lv = motion.plan.levels[0]
    shape = (2, motion.r_max, lv.s_pad)
    cur, nxt = empty(motion.rt, shape, np.float32, 0.0), empty(motion.rt, shape, np.float32)
    drive = to_device(motion.rt, drive_rows(lv, motion.r_max, 1.0, 0.0, 1.0))
    t0 = time.perf_counter()
    motion.bank.integrate(0, has_base=False, record_accel=False, jobs=[(0, motion.loop_frames, -1, 0)],
                          flags=F_WRITE_STATE, drive=drive, state_in=cur, state_out=nxt)
    motion.rt.queue.finish()
    return time.perf_counter() - t0


def median_of(fn, repeat: int) -> float:
    fn()                                          # warm-up: PoCL compiles per launch shape
    return float(np.median([fn() for _ in range(repeat)]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per case after the warm-up")
    ap.add_argument("--sizes", default="100,1000,10000,100000", help="comma-separated skeleton counts")
    args = ap.parse_args()
    rt = Runtime.get()
    kind = "CPU" if rt.is_cpu else "GPU"
    platform = rt.platform.name.strip()
    device = f"{kind}/{'PoCL' if platform.startswith('Portable Computing') else platform.split()[0]}"
    rows = []
    print(f"device: {rt.description}, DT_VEC_WIDTH={rt.tunables.vec_width}; "
          f"{PERIOD_S:g} s loop at {FPS:g} fps, {MODES} modes")
    header = (f"{'case':<30} {'device':<14} {'median s':>9} {'osc-steps/s':>12} {'numpy s':>9} "
              f"{'ratio':>7} {'plan s':>8}")
    print(header)
    print("-" * len(header))
    for n in [int(s) for s in args.sizes.split(",")]:
        sc = meadow(n)
        rig = build_rig(sc)
        motion = Motion.from_scene(rt, sc, rig)
        steps = motion.loop_frames * motion.substeps
        osc_steps = n * MODES * steps
        t_cl = median_of(lambda: opencl_pass(motion), args.repeat)
        t_np = median_of(lambda: numpy_pass(motion, NUMPY_STEPS), max(1, args.repeat // 2)) * steps / NUMPY_STEPS
        t_plan = median_of(lambda: Motion.from_scene(rt, sc, rig).timings["total"], max(1, args.repeat // 2))
        rows.append((n, t_cl, t_np, t_plan))
        print(f"{f'{n} skel x {MODES} modes x {steps} st':<30} {device[:14]:<14} {t_cl:9.4f} "
              f"{osc_steps / t_cl:12.3g} {t_np:9.3f} {t_np / t_cl:6.1f}x {t_plan:8.3f}")
    print("\ncost growth (time ratio to the previous size, for 10x the skeletons):")
    for (n0, c0, p0, q0), (n1, c1, p1, q1) in zip(rows, rows[1:]):
        print(f"  {n0:>6} -> {n1:<6}  opencl pass {c1 / c0:6.2f}x   numpy {p1 / p0:6.2f}x   plan {q1 / q0:6.2f}x")
    print(f"\nnumpy: float32, measured over {NUMPY_STEPS} steps and scaled to the loop; plan: dynamics.plan_motion "
          "from rig to checkpoints (both passes, periodic state, gains).")


if __name__ == "__main__":
    main()
