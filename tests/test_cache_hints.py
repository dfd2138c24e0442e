"""Caches are hints, never orders (issue 26): a FIFO, a link to /dev/zero, a link out of the cache, a
folder or a forged record where a cache keeps a device verdict, a compiled program or the demo is
absent to dyntex (one note, probed or built again, written afresh); text from a cache is printed
escaped; a cached "usable" verdict of a device that fails to build falls back as a fresh probe does.
And the DYNTEX_* variables: each documented, each malformed value exit 2 naming it, the frame-changing
ones part of the prepared-rig key; the small CLI messages of the issue."""

from __future__ import annotations

import json
import os
import re
import stat
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from dyntex_cl.device.choice import _probe_key, list_devices, probe, ranked

REPO = Path(__file__).resolve().parents[1]
DEFAULT = {"PYOPENCL_CTX": ""}          # the subprocess chooses by itself
ANSWER_S = 90                          # "within seconds": generous for a loaded 2-core machine, far from for ever


def _verdict_paths(store: Path, monkeypatch, refuse: str | None = None) -> dict:
    """{(p, d): the verdict file of that device} in ``store`` (keys computed as the CLI computes them)."""
    monkeypatch.setenv("DYNTEX_KERNEL_CACHE", str(store))
    if refuse is None:
        monkeypatch.delenv("DYNTEX_TEST_REFUSE_BUILD", raising=False)
    else:
        monkeypatch.setenv("DYNTEX_TEST_REFUSE_BUILD", refuse)
    return {(e[0], e[1]): store / "probes" / f"{_probe_key(e[2], e[3])}.json" for e in list_devices()}


def _devices(store: Path, **env):
    return run_cli("devices", env=dict(DEFAULT, DYNTEX_KERNEL_CACHE=str(store), **env), timeout=ANSWER_S)


@pytest.fixture(scope="module")
def fresh_devices(tmp_path_factory):
    """``dyntex devices`` on an empty verdict store: what every hostile store must answer."""
    p = _devices(tmp_path_factory.mktemp("fresh"))
    return p


def _plant(path: Path, kind: str, outside: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "zero":
        path.symlink_to("/dev/zero")
    elif kind == "folder":
        path.mkdir()
        (path / "inside").write_text("{}")
    elif kind == "link-out":
        outside.write_text(json.dumps({"usable": False, "reason": "OUTSIDE THE CACHE", "device": "x"}))
        path.symlink_to(outside)
    elif kind == "huge":
        path.write_text(json.dumps({"usable": True, "reason": "", "device": "x", "pad": "x" * (1 << 20)}))


@pytest.mark.parametrize("kind", ["fifo", "zero", "folder", "link-out", "huge"])
def test_a_hostile_verdict_file_is_absent_and_written_afresh(kind, fresh_devices, tmp_path, monkeypatch):
    store = tmp_path / "k"
    paths = _verdict_paths(store, monkeypatch)
    for path in paths.values():
        _plant(path, kind, tmp_path / f"outside-{path.name}")
    p = _devices(store)                                  # a FIFO read for ever, /dev/zero read to MemoryError: no
    assert p.returncode == fresh_devices.returncode, p.stderr
    assert p.stdout == fresh_devices.stdout              # every device probed as on an empty store
    assert "Traceback" not in p.stderr and "OUTSIDE" not in p.stdout + p.stderr
    notes = [ln for ln in p.stderr.splitlines() if "ignoring the cached device verdict" in ln]
    assert len(notes) == len(paths), p.stderr            # one note each
    for path in paths.values():
        if kind == "folder":
            assert path.is_dir() and not path.is_symlink()
        else:                                            # replaced by a regular file of the schema
            assert stat.S_ISREG(os.lstat(path).st_mode)
            assert set(json.loads(path.read_text())) == {"usable", "reason", "device"}
    if kind == "link-out":
        assert "OUTSIDE THE CACHE" in (tmp_path / f"outside-{next(iter(paths.values())).name}").read_text()
    if kind == "folder":
        again = _devices(store)
        assert again.stdout == fresh_devices.stdout
    assert not [f for f in (store / "probes").iterdir() if f.name.endswith(".tmp")], "a temporary left behind"


@pytest.mark.parametrize("kind", ["fifo", "zero"])
def test_a_render_answers_with_a_fifo_or_dev_zero_at_the_verdict(kind, tiny_scene, tmp_path, monkeypatch):
    store = tmp_path / "k"
    for path in _verdict_paths(store, monkeypatch).values():
        _plant(path, kind, tmp_path / "unused")
    p = run_cli("render", tiny_scene, "-o", tmp_path / "o" / "f.####.png", "--frames", "0-1", "--quiet",
                env=dict(DEFAULT, DYNTEX_KERNEL_CACHE=str(store)), timeout=ANSWER_S)
    assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in (tmp_path / "o").iterdir()) == ["f.0000.png", "f.0001.png"]


