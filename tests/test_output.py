"""Safe frame writes: temporary name then rename; encoder pool; output checks."""

import os
from pathlib import Path

import numpy as np
import pytest

from dyntex_cl.errors import DyntexError, InputError
from dyntex_cl.io.images import encode_for_file, read_image
from dyntex_cl.commands.progress import Progress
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
