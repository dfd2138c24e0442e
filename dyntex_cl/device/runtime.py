"""The OpenCL runtime: one place that owns the context, the queue and the programs.

Device choice, in order: the ``--device`` option, the ``PYOPENCL_CTX``
variable, the first GPU, the first CPU. Programs are built from the ``.cl``
files of the ``kernels/`` folder, one subfolder per stage named as the
subpackage that launches them (``kernels/dynamics/oscillator.cl`` for
``dyntex_cl/dynamics/``), with ``-I`` on ``kernels/device/`` (``common.h``)
and on the kernel's own folder, memoized per runtime (one runtime per context)
and per set of ``-D`` constants; kernels are fetched once and kept.

Examples
--------
>>> rt = Runtime.get()                                   # doctest: +SKIP
>>> knl = rt.kernel("dynamics/oscillator.cl", "integrate")   # doctest: +SKIP
"""

from __future__ import annotations

import atexit
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DeviceError, InputError

_NO_PLATFORM_HELP = (
    "no OpenCL platform found. Install a driver for your GPU, or the portable CPU "
    "implementation PoCL: pip install 'dyntex-cl[pocl]' (or, on Debian/Ubuntu, "
    "apt-get install pocl-opencl-icd)."
)


PACKAGE_DIR = Path(__file__).resolve().parent.parent   # dyntex_cl/


def _kernel_dir() -> Path:
    """``kernels/``: inside the installed package (the wheel ships it as ``dyntex_cl/kernels``), else
    beside the package in a checkout (the repository's top level, next to ``setup.cfg``)."""
    installed = PACKAGE_DIR / "kernels"
    checkout = PACKAGE_DIR.parent / "kernels"
    if not installed.is_dir() and (PACKAGE_DIR.parent / "setup.cfg").is_file() and checkout.is_dir():
        return checkout
    return installed


KERNEL_DIR = _kernel_dir()          # kernels/<stage>/*.cl, one folder per stage
DEVICE_DIR = KERNEL_DIR / "device"  # common.h, on every build's include path


def kernel_path(name: str) -> Path:
    """The source file ``name`` ('stage/file.cl', relative to ``kernels/``); raise if it is missing."""
    path = KERNEL_DIR / name
    if not path.is_file():
        raise DeviceError(f"kernel source {path} is missing; reinstall dyntex-cl")
    return path


_SOURCES_DIGEST: list = []


