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
