"""The prepared-rig store against what a careless script, a second user or a broken disk leaves in it:
nothing outside the store is touched (a canary folder survives each tampering), every record is
checked before use, and a tampered entry costs one note and a rebuild, with the frames of a render
without a store; the next run is clean. Real files, folders, links and FIFOs, real renders."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import pytest

from conftest import frames_of, run_cli, write_tiny_scene

pytest.importorskip("pyopencl")

DAY = 86400


def render(scene, out: Path, store: Path | None, timeout=120):
    where = ["--cache", store] if store is not None else ["--no-cache"]
    proc = run_cli("render", scene, "-o", out / "f.####.exr", "--frames", "0-3", "--exr-float", *where,
                   timeout=timeout)
    assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A scene and the frames of a render without a store."""
    root = tmp_path_factory.mktemp("store-hostile")
    scene = write_tiny_scene(root / "scene")
    render(scene, root / "reference", None)
    return scene, frames_of(root / "reference")


def make_canary(folder: Path) -> dict:
    """A folder outside the store with files and old subfolders (some named as the store's private
    folders are), every mtime two days old; returns what it holds, to compare with later."""
    folder.mkdir(parents=True)
    (folder / "keep.txt").write_text("the user's own file")
    for name in ("old-project", f"{'ab' * 32}-host-1-1", "trash-" + "cd" * 32 + "-host-2-2"):
        (folder / name).mkdir()
        (folder / name / "data.bin").write_bytes(b"precious")
    old = time.time() - 2 * DAY
    for p in [*folder.rglob("*"), folder]:
        os.utime(p, (old, old), follow_symlinks=False)
    return snapshot(folder)


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None, os.lstat(p).st_mtime_ns)
            for p in sorted(folder.rglob("*"))}


def the_index(store: Path) -> Path:
    (path,) = (store / "index").glob("*.json")
    return path


def the_entry(store: Path) -> Path:
    (path,) = [p for p in (store / "rigs").iterdir()]
    return path


def write_manifest(entry: Path, meta) -> None:
    """A manifest with a matching manifest.sha256: the checksum holds, the content is wrong."""
    blob = json.dumps(meta).encode()
    (entry / "manifest.json").write_bytes(blob)
    (entry / "manifest.sha256").write_text(hashlib.sha256(blob).hexdigest())


def warm_store(world, tmp_path) -> Path:
    scene, _ = world
    store = tmp_path / "store"
    proc = render(scene, tmp_path / "cold", store)
    assert "stored in" in proc.stdout
    return store


def check_rebuilt_twice(world, tmp_path, store, note_words=("rebuilding",)):
    """The first render after the tampering: exit 0, one note, the reference frames; the second: no note,
    the rebuilt entry loaded, the same frames."""
    scene, reference = world
    first = render(scene, tmp_path / "first", store)
    notes = [line for line in first.stderr.splitlines() if line.startswith("note:")]
    assert len(notes) == 1 and all(w in notes[0] for w in note_words), first.stderr
    assert "Traceback" not in first.stderr
    assert frames_of(tmp_path / "first") == reference
    second = render(scene, tmp_path / "second", store)
    assert "note:" not in second.stderr and "loaded from" in second.stdout, (second.stdout, second.stderr)
    assert frames_of(tmp_path / "second") == reference


@pytest.mark.parametrize("form", ["absolute", "dotdot"])
def test_an_index_key_naming_a_folder_outside_leaves_it_alone(world, tmp_path, form):
    store = warm_store(world, tmp_path)
    canary = tmp_path / "canary"
    before = make_canary(canary)
    index = the_index(store)
    record = json.loads(index.read_text())
    record["key"] = str(canary) if form == "absolute" else "../../canary"
    index.write_text(json.dumps(record))
    check_rebuilt_twice(world, tmp_path, store)
    assert snapshot(canary) == before
    assert run_cli("cache", "prune", "--max-size", "1", "--cache", store).returncode == 0
    assert snapshot(canary) == before