FORGED = [
    {"usable": "false", "reason": "", "device": None},      # a string is not a boolean (it was truthy)
    {"usable": 1, "reason": "", "device": None},
    {"usable": True, "device": None},                        # a key missing
    {"usable": True, "reason": "", "device": "another device"},
    {"usable": True, "reason": 7, "device": None},
    {"usable": False, "reason": "", "device": None},         # unusable without a reason
    ["usable", True],
]


@pytest.mark.slow
def test_forged_verdicts_are_ignored(fresh_devices, tmp_path, monkeypatch):
    from dyntex_cl.device.choice import device_identity

    entries = {(e[0], e[1]): e for e in list_devices()}
    for i, record in enumerate(FORGED):
        store = tmp_path / f"k{i}"
        for spec, path in _verdict_paths(store, monkeypatch).items():
            path.parent.mkdir(parents=True, exist_ok=True)
            mine = record
            if isinstance(record, dict) and "device" in record and record["device"] is None:
                mine = dict(record, device=device_identity(entries[spec][2], entries[spec][3]))
            path.write_text(json.dumps(mine))
        p = _devices(store)
        assert p.returncode == fresh_devices.returncode and p.stdout == fresh_devices.stdout, (record, p.stderr)
        assert p.stderr.count("ignoring the cached device verdict") == len(entries), p.stderr


def test_a_cached_reason_is_printed_escaped(tmp_path, monkeypatch):
    from dyntex_cl.device.choice import device_identity

    store = tmp_path / "k"
    entries = {(e[0], e[1]): e for e in list_devices()}
    evil = "bad\x1b[31m red \x1b]0;title\x07 \u009b2J\nsecond line"
    for spec, path in _verdict_paths(store, monkeypatch).items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"usable": False, "reason": evil,
                                    "device": device_identity(entries[spec][2], entries[spec][3])}))
    p = _devices(store)
    assert p.returncode == 1                              # every device forged unusable: none chosen
    out = p.stdout + p.stderr
    assert not re.search(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]", out), repr(out)
    assert "bad\\x1b[31m red \\x1b]0;title\\x07 \\x9b2J\\nsecond line" in p.stdout
    assert not [ln for ln in out.splitlines() if ln.startswith("second line")]


