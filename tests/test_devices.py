"""Which devices render: the probe build, skipping a device that really fails to build, the choice,
Intel's CPU runtime registered with pyopencl's ICD loader, compiler output kept from the user, and the
same frames on every usable CPU implementation (the GPU check's stand-in)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import POCL, SUITE_DEVICE, run_cli
from dyntex_cl.device import runtime as rt_mod
from dyntex_cl.device.runtime import (KERNEL_DIR, PROBE_BUILDS, Runtime, implementation, list_devices, probe,
                                      ranked)

REPO = Path(__file__).resolve().parents[1]
INTEL = "Intel(R) OpenCL"
DEFAULT = {"PYOPENCL_CTX": ""}          # the subprocess chooses by itself, not the suite's pinned PoCL


def _cpu_entries():
    import pyopencl as cl

    return [e for e in list_devices() if e[3].type & cl.device_type.CPU]


def _usable():
    return [e for e in list_devices() if probe(e[2], e[3]).usable]


def _spec(entry) -> str:
    return f"{entry[0]}:{entry[1]}"


def read_png(path: Path) -> np.ndarray:
    """The 8-bit codes of a PNG frame, as stored."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    px = inp.read_image(oiio.UINT8)
    inp.close()
    return np.asarray(px)


# ---------------------------------------------------------------- the probe


def test_the_probe_builds_every_kernel_file():
    files = {p.relative_to(KERNEL_DIR).as_posix() for p in KERNEL_DIR.rglob("*.cl")}
    assert {name for name, _ in PROBE_BUILDS} == files


def test_the_probe_passes_the_defines_a_real_render_passes(tiny_scene, monkeypatch):
    """Each real build's set of -D names is one of the probe's for that file (tunables aside)."""
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    seen: dict = {}
    real = Runtime.program

    def recording(self, filename, **extra):
        seen.setdefault(filename, set()).add(frozenset(extra))
        return real(self, filename, **extra)

    monkeypatch.setattr(Runtime, "program", recording)
    r = Renderer(Runtime(), load_scene(tiny_scene))
    r.render(np.array([0, 1]), "srgb8")
    r.render(np.array([0]), "half")
    r.set_output(("layers", "cryptomatte", "motion"))          # the passes' builds (raster/passes.py)
    r.render(np.array([0]), "float")
    from dyntex_cl.device.peak import run as peak_run          # and the calibration kernel of 'dyntex bench'

    peak_run(Runtime.get(), np.zeros((16, 16, 4), np.uint8), shape=(16, 16), depth=1)
    probe_names: dict = {}
    for name, defines in PROBE_BUILDS:
        probe_names.setdefault(name, set()).add(frozenset(defines))
    assert seen.keys() == probe_names.keys()
    for name, sets in seen.items():
        assert sets <= probe_names[name], (name, [sorted(s) for s in sets - probe_names[name]])


def test_the_suite_runs_on_pocl():
    if os.environ.get("DYNTEX_TEST_DEVICE"):
        pytest.skip("DYNTEX_TEST_DEVICE names the suite's device")
    if SUITE_DEVICE is None:
        pytest.skip("no usable PoCL device on this machine: the suite runs on the default device")
    assert Runtime.get().platform.name.strip() == POCL


def test_devices_marks_each_device_usable_or_not_and_the_verdict_is_kept(tmp_path):
    store = tmp_path / "kernels"
    p = run_cli("devices", env=dict(DEFAULT, DYNTEX_KERNEL_CACHE=str(store)), check=True)
    lines = [ln for ln in p.stdout.splitlines() if ln[:3].strip() in ("", "*") and ":" in ln[:8]]
    assert len(lines) == len(list_devices()), p.stdout
    for ln, e in zip(lines, list_devices()):
        verdict = probe(e[2], e[3])
        assert ln.rstrip().endswith("]  usable") if verdict.usable else ln.endswith(f"NOT usable: {verdict.reason}")
    assert sum(ln.startswith(" * ") for ln in lines) == 1
    verdicts = [json.loads(f.read_text()) for f in (store / "probes").glob("*.json")]
    assert sorted(v["usable"] for v in verdicts) == sorted(probe(e[2], e[3]).usable for e in list_devices())
    assert {v["device"].split("|")[0] for v in verdicts} == {e[2].name.strip() for e in list_devices()}


