"""Safe frame writes: temporary name then rename; encoder pool; output checks."""

import os
from pathlib import Path

import numpy as np
import pytest

from dyntex_cl.errors import DyntexError, InputError
from dyntex_cl.io.images import encode_for_file, read_image
from dyntex_cl.app.progress import Progress
from dyntex_cl.io.writer import (FrameWriter, check_output_path, stale_temps, temp_name,
                              write_frame_file)


def _frame(h=6, w=5):
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (h, w, 1))
    rgb = rng.uniform(0, 1, (h, w, 3)) * a
    return np.concatenate([rgb, a], axis=-1).astype(np.float32)


def test_temp_name_keeps_folder_and_extension(tmp_path):
    t = temp_name(tmp_path / "frame.0001.exr")
    assert t.parent == tmp_path and t.suffix == ".exr" and t.name.startswith(".")


@pytest.mark.parametrize("ext", [".png", ".exr", ".tif"])
def test_write_then_rename_leaves_only_the_final_file(tmp_path, ext):
    final = tmp_path / f"frame.0003{ext}"
    stale = tmp_path / f".frame.0003.partial-99999{ext}"       # left by a kill -9
    stale.write_bytes(b"half a file")
    px, unassoc = encode_for_file(_frame(), final)
    write_frame_file(final, px, unassociated=unassoc, options={})
    assert sorted(p.name for p in tmp_path.iterdir()) == [final.name]
    back = read_image(final)
    tol = 1e-6 if ext == ".exr" else 2.5 / 255
    assert np.abs(back - _frame()).max() < tol


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    import dyntex_cl.io.writer as output

    import errno

    real_write = os.write

    def boom(fd, data):          # half the bytes land, then the disk is full
        real_write(fd, bytes(data[:10]))
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(output.os, "write", boom)
    with pytest.raises(DyntexError, match="No space left on device"):
        write_frame_file(tmp_path / "f.png", np.zeros((2, 2, 4), np.uint8), unassociated=True, options={})
    assert list(tmp_path.iterdir()) == []
    assert stale_temps(tmp_path / "f.png") == []


def test_writer_pool_writes_every_frame_and_reports_failures(tmp_path, capsys):
    prog = Progress(5)
    w = FrameWriter(workers=2, progress=prog)
    for i in range(5):
        px, un = encode_for_file(_frame(), tmp_path / "x.png")
        w.submit(tmp_path / f"f{i}.png", px, unassociated=un, options={})
    w.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"f{i}.png" for i in range(5)]
    out = capsys.readouterr().out
    assert out.count("Saved: ") == 5 and "openjd_progress: 100" in out

    w = FrameWriter(workers=1, progress=Progress(1, quiet=True))
    with pytest.raises(DyntexError, match="writing a frame failed"):
        w.submit(tmp_path / "no_such_dir" / "f.png", np.zeros((2, 2, 4), np.uint8), unassociated=True, options={})
        w.close()
    w.pool.shutdown(wait=True)


def test_check_output_path(tmp_path):
    assert check_output_path(str(tmp_path / "a" / "b" / "f.####.png")) == tmp_path / "a" / "b"
    assert not (tmp_path / "a").exists()            # checking creates nothing
    check_output_path(str(tmp_path / "a" / "b" / "f.####.png"), create=True)
    assert (tmp_path / "a" / "b").is_dir()
    with pytest.raises(InputError, match="extension"):
        check_output_path(str(tmp_path / "f.####.xyz"))
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is a file"):
        check_output_path(str(tmp_path / "file" / "f.png"))
    if os.geteuid() != 0:  # root can write anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(InputError, match="not writable"):
            check_output_path(str(ro / "f.png"))
