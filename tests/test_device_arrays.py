"""device/arrays.py: uploads, placeholders and fills (issue 11: a fill builds no kernel)."""

from __future__ import annotations

import numpy as np
import pytest

from dyntex_cl.device.arrays import empty, fill_value, to_device
from dyntex_cl.device.runtime import Runtime


@pytest.fixture(scope="module")
def rt():
    return Runtime.get()


@pytest.mark.parametrize("dtype,value", [(np.float32, np.nan), (np.int32, -7), (np.uint8, 200), (np.float64, 0.25)])
def test_fill_sets_exactly_the_elements_asked(rt, dtype, value):
    a = to_device(rt, np.arange(64).astype(dtype))
    fill_value(a[8:24], value)
    got = a.get()
    want = np.arange(64).astype(dtype)
    want[8:24] = value
    np.testing.assert_array_equal(got, want)                 # NaN == NaN here, and the rest untouched
    b = empty(rt, (3, 5), dtype, fill=value)
    np.testing.assert_array_equal(b.get(), np.full((3, 5), value, dtype))


def test_fill_builds_no_program(rt, monkeypatch):
    import pyopencl as cl

    built = []
    monkeypatch.setattr(cl.Program, "build", lambda self, *a, **k: built.append(1) or self)
    fill_value(empty(rt, (1000,), np.int32), 0)
    assert built == []
