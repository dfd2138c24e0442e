"""The OpenCL runtime: one place that owns the context, the queue and the programs.

The device is chosen by :mod:`.choice` (``--device``, ``PYOPENCL_CTX``, else the best device that
builds the project's programs); programs are built from the ``kernels/`` folder (:mod:`.sources`),
memoized per runtime (one runtime per context) and per set of ``-D`` constants; kernels are fetched
once and kept. Compiler output (a non-empty build log) is kept from the user: it is collected in
:attr:`Runtime.compiler_output` (the ``--report`` records it) and printed on stderr with
``--verbose`` or ``DYNTEX_VERBOSE=1``.

Examples
--------
>>> rt = Runtime.get()                                   # doctest: +SKIP
>>> knl = rt.kernel(RESOLVE_HALF)                        # doctest: +SKIP
>>> knl(rt.queue, (n,), None, count=n, src=frame_dev, dst=out_dev)   # doctest: +SKIP
"""

from __future__ import annotations

import atexit
import os
import sys
import threading
import warnings
from pathlib import Path

from ..errors import DeviceError
from ..io.cachefile import note_once, read_regular, why, write_record
from .choice import (CPU_PREFERENCE, FIX_HELP, PROBE_BUILDS, Tunables, Usability, _select_device,  # noqa: F401
                     contradicted, describe_devices, device_identity, implementation, list_devices, probe, ranked,
                     selected_device_identity, short_implementation, tunables_for)
from .sources import (DEVICE_DIR, KERNEL_DIR, PACKAGE_DIR, binary_store, binary_store_usage,  # noqa: F401
                      build_options, kernel_path, kernel_sources_digest, prune_binaries, verbose)


BINARY_LIMIT = 256 << 20          # a compiled program of the project is a few MB; past this it is not one


class StaleVerdict(DeviceError):
    """A device chosen on a cached "usable" verdict failed to build, and a fresh probe agrees: the cache
    was wrong (forged or stale). The command runs again once, choosing among the devices as a fresh
    probe does (dyntex_cl/cli.py); the message is what is left if that cannot be done."""


