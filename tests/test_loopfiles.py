"""Loop files: no pop at the seam in any format, long files by stream copy, alpha for editors.

The seam measure: decode the file with imageio-ffmpeg, take the mean absolute difference (8-bit codes)
between consecutive frames; the seam step is frame F-1 -> frame 0. It must lie within the file's
ordinary steps, the coding must add to it no more than to an ordinary step, and frame 0 must be coded
as well as frame F-1 (their errors against the lossless frames within 10 %).
"""

from __future__ import annotations

import numpy as np
import pytest

from dyntex_cl.io.video import FORMATS, composite_on_black, seam_steps
from conftest import run_cli


@pytest.fixture(scope="module")
def loop_scene(tmp_path_factory):
    """A small demo scene without a background (transparent), 1 s at 30 fps, and its lossless frames."""
    from dyntex_cl.demo.painter import write_demo
    from dyntex_cl.device.runtime import Runtime
    from dyntex_cl.pipeline import Renderer
    from dyntex_cl.scene.parse import load_scene

    folder = tmp_path_factory.mktemp("loopscene")
    path = write_demo(folder / "scene", skeletons=16, size=(192, 108), seed=1)
    text = path.read_text().splitlines()
    text = [("period = 1.0" if line.startswith("period =") else line) for line in text
            if not line.startswith("background =")]
    path.write_text("\n".join(text) + "\n")
    scene = load_scene(path)
    frames = np.stack(list(Renderer(Runtime.get(None), scene).render(np.arange(scene.loop_frames), "srgb8")))
    assert (frames[..., 3] < 255).any()           # a transparent scene: alpha is kept or composited
    return path, frames


def decode(path, alpha=False) -> np.ndarray:
    import imageio_ffmpeg

    pix, c = ("rgba", 4) if alpha else ("rgb24", 3)
    gen = imageio_ffmpeg.read_frames(str(path), pix_fmt=pix, bpp=c)
    w, h = next(gen)["size"]
    return np.stack([np.frombuffer(b, np.uint8).reshape(h, w, c) for b in gen])


def seam_ok(decoded, lossless) -> list:
    """The reasons ``decoded`` pops at its seam (empty: no pop)."""
    m, ref = seam_steps(decoded, lossless), seam_steps(lossless)
    bad = []
    if m["seam"] > m["max"]:
        bad.append(f"seam {m['seam']:.3f} above the largest ordinary step {m['max']:.3f}")
    if ref["seam"] <= 1.25 * ref["median"] and m["seam"] > 1.25 * m["median"]:
        bad.append(f"seam {m['seam']:.3f} above 1.25 x the median step {m['median']:.3f}")
    # what the coding adds: each step over the lossless one, the seam's within 1.25x the ordinary median
    gain = np.append(m["ordinary"], m["seam"]) / np.maximum(np.append(ref["ordinary"], ref["seam"]), 1e-3)
    if gain[-1] > 1.25 * np.median(gain[:-1]):
        bad.append(f"the coding grows the seam step {gain[-1]:.2f}x, an ordinary step {np.median(gain[:-1]):.2f}x")
    if abs(m["error_first"] - m["error_last"]) > 0.1 * max(m["error_first"], m["error_last"]):
        bad.append(f"error at frame 0 {m['error_first']:.3f}, at frame F-1 {m['error_last']:.3f}")
    return bad


@pytest.mark.parametrize("ext", sorted(FORMATS))
def test_no_pop_at_the_seam(loop_scene, tmp_path, ext):
    scene, lossless = loop_scene
    out = tmp_path / f"loop{ext}"
    p = run_cli("render", scene, "-o", out, check=True)
    alpha = FORMATS[ext].alpha
    decoded = decode(out, alpha)
    assert len(decoded) == len(lossless)
    ref = lossless if alpha else composite_on_black(lossless)
    assert seam_ok(decoded, ref) == []
    if alpha:
        # the straight alpha, kept (ProRes: through 10-bit yuva444p10le, within one 8-bit code)
        assert np.abs(decoded[..., 3].astype(int) - lossless[..., 3]).max() <= 1
        assert "no alpha" not in p.stdout + p.stderr
    else:
        assert "composited over black" in p.stdout + p.stderr        # says what it does with alpha
    if ext == ".mkv":
        assert np.array_equal(decoded, lossless)                      # FFV1: lossless


def test_the_measure_sees_an_inter_coded_pop(loop_scene, tmp_path):
    """x264 at crf 18 with one keyframe at frame 0 (what a plain encode does) fails the measure."""
    import imageio_ffmpeg

    from dyntex_cl.io.video import Ffmpeg, LoopFormat

    _, lossless = loop_scene
    rgb = composite_on_black(lossless)
    out = tmp_path / "inter.mp4"
    fmt = LoopFormat("libx264", ("-pix_fmt", "yuv420p", "-crf", "18", "-preset", "medium"))
    enc = Ffmpeg(imageio_ffmpeg.get_ffmpeg_exe(), out, (rgb.shape[2], rgb.shape[1]), 30, fmt)
    for f in rgb:
        enc.send(np.ascontiguousarray(f), out)
    enc.finish(out)
    enc.kill()
    assert seam_ok(decode(out), rgb) != []