# ---------------------------------------------------------------- a device that really fails to build


def test_no_usable_device_exits_1_with_the_fix(tiny_scene, tmp_path):
    env = dict(DEFAULT, DYNTEX_TEST_REFUSE_BUILD="*", DYNTEX_KERNEL_CACHE=str(tmp_path / "k"))
    p = run_cli("devices", env=env)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert p.stdout.count("NOT usable") == len(list_devices()) and "DT_REFUSE_BUILD" in p.stdout
    assert "apt-get install pocl-opencl-icd" in p.stderr and "dyntex-cl[cpu]" in p.stderr
    out = tmp_path / "o"
    p = run_cli("render", tiny_scene, "-o", out / "f.####.png", "--frames", "0", env=env)
    assert p.returncode == 1 and "Traceback" not in p.stderr and not out.exists()
    assert "pocl-opencl-icd" in p.stderr and "error: " in p.stderr


def test_a_named_device_that_cannot_build_is_a_clear_error(tmp_path):
    first = list_devices()[0]
    env = dict(DEFAULT, DYNTEX_TEST_REFUSE_BUILD=first[2].name.strip(), DYNTEX_KERNEL_CACHE=str(tmp_path / "k"))
    p = run_cli("devices", "--device", _spec(first), env=env)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert f"--device '{_spec(first)}'" in p.stderr and "cannot build" in p.stderr and "DT_REFUSE_BUILD" in p.stderr
    p = run_cli("devices", env=dict(env, PYOPENCL_CTX=_spec(first)))
    assert p.returncode == 1 and "PYOPENCL_CTX" in p.stderr


def test_a_device_that_fails_to_build_is_skipped_with_one_note(tiny_scene, tmp_path):
    usable = ranked(_usable())
    platforms = {e[2].name.strip() for e in usable}
    if len(platforms) < 2:
        pytest.skip(f"needs two usable OpenCL implementations, this machine has {sorted(platforms)}")
    best, refused_name = usable[0], usable[0][2].name.strip()
    fallback = next(e for e in usable if e[2].name.strip() != refused_name)
    env = dict(DEFAULT, DYNTEX_TEST_REFUSE_BUILD=refused_name, DYNTEX_KERNEL_CACHE=str(tmp_path / "k"))
    report = tmp_path / "run.json"
    p = run_cli("render", tiny_scene, "-o", tmp_path / "o" / "f.####.png", "--frames", "0-1", "--report", report,
                env=env)
    assert p.returncode == 0, p.stderr
    notes = [ln for ln in p.stderr.splitlines() if ln.startswith("dyntex: note: skipping")]
    assert len(notes) == 1, p.stderr
    assert implementation(best[2]) in notes[0] and "DT_REFUSE_BUILD" in notes[0]
    assert "pocl-opencl-icd" in notes[0] and "dyntex-cl[cpu]" in notes[0]
    assert json.loads(report.read_text())["opencl_implementation"] == implementation(fallback[2])
    p = run_cli("devices", env=env)
    assert p.returncode == 0 and f"* {_spec(fallback)}" in p.stdout and "NOT usable" in p.stdout


# ---------------------------------------------------------------- the choice


def test_the_default_is_a_gpu_else_the_preferred_cpu_implementation():
    import pyopencl as cl

    usable = _usable()
    chosen = rt_mod._select_device(None) if not os.environ.get("PYOPENCL_CTX") else None
    if chosen is None:
        saved = os.environ.pop("PYOPENCL_CTX")
        try:
            chosen = rt_mod._select_device(None)
        finally:
            os.environ["PYOPENCL_CTX"] = saved
    gpus = [e for e in usable if e[3].type & cl.device_type.GPU]
    if gpus:
        assert chosen[3].type & cl.device_type.GPU
    else:
        names = [e[2].name.strip() for e in usable]
        best = min(names, key=lambda n: rt_mod.CPU_PREFERENCE.index(n) if n in rt_mod.CPU_PREFERENCE else 99)
        assert chosen[2].name.strip() == best


