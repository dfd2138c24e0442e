"""Safe frame writes: temporary name then rename; encoder pool; output checks."""

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from dyntex_cl.errors import DyntexError, InputError
from dyntex_cl.io.images import encode_for_file, read_image
from dyntex_cl.commands.progress import Progress
from dyntex_cl.io.writer import (FrameWriter, check_output_path, stale_temps, temp_name,
                              write_frame_file, format_options)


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


# --------------------------------------------------------------------------
# the fast PNG path (issue 11): fpng, checked in memory, exact, byte-stable


def _oiio_pixels(path):
    """``path``'s 8-bit values as stored (straight alpha kept: no premultiplication on read)."""
    import OpenImageIO as oiio

    cfg = oiio.ImageSpec()
    cfg.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), cfg)
    try:
        return inp.read_image(format=oiio.UINT8)
    finally:
        inp.close()


@pytest.mark.parametrize("channels", [4, 3])
def test_fast_png_decodes_with_openimageio_to_the_input_pixels(tmp_path, channels):
    from dyntex_cl.io import images

    rng = np.random.default_rng(7)
    px = rng.integers(0, 256, (37, 53, channels), dtype=np.uint8)
    if channels == 4:
        px[::3, ::2, 3] = 0           # transparent texels keep their colour in a straight-alpha PNG
        px[1::3, :, 3] = 255
    assert images.png_fast_applies(px, True)
    digest = write_frame_file(tmp_path / "f.png", px, unassociated=True, options={})
    data = (tmp_path / "f.png").read_bytes()
    assert data == images.encode_png_fast(px)                     # fpng wrote it
    assert digest == __import__("hashlib").sha256(data).hexdigest()
    assert np.array_equal(_oiio_pixels(tmp_path / "f.png"), px)
    assert images.encode_image(px, ".png", unassociated=True) == data     # the same bytes every time


def test_png_level_selects_openimageio_zlib_with_the_same_pixels(tmp_path):
    from dyntex_cl.io import images
    from dyntex_cl.io.writer import format_options

    assert format_options(".png") == {}
    assert format_options(".png", png_level=9) == {"png:compressionLevel": 9}
    px = np.random.default_rng(3).integers(0, 256, (40, 30, 4), dtype=np.uint8)
    assert not images.png_fast_applies(px, True, format_options(".png", png_level=9))
    assert not images.png_fast_applies(px, False)                 # associated alpha: OpenImageIO divides
    assert not images.png_fast_applies(px.astype(np.uint16), True)
    write_frame_file(tmp_path / "z.png", px, unassociated=True, options=format_options(".png", png_level=9))
    write_frame_file(tmp_path / "f.png", px, unassociated=True, options=format_options(".png"))
    assert (tmp_path / "z.png").read_bytes() != (tmp_path / "f.png").read_bytes()
    assert np.array_equal(_oiio_pixels(tmp_path / "z.png"), _oiio_pixels(tmp_path / "f.png"))


def test_fast_png_bytes_are_checked_before_writing(tmp_path, monkeypatch):
    from dyntex_cl.io import images

    px = np.random.default_rng(1).integers(0, 256, (16, 24, 4), dtype=np.uint8)
    good = images.encode_png_fast(px)
    images.check_png_bytes(good, 24, 16, 4)
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0x10
    for broken, why in [(good[:-5], "IEND"), (bytes(flipped), "CRC"), (b"GIF89a" + good[6:], "signature"),
                        (good + b"junk", "IEND")]:
        with pytest.raises(OSError, match=why):
            images.check_png_bytes(broken, 24, 16, 4)
    with pytest.raises(OSError, match="expected 25x16"):
        images.check_png_bytes(good, 25, 16, 4)
    with pytest.raises(OSError, match="colour type"):
        images.check_png_bytes(good, 24, 16, 3)

    class Truncating:                 # an encoder that returns a short buffer is caught, nothing written
        @staticmethod
        def from_ndarray(a):
            return good[:-20]

    monkeypatch.setattr(images, "_fpng", lambda: Truncating)
    with pytest.raises(DyntexError, match="not whole"):
        write_frame_file(tmp_path / "f.png", px, unassociated=True, options={})
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------
# issue 27: uncompressed TIFF laid out without OpenImageIO; durability in groups


def _read_unassociated(path):
    import OpenImageIO as oiio

    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    spec = inp.spec()
    px = inp.read_image(oiio.UINT8)
    inp.close()
    return px, spec