@pytest.mark.parametrize("ext", [".mp4", ".webm", ".mov", ".mkv"])
def test_loops_repeat_the_loop_exactly(loop_scene, tmp_path, ext):
    scene, lossless = loop_scene
    F = len(lossless)
    run_cli("render", scene, "-o", tmp_path / f"one{ext}", "--quiet", check=True)
    run_cli("render", scene, "-o", tmp_path / f"three{ext}", "--loops", "3", "--quiet", check=True)
    one, three = decode(tmp_path / f"one{ext}"), decode(tmp_path / f"three{ext}")
    assert len(three) == 3 * F                                          # the exact frame count
    for k in range(3):
        assert np.array_equal(three[k * F:(k + 1) * F], one)            # each repeat decodes as the first
    # the long file's check counts its packets: a wrong count is a failure
    import imageio_ffmpeg

    from dyntex_cl.errors import DyntexError
    from dyntex_cl.io.video import verify_repeats

    exe, path = imageio_ffmpeg.get_ffmpeg_exe(), tmp_path / f"three{ext}"
    verify_repeats(exe, path, path, 3 * F)
    with pytest.raises(DyntexError, match=f"holds {3 * F} frames; expected {3 * F + 1}"):
        verify_repeats(exe, path, path, 3 * F + 1)
    assert not [f for f in tmp_path.iterdir() if f.name.startswith(".")]


def test_duration_rounds_to_whole_loops(loop_scene, tmp_path):
    import imageio_ffmpeg

    scene, lossless = loop_scene
    out = tmp_path / "d.mp4"
    p = run_cli("render", scene, "-o", out, "--duration", "2.4s", check=True)   # 1 s loop: 2 loops
    n, secs = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert n == 2 * len(lossless) and secs == pytest.approx(2.0, abs=0.05)
    assert "2 x 30 frames = 2 s" in p.stdout + p.stderr


def test_duration_units():
    from dyntex_cl.commands.loopfile import parse_duration
    from dyntex_cl.errors import InputError

    assert parse_duration("90") == 90 and parse_duration("90s") == 90
    assert parse_duration("1.5m") == 90 and parse_duration("1h") == 3600 and parse_duration("2min") == 120
    for bad in ("", "1d", "-3", "0", "h", "1e999"):
        with pytest.raises(InputError):
            parse_duration(bad)


@pytest.mark.parametrize("argv, words", [
    (["-o", "{t}/l.gif", "--loops", "2"], "repeats itself"),
    (["-o", "{t}/l.mp4", "--loops", "0"], "1 or more"),
    (["-o", "{t}/l.mp4", "--loops", "2", "--duration", "1h"], "give one of them"),
    (["-o", "{t}/f.####.png", "--loops", "2"], "applies to loop files"),
    (["-o", "{t}/l.mp4", "--duration", "soon"], "--duration"),
    (["-o", "{t}/l.mp4", "--loops", "1000000000"], "exceed"),
])
def test_bad_loop_options_exit_2(tiny_scene, tmp_path, argv, words):
    p = run_cli("render", tiny_scene, *[a.format(t=tmp_path) for a in argv])
    assert p.returncode == 2 and words in p.stderr and "Traceback" not in p.stderr
    assert not [f for f in tmp_path.iterdir() if f.name != "scene"]


def test_a_loop_file_renders_from_the_stored_rig(tiny_scene, tmp_path):
    """A loop file opens its renderer as frames do: a stored rig is loaded, not built again (the store's
    hit, which only a loaded entry reports), ``--no-cache`` builds it, and the three files hold the same
    frames."""
    store = tmp_path / "store"

    def loop(name, *extra):
        out = tmp_path / name
        proc = run_cli("render", tiny_scene, "-o", out, *extra)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout, decode(out, alpha=True)

    cold, a = loop("a.mkv", "--cache", store)
    assert "stored in" in cold and "loaded from" not in cold
    assert len(list((store / "rigs").iterdir())) == 1
    warm, b = loop("b.mkv", "--cache", store)
    assert "loaded from" in warm and str(store) in warm
    plain, c = loop("c.mkv", "--cache", store, "--no-cache")
    assert "not stored (--no-cache)" in plain and "loaded from" not in plain
    assert len(list((store / "rigs").iterdir())) == 1
    assert len(a) == 12 and np.array_equal(a, b) and np.array_equal(a, c)