def test_a_forged_usable_verdict_of_a_failing_device_falls_back(tiny_scene, tmp_path, monkeypatch):
    """The preferred device is made to fail (DYNTEX_TEST_REFUSE_BUILD) and its verdict forged usable: the
    render does what it does on an empty store (the next usable device, or the 'no device' error), never
    exit 1 with a raw build log."""
    usable = ranked([e for e in list_devices() if probe(e[2], e[3]).usable])
    if not usable:
        pytest.skip("no usable OpenCL device")
    best = usable[0]
    refuse = best[2].name.strip()
    env = dict(DEFAULT, DYNTEX_TEST_REFUSE_BUILD=refuse)

    def render(store, out):
        return run_cli("render", tiny_scene, "-o", out / "f.####.png", "--frames", "0-1", "--no-cache",
                       "--report", out.parent / f"{out.name}.json", env=dict(env, DYNTEX_KERNEL_CACHE=str(store)),
                       timeout=ANSWER_S * 2)

    fresh = render(tmp_path / "k-fresh", tmp_path / "fresh")
    store = tmp_path / "k-forged"
    path = _verdict_paths(store, monkeypatch, refuse=refuse)[(best[0], best[1])]
    from dyntex_cl.device.choice import device_identity

    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"usable": True, "reason": "", "device": device_identity(best[2], best[3])}))
    forged = render(store, tmp_path / "forged")
    assert forged.returncode == fresh.returncode, forged.stderr
    assert "Traceback" not in forged.stderr and "Build on" not in forged.stderr, forged.stderr
    assert "failed:\n" not in forged.stderr
    if fresh.returncode == 0:
        a = json.loads((tmp_path / "fresh.json").read_text())["opencl_implementation"]
        assert json.loads((tmp_path / "forged.json").read_text())["opencl_implementation"] == a
    record = json.loads(path.read_text())                # the forged record was replaced by the truth
    assert record["usable"] is False and "DT_REFUSE_BUILD" in record["reason"]


def test_hostile_files_in_the_binary_store_are_built_again(tiny_scene, tmp_path):
    store = tmp_path / "k"
    env = dict(DEFAULT, DYNTEX_KERNEL_CACHE=str(store))
    args = ("render", tiny_scene, "--frames", "0-2", "--no-cache", "--quiet")
    run_cli(*args, "-o", tmp_path / "a" / "f.####.png", env=env, check=True, timeout=ANSWER_S * 2)
    binaries = sorted(store.glob("*.bin"))
    assert binaries
    for i, b in enumerate(binaries):
        b.unlink()
        if i % 2:
            os.mkfifo(b)
        else:
            b.symlink_to("/dev/zero")
    p = run_cli(*args, "-o", tmp_path / "b" / "f.####.png", env=env, timeout=ANSWER_S * 2)
    assert p.returncode == 0, p.stderr
    assert p.stderr.count("in the compiled-program store") == len(binaries), p.stderr
    for name in ("f.0000.png", "f.0001.png", "f.0002.png"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert all(stat.S_ISREG(os.lstat(b).st_mode) for b in binaries)      # written afresh at exit


@pytest.mark.parametrize("kind", ["link-out", "fifo-scene", "link-inside", "file"])
def test_a_hostile_demo_cache_is_written_again(kind, tmp_path, monkeypatch):
    from dyntex_cl.demo import cache, painter as demo

    real = demo.write_demo
    monkeypatch.setattr(demo, "write_demo", lambda d, **kw: real(d, skeletons=10, size=(128, 72), seed=1))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    first = cache.demo_scene_path(True)                   # the folder's name, and what a good one holds
    folder = first.parent
    good = sorted(p.name for p in folder.iterdir())
    import shutil

    shutil.rmtree(folder)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "scene.toml").write_text("# not the demo\n")
    if kind == "link-out":
        folder.symlink_to(outside, target_is_directory=True)
    elif kind == "fifo-scene":
        folder.mkdir()
        os.mkfifo(folder / "scene.toml")
    elif kind == "link-inside":
        folder.mkdir()
        (folder / "scene.toml").symlink_to(outside / "scene.toml")
    else:
        folder.write_text("not a folder")
    scene = cache.demo_scene_path(True)
    assert scene == first and stat.S_ISDIR(os.lstat(folder).st_mode)
    assert sorted(p.name for p in folder.iterdir()) == good
    assert stat.S_ISREG(os.lstat(scene).st_mode) and "not the demo" not in scene.read_text()
    assert (outside / "scene.toml").read_text() == "# not the demo\n"          # nothing outside touched