# ---------------------------------------------------------------- Intel's CPU runtime from PyPI


def _intel_library():
    from dyntex_cl.device.icd import intel_cpu_library

    lib = intel_cpu_library()
    if lib is None:
        pytest.skip("intel-opencl-rt is not installed (the [cpu] and [test] extras bring it on x86-64 Linux)")
    return lib


def _platform_names(env) -> list:
    code = ("from dyntex_cl.device.runtime import list_devices\n"
            "print('\\n'.join(e[2].name.strip() for e in list_devices()))")
    full = {k: v for k, v in os.environ.items() if k != "OCL_ICD_FILENAMES"}
    full.update(env)
    out = subprocess.run([sys.executable, "-c", code], env=full, capture_output=True, text=True, check=True)
    return out.stdout.split("\n")[:-1]


def test_intel_cpu_runtime_is_registered_beside_every_other_platform():
    lib = _intel_library()
    without = _platform_names({"DYNTEX_OPENCL_ICD": "0"})
    assert INTEL not in without
    with_intel = _platform_names({})
    assert sorted(with_intel) == sorted(without + [INTEL])
    # listed already (by the user, or a system-wide .icd): not a second time
    assert _platform_names({"OCL_ICD_FILENAMES": str(lib)}).count(INTEL) == 1


# ---------------------------------------------------------------- compiler output


def test_compiler_output_is_kept_from_the_user_and_in_the_report(tiny_scene, tmp_path):
    env = dict(DYNTEX_KERNEL_CACHE=str(tmp_path / "k"), POCL_CACHE_DIR=str(tmp_path / "pocl"))
    for e in [e for e in _cpu_entries() if probe(e[2], e[3]).usable]:
        report = tmp_path / f"{e[0]}.json"
        p = run_cli("render", tiny_scene, "-o", tmp_path / f"o{e[0]}" / "f.####.png", "--frames", "0",
                    "--device", _spec(e), "--report", report, env=env, check=True)
        assert "warning" not in p.stderr.lower() and "compiler output" not in p.stderr.lower(), p.stderr
        rep = json.loads(report.read_text())
        assert rep["opencl_implementation"] == implementation(e[2])
        assert isinstance(rep["compiler_output"], list)
        if e[2].name.strip() == INTEL:       # Intel's compiler always logs its build steps
            assert rep["compiler_output"] and all(c["log"] and c["program"].endswith(".cl")
                                                  for c in rep["compiler_output"])
            p = run_cli("render", tiny_scene, "-o", tmp_path / "v" / "f.####.png", "--frames", "0", "--device",
                        _spec(e), "--verbose", env=dict(env, DYNTEX_KERNEL_CACHE=str(tmp_path / "k2")), check=True)
            assert "compiler output of" in p.stderr and "dyntex: device" in p.stderr


# ---------------------------------------------------------------- one set of frames


def test_every_cpu_implementation_renders_the_demo_within_one_code_of_pocl(tmp_path):
    usable = [e for e in _cpu_entries() if probe(e[2], e[3]).usable]
    pocl = [e for e in usable if e[2].name.strip() == POCL]
    others = [e for e in usable if e[2].name.strip() != POCL]
    if not pocl or not others:
        pytest.skip(f"needs PoCL and another usable CPU implementation; usable: "
                    f"{sorted({implementation(e[2]) for e in usable})}")
    run_cli("demo", tmp_path / "demo", "--skeletons", "40", "--size", "320x180", check=True)
    frames = {}
    for e in [pocl[0], *others]:
        out = tmp_path / f"out{e[0]}"
        run_cli("render", tmp_path / "demo" / "scene.toml", "-o", out / "f.####.png", "--frames", "0,7,15",
                "--device", _spec(e), "--quiet", check=True)
        frames[e] = [read_png(f).astype(np.int16) for f in sorted(out.glob("*.png"))]
    ref = frames.pop(pocl[0])
    assert len(ref) == 3
    for e, got in frames.items():
        assert len(got) == 3
        worst = max(int(np.abs(a - b).max()) for a, b in zip(got, ref))
        assert worst <= 1, f"{implementation(e[2])}: max |d| {worst} codes against PoCL"

