"""Frame-range and pattern expansion (CONTRACT.md, "Commands")."""

import numpy as np
import pytest

from dyntex_cl.errors import InputError
from dyntex_cl.io.frames import check_pattern, expand_pattern, has_frame_token, parse_frames


@pytest.mark.parametrize("spec, expected", [
    ("0-4", [0, 1, 2, 3, 4]),
    ("7", [7]),
    ("1,5,3", [1, 5, 3]),                      # the order given is kept
    ("0-10x5", [0, 5, 10]),
    ("0-9x3,20-22", [0, 3, 6, 9, 20, 21, 22]),
    ("3,3,1-3", [3, 1, 2]),                    # duplicates removed, first occurrence kept
    ("238-241", [238, 239, 240, 241]),         # past the loop: allowed, wraps when rendered
    (" 0 - 2 ", [0, 1, 2]),
])
def test_parse_frames(spec, expected):
    assert parse_frames(spec, 240).tolist() == expected


def test_default_is_one_whole_loop():
    f = parse_frames(None, 240)
    assert f.dtype == np.int64 and f.tolist() == list(range(240))


@pytest.mark.parametrize("spec", ["", "abc", "1-", "-3", "1.5", "0-9x0", "--"])
def test_bad_ranges_are_input_errors(spec):
    with pytest.raises(InputError, match="--frames"):
        parse_frames(spec, 240)


@pytest.mark.parametrize("pattern, frame, expected", [
    ("out/frame.####.exr", 12, "out/frame.0012.exr"),
    ("out/frame.#.exr", 12, "out/frame.12.exr"),
    ("f_%04d.png", 7, "f_0007.png"),
    ("f_%d.png", 7, "f_7.png"),
    ("f_%4d.png", 7, "f_   7.png"),
    ("f.$F4.tif", 31, "f.0031.tif"),
    ("f.$F.tif", 31, "f.31.tif"),
    ("a/##/b.%03d.jpg", 5, "a/05/b.005.jpg"),
    ("f.####.exr", 123456, "f.123456.exr"),
])
def test_expand_pattern(pattern, frame, expected):
    assert expand_pattern(pattern, frame) == expected


def test_pattern_without_frame_number():
    assert not has_frame_token("still.png")
    check_pattern("still.png", np.array([3]))            # one frame: fine
    check_pattern("loop.mp4", np.arange(10))             # a video takes many
    with pytest.raises(InputError, match="no frame number"):
        check_pattern("still.png", np.arange(2))


def test_plain_lists_and_ranges_read_as_fileseq_reads_them_without_importing_it():
    """Issue 11: a farm task's ``--frames A-B`` is parsed without importing fileseq (50 ms a process);
    every plain comma list of numbers and ascending ranges gives fileseq's frames, in its order."""
    import random
    import subprocess
    import sys

    import fileseq

    from dyntex_cl.io.frames import _simple_frames

    rng = random.Random(11)
    specs = ["0", "5", "0-9", "007-010", "3,1,2", "0-3,2-5", "10-10", "12,12", "0-239"]
    for _ in range(500):
        specs.append(",".join(str(a) if rng.random() < 0.4 else f"{a}-{a + rng.randint(0, 30)}"
                              for a in (rng.randint(0, 60) for _ in range(rng.randint(1, 4)))))
    for spec in specs:
        assert parse_frames(spec, 10).tolist() == list(dict.fromkeys(int(f) for f in fileseq.FrameSet(spec))), spec
    for other in ("5-1", "0-10x2", "1-9:3", "-3", "1,,2", "0-100000000"):
        assert _simple_frames(other) is None, other             # fileseq's forms, and its errors
    code = ("import sys; from dyntex_cl.io.frames import parse_frames; parse_frames('0-23', 5); "
            "print('fileseq' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"
