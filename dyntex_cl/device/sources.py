"""Where the kernels live, what a build is given, and the store of compiled programs.

Programs are built from the ``.cl`` files of the ``kernels/`` folder, one subfolder per stage named as
the subpackage that launches them (``kernels/dynamics/oscillator.cl`` for ``dyntex_cl/dynamics/``),
with ``-I`` on ``kernels/device/`` (``common.h``) and on the kernel's own folder.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..env import get as env_get, raw as env_raw
from ..errors import DeviceError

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
    chosen = env_raw("DYNTEX_KERNEL_CACHE")
    if chosen is not None:
        return Path(chosen) if chosen else None
    from ..io.cachefile import cache_home

    return cache_home() / "kernels"


def binary_store_usage() -> tuple:
    """``(folder or None, binaries, bytes)`` of the compiled-program store."""
    store = binary_store()
    if store is None or not store.is_dir():
        return store, 0, 0
    sizes = [p.lstat().st_size for p in store.glob("*.bin")]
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
            st = path.lstat()
            stale_tmp = path.suffix == ".tmp" and now - st.st_mtime > 3600
            if (path.suffix == ".bin" and now - st.st_mtime > older_than_s) or stale_tmp:
                path.unlink()
                removed, freed = removed + 1, freed + st.st_size
        except OSError:
            continue
    return removed, freed



#: test-only: every build on a platform whose name and version hold this text (``*``: every platform;
#: ``PoCL 3.0-rc2``: the pyopencl wheel's PoCL only) gets
#: ``-DDT_REFUSE_BUILD=1``, which ``common.h`` turns into an ``#error``: a device that really fails to
#: build (tests/test_devices.py, ``.ci/run``)
REFUSE_ENV = "DYNTEX_TEST_REFUSE_BUILD"


def refused(platform) -> bool:
    """Whether :data:`REFUSE_ENV` is ``*`` or part of the name or version of ``platform`` (an OpenCL one)."""
    text = (env_raw(REFUSE_ENV) or "").strip().lower()
    about = f"{platform.name.strip()} {' '.join(platform.version.split())}".lower()
    return bool(text) and (text == "*" or text in about)


def verbose() -> bool:
    """``DYNTEX_VERBOSE`` (set by ``--verbose``): show compiler output and the device chosen."""
    return env_get("DYNTEX_VERBOSE", False)


def build_options(path: Path, defines: dict, platform) -> list:
    """The options of a build of ``path``: include path, OpenCL C 1.2, the ``-D`` constants.

    ``-w`` (no warnings) unless :func:`verbose`: PoCL's clang prints "N warnings generated." on the
    process's stderr itself, past any log the host could keep (the AVX-512 ABI note on ``int16``
    arguments); warnings change no generated code.
    """
    import numpy as np

    options = [f"-I{DEVICE_DIR}", f"-I{path.parent}", "-cl-std=CL1.2"] + ([] if verbose() else ["-w"])
    options += [f"-D{k}={int(v) if isinstance(v, (bool, np.bool_)) else v}" for k, v in sorted(defines.items())]
    if refused(platform):
        options.append("-DDT_REFUSE_BUILD=1")
    return options
