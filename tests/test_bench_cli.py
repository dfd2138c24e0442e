"""``dyntex bench`` (issue 27): its table, its JSON schema, its plot, device selection and bad options;
the calibration kernel against NumPy. Every run here is the tiny case, a few frames, one repeat."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import run_cli

TINY = ["bench", "--case", "tiny", "--frames", "2", "--repeats", "1", "--no-peer"]
STAGES = ("dynamics", "pose_skin", "setup", "binning", "tiles", "encoding", "readback", "writing")
STAT_KEYS = {"seconds_per_frame": float, "spread": float, "frames_per_s": float, "megapixels_per_s": float,
             "fragments_per_s": float, "runs": list}


def _usable_devices():
    from dyntex_cl.device.choice import list_devices, probe

    return [(f"{ip}:{idev}", plat.name.strip()) for ip, idev, plat, dev in list_devices() if probe(plat, dev).usable]


def _device_spec() -> str:
    """The PoCL device where it is usable here, else the first usable device."""
    usable = _usable_devices()
    if not usable:
        pytest.skip("no usable OpenCL device")
    pocl = [spec for spec, name in usable if "Portable Computing Language" in name]
    return (pocl or [usable[0][0]])[0]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One tiny ``dyntex bench`` on a named device (PoCL where usable), with --json and --plot."""
    tmp = tmp_path_factory.mktemp("bench")
    spec = _device_spec()
    proc = run_cli(*TINY, "--device", spec, "--json", tmp / "b.json", "--plot", tmp / "b.png",
                   "--cache", tmp / "cache", timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc, json.loads((tmp / "b.json").read_text()), tmp / "b.png", spec


def test_the_table_has_its_columns_and_a_row(tiny_run):
    proc, doc, _, spec = tiny_run
    lines = proc.stdout.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("| case"))
    cols = [c.strip() for c in lines[head].strip("|").split("|")]
    assert cols == ["case", "device", "frames/s", "spread", "ms/frame", "MPix/s", "Mfrag/s", "of peak", "to disk fps"]
    row = [c.strip() for c in lines[head + 2].strip("|").split("|")]
    assert row[0] == "tiny" and f"[{spec}]" in row[1]
    assert float(row[2]) > 0 and row[7].endswith("%")
    stage_head = next(line for line in lines if line.startswith("| case") and "tiles ms" in line)
    for title in ("dynamics", "pose+skin", "setup", "binning", "tiles", "encoding", "read-back", "writing"):
        assert f"{title} ms" in stage_head
    assert lines[0].startswith("machine: ") and "cores" in lines[0]
    assert any(line.startswith(f"device {spec}:") and "driver" in line and "peak" in line for line in lines)
    assert "tiny:" in proc.stderr                      # progress while it runs


def test_the_json_schema(tiny_run):
    _, doc, _, spec = tiny_run
    assert doc["schema"] == "dyntex-bench/1"
    m = doc["machine"]
    for key, kind in (("cpu", str), ("cores", int), ("python", str), ("pyopencl", str), ("devices", list)):
        assert isinstance(m[key], kind), key
    dev = m["devices"][0]
    for key in ("spec", "name", "platform", "platform_version", "implementation", "driver_version", "device_version"):
        assert isinstance(dev[key], str), key
    assert dev["spec"] == spec
    peak = doc["peaks"][spec]
    assert peak["fragments_per_s"] > 0 and peak["fragments_per_launch"] > 0
    (rec,) = doc["records"]
    assert (rec["case"], rec["skeletons"], rec["width"], rec["height"], rec["device"]) == ("tiny", 40, 192, 108, spec)
    assert rec["frames"] == 2 and rec["repeats"] == 1 and rec["triangles"] > 0 and rec["fragments_per_frame"] > 0
    for part in ("overall", "to_disk"):
        for key, kind in STAT_KEYS.items():
            assert isinstance(rec[part][key], kind), (part, key)
        assert rec[part]["frames_per_s"] == pytest.approx(1 / rec[part]["seconds_per_frame"])
    o = rec["overall"]
    assert o["fragments_per_s"] == pytest.approx(rec["fragments_per_frame"] / o["seconds_per_frame"])
    assert o["fraction_of_peak"] == pytest.approx(o["fragments_per_s"] / peak["fragments_per_s"])
    assert o["megapixels_per_s"] == pytest.approx(192 * 108 / o["seconds_per_frame"] / 1e6)
    assert set(rec["stages"]) == set(STAGES)
    for s in STAGES:
        assert rec["stages"][s]["seconds_per_frame"] >= 0 and isinstance(rec["stages"][s]["share"], float)


def test_the_plot_is_a_readable_png(tiny_run):
    import OpenImageIO as oiio

    _, _, png, _ = tiny_run
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    inp = oiio.ImageInput.open(str(png))
    spec = inp.spec()
    px = inp.read_image(oiio.UINT8)
    inp.close()
    assert (spec.width, spec.height) == (960, 540)
    assert len(np.unique(px.reshape(-1, px.shape[-1]), axis=0)) > 3      # bars and text, not a blank page


def test_the_demo_scene_is_cached(tiny_run):
    from dyntex_cl.bench.timing import demo_scene

    _, _, png, _ = tiny_run
    scene = demo_scene(40, 192, 108, root=png.parent / "cache")
    before = scene.stat().st_mtime_ns
    assert demo_scene(40, 192, 108, root=png.parent / "cache").stat().st_mtime_ns == before


@pytest.mark.parametrize("args,expect", [
    (["--device", "99:99"], "--device"),
    (["--case", "huge"], "--case"),
    (["--skeletons", "100"], "--size"),
    (["--skeletons", "100", "--size", "12x"], "--size"),
    (["--frames", "0"], "--frames"),
    (["--plot", "out.jpg"], "--plot"),
    (["--device", "0:0", "--all-devices"], "not allowed"),
    (["--bogus"], "unrecognized"),
])
def test_bad_options_exit_2(tmp_path, capsys, args, expect):
    from dyntex_cl.cli import main

    args = [str(tmp_path / a) if a == "out.jpg" else a for a in args]
    assert main(["bench", "--case", "tiny", *args]) == 2         # in-process: no interpreter start per case
    err = capsys.readouterr().err
    assert expect in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_calibration_kernel_matches_numpy():
    from dyntex_cl.device import peak
    from dyntex_cl.device.runtime import Runtime

    rt = Runtime.get(None)
    tex = peak.texture(32)
    for shape, depth in (((37, 11), 5), ((64, 24), 17)):
        out, seconds = peak.run(rt, tex, shape, depth)
        ref = peak.reference(tex, shape, depth)
        # float32 on the device against float64: at most one code apart (rounding at .5)
        assert np.abs(out.astype(int) - ref).max() <= 1
        assert (out == ref).mean() > 0.99 and seconds > 0
    with pytest.raises(ValueError, match="power of two"):
        peak.reference(np.zeros((30, 30, 4), np.uint8), (4, 4), 1)