def test_every_cache_lives_under_the_one_cache_folder(tmp_path, monkeypatch):
    """One cache-folder rule (issue 28): the prepared-rig store, the compiled programs (and the device
    verdicts beside them) and the built-in demo all sit under ``io.cachefile.cache_home()``, which follows
    XDG_CACHE_HOME; the overrides still win."""
    import argparse

    import platformdirs

    from dyntex_cl.demo import cache, painter as demo
    from dyntex_cl.device import choice, sources
    from dyntex_cl.io.cachefile import cache_home
    from dyntex_cl.store import rigcache

    for name in ("DYNTEX_CACHE", "DYNTEX_KERNEL_CACHE", "PYOPENCL_NO_CACHE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    home = cache_home()
    assert home == tmp_path / "xdg" / "dyntex-cl" == Path(platformdirs.user_cache_dir("dyntex-cl"))
    args = argparse.Namespace(cache=None, no_cache=False)
    assert rigcache.cache_root(args) == home
    assert sources.binary_store() == home / "kernels"
    assert choice._verdict_path("k") == home / "kernels" / "probes" / "k.json"
    real = demo.write_demo
    monkeypatch.setattr(demo, "write_demo", lambda d, **kw: real(d, skeletons=10, size=(128, 72), seed=1))
    scene = cache.demo_scene_path(True)
    assert scene.parent.parent == home and scene.parent.name.startswith("demo-") and scene.is_file()
    # the overrides, each for its own cache only
    monkeypatch.setenv("DYNTEX_CACHE", str(tmp_path / "rigs"))
    monkeypatch.setenv("DYNTEX_KERNEL_CACHE", str(tmp_path / "bins"))
    assert rigcache.cache_root(args) == tmp_path / "rigs"
    assert rigcache.cache_root(argparse.Namespace(cache=str(tmp_path / "flag"), no_cache=False)) == tmp_path / "flag"
    assert rigcache.cache_root(argparse.Namespace(cache=None, no_cache=True)) is None
    assert sources.binary_store() == tmp_path / "bins"
    assert cache.demo_scene_path(True) == scene


# ---------------------------------------------------------------- the DYNTEX_* variables

BAD_VALUES = [
    ("DYNTEX_RASTER_TILE", "bogus"), ("DYNTEX_WIND_BLOCKED_NODES", "abc"), ("DYNTEX_WIND_BLOCKED_NODES", "-1"),
    ("DYNTEX_WIND_SEGMENT_NODES", "abc"), ("DYNTEX_WIND_SEGMENT_NODES", "3"), ("DYNTEX_WIND_SEGMENT_NODES", "1e9"),
    ("DYNTEX_CACHE_MAX", "lots"), ("DYNTEX_SERVER_TIMEOUT", "abc"), ("DYNTEX_SERVER_TIMEOUT", "-5"),
    ("DYNTEX_VERBOSE", "maybe"), ("DYNTEX_OPENCL_ICD", "bogus"),
]


@pytest.mark.parametrize("name,value", BAD_VALUES)
def test_a_malformed_variable_is_exit_2_naming_it(name, value, tiny_scene, tmp_path):
    p = run_cli("render", tiny_scene, "-o", tmp_path / "o" / "f.####.png", env={name: value})
    assert p.returncode == 2, p.stderr
    assert p.stderr.startswith(f"dyntex: error: {name}: got {value!r}; expected"), p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "o").exists()


def _variables_read() -> set:
    """Every DYNTEX_* name in the package and the kernels (include guards, ending in _H, aside)."""
    found = set()
    for path in [*(REPO / "dyntex_cl").rglob("*.py"), *(REPO / "kernels").rglob("*.c[lh]")]:
        found |= set(re.findall(r"\bDYNTEX_[A-Z0-9_]+", path.read_text()))
    return {n for n in found if not n.endswith("_H")}