def test_a_store_tmp_that_is_a_link_is_never_looked_into(world, tmp_path):
    scene, reference = world
    store = warm_store(world, tmp_path)
    canary = tmp_path / "canary"
    before = make_canary(canary)
    shutil.rmtree(store / "tmp", ignore_errors=True)
    (store / "tmp").symlink_to(canary)
    for prune in (["--older-than", "0"], ["--max-size", "1"]):
        proc = run_cli("cache", "prune", *prune, "--cache", store)
        assert proc.returncode == 0, proc.stderr
        assert snapshot(canary) == before
    # a cold render with that store: the rig is not stored (a note), the frames are right, nothing outside
    proc = render(scene, tmp_path / "o", store)
    assert "not stored" in proc.stderr and "stored in" not in proc.stdout, (proc.stdout, proc.stderr)
    assert frames_of(tmp_path / "o") == reference
    assert snapshot(canary) == before and (store / "tmp").is_symlink()


@pytest.mark.parametrize("name", ["rigs", "index"])
def test_a_store_folder_that_is_a_link_is_not_looked_into(world, tmp_path, name):
    """``rigs/`` or ``index/`` replaced by a link to a copy of themselves, then the entry damaged: the
    render notes it and renders without the store; nothing in the link's target is moved or removed."""
    scene, reference = world
    store = warm_store(world, tmp_path)
    canary = tmp_path / "canary"
    shutil.copytree(store / name, canary)
    shutil.rmtree(store / name)
    (store / name).symlink_to(canary)
    for p in canary.rglob("manifest.json"):
        p.write_text("[]")                                       # damaged: the store would discard it
    before = snapshot(canary)
    for run in ("a", "b"):
        proc = render(scene, tmp_path / run, store)
        assert "Traceback" not in proc.stderr and "note:" in proc.stderr, proc.stderr
        assert frames_of(tmp_path / run) == reference
        assert snapshot(canary) == before
    assert run_cli("cache", "prune", "--max-size", "1", "--cache", store).returncode == 0
    assert snapshot(canary) == before


def test_an_index_record_that_is_a_link_is_replaced_not_followed(world, tmp_path):
    store = warm_store(world, tmp_path)
    canary = tmp_path / "canary"
    before = make_canary(canary)
    index = the_index(store)
    (canary / "record.json").write_bytes(index.read_bytes())
    before = snapshot(canary)
    index.unlink()
    index.symlink_to(canary / "record.json")
    check_rebuilt_twice(world, tmp_path, store, ("did not write", "symbolic link"))
    assert snapshot(canary) == before and not index.is_symlink()


def test_an_entry_that_is_a_link_is_removed_as_a_link(world, tmp_path):
    store = warm_store(world, tmp_path)
    canary = tmp_path / "canary"
    entry = the_entry(store)
    shutil.copytree(entry, canary)             # a whole, valid entry, but outside the store
    before = snapshot(canary)
    shutil.rmtree(entry)
    entry.symlink_to(canary)
    check_rebuilt_twice(world, tmp_path, store)
    assert snapshot(canary) == before and not entry.is_symlink() and entry.is_dir()


def test_a_manifest_that_is_a_link_is_not_read_nor_touched(world, tmp_path):
    """``os.utime`` on a link changes its target: the store never touches the times of a link."""
    store = warm_store(world, tmp_path)
    canary = tmp_path / "canary"
    make_canary(canary)
    manifest = the_entry(store) / "manifest.json"
    (canary / "manifest.json").write_bytes(manifest.read_bytes())
    old = time.time() - 2 * DAY
    os.utime(canary / "manifest.json", (old, old))
    before = snapshot(canary)
    manifest.unlink()
    manifest.symlink_to(canary / "manifest.json")
    check_rebuilt_twice(world, tmp_path, store)
    assert snapshot(canary) == before


