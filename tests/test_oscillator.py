"""The oscillator kernel (kernels/dynamics/oscillator.cl) against float64 references.

A small harness below fills the kernel's buffers exactly as its header
documents, so these tests check the kernel's own contract, independent of
dynamics.Motion. Every output buffer starts as NaN, so an element the kernel
fails to write fails the comparison.

Tolerances: the device runs float32. Each step rounds a handful of products of
size at most ``scale`` (the largest state or input term), so after ``n`` steps
of a stable recurrence (|eigenvalues| <= 1) the error is at most about
``n * 4 * 2^-24 * scale``; that worst case is the tolerance.
"""

from pathlib import Path

import numpy as np
import pyopencl as cl
import pytest

from dyntex_cl.dynamics import mechanics
from dyntex_cl.dynamics.oscillator import (BASE_PARAMS, F_RECORD_MODAL, F_WRITE_CKPT, F_WRITE_MOMENTS, F_WRITE_STATE,
                                           INTEGRATE_PARAMS, STRUCTS, base_kernel, integrate_kernel, kernel_defines,
                                           pack, shared_defines)
from dyntex_cl.dynamics.plan import MAX_SUBSTEPS, MIN_SUBSTEPS, choose_substeps
from dyntex_cl.scene.rig import build_rig
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.scene.parse import parse_scene
from dyntex_cl.dynamics.wind import WindField

EPS32 = 2.0 ** -24


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


