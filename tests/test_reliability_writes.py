"""Issue 9, the output side: every write verified (a real full disk), inputs never overwritten,
concurrent writers, signals, byte-stable files (issue 11), and the output error cases."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli, write_tiny_scene

from dyntex_cl.io.images import check_image_file, read_image

IMAGE_EXTS = (".png", ".jpg", ".exr", ".tif")


def _decodes(path: Path) -> bool:
    try:
        check_image_file(path)
        read_image(path)
    except Exception:
        return False
    return True


def _temporaries(folder: Path) -> list:
    return sorted(str(p) for p in Path(folder).rglob("*") if ".partial" in p.name or p.name.endswith(".tmp"))


# --------------------------------------------------------------------------
# a real full disk


@pytest.fixture
def full_disk(tmp_path):
    """A 256 KiB tmpfs, filled to the last block; unmounted afterwards."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root (tests run as an ordinary user)")
    mnt = tmp_path / "full"
    mnt.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)], capture_output=True,
                          text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
    try:
        fd = os.open(mnt / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while True:
                os.write(fd, b"x" * 4096)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
        finally:
            os.close(fd)
        assert os.statvfs(mnt).f_bavail == 0
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _assert_clean_failure(proc, final: Path, folder: Path):
    assert proc.returncode == 1, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert "No space left on device" in proc.stderr, proc.stderr
    assert str(final.parent) in proc.stderr
    assert _temporaries(folder) == []
    for p in Path(folder).rglob("*"):
        if p.is_file() and p.name != "filler":
            assert p.suffix not in IMAGE_EXTS or _decodes(p), f"{p} is under a final name and does not decode"


@pytest.mark.parametrize("ext", IMAGE_EXTS)
def test_full_disk_frames_exit_1_and_leave_no_broken_frame(tiny_scene, full_disk, ext):
    final = full_disk / "out" / f"f.0000{ext}"
    proc = run_cli("render", tiny_scene, "-o", full_disk / "out" / f"f.####{ext}", "--frames", "0-3", "--quiet")
    _assert_clean_failure(proc, final, full_disk)
    assert f"cannot write {full_disk / 'out'}" in proc.stderr
    assert not (full_disk / "out").exists()          # made by this run, nothing written: removed


def test_full_disk_partway_frames_written_before_decode(tmp_path, tiny_scene):
    """The disk fills during the run: frames written before are whole, the rest are absent."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    mnt = tmp_path / "m"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)]).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        proc = run_cli("render", tiny_scene, "-o", mnt / "f.####.png", "--frames", "0-200", "--quiet")
        assert proc.returncode == 1 and "No space left on device" in proc.stderr
        frames = sorted(mnt.glob("f.*.png"))
        assert frames, "some frames fit before the disk filled"
        assert all(_decodes(p) and p.stat().st_size > 0 for p in frames)
        assert _temporaries(mnt) == []
        # --skip-existing keeps the whole frames and does not skip a broken one
        (mnt / "f.0000.png").write_bytes(b"")
        before = {p.name: p.read_bytes() for p in frames[1:]}
        for p in list(mnt.glob("f.*.png"))[len(frames) // 2:]:
            p.unlink()
        for p in frames[len(frames) // 2:]:
            before.pop(p.name, None)
        proc = run_cli("render", tiny_scene, "-o", mnt / "f.####.png", "--frames", f"0-{len(frames) // 2 - 1}",
                       "--skip-existing", "--quiet")
        assert proc.returncode == 0, proc.stderr
        assert _decodes(mnt / "f.0000.png")
        for name, data in before.items():
            if (mnt / name).exists():
                assert (mnt / name).read_bytes() == data
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_full_disk_loop_video(tmp_path, full_disk):
    scene = write_tiny_scene(tmp_path / "s", period=2.0)
    final = full_disk / "loop.mp4"
    proc = run_cli("render", scene, "-o", final, "--quiet")
    _assert_clean_failure(proc, final, full_disk)
    assert not final.exists()
    assert "loop.mp4" in proc.stderr


def test_full_disk_report(tiny_scene, tmp_path, full_disk):
    report = full_disk / "report.json"
    proc = run_cli("render", tiny_scene, "-o", tmp_path / "o" / "f.####.png", "--frames", "0", "--quiet",
                   "--report", report)
    _assert_clean_failure(proc, report, full_disk)
    assert f"cannot write {report}" in proc.stderr
    assert not report.exists()


def test_full_disk_motion_cache(tiny_scene, full_disk):
    out = full_disk / "m.npz"
    proc = run_cli("simulate", tiny_scene, "-o", out, "--quiet")
    _assert_clean_failure(proc, out, full_disk)
    assert f"cannot write {out}" in proc.stderr
    assert not out.exists()


def test_partial_write_is_never_renamed(tmp_path, monkeypatch):
    """A short write that the OS reports as success (n < len) is completed or refused, never renamed short."""
    from dyntex_cl.io import writer as output

    real_write = os.write
    calls = []

    def short(fd, data):
        calls.append(len(data))
        return real_write(fd, bytes(data[:7]))      # 7 bytes at a time: the loop must finish the job

    monkeypatch.setattr(output.os, "write", short)
    data = bytes(range(256)) * 10
    output.write_bytes_atomic(tmp_path / "x.bin", data)
    assert (tmp_path / "x.bin").read_bytes() == data and len(calls) > 1
    monkeypatch.setattr(output.os, "write", lambda fd, d: 0)
    with pytest.raises(output.WriteError, match="y.bin"):
        output.write_bytes_atomic(tmp_path / "y.bin", data)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bin"]


def test_skip_existing_rerenders_broken_frames(tiny_scene, tmp_path):
    out = tmp_path / "o"
    run_cli("render", tiny_scene, "-o", out / "f.####.png", "--frames", "0-2", "--quiet", check=True)
    good = (out / "f.0001.png").read_bytes()
    (out / "f.0000.png").write_bytes(b"")                       # 0 bytes
    (out / "f.0002.png").write_bytes(good[:40])                 # a truncated header
    proc = run_cli("render", tiny_scene, "-o", out / "f.####.png", "--frames", "0-2", "--skip-existing",
                   "--report", tmp_path / "r.json", "--quiet")
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["frames_skipped"] == 1
    assert sorted(f["frame"] for f in report["frames"]) == [0, 2]
    assert all(_decodes(out / f"f.{i:04d}.png") for i in range(3))


# --------------------------------------------------------------------------
# inputs are sacred


def _scene_with_everything(folder: Path) -> Path:
    scene = write_tiny_scene(folder)
    from dyntex_cl.io.writer import write_image

    write_image(folder / "bg.png", np.full((64, 96, 4), 128, np.uint8), unassociated=True)
    text = scene.read_text().replace("background = [0.2, 0.3, 0.5, 1.0]", 'background = "bg.png"')
    scene.write_text(text)
    return scene


def _snapshot(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


@pytest.mark.parametrize("case", ["layer", "scene-report", "layer-report", "background", "symlink", "hardlink",
                                  "report-is-frame", "simulate", "skeletonize", "loop"])
def test_outputs_never_replace_inputs(tmp_path, case):
    folder = tmp_path / "s"
    scene = _scene_with_everything(folder)
    before = _snapshot(folder)
    out = tmp_path / "o"
    if case == "symlink":
        (tmp_path / "link").mkdir()
        os.symlink(folder / "back.png", tmp_path / "link" / "f.0000.png")
    if case == "hardlink":
        (tmp_path / "hard").mkdir()
        os.link(folder / "front.png", tmp_path / "hard" / "f.0000.png")
    args = {
        "layer": ["render", scene, "-o", folder / "back.png", "--frames", "0"],
        "scene-report": ["render", scene, "-o", out / "f.####.png", "--report", scene],
        "layer-report": ["render", scene, "-o", out / "f.####.png", "--report", folder / "front.png"],
        "background": ["render", scene, "-o", folder / "bg.png", "--frames", "0"],
        "symlink": ["render", scene, "-o", tmp_path / "link" / "f.####.png", "--frames", "0"],
        "hardlink": ["render", scene, "-o", tmp_path / "hard" / "f.####.png", "--frames", "0"],
        "report-is-frame": ["render", scene, "-o", out / "f.####.png", "--report", out / "f.0000.png"],
        "simulate": ["simulate", scene, "-o", folder / "back.npz"],
        "skeletonize": ["skeletonize", scene, "-o", scene, "--force"],
        "loop": ["render", scene, "-o", folder / "scene.mp4"],
    }[case]
    if case == "simulate":           # a .npz input: the scene may not name one, so alias the scene file
        os.link(scene, folder / "back.npz")
        before = _snapshot(folder)
    if case == "loop":
        os.symlink(scene, folder / "scene.mp4")
        before = _snapshot(folder)
    proc = run_cli(*args)
    assert proc.returncode == 2, (case, proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert "refusing to overwrite an input" in proc.stderr or "a frame this render writes" in proc.stderr
    assert _snapshot(folder) == before
    assert not out.exists()


def test_scene_inputs_lists_layered_files_and_svg_rigs(tmp_path):
    from dyntex_cl.io.writer import scene_inputs

    scene = _scene_with_everything(tmp_path / "s")
    from dyntex_cl.scene.parse import load_scene

    files = {Path(p).name for p in scene_inputs(load_scene(scene))}
    assert files == {"scene.toml", "back.png", "front.png", "bg.png"}


def test_scene_inputs_include_the_svg_rigs(tmp_path):
    """The SVG rigs a scene's layers read are inputs (the store's key, never an output), named by the parsed
    scene itself: ``[rig]``'s for a layer without its own skeletons, a layer's own."""
    from conftest import write_tiny_scene
    from dyntex_cl.io.writer import scene_inputs
    from dyntex_cl.scene.parse import load_scene
    from dyntex_cl.scene.skeletonize import svg_layers
    from dyntex_cl.scene.svgrig import write_svg_rig

    tiny = load_scene(write_tiny_scene(tmp_path))
    back, front = svg_layers(tiny)
    write_svg_rig(tmp_path / "rig.svg", (tiny.width, tiny.height), [back])
    write_svg_rig(tmp_path / "b.svg", (tiny.width, tiny.height), [front])
    scene = tmp_path / "svg.toml"
    scene.write_text('[scene]\nwidth = 96\nheight = 64\nfps = 12\nperiod = 1.0\n[rig]\nskeletons = "rig.svg"\n'
                     '[[layers]]\nname = "back"\nimage = "back.png"\n'
                     '[[layers]]\nname = "front"\nimage = "front.png"\noffset = [4, 0]\nskeletons = "b.svg"\n')
    sc = load_scene(scene)
    assert [layer.rig_file for layer in sc.layers] == [(tmp_path / "rig.svg").resolve(), (tmp_path / "b.svg").resolve()]
    assert [Path(p).name for p in scene_inputs(sc)] == ["svg.toml", "back.png", "front.png", "rig.svg", "b.svg"]
    assert all(layer.rig_file is None for layer in tiny.layers)


def test_demo_refuses_a_non_empty_folder_without_force(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    (d / "mine.png").write_bytes(b"artist's work")
    proc = run_cli("demo", d, "--skeletons", "10", "--size", "160x96")
    assert proc.returncode == 2 and "--force" in proc.stderr
    assert [p.name for p in d.iterdir()] == ["mine.png"]
    proc = run_cli("demo", d, "--skeletons", "10", "--size", "160x96", "--force")
    assert proc.returncode == 0, proc.stderr
    assert (d / "scene.toml").is_file() and (d / "mine.png").read_bytes() == b"artist's work"


# --------------------------------------------------------------------------
# concurrent writers


def test_stale_cleanup_spares_live_writers(tmp_path):
    from dyntex_cl.io.writer import remove_stale_temps, temp_name

    final = tmp_path / "f.0001.png"
    mine = temp_name(final)
    assert str(os.getpid()) in mine.name and mine.suffix == ".png"
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        dead = subprocess.Popen([sys.executable, "-c", "pass"])
        dead.wait()
        host = mine.name.split(".partial-")[1].split("-")[0]
        live_t = tmp_path / f".f.0001.partial-{host}-{live.pid}-1.png"
        dead_t = tmp_path / f".f.0001.partial-{host}-{dead.pid}-1.png"
        other_host = tmp_path / f".f.0001.partial-elsewhere-{dead.pid}-1.png"
        for p in (live_t, dead_t, other_host, mine):
            p.write_bytes(b"x")
        remove_stale_temps(final)
        assert live_t.exists() and other_host.exists() and mine.exists()
        assert not dead_t.exists()
    finally:
        live.kill()
        live.wait()


@pytest.mark.parametrize("n", [2, 4])
def test_concurrent_renders_of_the_same_frames(tiny_scene, tmp_path, n):
    out = tmp_path / "o"
    env = dict(os.environ)
    procs = [subprocess.Popen([sys.executable, "-m", "dyntex_cl", "render", str(tiny_scene), "-o",
                               str(out / "f.####.png"), "--frames", "0-11", "--quiet", "--workers", "2"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for _ in range(n)]
    results = [p.communicate(timeout=300) for p in procs]
    for p, (so, se) in zip(procs, results):
        assert p.returncode == 0, se
    assert sorted(p.name for p in out.iterdir()) == [f"f.{i:04d}.png" for i in range(12)]
    assert all(_decodes(p) for p in out.iterdir())


# --------------------------------------------------------------------------
# signals


def _start_slow_render(tmp_path, out):
    scene = write_tiny_scene(tmp_path / "big", width=1280, height=720, period=10.0)
    proc = subprocess.Popen([sys.executable, "-m", "dyntex_cl", "render", str(scene), "-o", str(out / "f.####.png"),
                             "--png-level", "9", "--batch", "16"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "CI": "1"})
    for line in proc.stdout:        # wait until frames are being written
        if line.startswith("Saved:"):
            break
    return proc


def test_sigterm_stops_within_seconds_with_whole_frames(tmp_path):
    out = tmp_path / "o"
    proc = _start_slow_render(tmp_path, out)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=60)
    waited = time.monotonic() - t0
    assert proc.returncode == 143
    assert waited < 5.0, f"stopping took {waited:.1f} s"
    assert _temporaries(out) == []
    frames = list(out.glob("f.*.png"))
    assert 0 < len(frames) < 120
    assert all(_decodes(p) for p in frames)


def test_double_sigterm_exits_128_plus_the_first_signal(tmp_path):
    out = tmp_path / "o"
    proc = _start_slow_render(tmp_path, out)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)
    assert proc.returncode == 143
    assert _temporaries(out) == []


# --------------------------------------------------------------------------
# byte-stable files (issue 11)


@pytest.mark.parametrize("ext", IMAGE_EXTS)
def test_two_renders_give_identical_bytes(tiny_scene, tmp_path, ext):
    a = run_cli("render", tiny_scene, "-o", tmp_path / "a" / f"f.####{ext}", "--frames", "0-1", "--quiet",
                "--report", tmp_path / "a.json")
    time.sleep(1.1)        # a clock stamp would change by now
    b = run_cli("render", tiny_scene, "-o", tmp_path / "b" / f"f.####{ext}", "--frames", "0-1", "--quiet",
                "--report", tmp_path / "b.json")
    assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
    for i in range(2):
        assert (tmp_path / "a" / f"f.{i:04d}{ext}").read_bytes() == (tmp_path / "b" / f"f.{i:04d}{ext}").read_bytes()
    report = json.loads((tmp_path / "a.json").read_text())
    assert len(report["frames"]) == 2
    for entry in report["frames"]:
        assert entry["sha256"] == hashlib.sha256(Path(entry["path"]).read_bytes()).hexdigest()


@pytest.mark.parametrize("ext", [".tif", ".exr"])
def test_source_date_epoch_gives_a_fixed_date(tiny_scene, tmp_path, ext):
    import OpenImageIO as oiio

    env = {"SOURCE_DATE_EPOCH": "1600000000"}
    run_cli("render", tiny_scene, "-o", tmp_path / f"f.####{ext}", "--frames", "0", "--quiet", env=env, check=True)
    inp = oiio.ImageInput.open(str(tmp_path / f"f.0000{ext}"))
    assert inp.spec().get_string_attribute("DateTime") == "2020:09:13 12:26:40"
    inp.close()
    proc = run_cli("render", tiny_scene, "-o", tmp_path / f"g.####{ext}", "--frames", "0", "--quiet",
                   env={"SOURCE_DATE_EPOCH": "yesterday"})
    assert proc.returncode == 2 and "SOURCE_DATE_EPOCH" in proc.stderr


# --------------------------------------------------------------------------
# the output error cases of the issue


@pytest.mark.parametrize("which", ["report", "simulate", "skeletonize"])
def test_outputs_naming_a_folder_exit_2(tiny_scene, tmp_path, which):
    folder = tmp_path / "a_folder.npz" if which == "simulate" else tmp_path / "a_folder"
    folder.mkdir()
    args = {"report": ["render", tiny_scene, "-o", tmp_path / "o" / "f.####.png", "--report", folder],
            "simulate": ["simulate", tiny_scene, "-o", folder],
            "skeletonize": ["skeletonize", tiny_scene, "-o", folder, "--force"]}[which]
    proc = run_cli(*args)
    assert proc.returncode == 2 and "is a folder" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()


def test_dask_bad_address_exit_2(tiny_scene, tmp_path):
    pytest.importorskip("distributed")
    proc = run_cli("render", tiny_scene, "-o", tmp_path / "out" / "f.####.png", "--dask", "not a url")
    assert proc.returncode == 2 and "--dask" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_dask_unreachable_scheduler_leaves_no_output_folder(tiny_scene, tmp_path):
    pytest.importorskip("distributed")
    proc = run_cli("render", tiny_scene, "-o", tmp_path / "out" / "f.####.png", "--dask", "tcp://127.0.0.1:1",
                   timeout=120)
    assert proc.returncode == 2 and "cannot connect" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_check_into_head_has_no_broken_pipe_traceback(tiny_scene):
    proc = subprocess.run(f"'{sys.executable}' -m dyntex_cl check '{tiny_scene}' | head -3", shell=True,
                          capture_output=True, text=True, timeout=120)
    assert len(proc.stdout.splitlines()) == 3
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr


@pytest.mark.parametrize("opt,value", [("--exr-compression", "zipp"), ("--tiff-compression", "lzma"),
                                       ("--exr-compression", "piz:3")])
def test_unknown_compression_exit_2_listing_accepted(tiny_scene, tmp_path, opt, value):
    proc = run_cli("render", tiny_scene, "-o", tmp_path / "o" / "f.####.exr", opt, value)
    assert proc.returncode == 2 and opt in proc.stderr and "none" in proc.stderr and "zip" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_failed_skeletonize_and_report_leave_no_partials(tiny_scene, tmp_path, monkeypatch):
    from dyntex_cl.io import writer as output
    from dyntex_cl.commands.render import _write_json_atomic
    from dyntex_cl.scene.parse import load_scene
    from dyntex_cl.scene.skeletonize import write_scene

    def full(fd, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(output.os, "write", full)
    with pytest.raises(output.WriteError, match="No space left on device"):
        _write_json_atomic(tmp_path / "r" / "rep.json", {"a": 1})
    scene = load_scene(tiny_scene)
    with pytest.raises(output.WriteError, match="dd.toml"):
        write_scene(scene, tmp_path / "dd.toml")
    assert _temporaries(tmp_path) == [] and not (tmp_path / "dd.toml").exists()


def test_scratch_files_of_dead_processes_are_swept(tmp_path, monkeypatch):
    from dyntex_cl.io import images

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    # OpenImageIO's formats encode into scratch files (default PNG is fpng, in memory: none)
    stale = tmp_path / f"dyntex-encode-{dead.pid}-1-abc.tif"
    live = tmp_path / f"dyntex-encode-{os.getppid()}-1-abc.tif"
    stale.write_bytes(b"x")
    live.write_bytes(b"x")
    monkeypatch.setenv("DYNTEX_SCRATCH", str(tmp_path))
    monkeypatch.setattr(images, "_scratch_swept", set())
    images.encode_image(np.zeros((4, 4, 4), np.uint8), ".tif", unassociated=True)
    assert not stale.exists() and live.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [live.name]     # its own scratch file is gone too