TAMPERINGS = {
    "a JSON list": lambda m: [m],
    "no arrays": lambda m: {k: v for k, v in m.items() if k != "arrays"},
    "arrays_bytes a string": lambda m: {**m, "arrays_bytes": str(m["arrays_bytes"])},
    "a shape of strings": lambda m: {**m, "arrays": {n: {**a, "shape": [str(x) for x in a["shape"]]}
                                                     for n, a in m["arrays"].items()}},
    "an object dtype": lambda m: {**m, "arrays": {n: {**a, "dtype": "|O"} for n, a in m["arrays"].items()}},
    "inputs null": lambda m: {**m, "inputs": None},
    "a tree that is a number": lambda m: {**m, "tree": 7},
    "a scene width of text": lambda m: _retype_width(m, "96"),
    "a negative scene width": lambda m: _retype_width(m, -96),
}


def _retype_width(meta, value):
    text = json.dumps(meta["tree"]).replace('"width": 96', f'"width": {json.dumps(value)}', 1)
    assert text != json.dumps(meta["tree"])
    return {**meta, "tree": json.loads(text)}


@pytest.mark.parametrize("case", sorted(TAMPERINGS))
def test_a_tampered_manifest_with_a_matching_checksum_is_rebuilt(world, tmp_path, case):
    store = warm_store(world, tmp_path)
    entry = the_entry(store)
    meta = json.loads((entry / "manifest.json").read_text())
    write_manifest(entry, TAMPERINGS[case](meta))
    check_rebuilt_twice(world, tmp_path, store)


@pytest.mark.parametrize("record", [
    lambda r: {**r, "inputs": None},
    lambda r: {**r, "inputs": [[1, 2]]},
    lambda r: [r],
    lambda r: {**r, "key": "f" * 64},                     # of the store's form, not the digest of the inputs
    lambda r: {**r, "format": "5"},
    lambda r: {**r, "extra": 1},
], ids=["inputs-null", "inputs-numbers", "a-list", "another-key", "format-text", "extra-key"])
def test_a_malformed_index_record_is_rebuilt(world, tmp_path, record):
    store = warm_store(world, tmp_path)
    index = the_index(store)
    index.write_text(json.dumps(record(json.loads(index.read_text()))))
    check_rebuilt_twice(world, tmp_path, store)


@pytest.mark.parametrize("name", ["manifest.sha256", "arrays.bin"])
def test_a_fifo_in_an_entry_never_hangs_the_render(world, tmp_path, name):
    store = warm_store(world, tmp_path)
    path = the_entry(store) / name
    path.unlink()
    os.mkfifo(path)
    check_rebuilt_twice(world, tmp_path, store)


def test_an_index_input_that_is_a_fifo_is_not_waited_on(world, tmp_path):
    store = warm_store(world, tmp_path)
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    index = the_index(store)
    record = json.loads(index.read_text())
    record["inputs"].append([str(fifo), "0" * 64])
    index.write_text(json.dumps(record))
    scene, reference = world
    proc = render(scene, tmp_path / "o", store, timeout=60)      # a stale record: rebuilt, no hang
    assert frames_of(tmp_path / "o") == reference and "Traceback" not in proc.stderr


def test_foreign_names_in_the_store_are_left_alone_by_prune(world, tmp_path):
    store = warm_store(world, tmp_path)
    foreign = [store / "rigs" / "not-a-key", store / "tmp" / "users-notes", store / "rigs" / ("a" * 63)]
    for p in foreign:
        p.mkdir(parents=True, exist_ok=True)
        (p / "f").write_text("x")
        old = time.time() - 3 * DAY
        os.utime(p, (old, old))
    proc = run_cli("cache", "prune", "--older-than", "0", "--cache", store)
    assert proc.returncode == 0 and "removed 1 prepared rig" in proc.stdout, proc.stdout
    assert all((p / "f").read_text() == "x" for p in foreign)