@pytest.mark.parametrize("shape", [(1, 1, 4), (33, 70, 4), (64, 9, 3), (65, 17, 4)])
def test_fast_tiff_reads_back_as_openimageio_writes_it(tmp_path, shape):
    from dyntex_cl.io.images import encode_image, tiff_fast_applies

    px = np.random.default_rng(3).integers(0, 256, shape, dtype=np.uint8)
    options = format_options(".tif", tiff_compression="none")
    assert tiff_fast_applies(px, ".tif", True, options)
    digest = write_frame_file(tmp_path / "f.tif", px, unassociated=True, options=options)
    assert digest == hashlib.sha256((tmp_path / "f.tif").read_bytes()).hexdigest()
    (tmp_path / "o.tif").write_bytes(encode_image(px, ".tif", unassociated=True, options=options))
    ours, spec = _read_unassociated(tmp_path / "f.tif")
    theirs, ref = _read_unassociated(tmp_path / "o.tif")
    assert np.array_equal(ours.reshape(shape), px) and np.array_equal(ours, theirs)
    assert {a.name: a.value for a in spec.extra_attribs} == {a.name: a.value for a in ref.extra_attribs}
    assert np.array_equal(read_image(tmp_path / "f.tif"), read_image(tmp_path / "o.tif"))


def test_fast_tiff_only_where_it_applies():
    from dyntex_cl.io.images import tiff_fast_applies

    px = np.zeros((4, 4, 4), np.uint8)
    assert not tiff_fast_applies(px, ".tif", True, {"compression": "lzw"})
    assert not tiff_fast_applies(px.astype(np.uint16), ".tif", True, {"compression": "none"})
    assert not tiff_fast_applies(px, ".tif", False, {"compression": "none"})       # associated RGBA
    assert not tiff_fast_applies(px, ".png", True, {"compression": "none"})


def test_a_header_that_reads_back_wrong_is_never_renamed(tmp_path, monkeypatch):
    from dyntex_cl.io import writer

    monkeypatch.setattr(writer, "_read_head", lambda path, n: b"\0" * n)
    with pytest.raises(writer.WriteError, match="f.tif"):
        write_frame_file(tmp_path / "f.tif", np.zeros((4, 4, 4), np.uint8), unassociated=True,
                         options={"compression": "none"})
    assert list(tmp_path.iterdir()) == []


class _Saved:
    def __init__(self):
        self.paths = []

    def saved(self, path):
        self.paths.append(path)


def test_frames_are_renamed_only_after_their_data_is_synced(tmp_path, monkeypatch):
    """The committer's order: fdatasync of a frame's data, then its rename; a failed sync leaves no frame."""
    from dyntex_cl.io import writer

    events = []
    real_sync, real_replace = os.fdatasync, os.replace

    def sync(fd):
        events.append("sync")
        return real_sync(fd)

    def replace(a, b):
        events.append("rename")
        return real_replace(a, b)

    monkeypatch.setattr(writer.os, "fdatasync", sync)
    monkeypatch.setattr(writer.os, "replace", replace)
    saved = _Saved()
    fw = writer.FrameWriter(workers=2, progress=saved)
    px = np.full((8, 8, 4), 200, np.uint8)
    for i in range(6):
        fw.submit(tmp_path / f"f.{i}.tif", px, unassociated=True, options={"compression": "none"})
    fw.close()
    assert [p.name for p in fw.written] == [f"f.{i}.tif" for i in range(6)]
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"f.{i}.tif" for i in range(6)]
    assert len(saved.paths) == 6 and set(fw.hashes) == {str(tmp_path / f"f.{i}.tif") for i in range(6)}
    assert events.count("sync") == 6 and events.count("rename") == 6
    renames_seen = syncs_seen = 0       # every rename comes after as many syncs as renames so far
    for e in events:
        syncs_seen += e == "sync"
        renames_seen += e == "rename"
        assert renames_seen <= syncs_seen

    def failing(fd):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(writer.os, "fdatasync", failing)
    fw = writer.FrameWriter(workers=1, progress=_Saved())
    fw.submit(tmp_path / "bad.tif", px, unassociated=True, options={"compression": "none"})
    with pytest.raises(writer.DyntexError, match="bad.tif"):
        fw.close()
    assert not (tmp_path / "bad.tif").exists()
    assert not [p for p in tmp_path.iterdir() if "partial" in p.name]


def test_fast_tiff_carries_source_date_epoch(tmp_path, monkeypatch):
    import OpenImageIO as oiio

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1600000000")
    write_frame_file(tmp_path / "f.tif", np.zeros((3, 5, 4), np.uint8), unassociated=True,
                     options={"compression": "none"})
    inp = oiio.ImageInput.open(str(tmp_path / "f.tif"))
    assert inp.spec().get_string_attribute("DateTime") == "2020:09:13 12:26:40"
    inp.close()
