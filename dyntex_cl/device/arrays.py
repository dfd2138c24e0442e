"""Typed device arrays: the one way host data goes to the device and device data passes between stages.

Stages hand each other :class:`pyopencl.array.Array` objects ("a numpy.ndarray work-alike"), so the
shape and dtype travel with the buffer instead of living in docstrings and byte-count checks. OpenCL
cannot allocate an empty buffer and PyOpenCL gives an empty array no buffer at all, so kernels are
handed :func:`data` of an array, which is a shared one-element placeholder when the array is empty (the
launch covers no element of it then).

Examples
--------
>>> rest_dev = to_device(rt, rig.rest_points, np.float32)      # doctest: +SKIP
>>> out = empty(rt, (frames, rig.point_count, 2), np.float32)  # doctest: +SKIP
>>> knl(rt.queue, gsize, lsize, data(rest_dev), data(out))     # doctest: +SKIP
>>> out.get()                                                  # doctest: +SKIP
"""

from __future__ import annotations

import weakref

import numpy as np

_PLACEHOLDERS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def to_device(runtime, host, dtype=None):
    """Upload ``host`` (contiguous, cast to ``dtype`` when given) as an array on ``runtime``'s queue."""
    import pyopencl.array as cl_array

    host = np.ascontiguousarray(host, dtype)
    if host.size == 0:
        return cl_array.empty(runtime.queue, host.shape, host.dtype)
    return cl_array.to_device(runtime.queue, host)


def empty(runtime, shape, dtype, fill=None):
    """A new device array; filled with ``fill`` when given (tests pre-fill outputs with NaN)."""
    import pyopencl.array as cl_array

    arr = cl_array.empty(runtime.queue, tuple(int(n) for n in np.atleast_1d(shape)), np.dtype(dtype))
    if fill is not None and arr.size:
        fill_value(arr, fill)
    return arr


def fill_value(arr, value) -> None:
    """Set every element of contiguous device array ``arr`` to ``value``, in order on its queue.

    By ``clEnqueueFillBuffer`` with the value's bytes as the pattern: unlike ``Array.fill``, no
    kernel is generated and built in each process (80 ms of every start-up on PoCL).
    """
    import pyopencl as cl

    if not arr.size:
        return
    if not arr.flags.forc:
        raise ValueError("fill_value needs a contiguous device array")
    pattern = np.full(1, value, arr.dtype)
    cl.enqueue_fill_buffer(arr.queue, arr.base_data, pattern, arr.offset, arr.nbytes)


def data(arr):
    """The buffer to pass to a kernel for ``arr``: its data, or a placeholder when it is empty."""
    if arr.size:
        return arr.data
    import pyopencl as cl

    ctx = arr.context
    buf = _PLACEHOLDERS.get(ctx)
    if buf is None:
        buf = _PLACEHOLDERS[ctx] = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 16)
    return buf


def check_shape(name: str, arr, shape, dtype) -> None:
    """Raise ValueError unless device array ``arr`` has exactly ``shape`` and ``dtype``."""
    shape = tuple(int(n) for n in shape)
    if tuple(arr.shape) != shape or arr.dtype != np.dtype(dtype):
        raise ValueError(f"{name} is {arr.dtype}{tuple(arr.shape)}; expected {np.dtype(dtype)}{shape}")