def test_a_failed_removal_is_exit_1_with_the_path(tmp_path, monkeypatch, capsys):
    from dyntex_cl import cli
    from dyntex_cl.io import prepared

    store = prepared.RigStore(tmp_path / "s")
    key = "1" * 64
    store.save(key, {"i": 1}, {"a": __import__("numpy").zeros(10)}, [("/x/scene.toml", "0" * 64)])

    def refuse(path, *a, **k):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(prepared.os, "rename", refuse)
    monkeypatch.setattr(prepared.os, "unlink", refuse)
    monkeypatch.setattr(prepared.os, "rmdir", refuse)
    status = cli.main(["cache", "prune", "--max-size", "1", "--cache", str(tmp_path / "s")])
    out, err = capsys.readouterr()
    assert status == 1 and "removed 0 prepared rig" in out, (out, err)
    assert str(store.entry_dir(key)) in err and "Permission denied" in err
    assert store.entries() and store.entries()[0][0] == key


def test_names_not_of_the_store_form_are_refused():
    from dyntex_cl.io.prepared import ForeignRecord, RigStore

    store = RigStore("/nonexistent-store")
    for bad in ("/etc", "../../x", "A" * 64, "a" * 63, "a" * 64 + "/..", "", None, 5):
        with pytest.raises(ForeignRecord):
            store.entry_dir(bad)
        with pytest.raises(ForeignRecord):
            store.index_path(bad)


def test_the_log_says_what_happened_to_the_rig(world, tmp_path, monkeypatch, capsys):
    """A rig stored whose automatic prune then fails: "stored in" and a note on the prune, no "not stored";
    a rig that could not be stored: "not stored", no "stored in". The store's own code runs on real
    folders; only the operating system's answers are made to fail (a removal refused, a disk full)."""
    import errno

    import numpy as np

    from dyntex_cl import cli
    from dyntex_cl.io import prepared

    scene, reference = world
    store = prepared.RigStore(tmp_path / "store")
    victim = "ab" * 32                           # an older entry the automatic prune must remove
    store.save(victim, {"i": 1}, {"a": np.zeros(10)}, [("/x/scene.toml", "0" * 64)])
    victim_dir = str(store.entry_dir(victim))
    monkeypatch.setenv("DYNTEX_CACHE_MAX", "1")  # every other entry goes
    real_rename, real_rmtree = os.rename, shutil.rmtree

    def rename(src, dst, *a, **k):
        if str(src) == victim_dir:
            raise PermissionError(errno.EACCES, "Permission denied", str(src))
        return real_rename(src, dst, *a, **k)

    def rmtree(path, *a, onerror=None, **k):
        if str(path) == victim_dir:                   # refused in place too: the removal fails
            refused = PermissionError(errno.EACCES, "Permission denied")
            return onerror(os.rmdir, str(path), (PermissionError, refused, None))
        return real_rmtree(path, *a, onerror=onerror, **k)

    monkeypatch.setattr(prepared.os, "rename", rename)
    monkeypatch.setattr(prepared.shutil, "rmtree", rmtree)
    argv = ["render", str(scene), "-o", str(tmp_path / "a" / "f.####.exr"), "--frames", "0-3", "--exr-float",
            "--cache", str(tmp_path / "store")]
    assert cli.main(argv) == 0
    out, err = capsys.readouterr()
    assert "stored in" in out and "not stored" not in out + err, (out, err)
    assert f"could not remove {victim_dir} (Permission denied)" in err
    assert frames_of(tmp_path / "a") == reference
    assert len(store.entries()) == 2                       # the new entry is whole, the victim stayed
    monkeypatch.undo()

    store2 = str(tmp_path / "store2")
    real_write = os.write

    def write(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").startswith(store2):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(prepared.os, "write", write)
    argv[3] = str(tmp_path / "b" / "f.####.exr")
    argv[-1] = store2
    assert cli.main(argv) == 0
    out, err = capsys.readouterr()
    assert "not stored" in out and "stored in" not in out and "No space left on device" in err, (out, err)
    assert frames_of(tmp_path / "b") == reference
    assert prepared.RigStore(store2).entries() == []       # nothing half-written under an entry's name
