"""Compiled programs are reused by the next process from the binary store (device/runtime.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("pyopencl")

# One process: build skin.cl, say whether it came from the store, and exit (writing the store).
_BUILD = """
from dyntex_cl.device.runtime import Runtime
hits = []
lookup = Runtime._cached_build
def probe(self, *args):
    prg = lookup(self, *args)
    hits.append(prg is not None)
    return prg
Runtime._cached_build = probe
Runtime.get().program("mesh/skin.cl")
print("loaded" if hits == [True] else "built")
"""


def _run(store: Path, **env) -> str:
    environ = {k: v for k, v in os.environ.items() if k != "PYOPENCL_NO_CACHE"}
    environ.update(DYNTEX_KERNEL_CACHE=str(store), PYTHONPATH=str(Path(__file__).parents[1]), **env)
    out = subprocess.run([sys.executable, "-c", _BUILD], env=environ, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()[-1]


def test_a_second_process_loads_the_stored_binary(tmp_path):
    store = tmp_path / "kernels"
    assert _run(store) == "built"
    stored = list(store.glob("*.bin"))
    assert len(stored) == 1 and stored[0].stat().st_size > 0, "the first process stores its binary at exit"
    assert _run(store) == "loaded", "the second process builds from the stored binary, not the source"


def test_a_damaged_binary_is_rebuilt_and_replaced(tmp_path):
    store = tmp_path / "kernels"
    _run(store)
    (entry,) = store.glob("*.bin")
    entry.write_bytes(b"not a program binary")
    assert _run(store) == "built"
    assert entry.read_bytes() != b"not a program binary"
    assert _run(store) == "loaded"


def test_pyopencl_no_cache_turns_the_store_off(tmp_path):
    store = tmp_path / "kernels"
    assert _run(store, PYOPENCL_NO_CACHE="1") == "built"
    assert not store.exists()


def test_cache_prune_removes_compiled_programs_unused_for_the_days_given(tmp_path):
    """A loaded binary's mtime marks its last use; `dyntex cache prune --older-than D` removes binaries
    unused for D days (other versions and drivers pile up) and `dyntex cache info` counts them."""
    store = tmp_path / "kernels"
    assert _run(store) == "built"
    (binary,) = store.glob("*.bin")
    stale = store / ("0" * 64 + ".bin")
    stale.write_bytes(b"old driver's binary")
    os.utime(stale, (1000, 1000))
    os.utime(binary, (1000, 1000))
    assert _run(store) == "loaded"                       # use refreshes its time
    env = {k: v for k, v in os.environ.items() if k != "PYOPENCL_NO_CACHE"}
    env.update(DYNTEX_KERNEL_CACHE=str(store), PYTHONPATH=str(Path(__file__).parents[1]))
    cmd = [sys.executable, "-m", "dyntex_cl", "cache"]
    info = subprocess.run(cmd + ["info", "--cache", str(tmp_path / "rigs")], env=env, capture_output=True, text=True)
    assert info.returncode == 0 and "2 compiled kernel program(s)" in info.stdout, info.stdout + info.stderr
    pruned = subprocess.run(cmd + ["prune", "--older-than", "1", "--cache", str(tmp_path / "rigs")], env=env,
                            capture_output=True, text=True)
    assert pruned.returncode == 0 and "removed 1 compiled kernel program(s)" in pruned.stdout, pruned.stdout
    assert binary.is_file() and not stale.exists()