def test_every_variable_is_parsed_in_one_place_and_documented():
    from dyntex_cl import env
    from dyntex_cl.raster.rasterizer import TILE_ALGOS

    read = _variables_read()
    assert read - set(env.VARIABLES) == set(), "read but not in dyntex_cl/env.py"
    limits = (REPO / "docs" / "LIMITS.md").read_text()
    undocumented = [n for n in env.VARIABLES if f"`{n}`" not in limits]
    assert not undocumented, f"not in docs/LIMITS.md: {undocumented}"
    for name, var in env.VARIABLES.items():
        if var.test:
            assert re.search(rf"`{name}`[^\n]*test only", limits), f"{name} is not named test-only in LIMITS.md"
    with pytest.raises(Exception):
        env.VARIABLES["DYNTEX_RASTER_TILE"].parse("nope", "DYNTEX_RASTER_TILE")
    for algo in TILE_ALGOS:
        assert env.VARIABLES["DYNTEX_RASTER_TILE"].parse(algo, "DYNTEX_RASTER_TILE") == algo
    # the variables read outside env.py are read through it: no os.environ of a DYNTEX_ name elsewhere
    for path in (REPO / "dyntex_cl").rglob("*.py"):
        if path.name != "env.py":
            text = path.read_text()
            assert not re.search(r"environ(?:\.get)?\(?\[?[\"']DYNTEX_(?!VERBOSE[\"']\] = )", text), path


@pytest.mark.slow
def test_a_frame_changing_variable_is_part_of_the_rig_key(tiny_scene, tmp_path):
    """A rig stored under DYNTEX_WIND_* values is not served to a render without them: its frames are
    those of --no-cache."""
    store = tmp_path / "store"
    segmented = {"DYNTEX_WIND_BLOCKED_NODES": "0", "DYNTEX_WIND_SEGMENT_NODES": "8", "DYNTEX_CACHE": str(store)}
    plain = {"DYNTEX_CACHE": str(store)}
    args = ("render", tiny_scene, "--quiet")
    run_cli(*args, "-o", tmp_path / "seg" / "f.####.png", env=segmented, check=True)
    run_cli(*args, "-o", tmp_path / "plain" / "f.####.png", env=plain, check=True)
    run_cli(*args, "-o", tmp_path / "ref" / "f.####.png", "--no-cache", env=plain, check=True)
    run_cli(*args, "-o", tmp_path / "seg-ref" / "f.####.png", "--no-cache", env=segmented, check=True)
    frames = {d: [p.read_bytes() for p in sorted((tmp_path / d).glob("f.*.png"))]
              for d in ("seg", "plain", "ref", "seg-ref")}
    assert frames["seg"] != frames["ref"], "the variables changed no frame: the test shows nothing"
    assert frames["plain"] == frames["ref"] and frames["seg"] == frames["seg-ref"]
    assert len(list((store / "rigs").iterdir())) == 2


# ---------------------------------------------------------------- the small CLI items


def test_a_blank_device_choice_is_exit_2(tmp_path):
    p = run_cli("devices", "--device", "", env=DEFAULT)
    assert p.returncode == 2 and "--device: got ''" in p.stderr, p.stderr
    p = run_cli("devices", env={"PYOPENCL_CTX": " "})
    assert p.returncode == 2 and "PYOPENCL_CTX: got ' '" in p.stderr, p.stderr
    p = run_cli("devices", env={"PYOPENCL_CTX": ""})       # empty: unset, dyntex chooses
    assert p.returncode in (0, 1) and "PYOPENCL_CTX" not in p.stderr


@pytest.mark.parametrize("out,says", [("l.avi", "has extension '.avi', which dyntex does not write"),
                                      ("", "an empty path"), ("folder/", "has no extension")])
def test_an_output_dyntex_does_not_write_is_told_so(out, says, tiny_scene, tmp_path):
    p = run_cli("render", tiny_scene, "-o", os.path.join(str(tmp_path), out) if out else "")
    assert p.returncode == 2 and says in p.stderr and "frame number" not in p.stderr, p.stderr


def test_sizes_print_in_a_unit_that_shows_them():
    from dyntex_cl.budget import human_bytes

    assert human_bytes(0) == "0 bytes" and human_bytes(640) == "640 bytes"
    assert human_bytes(30_500) == "30.5 KB" and human_bytes(12_345_678) == "12.3 MB"
    assert human_bytes(3.2e9) == "3.2 GB" and human_bytes(np.int64(2) * 10**12) == "2.0 TB"


# ---------------------------------------------------------------- the shared reader and writer


