"""Byte-stable outputs (issue 11): the motion cache, like frames and glTF files, has the same bytes in
any run (no clock time in its zip members, the mesh arrays spooled to disk included)."""

from __future__ import annotations

import time

from conftest import run_cli


def test_motion_cache_with_mesh_has_the_same_bytes_in_two_runs(tiny_scene, tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    run_cli("simulate", tiny_scene, "-o", a, "--frames", "0-3", "--with-mesh", "--quiet", check=True)
    time.sleep(2.1)                 # zip timestamps have a 2 s resolution: a clock stamp would differ now
    run_cli("simulate", tiny_scene, "-o", b, "--frames", "0-3", "--with-mesh", "--quiet", check=True)
    assert a.read_bytes() == b.read_bytes()
