"""``dyntex export`` writes a whole asset or nothing: a folder at the output or a side file's path is exit 2
before any work, a ``.gltf`` set is replaced as a set, a range too long for memory is refused up front."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from conftest import run_cli

pytest.importorskip("pyopencl")


def listing(folder: Path) -> list:
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("where", ["loop.gltf", "loop.bin", "loop_0_back.png", "loop_1_front.png"])
def test_a_folder_at_the_output_or_a_side_file_is_exit_2_before_any_work(tiny_scene, tmp_path, where):
    out = tmp_path / "out"
    (out / where).mkdir(parents=True)
    (out / where / "inside.txt").write_text("mine")
    proc = run_cli("export", tiny_scene, "-o", out / "loop.gltf", "--no-cache")
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "is a folder" in proc.stderr and where in proc.stderr and "Traceback" not in proc.stderr
    assert listing(out) == [where] and listing(out / where) == ["inside.txt"]


def test_a_folder_at_a_glb_output_is_exit_2(tiny_scene, tmp_path):
    (tmp_path / "loop.glb").mkdir()
    proc = run_cli("export", tiny_scene, "-o", tmp_path / "loop.glb", "--no-cache")
    assert proc.returncode == 2 and "is a folder" in proc.stderr and "Traceback" not in proc.stderr
    assert listing(tmp_path) == ["loop.glb", "scene"]


def test_a_range_over_the_memory_budget_is_refused_up_front_with_the_figure(tiny_scene, tmp_path):
    out = tmp_path / "out" / "loop.gltf"
    proc = run_cli("export", tiny_scene, "-o", out, "--frames", "0-999999", "--max-memory", "1G", "--no-cache")
    assert proc.returncode == 2, proc.stderr
    assert "--frames: 1,000,001 keyframes" in proc.stderr and "GiB of host memory" in proc.stderr, proc.stderr
    assert "budget is 1.00 GiB" in proc.stderr and not (tmp_path / "out").exists()
    ok = run_cli("export", tiny_scene, "-o", out, "--frames", "0-99", "--max-memory", "1G", "--no-cache")
    assert ok.returncode == 0, ok.stderr


def test_re_exporting_replaces_the_gltf_set_as_a_set(tiny_scene, tmp_path):
    out = tmp_path / "loop.gltf"
    for frames in ("0-3", "0-7"):
        proc = run_cli("export", tiny_scene, "-o", out, "--frames", frames, "--no-cache")
        assert proc.returncode == 0, proc.stderr
        doc = json.loads(out.read_text())
        (buf,) = doc["buffers"]
        assert (tmp_path / buf["uri"]).stat().st_size == buf["byteLength"]
        assert all((tmp_path / im["uri"]).is_file() for im in doc["images"])
    assert not [p for p in tmp_path.iterdir() if ".partial" in p.name or ".old" in p.name]


def _sets(tmp_path: Path):
    from dyntex_cl.export.gltf import _replace_set

    out = tmp_path / "loop.gltf"
    side = tmp_path / "loop.bin"
    out.write_text("old gltf naming the old bin")
    side.write_text("old bin")
    tmps = {side: tmp_path / ".loop.bin.partial", out: tmp_path / ".loop.gltf.partial"}
    tmps[side].write_text("new bin")
    tmps[out].write_text("new gltf naming the new bin")
    return _replace_set, out, side, tmps, tmp_path / ".loop.gltf.old"


@pytest.mark.parametrize("fail_at", [0, 1])
def test_an_interrupted_replacement_never_leaves_a_gltf_naming_another_exports_bin(tmp_path, monkeypatch, fail_at):
    replace_set, out, side, tmps, aside = _sets(tmp_path)
    real = os.replace
    calls = []

    def flaky(src, dst):
        if Path(src) in tmps.values():
            calls.append(dst)
            if len(calls) - 1 == fail_at:
                raise OSError(5, "Input/output error")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", flaky)
    with pytest.raises(OSError):
        replace_set(out, tmps, aside)
    if fail_at == 0:         # nothing of the old set changed: it stays whole
        assert out.read_text() == "old gltf naming the old bin" and side.read_text() == "old bin"
    else:                    # the new bin is in: no .gltf at all rather than the old one naming it
        assert not out.exists() and side.read_text() == "new bin"
    assert not aside.exists()


def test_a_replacement_that_goes_through_gives_the_new_set(tmp_path):
    replace_set, out, side, tmps, aside = _sets(tmp_path)
    sizes = replace_set(out, tmps, aside)
    assert out.read_text() == "new gltf naming the new bin" and side.read_text() == "new bin"
    assert set(sizes) == {out, side} and not aside.exists()
