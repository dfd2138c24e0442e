"""Kernels launched by name (device/kernels.py, issue 28): the declared arguments are the only ones a
launch takes, and a buffer given where another belongs is refused (by its name, or by its element type).
tests/test_architecture.py checks every declaration against its kernel's signature."""

from __future__ import annotations

import numpy as np
import pytest

from dyntex_cl.device.arrays import empty, to_device
from dyntex_cl.device.kernels import F32, KernelArgs
from dyntex_cl.device.runtime import Runtime
from dyntex_cl.raster.encode import RESOLVE_HALF, Encoder


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


@pytest.fixture(scope="module")
def knl(rt):
    return Encoder(rt, DT_TEX_FLOAT=0, DT_TEX16=0).k_half


def _pixels(rt, n=37):
    host = np.random.default_rng(3).normal(0, 4, (n, 4)).astype(np.float32)
    return host, to_device(rt, host), empty(rt, (n, 4), np.float16)


def test_a_launch_by_name_computes_what_numpy_does(rt, knl):
    host, src, dst = _pixels(rt)
    knl(rt.queue, (64,), None, count=len(host), src=src, dst=dst)
    np.testing.assert_array_equal(dst.get(), host.astype(np.float16))    # round to nearest even, both


@pytest.mark.parametrize("change, says", [
    (lambda a: a.pop("dst"), "missing ['dst']"),
    (lambda a: a.update(out=a.pop("dst")), "unknown ['out']"),
    (lambda a: a.update(extra=1), "unknown ['extra']"),
])
def test_a_missing_extra_or_misnamed_argument_is_refused(rt, knl, change, says):
    host, src, dst = _pixels(rt)
    args = dict(count=len(host), src=src, dst=dst)
    change(args)
    with pytest.raises(TypeError, match="resolve_half") as err:
        knl(rt.queue, (64,), None, **args)
    assert says in str(err.value) and "['count', 'src', 'dst']" in str(err.value)


def test_two_buffers_swapped_are_refused(rt, knl):
    host, src, dst = _pixels(rt)
    before = dst.get()
    with pytest.raises(TypeError, match=r"src is a float16 array; the kernel takes float32"):
        knl(rt.queue, (64,), None, count=len(host), src=dst, dst=src)
    np.testing.assert_array_equal(dst.get(), before)                    # nothing was launched
    np.testing.assert_array_equal(src.get(), host)


def test_a_buffer_for_a_scalar_or_a_number_for_a_buffer_is_refused(rt, knl):
    host, src, dst = _pixels(rt)
    with pytest.raises(TypeError, match=r"count is a scalar \(int32\); got a buffer"):
        knl(rt.queue, (64,), None, count=src, src=src, dst=dst)
    with pytest.raises(TypeError, match="dst is a buffer; got ndarray"):
        knl(rt.queue, (64,), None, count=len(host), src=src, dst=np.empty((len(host), 4), np.float16))


def test_a_kernel_is_declared_once():
    assert KernelArgs("raster/resolve.cl", "resolve_half", **dict(RESOLVE_HALF.args)).args == RESOLVE_HALF.args
    with pytest.raises(ValueError, match="declared twice"):
        KernelArgs("raster/resolve.cl", "resolve_half", count=np.int32, src=F32, dst=F32)