def kernel_sources_digest() -> str:
    """sha256 over every kernel source and header (names and bytes): what a result of the device
    depends on besides its inputs, so stores keyed by it miss when a kernel's text changes."""
    if not _SOURCES_DIGEST:
        import hashlib

        h = hashlib.sha256()
        for path in sorted(KERNEL_DIR.rglob("*")):
            if path.suffix in (".cl", ".h") and path.is_file():
                h.update(path.relative_to(KERNEL_DIR).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
        _SOURCES_DIGEST.append(h.hexdigest())
    return _SOURCES_DIGEST[0]


def binary_store() -> Path | None:
    """Where compiled program binaries are kept: ``DYNTEX_KERNEL_CACHE``, else the user cache folder.

    None when ``PYOPENCL_NO_CACHE`` is set (or ``DYNTEX_KERNEL_CACHE`` is empty): every program is
    then built from source.
    """
    if os.environ.get("PYOPENCL_NO_CACHE", "").lower() in ("1", "true", "yes", "on"):
        return None
    chosen = os.environ.get("DYNTEX_KERNEL_CACHE")
    if chosen is not None:
        return Path(chosen) if chosen else None
    import platformdirs

    return Path(platformdirs.user_cache_dir("dyntex-cl")) / "kernels"


def binary_store_usage() -> tuple:
    """``(folder or None, binaries, bytes)`` of the compiled-program store."""
    store = binary_store()
    if store is None or not store.is_dir():
        return store, 0, 0
    sizes = [p.stat().st_size for p in store.glob("*.bin")]
    return store, len(sizes), sum(sizes)


def prune_binaries(older_than_s: float) -> tuple:
    """Remove compiled programs not used for ``older_than_s`` seconds (other versions, other drivers,
    other devices pile up there); return ``(removed, bytes freed)``. A removed one is built again when
    needed."""
    import time

    store = binary_store()
    removed = freed = 0
    if store is None or not store.is_dir():
        return removed, freed
    now = time.time()
    for path in store.iterdir():
        try:
            st = path.stat()
            stale_tmp = path.suffix == ".tmp" and now - st.st_mtime > 3600
            if (path.suffix == ".bin" and now - st.st_mtime > older_than_s) or stale_tmp:
                path.unlink()
                removed, freed = removed + 1, freed + st.st_size
        except OSError:
            continue
    return removed, freed


def _platforms():
    import pyopencl as cl

    try:
        platforms = cl.get_platforms()
    except cl.LogicError as exc:  # clGetPlatformIDs fails with -1001 when no ICD is installed
        raise DeviceError(_NO_PLATFORM_HELP) from exc
    if not platforms:
        raise DeviceError(_NO_PLATFORM_HELP)
    return platforms


def list_devices():
    """Every (platform index, device index, platform, device) the ICD loader sees."""
    out = []
    for ip, platform in enumerate(_platforms()):
        try:
            devices = platform.get_devices()
        except Exception as exc:  # a broken platform must not hide the others
            raise DeviceError(f"OpenCL platform '{platform.name}' failed to list its devices: {exc}") from exc
        for idev, device in enumerate(devices):
            out.append((ip, idev, platform, device))
    return out


def device_identity(platform, device) -> str:
    """Platform, device and driver as one string: what float32 results and compiled binaries depend on."""
    return "|".join(x.strip() for x in (platform.name, platform.version, device.name, device.version,
                                        device.driver_version))


def selected_device_identity(spec: str | None) -> str:
    """:func:`device_identity` of the device ``spec`` selects, without creating a context."""
    _, _, platform, device = _select_device(spec)
    return device_identity(platform, device)


def _select_device(spec: str | None):
    """Pick a device: ``spec`` ("P:D", "P", or a name substring), PYOPENCL_CTX, GPU, CPU."""
    import pyopencl as cl

    entries = list_devices()
    if not entries:
        raise DeviceError(_NO_PLATFORM_HELP)
    source = "--device"
    if spec is None and os.environ.get("PYOPENCL_CTX"):
        spec, source = os.environ["PYOPENCL_CTX"], "PYOPENCL_CTX"
    if spec is not None:
        spec = spec.strip()
        parts = spec.split(":")
        if all(p.isdigit() for p in parts if p) and 1 <= len(parts) <= 2 and parts[0]:
            ip = int(parts[0])
            idev = int(parts[1]) if len(parts) == 2 and parts[1] else 0
            for e in entries:
                if e[0] == ip and e[1] == idev:
                    return e
            raise InputError(
                f"{source}: no OpenCL device '{spec}'; run 'dyntex devices' to list them "
                "(give 'PLATFORM:DEVICE' indices or part of a device name)"
            )
        for e in entries:
            if spec.lower() in e[3].name.lower() or spec.lower() in e[2].name.lower():
                return e
        raise InputError(
            f"{source}: no OpenCL device matches '{spec}'; run 'dyntex devices' to list them"
        )
    for kind in (cl.device_type.GPU, cl.device_type.CPU):
        for e in entries:
            if e[3].type & kind:
                return e
    return entries[0]


@dataclass(frozen=True)
class Tunables:
    """Per-device compile-time constants (passed to every build as ``-D``)."""

    vec_width: int  # lanes of the oscillator's explicit vector type
    tile_log2: int  # rasterizer tile side, log2 pixels

    def defines(self) -> dict:
        return {"DT_VEC_WIDTH": self.vec_width, "DT_TILE_LOG2": self.tile_log2}


def tunables_for(device) -> Tunables:
    import pyopencl as cl

    if device.type & cl.device_type.CPU:
        # Explicit vectors: PoCL's own vectoriser leaves the oscillator
        # recurrence scalar (docs/DESIGN.md, PoCL notes). Use the native float width.
        width = int(device.preferred_vector_width_float or 4)
        width = max(w for w in (1, 2, 4, 8, 16) if w <= max(width, 1))
        # 32 x 32 tiles: a triangle meets fewer tiles, so the tile stage pays its per-triangle setup
        # less often (x1.13 CPU time on the 20,000-skeleton demo, x1.02 at 1,000, frames the same).
        return Tunables(vec_width=width, tile_log2=5)
    return Tunables(vec_width=1, tile_log2=4)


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
        atexit.register(self._store_binaries)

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
            options = [f"-I{DEVICE_DIR}", f"-I{path.parent}", "-cl-std=CL1.2"]
            options += [f"-D{k}={int(v) if isinstance(v, (bool, np.bool_)) else v}" for k, v in sorted(defines.items())]
            prg = self._cached_build(source, options, [str(DEVICE_DIR), str(path.parent)])
            if prg is None:
                try:
                    prg = cl.Program(self.ctx, source).build(options=options)
                except cl.RuntimeError as exc:
                    raise DeviceError(f"building {filename} for {self.description} failed:\n{exc}") from exc
                if self._unstored and self._unstored[-1][1] is None:
                    self._unstored[-1] = (self._unstored[-1][0], prg)
            self._programs[key] = prg
            return prg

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
            binary = path.read_bytes()
        except OSError:
            binary = None
        if binary:
            try:
                prg = cl.Program(self.ctx, [self.device], [binary]).build(options=options)
            except (cl.Error, ValueError):
                pass                                          # foreign or damaged: build and replace
            else:
                try:
                    os.utime(path)                            # last use, for prune_binaries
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
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
                tmp.write_bytes(prg.binaries[0])
                os.replace(tmp, path)            # atomic: a racing process reads a whole binary or none
            except OSError:
                pass                             # a read-only or full cache: the next process builds again
        self._unstored.clear()

    def kernel(self, filename: str, name: str, *, arg_dtypes=None, **extra_defines):
        """The kernel ``name`` of ``filename``, fetched once per program and kept.

        ``arg_dtypes`` declares the argument types once (``set_scalar_arg_dtypes``: a NumPy dtype for a
        scalar or a launch-constant struct, ``None`` for a buffer), so that launches pass plain Python
        numbers and a wrong count of arguments fails at the call.
        """
        import pyopencl as cl

        prg = self.program(filename, **extra_defines)
        key = (id(prg), name)
        knl = self._kernels.get(key)
        if knl is None:
            knl = cl.Kernel(prg, name)
            if arg_dtypes is not None:
                knl.set_scalar_arg_dtypes(list(arg_dtypes))
            self._kernels[key] = knl
        return knl

    def local_size(self, dims: int):
        """The work-group shape of launches whose work items are independent: groups of one on a CPU.

        Left to itself PoCL put all 625 work items of a 10^4-skeleton launch in one work-group, which
        runs on one core; groups of one spread over the cores. GPUs choose better than we would.
        """
        return (1,) * int(dims) if self.is_cpu else None

    def memory_bytes(self) -> int:
        return int(self.device.global_mem_size)


def describe_devices(device_spec: str | None = None) -> str:
    """The text of ``dyntex devices``: every platform and device, the chosen one marked."""
    import pyopencl as cl

    entries = list_devices()
    chosen = _select_device(device_spec)
    lines = []
    last_platform = None
    for ip, idev, platform, device in entries:
        if ip != last_platform:
            lines.append(f"platform {ip}: {platform.name.strip()} ({platform.version.strip()})")
            last_platform = ip
        kind = "GPU" if device.type & cl.device_type.GPU else "CPU" if device.type & cl.device_type.CPU else "other"
        mark = "*" if (ip, idev) == (chosen[0], chosen[1]) else " "
        lines.append(
            f" {mark} {ip}:{idev}  {device.name.strip()}  [{kind}, {device.max_compute_units} compute units, "
            f"{device.global_mem_size / 2**30:.1f} GiB, {device.version.strip()}]"
        )
    lines.append("* = the device dyntex uses (choose with --device P:D or PYOPENCL_CTX)")
    return "\n".join(lines)