class Runtime:
    """Context, queue, tunables and memoized programs of one OpenCL device."""

    _default: "Runtime | None" = None
    _lock = threading.Lock()

    def __init__(self, device_spec: str | None = None):
        import pyopencl as cl

        self.platform_index, self.device_index, self.platform, self.device = _select_device(device_spec)
        self.ctx = cl.Context([self.device])
        self.queue = cl.CommandQueue(self.ctx)
        self.tunables = tunables_for(self.device)
        self.is_cpu = bool(self.device.type & cl.device_type.CPU)
        try:                            # cl_khr_fp64: 16-bit texels are decoded in double precision
            self.has_fp64 = bool(self.device.double_fp_config)
        except cl.Error:
            self.has_fp64 = False
        self._programs: dict = {}
        self._kernels: dict = {}
        self._build_lock = threading.Lock()
        self._unstored: list = []          # (path, program) to write into the binary store at exit
        self.compiler_output: list = []    # {"program", "log"} of each build from source with a non-empty log
        if verbose():
            print(f"dyntex: device {self.description}", file=sys.stderr)
        atexit.register(self._store_binaries)

    @classmethod
    def forget(cls) -> None:
        """Drop the process-wide runtime (after a :class:`StaleVerdict`: the next :meth:`get` chooses again)."""
        with cls._lock:
            cls._default = None

    @classmethod
    def get(cls, device_spec: str | None = None) -> "Runtime":
        """The process-wide runtime for ``device_spec`` (created on first use)."""
        with cls._lock:
            rt = cls._default
            if rt is None or (device_spec is not None and rt._spec != device_spec):
                rt = cls(device_spec)
                rt._spec = device_spec
                cls._default = rt
            return rt

    _spec: str | None = None

    @property
    def implementation(self) -> str:
        """The OpenCL implementation: platform name and version (:func:`.choice.implementation`)."""
        return implementation(self.platform)

    @property
    def short_implementation(self) -> str:
        """'PoCL 3.0-rc2', 'Intel(R) OpenCL 3.1' (:func:`.choice.short_implementation`)."""
        return short_implementation(self.platform)

    @property
    def description(self) -> str:
        return f"{self.device.name.strip()} [{self.platform.name.strip()}, {self.platform_index}:{self.device_index}]"

    def program(self, filename: str, **extra_defines):
        """Build ``filename`` ('stage/file.cl', relative to ``kernels/``; memoized per set of defines).

        The include path holds ``kernels/device/`` (common.h) and the kernel's own folder (its stage header).
        A failed build raises with its log.
        """
        import pyopencl as cl

        defines = dict(self.tunables.defines())
        defines.update(extra_defines)
        key = (filename, tuple(sorted(defines.items())))
        with self._build_lock:
            prg = self._programs.get(key)
            if prg is not None:
                return prg
            path = kernel_path(filename)
            source = path.read_text()
            options = build_options(path, defines, self.platform)
            with warnings.catch_warnings():        # a non-empty log is kept in compiler_output instead
                warnings.simplefilter("ignore", cl.CompilerWarning)
                prg = self._cached_build(source, options, [str(DEVICE_DIR), str(path.parent)])
                if prg is None:
                    try:
                        prg = cl.Program(self.ctx, source).build(options=options)
                    except cl.RuntimeError as exc:
                        if contradicted(self.platform, self.device):
                            raise StaleVerdict(f"{self.description} was chosen on a cached verdict that it builds "
                                               f"dyntex-cl's programs, but building {filename} failed; it is "
                                               "probed again and skipped") from exc
                        raise DeviceError(f"building {filename} for {self.description} failed:\n{exc}") from exc
                    self._keep_log(filename, prg)
                if self._unstored and self._unstored[-1][1] is None:
                    self._unstored[-1] = (self._unstored[-1][0], prg)
            self._programs[key] = prg
            return prg

    def _keep_log(self, filename: str, prg) -> None:
        """A non-empty build log of ``prg``: into :attr:`compiler_output`, and on stderr if verbose."""
        import pyopencl as cl

        try:
            log = str(prg.get_build_info(self.device, cl.program_build_info.LOG) or "").strip()
        except cl.Error:
            return
        if log:
            self.compiler_output.append({"program": filename, "log": log})
            if verbose():
                print(f"dyntex: compiler output of {filename} on {self.description}:\n{log}", file=sys.stderr)

    def _cached_build(self, source: str, options: list, include_path: list):
        """The program from the binary store (see :func:`binary_store`), or None on a miss.

        PoCL caches sources itself, but a hit there still preprocesses the source with clang
        (~35 ms a program here, ~0.4 s a render) while a stored binary loads in ~2 ms; and
        PyOpenCL skips its own binary cache on such an ICD. A miss builds as before (the cold
        path stays as fast) and the binary is stored when the process exits. None when the store
        is off or the stored binary does not load (it is then rebuilt and replaced).
        """
        import pyopencl as cl

        store = binary_store()
        if store is None:
            return None
        key = self._binary_key(source, options, include_path)
        path = store / f"{key}.bin"
        try:
            binary = read_regular(path, BINARY_LIMIT)
        except FileNotFoundError:
            binary = None
        except OSError as exc:                                # a FIFO, a link, a device, too big: absent
            note_once(("binary", str(path)), f"ignoring {path} in the compiled-program store ({why(exc)}); "
                                             "building the program again")
            binary = None
        if binary:
            try:
                prg = cl.Program(self.ctx, [self.device], [binary]).build(options=options)
            except (cl.Error, ValueError):
                pass                                          # foreign or damaged: build and replace
            else:
                try:
                    os.utime(path, follow_symlinks=False)     # last use, for prune_binaries
                except OSError:
                    pass
                return prg
        self._unstored.append((path, None))
        return None

    def _binary_key(self, source: str, options: list, include_path: list) -> str:
        """Source, options, every header beside it, the device, its driver and PyOpenCL: sha256."""
        import hashlib

        import pyopencl as cl

        h = hashlib.sha256()
        for part in (source, " ".join(options), device_identity(self.platform, self.device), cl.VERSION_TEXT):
            h.update(part.encode() + b"\0")
        for folder in include_path:
            for header in sorted(Path(folder).glob("*.h")):
                h.update(header.name.encode() + b"\0" + header.read_bytes())
        return h.hexdigest()

    def _store_binaries(self):
        """Write the binaries of the programs built from source in this process (at exit)."""
        for path, prg in self._unstored:
            if prg is None:
                continue
            try:
                binary = prg.binaries[0]
            except Exception:                    # noqa: BLE001  no binary to keep: built again next time
                continue
            # atomic: a racing process reads a whole binary or none; a read-only or full cache, or a
            # folder in its place: not written, the next process builds again
            write_record(path, binary)
        self._unstored.clear()

    def kernel(self, decl, **extra_defines):
        """The kernel that ``decl`` (a :class:`.kernels.KernelArgs`) declares, built with ``extra_defines``:
        a :class:`.kernels.Launcher`, called with the arguments by keyword. Fetched once per program and kept.
        """
        import pyopencl as cl

        from .kernels import Launcher

        prg = self.program(decl.filename, **extra_defines)
        key = (id(prg), decl.name)
        knl = self._kernels.get(key)
        if knl is None:
            kernel = cl.Kernel(prg, decl.name)
            if kernel.num_args != len(decl.args):
                raise DeviceError(f"{decl.filename}:{decl.name} takes {kernel.num_args} arguments; "
                                  f"{len(decl.args)} are declared")
            kernel.set_scalar_arg_dtypes(decl.scalar_dtypes())
            knl = self._kernels[key] = Launcher(kernel, decl)
        return knl

    def local_size(self, dims: int):
        """The work-group shape of launches whose work items are independent: groups of one on a CPU.

        Left to itself PoCL put all 625 work items of a 10^4-skeleton launch in one work-group, which
        runs on one core; groups of one spread over the cores. GPUs choose better than we would.
        """
        return (1,) * int(dims) if self.is_cpu else None

    def memory_bytes(self) -> int:
        return int(self.device.global_mem_size)

