"""Kernel argument declarations: each kernel's arguments written once, launched by name.

A kernel's arguments are declared once, in the module that launches it, as a :class:`KernelArgs`:
the ``.cl`` file, the kernel's name and its parameters in the kernel's order, each named as in the
kernel's signature and of a kind: a NumPy scalar dtype (``np.int32``, ``np.float32``) or a struct
dtype for a launch constant, or a :class:`Buf` for a ``__global`` buffer (with the NumPy dtype of
its scalar elements, ``None`` where a ``-D`` constant decides it). :meth:`.Runtime.kernel` builds it
and returns a :class:`Launcher`, called with every argument by keyword::

    knl(queue, gsize, lsize, count=n, src=frame_dev, dst=out_dev)

A missing, extra or misnamed argument raises TypeError naming the kernel; a device array passed to
a buffer whose element dtype is declared must have that dtype, a scalar is never given a buffer nor
a buffer a scalar, so two buffers swapped are refused by name or by dtype. Every declaration is
kept in :data:`DECLARED`; tests/test_architecture.py parses every kernel's signature in
``kernels/`` and compares it (names, order, scalar or buffer, element type) with its declaration,
so the two cannot drift.

Examples
--------
>>> RESOLVE_HALF = KernelArgs("raster/resolve.cl", "resolve_half",
...                           count=np.int32, src=Buf(np.float32), dst=Buf(np.float16))
>>> RESOLVE_HALF.names
('count', 'src', 'dst')
"""

from __future__ import annotations

import numpy as np

from .arrays import data


class Buf:
    """A ``__global`` buffer argument; ``dtype`` is the NumPy dtype of its scalar elements (``float2``:
    float32), ``None`` where a compile definition decides it (then unchecked)."""

    __slots__ = ("dtype",)

    def __init__(self, dtype=None):
        self.dtype = None if dtype is None else np.dtype(dtype)

    def __eq__(self, other):
        return isinstance(other, Buf) and other.dtype == self.dtype

    def __hash__(self):
        return hash(self.dtype)

    def __repr__(self):
        return f"Buf({self.dtype})" if self.dtype is not None else "Buf()"


#: (file, kernel name) -> its KernelArgs: every declaration made (tests compare them with the .cl files)
DECLARED: dict = {}


class KernelArgs:
    """The arguments of kernel ``name`` of ``filename`` ('stage/file.cl', relative to ``kernels/``),
    in the kernel's order: ``name=kind`` with kind a NumPy (struct) dtype or a :class:`Buf`."""

    def __init__(self, filename: str, name: str, **args):
        self.filename, self.name = filename, name
        self.args = tuple((arg, kind if isinstance(kind, Buf) else np.dtype(kind)) for arg, kind in args.items())
        self.names = tuple(arg for arg, _ in self.args)
        self._names = frozenset(self.names)
        old = DECLARED.get((filename, name))
        if old is not None and old.args != self.args:
            raise ValueError(f"{filename}:{name} is declared twice, differently")
        DECLARED[(filename, name)] = self

    def scalar_dtypes(self) -> list:
        """For ``set_scalar_arg_dtypes``: the dtype of each scalar, None for each buffer."""
        return [None if isinstance(kind, Buf) else kind for _, kind in self.args]

    def __repr__(self):
        return f"KernelArgs({self.filename}:{self.name}, {', '.join(self.names)})"


class Launcher:
    """A built kernel called with its declared arguments by keyword (see the module docstring).

    ``kernel`` is the :class:`pyopencl.Kernel` (its scalar dtypes set from the declaration).
    """

    __slots__ = ("kernel", "decl")

    def __init__(self, kernel, decl: KernelArgs):
        self.kernel, self.decl = kernel, decl

    def __call__(self, queue, global_size, local_size, **args):
        decl = self.decl
        if args.keys() != decl._names:
            missing = [n for n in decl.names if n not in args]
            extra = sorted(set(args) - decl._names)
            raise TypeError(f"kernel {decl.name} ({decl.filename}): "
                            + "; ".join(part for part in (f"missing {missing}" if missing else "",
                                                          f"unknown {extra}" if extra else "") if part)
                            + f"; it takes {list(decl.names)}")
        values = []
        for name, kind in decl.args:
            values.append(_argument(decl, name, kind, args[name]))
        return self.kernel(queue, global_size, local_size, *values)


def _argument(decl: KernelArgs, name: str, kind, value):
    """``value`` as the kernel takes it: a device array's buffer, checked against the declaration."""
    import pyopencl as cl
    import pyopencl.array as cl_array

    if isinstance(kind, Buf):
        if isinstance(value, cl_array.Array):
            if kind.dtype is not None and value.dtype != kind.dtype:
                raise TypeError(f"kernel {decl.name} ({decl.filename}): {name} is a {value.dtype} array; "
                                f"the kernel takes {kind.dtype} elements")
            return data(value)
        if isinstance(value, cl.MemoryObjectHolder):
            return value
        raise TypeError(f"kernel {decl.name} ({decl.filename}): {name} is a buffer; got {type(value).__name__}")
    if isinstance(value, (cl_array.Array, cl.MemoryObjectHolder)):
        raise TypeError(f"kernel {decl.name} ({decl.filename}): {name} is a scalar ({kind}); got a buffer")
    return value


#: the buffers of the scalar element types the kernels use (``float2 *`` is an F32 buffer)
F16, F32, I32, U32, I64, U8, U16 = (Buf(t) for t in (np.float16, np.float32, np.int32, np.uint32, np.int64,
                                                     np.uint8, np.uint16))