def test_the_shared_reader_opens_regular_files_only_and_bounded(tmp_path):
    import errno

    from dyntex_cl.io.cachefile import read_regular

    fifo, zero = tmp_path / "fifo", tmp_path / "zero"
    os.mkfifo(fifo)
    zero.symlink_to("/dev/zero")
    (tmp_path / "real").write_bytes(b"12345")
    (tmp_path / "link").symlink_to(tmp_path / "real")
    for path, says in ((fifo, "a FIFO"), (zero, "symbolic link"), (tmp_path / "link", "symbolic link"),
                       (tmp_path, "a folder")):
        with pytest.raises(OSError, match=says):
            read_regular(path, 100)
    with pytest.raises(OSError, match="a character device"):
        read_regular(zero, 100, follow=True)                 # followed on purpose: still not a regular file
    assert read_regular(tmp_path / "real", 5) == b"12345"
    with pytest.raises(OSError) as info:
        read_regular(tmp_path / "real", 4)
    assert info.value.errno == errno.EFBIG


def test_the_shared_writer_replaces_what_lies_there_but_a_folder(tmp_path):
    from dyntex_cl.io.cachefile import read_regular, write_record

    planted = tmp_path / f".r.{os.getpid()}.tmp"
    os.mkfifo(planted)                                       # at our temporary's name: never opened
    assert write_record(tmp_path / "r", b"one") and read_regular(tmp_path / "r") == b"one"
    os.mkfifo(tmp_path / "f")
    (tmp_path / "z").symlink_to("/dev/zero")
    assert write_record(tmp_path / "f", b"two") and write_record(tmp_path / "z", b"three")
    assert read_regular(tmp_path / "f") == b"two" and read_regular(tmp_path / "z") == b"three"
    (tmp_path / "d").mkdir()
    assert write_record(tmp_path / "d", b"four") is False and (tmp_path / "d").is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d", "f", "r", "z"]   # no temporary left


def test_printable_escapes_every_control_character():
    from dyntex_cl.io.cachefile import printable

    assert printable("plain text, üñí") == "plain text, üñí"
    assert printable("\x1b[2J\x07\x00\x7f\u009b\u2028\n\r\t\\") == "\\x1b[2J\\x07\\x00\\x7f\\x9b\\u2028\\n\\r\\t\\\\"


@pytest.mark.slow
def test_a_server_renders_a_job_with_its_frame_changing_variables(tiny_scene, tmp_path, server):
    """The wind variables go with a job to ``dyntex serve`` (and into the key of the rig it keeps), so a
    served render is the task's local render, not the server's."""
    segmented = {"DYNTEX_WIND_BLOCKED_NODES": "0", "DYNTEX_WIND_SEGMENT_NODES": "8"}
    args = ("render", tiny_scene, "--frames", "0-5")
    for name, env in (("plain", {}), ("seg", segmented), ("plain-again", {})):
        served = run_cli(*args, "-o", tmp_path / f"srv-{name}" / "f.####.png", "--server", server, env=env)
        assert served.returncode == 0 and "no dyntex server" not in served.stderr, served.stderr
        assert "openjd_progress: 100" in served.stdout
        run_cli(*args, "-o", tmp_path / f"ref-{name}" / "f.####.png", "--no-cache", "--quiet", env=env, check=True)
    frames = {d.name: [p.read_bytes() for p in sorted(d.glob("f.*.png"))] for d in tmp_path.iterdir()
              if d.name.startswith(("srv-", "ref-"))}
    assert frames["ref-seg"] != frames["ref-plain"]
    for name in ("plain", "seg", "plain-again"):
        assert frames[f"srv-{name}"] == frames[f"ref-{name}"], name


def test_a_fifo_as_the_scene_is_refused_with_the_store_on(tmp_path):
    """The store's key reads the scene's bytes: a FIFO there is refused as load_scene refuses it, not
    waited on for ever."""
    fifo = tmp_path / "scene.toml"
    os.mkfifo(fifo)
    p = run_cli("render", fifo, "-o", tmp_path / "o" / "f.####.png", "--cache", tmp_path / "store", timeout=ANSWER_S)
    assert p.returncode == 2 and "FIFO" in p.stderr, p.stderr
