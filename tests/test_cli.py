"""The ``dyntex`` commands as CONTRACT.md states them, run as real subprocesses."""

from __future__ import annotations

import numpy as np
import pytest

from dyntex_cl.io.images import read_image

from conftest import run_cli, write_tiny_scene


def test_help_and_version():
    assert run_cli("--help").returncode == 0
    p = run_cli("--version")
    assert p.returncode == 0 and "dyntex-cl" in p.stdout


def test_devices_marks_the_device_used():
    p = run_cli("devices", check=True)
    assert "platform 0" in p.stdout and " * " in p.stdout


def test_bad_device_is_an_input_error():
    p = run_cli("devices", "--device", "7:7")
    assert p.returncode == 2 and "no OpenCL device" in p.stderr and "Traceback" not in p.stderr
    p = run_cli("devices", env={"PYOPENCL_CTX": "no-such-device-name"})
    assert p.returncode == 2 and "PYOPENCL_CTX" in p.stderr


def test_no_platform_message_says_how_to_get_one(monkeypatch):
    import pyopencl as cl

    from dyntex_cl.errors import DeviceError
    from dyntex_cl.device.runtime import list_devices

    monkeypatch.setattr(cl, "get_platforms", lambda: [])
    with pytest.raises(DeviceError, match=r"dyntex-cl\[pocl\]"):
        list_devices()


def test_check_prints_what_the_scene_holds(tiny_scene):
    p = run_cli("check", tiny_scene, check=True)
    out = p.stdout
    for fragment in ("96x64 px", "12 frames", "back", "front", "skeletons 3", "2 level(s)", "MiB", "valid"):
        assert fragment in out, (fragment, out)


def test_check_bad_scene_exit_2_without_traceback(tmp_path):
    scene = write_tiny_scene(tmp_path)
    scene.write_text(scene.read_text().replace("frequency = 1.2", "frequency = 6.5"))
    p = run_cli("check", scene)
    assert p.returncode == 2
    assert str(scene) in p.stderr and "layers[0].skeletons[0].frequency" in p.stderr
    assert "half the frame rate" in p.stderr and "Traceback" not in p.stderr


def test_bad_options_exit_2_and_write_nothing(tiny_scene, tmp_path):
    out = tmp_path / "out"
    for args in (["--frames", "x-y"], ["--frames", "3-1x0"], ["--png-level", "12"]):
        p = run_cli("render", tiny_scene, "-o", out / "f.####.png", *args)
        assert p.returncode == 2, (args, p.stderr)
        assert "Traceback" not in p.stderr
    p = run_cli("render", tiny_scene, "-o", out / "f.png", "--frames", "0-1")
    assert p.returncode == 2 and "no frame number" in p.stderr
    p = run_cli("render", tiny_scene, "-o", out / "f.####.xyz")
    assert p.returncode == 2 and "extension" in p.stderr
    assert not out.exists() or not any(out.iterdir())
    p = run_cli("render", tmp_path / "missing.toml", "-o", out / "f.####.png")
    assert p.returncode == 2 and "not found" in p.stderr


