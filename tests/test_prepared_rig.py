"""The prepared-rig store (issue 11): keyed by content, safe under races, corruption detected, and
frames from a stored rig bit-identical to frames without one."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import frames_of, run_cli, write_tiny_scene
from dyntex_cl.io.prepared import CorruptEntry, RigStore, flatten, unflatten
from dyntex_cl.pipeline import PreparedRig, prepare
from dyntex_cl.scene.parse import load_scene


def render(scene, out, store, *extra):
    proc = run_cli("render", scene, "-o", out / "f.####.exr", "--frames", "0-3", "--exr-float", "--cache", store,
                   *extra)
    assert proc.returncode == 0, proc.stderr
    return proc


def entries(store: Path) -> list:
    return sorted(p.name for p in (store / "rigs").iterdir()) if (store / "rigs").is_dir() else []


def test_flatten_round_trip_is_exact(tiny_scene):
    from dyntex_cl.device.runtime import Runtime

    prepared = prepare(load_scene(tiny_scene), Runtime.get())
    tree, arrays = flatten(prepared)
    json.dumps(tree)                                       # plain JSON, no pickle
    back = unflatten(json.loads(json.dumps(tree)), arrays, PreparedRig.classes())
    assert back.scene == prepared.scene
    for a, b in zip(back.meshes, prepared.meshes):
        np.testing.assert_array_equal(a.rest, b.rest)
        np.testing.assert_array_equal(a.weight, b.weight)
    for name in ("texels", "texels8", "lut8", "triangles", "tri_window", "tex_info"):
        a, b = getattr(back.atlas, name), getattr(prepared.atlas, name)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    assert back.atlas.layer_texels == prepared.atlas.layer_texels
    np.testing.assert_array_equal(back.rig.rest_points, prepared.rig.rest_points)
    for a, b in zip(back.plan.levels, prepared.plan.levels):
        np.testing.assert_array_equal(a.ckpt, b.ckpt)
    np.testing.assert_array_equal(back.plan.wind.g_phase, prepared.plan.wind.g_phase)
    with pytest.raises(CorruptEntry, match="unknown class"):
        unflatten(tree, arrays, {})


def test_tree_stores_shared_objects_once_and_long_tuples_by_columns():
    """Objects met twice come back as one object; a long tuple of one dataclass is stored by columns and
    comes back equal, field types included (ints stay ints, tuples stay tuples, polylines, None)."""
    from dyntex_cl.scene.model import Layer, Scene, Skeleton, Wind

    skels = tuple(Skeleton(name=f"s{i}", points=((1, 2.5), (3.0, -4)) if i % 2 else ((0.0, 0.0), (1e-300, 7)),
                           freq_hz=1.5 + i, amplitude_px=2, damping_time_s=0.5, lean_px=-0.0, modes=3,
                           parent="" if i < 3 else "s0", base_excitation=1.0, layer_index=i % 2, key=f"k.{i}")
                  for i in range(20))
    layers = tuple(Layer(name=f"L{j}", image=Path(f"/x/{j}.png"), subimage=None if j else "2", offset=(1, 2.0),
                         skeletons=skels[j::2], width=10, height=20, key=f"layers.{j}") for j in range(2))
    scene = Scene(path=Path("/x/scene.toml"), width=64, height=48, fps=30.0, period_s=2.0,
                  background=(0.1, 0.2, 0.3, 1.0), seed=7, wind=Wind(), layers=layers,
                  skeletons=skels[0::2] + skels[1::2])
    tree, arrays = flatten(scene)
    text = json.dumps(tree)
    assert "__columns__" in text and "__refs__" in text
    back = unflatten(json.loads(text), arrays, PreparedRig.classes())
    assert back == scene
    assert all(a is b for a, b in zip(back.skeletons, back.layers[0].skeletons + back.layers[1].skeletons))
    s1 = back.skeletons[10]                      # skels[1]: int and float coordinates as given
    assert s1.points == ((1, 2.5), (3.0, -4)) and type(s1.points[0][0]) is int and type(s1.amplitude_px) is int
    assert str(back.skeletons[0].lean_px) == "-0.0" and back.layers[0].subimage == "2"
    tree["fields"]["layers"]["__tuple__"][0]["fields"]["skeletons"]["fields"]["name"]["__plain__"].pop()
    with pytest.raises(CorruptEntry, match="rows"):
        unflatten(json.loads(json.dumps(tree)), arrays, PreparedRig.classes())
    # float points only (what the scene parser gives): the points go into two arrays, not JSON
    floats = tuple(dataclasses.replace(s, points=tuple((float(x), float(y)) for x, y in s.points)) for s in skels)
    tree, arrays = flatten(floats)
    assert "__polyline_arrays__" in json.dumps(tree) and len(arrays) == 2
    back = unflatten(json.loads(json.dumps(tree)), arrays, PreparedRig.classes())
    assert back == floats and all(type(s.points[0]) is tuple for s in back)


def test_warm_render_uses_the_store_and_gives_the_same_bits(tiny_scene, tmp_path):
    store = tmp_path / "store"
    cold = render(tiny_scene, tmp_path / "a", store)
    assert "stored in" in cold.stdout and len(entries(store)) == 1
    warm = render(tiny_scene, tmp_path / "b", store)
    assert "loaded from" in warm.stdout
    plain = render(tiny_scene, tmp_path / "c", store, "--no-cache")
    assert "--no-cache" in plain.stdout
    assert frames_of(tmp_path / "a") == frames_of(tmp_path / "b") == frames_of(tmp_path / "c")
    assert len(frames_of(tmp_path / "a")) == 4


def test_the_key_follows_the_content(tiny_scene, tmp_path):
    store = tmp_path / "store"
    render(tiny_scene, tmp_path / "o", store)
    assert len(entries(store)) == 1
    # a render option that does not change the prepared rig: reused
    proc = run_cli("render", tiny_scene, "-o", tmp_path / "o2" / "f.####.png", "--frames", "0", "--png-level", "9",
                   "--cache", store)
    assert proc.returncode == 0 and "loaded from" in proc.stdout and len(entries(store)) == 1
    # the scene edited: a new entry
    text = tiny_scene.read_text()
    tiny_scene.write_text(text.replace("frequency = 1.2", "frequency = 1.3"))
    assert "stored in" in render(tiny_scene, tmp_path / "o3", store).stdout
    assert len(entries(store)) == 2
    # a layer image's bytes changed, the scene file not: a new entry again
    img = tiny_scene.parent / "back.png"
    from dyntex_cl.io.writer import write_image
    from conftest import paint_bar

    write_image(img, paint_bar(96, 64, 16, 24, 6, 62, (90, 160, 60)), unassociated=True)
    assert "stored in" in render(tiny_scene, tmp_path / "o4", store).stdout
    assert len(entries(store)) == 3
    # and back to the first bytes of both: the first entry is found again
    tiny_scene.write_text(text)
    write_tiny_scene(tiny_scene.parent)
    assert "loaded from" in render(tiny_scene, tmp_path / "o5", store).stdout
    assert len(entries(store)) == 3


@pytest.mark.parametrize("damage", ["truncate", "bitflip", "manifest", "foreign"])
def test_a_damaged_entry_is_rebuilt_never_used(tiny_scene, tmp_path, damage):
    store = tmp_path / "store"
    render(tiny_scene, tmp_path / "a", store)
    (key,) = entries(store)
    folder = store / "rigs" / key
    biggest = folder / "arrays.bin"                  # every array of the entry
    if damage == "truncate":
        biggest.write_bytes(biggest.read_bytes()[:-100])
    elif damage == "bitflip":
        blob = bytearray(biggest.read_bytes())
        blob[len(blob) // 2] ^= 0x10
        biggest.write_bytes(bytes(blob))
    elif damage == "manifest":
        m = folder / "manifest.json"
        m.write_text(m.read_text().replace('"float32"', '"float64"', 1) + " ")
    else:   # a valid entry written by another version of dyntex-cl
        m = json.loads((folder / "manifest.json").read_text())
        m["dyntex_cl"] = "0.0.0-other"
        blob = json.dumps(m).encode()
        (folder / "manifest.json").write_bytes(blob)
        (folder / "manifest.sha256").write_text(hashlib.sha256(blob).hexdigest())
    proc = render(tiny_scene, tmp_path / "b", store)
    assert "stored in" in proc.stdout and "rebuilding" in proc.stderr, (proc.stdout, proc.stderr)
    assert frames_of(tmp_path / "a") == frames_of(tmp_path / "b")
    assert "loaded from" in render(tiny_scene, tmp_path / "c", store).stdout   # the rebuilt entry is whole


@pytest.mark.parametrize("n", [2, 8])
def test_racing_tasks_on_one_key(tiny_scene, tmp_path, n):
    store = tmp_path / "store"
    procs = [subprocess.Popen([sys.executable, "-m", "dyntex_cl", "render", str(tiny_scene), "-o",
                               str(tmp_path / f"o{i}" / "f.####.exr"), "--frames", "0-1", "--exr-float",
                               "--cache", str(store), "--quiet"], stderr=subprocess.PIPE, text=True)
             for i in range(n)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    assert len(entries(store)) == 1
    assert not any((store / "tmp").iterdir()) if (store / "tmp").is_dir() else True
    first = frames_of(tmp_path / "o0")
    assert all(frames_of(tmp_path / f"o{i}") == first for i in range(n))
    key = entries(store)[0]
    inputs = [tuple(i) for i in json.loads((store / "rigs" / key / "manifest.json").read_text())["inputs"]]
    assert RigStore(store).load(key, inputs) is not None      # the surviving entry verifies


def test_prepare_command_prints_the_size_and_prune_removes(tiny_scene, tmp_path):
    store = tmp_path / "store"
    proc = run_cli("prepare", tiny_scene, "--cache", store)
    assert proc.returncode == 0, proc.stderr
    (key,) = entries(store)
    size = RigStore.size_of(store / "rigs" / key)
    assert f"size: {size} bytes" in proc.stdout
    again = run_cli("prepare", tiny_scene, "--cache", store)
    assert "already stored" in again.stdout
    info = run_cli("cache", "info", "--cache", store)
    assert key[:16] in info.stdout
    pruned = run_cli("cache", "prune", "--max-size", "1", "--cache", store)
    assert pruned.returncode == 0 and "removed 1" in pruned.stdout
    assert entries(store) == []
    bad = run_cli("prepare", tiny_scene, "--no-cache")
    assert bad.returncode == 2


def test_prune_keeps_the_most_recently_used(tmp_path):
    store = RigStore(tmp_path / "s")
    inputs = [("/x/scene.toml", "0" * 64)]
    k1, k2, k3 = ("1" * 64, "2" * 64, "3" * 64)
    for i, key in enumerate([k1, k2, k3]):
        store.save(key, {"i": i}, {"a": np.full(1000, i, np.float64)}, inputs)
        os.utime(store.entry_dir(key) / "manifest.json", (1000 + i, 1000 + i))
    store.load(k1, inputs)                              # k1 used last
    size = RigStore.size_of(store.entry_dir(k1))
    removed, _, failed = store.prune(max_bytes=size)
    assert removed == 2 and not failed and [e[0] for e in store.entries()] == [k1]


def test_an_unwritable_store_costs_a_note_not_the_render(tiny_scene, tmp_path):
    store = tmp_path / "store-file"
    store.write_text("not a folder")
    proc = run_cli("render", tiny_scene, "-o", tmp_path / "o" / "f.####.png", "--frames", "0", "--cache", store)
    assert proc.returncode == 0, proc.stderr
    assert "not stored" in proc.stderr and (tmp_path / "o" / "f.0000.png").is_file()


def test_a_killed_writers_private_folder_is_swept(tmp_path):
    """A render stores a new entry on a thread while it renders; one killed meanwhile leaves only its
    private folder, which the next prune of any process on the host removes (a live one's stays)."""
    import socket

    store = RigStore(tmp_path / "s")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    host = socket.gethostname()
    gone = tmp_path / "s" / "tmp" / f"{'ab' * 32}-{host}-{dead}-123"
    live = tmp_path / "s" / "tmp" / f"{'cd' * 32}-{host}-{os.getpid()}-456"
    other = tmp_path / "s" / "tmp" / f"{'ef' * 32}-another-host-{dead}-789"
    for p in (gone, live, other):
        p.mkdir(parents=True)
        (p / "arrays.bin").write_bytes(b"partial")
    store.prune(max_bytes=1 << 30)
    assert not gone.exists() and live.exists() and other.exists()


def test_a_cold_render_stores_its_entry_while_it_renders(tiny_scene, tmp_path):
    store = tmp_path / "store"
    proc = render(tiny_scene, tmp_path / "a", store)
    assert "stored in" in proc.stdout and "being stored" not in proc.stdout   # told once it is whole
    (key,) = entries(store)
    assert (store / "rigs" / key / "arrays.bin").is_file()
    assert "loaded from" in render(tiny_scene, tmp_path / "b", store).stdout
    assert frames_of(tmp_path / "a") == frames_of(tmp_path / "b")