class Bank:
    """Oscillators (S skeletons x R modes) packed in the kernel's layout.

    ``tip`` is (S, R, 2): the posed tip's displacement per unit ``q_r`` (the
    C_EX, C_EY coefficient rows), which the moments read.
    """

    def __init__(self, rt, omega, zeta, beta, tip, *, fps, substeps, ckpt_frames, vec, has_base=False,
                 record_accel=False, wind=None, slots=None, table_nodes=None):
        self.rt, self.fps, self.M, self.K = rt, fps, substeps, ckpt_frames
        S, R = omega.shape
        self.S, self.R, self.vec = S, R, vec
        self.s_pad = -(-S // vec) * vec
        self.h = 1.0 / (fps * substeps)
        pad = lambda a: np.concatenate([a, np.zeros((self.s_pad - S,) + a.shape[1:])])  # noqa: E731
        self.disc = mechanics.discretise(pad(omega).T.ravel(), pad(zeta).T.ravel(), pad(beta).T.ravel(), self.h)
        d = self.disc
        tip = np.asarray(tip, np.float64)
        tip_x, tip_y = pad(tip[..., 0]).T.ravel(), pad(tip[..., 1]).T.ravel()
        self.coef = np.stack([d.P[:, 0, 0], d.P[:, 0, 1], d.P[:, 1, 0], d.P[:, 1, 1], d.g0[:, 0], d.g0[:, 1],
                              d.g1[:, 0], d.g1[:, 1], d.m[:, 0], d.m[:, 1], d.ma[:, 0], d.ma[:, 1], d.beta,
                              tip_x, tip_y]).astype(np.float32)
        self.wind = wind
        par = np.zeros((4, self.s_pad), np.float32)
        shift = np.zeros(self.s_pad, np.int32)
        if wind is not None:
            par[:, :S] = [wind.shift_weight, wind.along, wind.across, wind.mean_drag]
            shift[:S] = wind.shift_index
            self.table = wind.device_table()
            self.turb, self.turb_v = wind.turbulence, wind.cross_turbulence
        else:
            # no wind: a zero table as long as the run (the kernel indexes it mod its length,
            # with frames in [0, table_len / substeps])
            self.table = np.zeros((table_nodes, 4), np.float32)
            self.turb = self.turb_v = 0.0
        self.table_len = self.table.shape[0]
        self.slot = np.full(self.s_pad, -1, np.int32)
        if slots is not None:
            self.slot[:S] = slots
        self.n_slots = max(1, int(self.slot.max()) + 1)
        self.knl = integrate_kernel(rt, **kernel_defines(R, substeps, ckpt_frames, has_base, record_accel, vec))
        self.bufs = dict(coef=self.ro(self.coef), par=self.ro(par), shift=self.ro(shift),
                         tab=self.ro(self.table), skel=self.ro(np.r_[np.arange(S), -np.ones(self.s_pad - S)]
                                                                .astype(np.int32)), slot=self.ro(self.slot))
        self.knodes = ckpt_frames * substeps + 1

    def ro(self, a):
        a = np.ascontiguousarray(a)
        return cl.Buffer(self.rt.ctx, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=a)

    def nan_buffer(self, n):
        a = np.full(max(n, 1), np.nan, np.float32)
        return cl.Buffer(self.rt.ctx, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR, hostbuf=a)

    def drive(self, gw, gb, out, qbar=None):
        d = np.zeros((3 + self.R, self.s_pad), np.float32)
        d[0, :self.S], d[1, :self.S], d[2, :self.S] = gw, gb, out
        if qbar is not None:
            d[3:, :self.S] = np.asarray(qbar).T
        return d

    def state(self, y):
        """(S, R, 2) y -> kernel layout [2][R][s_pad]."""
        out = np.zeros((2, self.R, self.s_pad), np.float32)
        out[:, :, :self.S] = np.transpose(y, (2, 1, 0))
        return out

    def run(self, *, jobs, flags, drive, state_in=None, ckpt=None, n_ckpt=0, base=None, records=None,
            n_rows=0, n_blocks=1):
        """Launch; returns the host copies of every output buffer."""
        jobs = np.asarray(jobs, np.int32).reshape(-1, 4)
        nj = len(jobs)
        rec_off = np.zeros(nj + 1, np.int32)
        rec_list = np.zeros((1, 2), np.int32)
        if records is not None:
            rec_off[1:] = np.cumsum([len(r) for r in records])
            if rec_off[-1]:
                rec_list = np.concatenate([np.asarray(r, np.int32).reshape(-1, 2) for r in records])
        st_bytes = 2 * self.R * self.s_pad
        state_in = np.zeros(st_bytes, np.float32) if state_in is None else state_in
        ckpt_dev = self.nan_buffer(n_ckpt * st_bytes) if ckpt is None else self.ro(ckpt)
        state_out = self.nan_buffer(st_bytes)
        moments = self.nan_buffer(n_blocks * 3 * self.s_pad)
        modal = self.nan_buffer(n_rows * self.S * self.R)
        acc = self.nan_buffer(n_blocks * self.knodes * self.n_slots * self.R)
        base_dev = self.ro(np.zeros(1, np.float32) if base is None else np.asarray(base, np.float32))
        b = self.bufs
        params = pack(INTEGRATE_PARAMS, s_pad=self.s_pad, table_len=self.table_len, turb=self.turb,
                      turb_v=self.turb_v, flags=flags, s_total=self.S, n_slots=self.n_slots, tab_off=0)
        bufs = dict(coef=b["coef"], par=b["par"], shift=b["shift"], drive=self.ro(np.asarray(drive, np.float32)),
                    wind_tab=b["tab"], jobs=self.ro(jobs), state_in=self.ro(np.asarray(state_in, np.float32)),
                    state_out=state_out, ckpt=ckpt_dev, base=base_dev, moments=moments, rec_off=self.ro(rec_off),
                    rec_list=self.ro(rec_list), modal=modal, skel_index=b["skel"], acc=acc,
                    acc_slot=b["slot"])                                         # alive until enqueued
        local = (1, 1) if self.rt.is_cpu else None
        self.knl(self.rt.queue, (self.s_pad // self.vec, nj), local, p=params, **bufs)
        out = {}
        for name, buf, shape in (("state", state_out, (2, self.R, self.s_pad)),
                                 ("ckpt", ckpt_dev, (max(n_ckpt, 1), 2, self.R, self.s_pad) if n_ckpt else None),
                                 ("moments", moments, (n_blocks, 3, self.s_pad)),
                                 ("modal", modal, (n_rows, self.S, self.R)),
                                 ("acc", acc, (n_blocks, self.knodes, self.n_slots, self.R))):
            if shape is None:
                continue
            host = np.empty(int(np.prod(shape)), np.float32)
            cl.enqueue_copy(self.rt.queue, host, buf)
            out[name] = host.reshape(shape)
        return out

    def reference(self, y0, forces, coef64=None):
        """float64 recurrence from y0 (kernel layout [2][R][s_pad]) over the node forces
        (nodes, s_pad): states (nodes, R, s_pad, 2).

        With the float32-rounded coefficients (as the device holds them), the
        only difference left to the kernel is float32 arithmetic.
        """
        c = self.coef.astype(np.float64) if coef64 is None else coef64
        R, sp = self.R, self.s_pad
        P = c[0:4].reshape(4, R, sp)
        g0, g1 = c[4:6].reshape(2, R, sp), c[6:8].reshape(2, R, sp)
        y = np.zeros((forces.shape[0], R, sp, 2))
        y[0] = np.transpose(y0, (1, 2, 0))
        for k in range(forces.shape[0] - 1):
            fk, fk1 = forces[k], forces[k + 1]
            a, b = y[k, ..., 0], y[k, ..., 1]
            y[k + 1, ..., 0] = P[0] * a + P[1] * b + g0[0] * fk + g1[0] * fk1
            y[k + 1, ..., 1] = P[2] * a + P[3] * b + g0[1] * fk + g1[1] * fk1
        return y

    def q(self, y):
        c = self.coef.astype(np.float64)
        m0, m1 = c[8].reshape(self.R, self.s_pad), c[9].reshape(self.R, self.s_pad)
        return m0 * y[..., 0] + m1 * y[..., 1]


def analytic(w, z, q0, v0, a, b, beta, t):
    """q(t) of q'' + 2 z w q' + w^2 q = beta (a + b t), q(0) = q0, q'(0) = v0 (float64)."""
    B = beta * b / w ** 2                       # particular solution A + B t
    A = (beta * a - 2 * z * w * B) / w ** 2
    c0, c1 = q0 - A, v0 - B                     # homogeneous part's initial state
    if z < 1:
        wd = w * np.sqrt(1 - z * z)
        hom = np.exp(-z * w * t) * (c0 * np.cos(wd * t) + (c1 + z * w * c0) / wd * np.sin(wd * t))
    elif z == 1:
        hom = np.exp(-w * t) * (c0 + (c1 + w * c0) * t)
    else:
        r = np.sqrt(z * z - 1)
        l1, l2 = -w * (z - r), -w * (z + r)
        k2 = (c1 - l1 * c0) / (l2 - l1)
        hom = (c0 - k2) * np.exp(l1 * t) + k2 * np.exp(l2 * t)
    return A + B * t + hom


@pytest.mark.parametrize("zeta", [0.08, 1.0, 2.5])
def test_one_oscillator_against_its_analytic_solution(rt, zeta):
    """Free vibration plus a ramp force (exactly piecewise linear), under-, critically and over-damped."""
    fps, M, K = 30.0, 4, 16
    w, beta = 2 * np.pi * 1.3, 0.78
    bank = Bank(rt, np.array([[w]]), np.array([[zeta]]), np.array([[beta]]), np.array([[[2.0, 0.0]]]),
                fps=fps, substeps=M, ckpt_frames=K, vec=rt.tunables.vec_width, has_base=True,
                table_nodes=6 * K * M)
    q0, v0, a, b = 3.0, -20.0, 50.0, -8.0
    y0 = np.linalg.solve(bank.disc.T[0], [q0, v0])
    n_blocks, frames = 6, 6 * K
    t_nodes = (np.arange(n_blocks)[:, None] * K * M + np.arange(bank.knodes)[None, :]) * bank.h
    base = np.zeros((n_blocks, bank.knodes, bank.s_pad), np.float32)
    base[:, :, 0] = a + b * t_nodes
    rows = [np.stack([np.arange(frames + 1), np.arange(frames + 1)], -1)]
    out = bank.run(jobs=[(0, frames, -1, 0)], flags=F_RECORD_MODAL | F_WRITE_STATE,
                   drive=bank.drive(0.0, 1.0, 1.0), state_in=bank.state(y0[None, None, :]), base=base,
                   records=rows, n_rows=frames + 1, n_blocks=n_blocks)
    t = np.arange(frames + 1) / fps
    ref = analytic(w, zeta, q0, v0, a, b, beta, t)
    got = out["modal"][:, 0, 0].astype(np.float64)
    steps = frames * M
    # float32 rounding of the step coefficients shifts an underdamped mode's phase by
    # about 2^-24 per step as well: the same n * 2^-24 growth as the arithmetic
    scale = np.abs(ref).max() + 1.0
    tol = steps * 4 * EPS32 * scale
    err = np.abs(got - ref).max()
    assert err < tol, f"zeta {zeta}: max error {err:.3g} px / tol {tol:.3g} px"


def make_wind(n_skel, seed=3, period=6.0, fps=30.0, M=4):
    rng = np.random.default_rng(seed)
    skel = "".join(f"""
[[layers.skeletons]]
name = "s{i}"
points = [[{x:.2f}, 500], [{x + dx:.2f}, 300]]
frequency = 1.0
""" for i, (x, dx) in enumerate(zip(rng.uniform(0, 900, n_skel), rng.uniform(-150, 150, n_skel))))
    text = f"""
[scene]
width = 1000
height = 600
fps = {fps}
period = {period}
seed = {seed}
[wind]
speed = 350.0
direction = 15.0
turbulence = 0.6
gust_size = 120.0
[[layers]]
image = "a.png"
{skel}"""
    sc = parse_scene(text, Path("/tmp/osc/scene.toml"), check_images=False)
    return sc, WindField(sc, build_rig(sc), M)


def random_modes(rng, S, R):
    w1 = 2 * np.pi * rng.uniform(0.3, 3.0, S)
    tau = rng.uniform(0.2, 4.0, S)
    omega, c = mechanics.modal_frequencies(w1 / (2 * np.pi), tau, R)
    zeta = 0.5 * c[:, None] * omega
    zeta[0, 0] = 1.0                                    # one critically damped oscillator too
    beta = np.tile(mechanics.participation(np.arange(R)), (S, 1))
    # 2-D tip vectors as a curved skeleton has them: V_r(1) long, turned off the normal
    angle = rng.uniform(-0.6, 0.6, (S, R))
    tip = mechanics.tip_value(np.arange(R))[None, :, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    return omega, zeta, beta, tip


@pytest.mark.parametrize("vec", [1, 4, 16])
def test_kernel_against_numpy_integrator_for_many_oscillators(rt, vec):
    """Wind drag computed in the kernel, plus a base force, for 37 skeletons x 3 modes."""
    S, R, fps, M, K = 37, 3, 30.0, 4, 32
    sc, wf = make_wind(S, fps=fps, M=M)
    rng = np.random.default_rng(5)
    omega, zeta, beta, tip = random_modes(rng, S, R)
    bank = Bank(rt, omega, zeta, beta, tip, fps=fps, substeps=M, ckpt_frames=K, vec=vec, has_base=True, wind=wf)
    frames = sc.loop_frames                           # 180 frames, 720 steps, across block boundaries
    n_blocks = -(-frames // K)
    gw, gb, out_gain = rng.uniform(0.5, 2.0, S), rng.uniform(-1, 1, S), rng.uniform(0.5, 3.0, S)
    qbar = rng.normal(size=(S, R))
    base = rng.normal(size=(n_blocks, bank.knodes, bank.s_pad)).astype(np.float32) * 2.0
    base[:, :, S:] = 0.0
    y0 = rng.normal(size=(S, R, 2)) * 5.0
    rows = [np.stack([np.arange(frames + 1), np.arange(frames + 1)], -1)]
    out = bank.run(jobs=[(0, frames, -1, 0)], flags=F_RECORD_MODAL | F_WRITE_STATE,
                   drive=bank.drive(gw, gb, out_gain, qbar), state_in=bank.state(y0), base=base,
                   records=rows, n_rows=frames + 1, n_blocks=n_blocks)
    # the force at the nodes, float64: wind drag from the float32 table the kernel reads, and the
    # base force of each block (a block's first node is its own, not the previous block's last)
    wf32 = WindField(sc, build_rig(sc), M)
    wf32.g_table = wf.device_table()[:, 1].astype(np.float64)
    wf32.h_table = wf.device_table()[:, 3].astype(np.float64)
    nodes = np.arange(frames * M + 1)
    drag = np.zeros((nodes.size, bank.s_pad))
    drag[:, :S] = wf32.drag(nodes)
    drag[:, :S] += wf.mean_drag - wf.mean_drag.astype(np.float32)   # the kernel subtracts the float32 mean
    pad = lambda a: np.r_[a, np.zeros(bank.s_pad - S)]  # noqa: E731
    y = np.transpose(bank.state(y0), (1, 2, 0)).astype(np.float64)[None]
    states = []
    for blk in range(n_blocks):
        k0, k1 = blk * K * M, min((blk + 1) * K, frames) * M
        local = np.arange(k1 - k0 + 1)
        force = pad(gw.astype(np.float32)) * drag[k0:k1 + 1] + pad(gb.astype(np.float32)) * base[blk, local]
        traj = bank.reference(np.transpose(y[-1], (2, 0, 1)), force)
        states.append(traj[:-1] if blk < n_blocks - 1 else traj)
        y = traj[-1:]
    states = np.concatenate(states)[::M]                               # at the frames
    ref = pad(out_gain.astype(np.float32))[None, None, :] * bank.q(states) \
        + np.pad(qbar.T, ((0, 0), (0, bank.s_pad - S)))[None]
    ref = np.transpose(ref, (0, 2, 1))[:, :S]
    got = out["modal"].astype(np.float64)
    assert not np.isnan(got).any()
    scale = np.abs(ref).max()
    tol = frames * M * 4 * EPS32 * scale
    err = np.abs(got - ref).max()
    assert err < tol, f"vec {vec}: max error {err:.3g} / tol {tol:.3g} (scale {scale:.3g})"
    # the final state, too
    final = np.transpose(out["state"], (1, 2, 0))[:, :S]                # (R, S, 2)
    ref_final = np.transpose(y[0], (0, 1, 2))[:, :S]
    err = np.abs(final - ref_final).max()
    tol_s = frames * M * 4 * EPS32 * np.abs(ref_final).max()
    assert err < tol_s, f"final state error {err:.3g} / tol {tol_s:.3g}"


def test_checkpoint_restarts_are_bit_identical_and_moments_exact(rt):
    """A frame computed from its checkpoint equals the frame of the continuous pass, bit for bit."""
    S, R, fps, M, K = 20, 2, 30.0, 4, 16
    sc, wf = make_wind(S, fps=fps, M=M, period=4.0)
    omega, zeta, beta, tip = random_modes(np.random.default_rng(9), S, R)
    bank = Bank(rt, omega, zeta, beta, tip, fps=fps, substeps=M, ckpt_frames=K, vec=rt.tunables.vec_width, wind=wf)
    F = sc.loop_frames                          # 120 frames: 7 whole blocks and a partial one
    n_blocks = -(-F // K)
    y0 = np.random.default_rng(2).normal(size=(S, R, 2))
    drive = bank.drive(1.0, 0.0, 1.7)
    rows = [np.stack([np.arange(F), np.arange(F)], -1)]
    cont = bank.run(jobs=[(0, F, -1, 0)], flags=F_RECORD_MODAL | F_WRITE_CKPT | F_WRITE_MOMENTS | F_WRITE_STATE,
                    drive=drive, state_in=bank.state(y0), n_ckpt=n_blocks, records=rows, n_rows=F,
                    n_blocks=n_blocks)
    assert not np.isnan(cont["ckpt"]).any()
    assert np.array_equal(cont["ckpt"][0], bank.state(y0)), "checkpoint 0 is the start state"
    # record a scattering of frames, one job per block, each from its checkpoint
    want = np.array([0, 5, 15, 16, 17, 40, 63, 64, 100, 119])
    blocks = np.unique(want // K)
    recs = [np.stack([want[want // K == b] - b * K, np.flatnonzero(want // K == b)], -1) for b in blocks]
    jobs = [(b * K, int(r[-1, 0]), b, i) for i, (b, r) in enumerate(zip(blocks, recs))]
    part = bank.run(jobs=jobs, flags=F_RECORD_MODAL, drive=drive, ckpt=cont["ckpt"].ravel(), n_ckpt=n_blocks,
                    records=recs, n_rows=want.size, n_blocks=len(blocks))
    assert np.array_equal(part["modal"], cont["modal"][want]), "restart from a checkpoint changed a frame"
    # per-block moments of the posed tip's linear displacement d = sum_r e_r q_r (x, y) and of
    # |d|^2, against float64 sums of the recorded frames
    d = np.einsum("fsr,srk->fsk", cont["modal"].astype(np.float64), tip)            # (F, S, 2)
    for b in range(n_blocks):
        t = d[b * K:(b + 1) * K]
        dmax = np.abs(t).max()
        for k, (ref, size) in enumerate(((t[..., 0].sum(0), dmax), (t[..., 1].sum(0), dmax),
                                         ((t ** 2).sum((0, 2)), 2 * dmax ** 2))):
            got = cont["moments"][b, k, :S].astype(np.float64)
            # per frame: R products and sums of size |d| (or |d|^2), then a Kahan sum
            tol = 8 * EPS32 * (R + 2) * size * len(t) + 1e-30
            err = np.abs(got - ref).max()
            assert err < tol, f"block {b} moment {k}: error {err:.3g} / tol {tol:.3g}"


def test_acceleration_output(rt):
    """q'' = out_gain (ma . y + beta F) at every node, for the lanes that have a slot."""
    S, R, fps, M, K = 5, 2, 30.0, 2, 8
    sc, wf = make_wind(S, fps=fps, M=M, period=2.0)
    omega, zeta, beta, tip = random_modes(np.random.default_rng(4), S, R)
    slots = np.array([-1, 0, -1, 1, 2])
    bank = Bank(rt, omega, zeta, beta, tip, fps=fps, substeps=M, ckpt_frames=K, vec=rt.tunables.vec_width,
                wind=wf, record_accel=True, slots=slots)
    frames = 2 * K + 3                                  # two whole blocks and part of a third
    n_blocks = 3
    y0 = np.random.default_rng(1).normal(size=(S, R, 2)) * 3
    out_gain = np.array([1.0, 2.0, 1.0, 0.5, 3.0])
    out = bank.run(jobs=[(0, frames, -1, 0)], flags=F_WRITE_STATE, drive=bank.drive(1.0, 0.0, out_gain),
                   state_in=bank.state(y0), n_blocks=n_blocks)
    nodes = np.arange(frames * M + 1)
    force = np.zeros((nodes.size, bank.s_pad))
    force[:, :S] = wf.drag(nodes)
    traj = bank.reference(bank.state(y0).astype(np.float64), force)       # (nodes, R, s_pad, 2)
    c = bank.coef.astype(np.float64)
    ma0, ma1, bt = (c[i].reshape(R, bank.s_pad) for i in (10, 11, 12))
    qdd = (ma0 * traj[..., 0] + ma1 * traj[..., 1] + bt * force[:, None, :]) * np.r_[out_gain, np.zeros(bank.s_pad - S)]
    for blk in range(n_blocks):
        last = min(K, frames - blk * K) * M
        for node in range(last + 1):
            k = blk * K * M + node
            for s in np.flatnonzero(slots >= 0):
                got = out["acc"][blk, node, slots[s]]
                ref = qdd[k, :, s]
                tol = nodes.size * 8 * EPS32 * np.abs(qdd[:, :, s]).max()
                assert np.all(np.abs(got - ref) < tol), f"block {blk} node {node} skeleton {s}: {got} vs {ref}"


def test_base_excitation_kernel(rt):
    """Child root accelerations from parent q'' and the parent's frame, against NumPy."""
    R, K, M = 3, 4, 2
    knodes = K * M + 1
    rng = np.random.default_rng(0)
    n_child, s_pad, n_slots, s_pad_prev, nb = 5, 8, 3, 4, 2
    acc = rng.normal(size=(nb, knodes, n_slots, R)).astype(np.float32)
    frame_prev = rng.normal(size=(nb, knodes, 3, s_pad_prev)).astype(np.float32)
    ngeo = 3 * R + 6
    geo = rng.normal(size=(ngeo, s_pad)).astype(np.float32)
    link = np.array([[0, 2, 1, 0, 2, 0, 0, 0], [-1, 3, 0, -1, 1, -1, -1, -1]], np.int32)
    knl = base_kernel(rt, **kernel_defines(R, M, K))
    mf = cl.mem_flags
    ro = lambda a: cl.Buffer(rt.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a))  # noqa: E731
    frame_out = cl.Buffer(rt.ctx, mf.READ_WRITE | mf.COPY_HOST_PTR,
                          hostbuf=np.full(nb * knodes * 3 * s_pad, np.nan, np.float32))
    base_out = cl.Buffer(rt.ctx, mf.READ_WRITE | mf.COPY_HOST_PTR,
                         hostbuf=np.full(nb * knodes * s_pad, np.nan, np.float32))
    params = pack(BASE_PARAMS, s_pad=s_pad, n_child=n_child, n_slots=n_slots, s_pad_prev=s_pad_prev, write_frame=1)
    bufs = dict(acc=ro(acc), frame_prev=ro(frame_prev), geo=ro(geo), link=ro(link), frame_out=frame_out,
                base_out=base_out)                                              # kept alive until enqueued
    knl(rt.queue, (s_pad, knodes, nb), None, p=params, **bufs)
    fo = np.empty((nb, knodes, 3, s_pad), np.float32)
    bo = np.empty((nb, knodes, s_pad), np.float32)
    cl.enqueue_copy(rt.queue, fo, frame_out)
    cl.enqueue_copy(rt.queue, bo, base_out)
    g = geo.astype(np.float64)
    for c in range(s_pad):
        if c >= n_child:
            assert np.all(bo[..., c] == 0) and np.all(fo[..., c] == 0)
            continue
        qdd = acc[:, :, link[0, c], :].astype(np.float64)               # (nb, knodes, R)
        ax = qdd @ g[0:2 * R:2, c]
        ay = qdd @ g[1:2 * R:2, c]
        al = qdd @ g[2 * R:3 * R, c]
        if link[1, c] >= 0:
            a_p = frame_prev[:, :, :, link[1, c]].astype(np.float64)
            lp = g[3 * R:3 * R + 2, c]
            ax += a_p[..., 0] - a_p[..., 2] * lp[1]
            ay += a_p[..., 1] + a_p[..., 2] * lp[0]
            al += a_p[..., 2]
        lc, n = g[3 * R + 2:3 * R + 4, c], g[3 * R + 4:3 * R + 6, c]
        base = n[0] * (ax - al * lc[1]) + n[1] * (ay + al * lc[0])
        for got, ref in ((fo[:, :, 0, c], ax), (fo[:, :, 1, c], ay), (fo[:, :, 2, c], al), (bo[:, :, c], base)):
            tol = 32 * EPS32 * (np.abs(ref).max() + np.abs(g[:, c]).max() * np.abs(qdd).max() * 10)
            err = np.abs(got - ref).max()
            assert err < tol, f"child {c}: error {err:.3g} / tol {tol:.3g}"


def test_substeps_resolve_the_fastest_resonant_mode():
    def rig_of(freq, tau, modes):
        text = f"""
[scene]
width = 100
height = 100
fps = 30
period = 2.0
[[layers]]
image = "a.png"
[[layers.skeletons]]
points = [[10, 90], [10, 10]]
frequency = {freq}
damping_time = {tau}
modes = {modes}
"""
        return build_rig(parse_scene(text, Path("/tmp/osc/scene.toml"), check_images=False))

    # 1 Hz, tau 1.5 s: mode 2 (6.3 Hz) is resonant, zeta 0.67; 8 samples a period need 50 Hz < 4 x 30
    assert choose_substeps(rig_of(1.0, 1.5, 3), 30.0, 3) == MIN_SUBSTEPS
    # 3 Hz, tau 5 s: mode 2 at 18.8 Hz, zeta 0.07: 8 x 18.8 / 30 -> 6 substeps
    assert choose_substeps(rig_of(3.0, 5.0, 2), 30.0, 2) == 6
    # mode 4 at 344 Hz, lightly damped: capped
    assert choose_substeps(rig_of(10.0, 100.0, 4), 30.0, 4) == MAX_SUBSTEPS
    # heavily damped higher modes need nothing finer
    assert choose_substeps(rig_of(3.0, 0.05, 4), 30.0, 4) == MIN_SUBSTEPS


# ---------------------------------------------------------------------------- the kernels' interface

LAYOUT_SOURCE = """
#include "dynamics.h"
#define OFFSET(T, f) ((int)((__private char *)&x_##T.f - (__private char *)&x_##T))
__kernel void layout(__global int *out)
{
%s
}
"""


def test_launch_structs_match_their_numpy_dtypes(rt):
    """sizeof and the offset of every field of dynamics.h's structs equal oscillator.py's dtypes."""
    lines, expected = [], []
    for name, dtype in STRUCTS.items():
        lines.append(f"    {name} x_{name};")
        lines.append(f"    out[{len(expected)}] = (int)sizeof({name});")
        expected.append(dtype.itemsize)
        for field in dtype.names:
            lines.append(f"    out[{len(expected)}] = OFFSET({name}, {field});")
            expected.append(dtype.fields[field][1])
    from dyntex_cl.device.runtime import KERNEL_DIR

    folder = KERNEL_DIR / "dynamics"
    options = [f"-I{folder}"] + [f"-D{k}={v}" for k, v in shared_defines().items()]
    prg = cl.Program(rt.ctx, LAYOUT_SOURCE % "\n".join(lines)).build(options=options)
    out = cl.Buffer(rt.ctx, cl.mem_flags.WRITE_ONLY, 4 * len(expected))
    prg.layout(rt.queue, (1,), None, out)
    got = np.empty(len(expected), np.int32)
    cl.enqueue_copy(rt.queue, got, out)
    assert got.tolist() == expected


def test_the_header_refuses_to_build_without_the_shared_constants(rt):
    from dyntex_cl.device.runtime import KERNEL_DIR

    folder = KERNEL_DIR / "dynamics"
    defines = shared_defines()
    del defines["NMOM"]
    src = '#include "dynamics.h"\n__kernel void k(__global int *o) { o[0] = NCOEF; }\n'
    with pytest.raises(cl.RuntimeError, match="NMOM"):
        cl.Program(rt.ctx, src).build(options=[f"-I{folder}"] + [f"-D{k}={v}" for k, v in defines.items()])