def test_unwritable_output_refused_before_rendering(tiny_scene, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    p = run_cli("render", tiny_scene, "-o", blocker / "f.####.png")
    assert p.returncode == 2 and "is a file" in p.stderr


def test_render_writes_frames_and_reports(tiny_scene, tmp_path):
    out = tmp_path / "out"
    p = run_cli("render", tiny_scene, "-o", out / "f.%03d.png", "--frames", "0-2", "--report", tmp_path / "r.json",
                check=True)
    assert sorted(x.name for x in out.iterdir()) == ["f.000.png", "f.001.png", "f.002.png"]
    assert p.stdout.count("Saved: ") == 3 and "openjd_progress: 100" in p.stdout
    assert "frames/s" in p.stdout
    import json

    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["frames_written"] == 3 and len(rep["scene_sha256"]) == 64 and "raster_s" in rep["stages"]
    img = read_image(out / "f.000.png")
    assert img.shape == (64, 96, 4) and np.all(img[..., 3] > 0.99)   # opaque background


def test_quiet_prints_nothing(tiny_scene, tmp_path):
    p = run_cli("render", tiny_scene, "-o", tmp_path / "f.####.exr", "--frames", "0", "--quiet", check=True)
    assert p.stdout == ""


def test_demo_command_writes_a_valid_scene(tmp_path):
    p = run_cli("demo", tmp_path / "d", "--skeletons", "12", "--size", "320x180", "--seed", "4", check=True)
    assert (tmp_path / "d" / "scene.toml").is_file(), p.stdout
    q = run_cli("check", tmp_path / "d" / "scene.toml", check=True)
    assert "320x180" in q.stdout and "skeletons 12" in q.stdout
    bad = run_cli("demo", tmp_path / "e", "--skeletons", "5")
    assert bad.returncode == 2
    bad = run_cli("demo", tmp_path / "e", "--size", "big")
    assert bad.returncode == 2 and "--size" in bad.stderr


def test_simulate_writes_the_motion_cache_of_the_contract(tiny_scene, tmp_path):
    out = tmp_path / "m.npz"
    run_cli("simulate", tiny_scene, "-o", out, "--frames", "0-3,12", check=True)
    with np.load(out, allow_pickle=False) as z:
        F, S, P = 5, 3, 10
        assert float(z["fps"]) == 12.0 and float(z["period"]) == 1.0
        assert z["frame"].dtype == np.int64 and z["frame"].tolist() == [0, 1, 2, 3, 12]
        assert z["time"].dtype == np.float64 and np.allclose(z["time"], [0, 1 / 12, 2 / 12, 3 / 12, 0])
        assert z["skeleton_names"].tolist() == ["stem-a", "stem-b", "twig"]
        assert z["skeleton_offsets"].dtype == np.int64 and z["skeleton_offsets"].tolist() == [0, 4, 7, 10]
        assert z["rest_points"].shape == (P, 2) and z["rest_points"].dtype == np.float32
        assert np.allclose(z["rest_points"][4], [52.5 + 4, 62])        # output-frame pixels (layer offset)
        assert z["points"].shape == (F, P, 2) and z["points"].dtype == np.float32
        assert z["modal"].shape == (F, S, 3) and z["modal"].dtype == np.float32
        assert np.all(z["modal"][:, 2, 1:] == 0) and np.all(z["modal"][:, 1, 2] == 0)   # fewer modes -> 0
        assert z["wind"].shape == (F, S) and z["wind"].dtype == np.float32
        assert np.array_equal(z["points"][0], z["points"][4])           # frame F is frame 0


def test_simulate_with_mesh(tiny_scene, tmp_path):
    out = tmp_path / "m.npz"
    run_cli("simulate", tiny_scene, "-o", out, "--frames", "0-1", "--with-mesh", check=True)
    with np.load(out) as z:
        for i in range(2):
            tri, rest, verts = z[f"mesh{i}_triangles"], z[f"mesh{i}_rest"], z[f"mesh{i}_vertices"]
            assert tri.dtype == np.int32 and tri.ndim == 2 and tri.shape[1] == 3
            assert rest.dtype == np.float32 and rest.shape[1] == 2
            assert verts.dtype == np.float32 and verts.shape == (2, len(rest), 2)
            assert tri.min() >= 0 and tri.max() < len(rest)


def test_kernels_ship_with_the_package():
    """Every .cl/.h source lies in kernels/<stage>/ and is found through the package, from an installed
    copy (the wheel ships it as dyntex_cl/kernels) as from a checkout (CI runs ``python -P``: the
    installed copy)."""
    from dyntex_cl.device.runtime import KERNEL_DIR, kernel_path

    for needed in ("device/common.h", "dynamics/oscillator.cl", "dynamics/periodic.cl", "pose/pose.cl",
                   "mesh/skin.cl", "raster/raster.h", "raster/setup.cl", "raster/bin.cl",
                   "raster/tile.cl", "raster/resolve.cl"):
        assert kernel_path(needed).is_file(), (needed, KERNEL_DIR)
        assert KERNEL_DIR.name == "kernels", KERNEL_DIR


def test_bad_background_leaves_no_output_folder(tmp_path):
    """An input error found while building the stages still leaves nothing written."""
    scene = write_tiny_scene(tmp_path / "s")
    from dyntex_cl.io.writer import write_image

    write_image(tmp_path / "s" / "bg.png", np.zeros((10, 10, 4), np.uint8), unassociated=True)
    scene.write_text(scene.read_text().replace("background = [0.2, 0.3, 0.5, 1.0]", 'background = "bg.png"'))
    out = tmp_path / "new" / "folder"
    p = run_cli("render", scene, "-o", out / "f.####.png", "--frames", "0")
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "new").exists()


def test_render_without_a_scene_renders_the_built_in_demo(tmp_path):
    """The README's first command: `dyntex render -o ...` with no SCENE renders the 1280x720 demo."""
    env = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    out = tmp_path / "out"
    run_cli("render", "-o", out / "frame.####.png", "--frames", "0", "--quiet", env=env, check=True)
    img = read_image(out / "frame.0000.png")
    assert img.shape == (720, 1280, 4) and np.all(img[..., 3] > 0.99)
    cached = list((tmp_path / "cache" / "dyntex-cl").glob("demo-*/scene.toml"))
    assert len(cached) == 1
    # a second run reuses the cached demo instead of painting it again
    run_cli("render", "-o", out / "frame.####.png", "--frames", "1", "--quiet", env=env, check=True)
    assert list((tmp_path / "cache" / "dyntex-cl").glob("demo-*/scene.toml")) == cached
