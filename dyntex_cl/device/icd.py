"""Intel's CPU OpenCL runtime from PyPI, made visible to pyopencl's ICD loader.

The ``intel-opencl-rt`` wheel (the ``[cpu]`` extra) installs ``lib/libintelocl.so`` into the
environment, but its ``etc/OpenCL/vendors/intel-cpu.icd`` names a placeholder path from its build,
and the loader inside the pyopencl wheel (ocl-icd) reads ``/etc/OpenCL/vendors`` (or
``OCL_ICD_VENDORS``), then the ICDs shipped beside pyopencl (``PYOPENCL_HOME``), never the
environment's ``etc/``. ocl-icd also loads every library listed in ``OCL_ICD_FILENAMES``, *in
addition* to those folders, so :func:`register_cpu_runtimes` appends the installed library there, in
this process's environment only, before the loader's first platform query: every other platform
stays visible, nothing is written to disk, and the processes this one starts inherit the same view.

``DYNTEX_OPENCL_ICD=0`` turns the registration off. A library the loader already lists (a system-wide
``.icd`` file naming a ``libintelocl``, or ``OCL_ICD_FILENAMES``) is not added twice.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..env import get as env_get

VENDORS_DIR = "/etc/OpenCL/vendors"          # ocl-icd's folder when OCL_ICD_VENDORS is unset
_DONE: list = []


def _wheel_library(distribution: str, name: str) -> Path | None:
    """The installed file ``name`` of the pip distribution ``distribution``, if there is one."""
    from importlib import metadata

    try:
        files = metadata.distribution(distribution).files or []
    except metadata.PackageNotFoundError:
        return None
    for entry in files:
        if entry.name == name:
            path = Path(entry.locate()).resolve()
            if path.is_file():
                return path
    return None


def intel_cpu_library() -> Path | None:
    """``libintelocl.so`` of the ``intel-opencl-rt`` wheel in this environment, else None."""
    return _wheel_library("intel-opencl-rt", "libintelocl.so")


def _listed_libraries() -> list:
    """The library names the ICD loader reads without us: OCL_ICD_FILENAMES and the vendors folder."""
    names = [p for p in os.environ.get("OCL_ICD_FILENAMES", "").split(":") if p]
    folder = Path(os.environ.get("OCL_ICD_VENDORS") or VENDORS_DIR)
    if folder.is_file():                      # ocl-icd also takes OCL_ICD_VENDORS as one .icd file
        icds = [folder]
    else:
        try:
            icds = sorted(folder.glob("*.icd"))
        except OSError:
            icds = []
    for icd in icds:
        try:
            names.append(icd.read_text().strip())
        except OSError:
            continue
    return names


def register_cpu_runtimes() -> list:
    """Append the CPU runtimes installed from PyPI to ``OCL_ICD_FILENAMES`` (once per process).

    Returns the libraries added. Must run before the first ``clGetPlatformIDs`` of the process
    (:func:`dyntex_cl.device.runtime.list_devices` calls it first); later changes are not seen by
    the loader.
    """
    if _DONE:
        return _DONE[0]
    added: list = []
    _DONE.append(added)
    if not env_get("DYNTEX_OPENCL_ICD", True):
        return added
    lib = intel_cpu_library()
    if lib is None:
        return added
    listed = _listed_libraries()
    if any(Path(name).name.startswith("libintelocl") for name in listed):
        return added                          # registered already (system-wide or by the user)
    os.environ["OCL_ICD_FILENAMES"] = ":".join([*filter(None, [os.environ.get("OCL_ICD_FILENAMES")]), str(lib)])
    added.append(str(lib))
    return added
