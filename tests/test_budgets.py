"""Issue 9, budgets: one estimator (dyntex_cl/budget.py) that check prints and check, render and
simulate enforce before any work, naming the keys and the figure; --max-memory raises the budget."""

from __future__ import annotations

import numpy as np
import pytest

from dyntex_cl import budget
from dyntex_cl.errors import InputError
from dyntex_cl.io.writer import write_image
from dyntex_cl.io.layered import texture_boxes
from dyntex_cl.commands.render import estimate_device_memory
from dyntex_cl.scene.parse import load_scene

from conftest import paint_bar, run_cli, write_tiny_scene


def long_loop(tmp_path, period="1e6", fps="30"):
    scene = write_tiny_scene(tmp_path / "s")
    text = scene.read_text().replace("period = 1.0", f"period = {period}").replace("fps = 12", f"fps = {fps}")
    scene.write_text(text)
    return scene


@pytest.mark.parametrize("text,value", [("8G", 8 << 30), ("512M", 512 << 20), ("1.5T", int(1.5 * 2**40)),
                                        ("4096", 4096), ("64k", 64 << 10), ("2GiB", 2 << 30)])
def test_parse_size(text, value):
    assert budget.parse_size(text) == value


@pytest.mark.parametrize("text", ["", "lots", "-1G", "8X", "0", "1e400"])
def test_parse_size_refuses(text):
    with pytest.raises(InputError, match="--max-memory"):
        budget.parse_size(text)


def test_wind_and_plan_grow_with_the_loop_and_are_named(tmp_path):
    a = budget.estimate(load_scene(long_loop(tmp_path / "a", period="10")))
    b = budget.estimate(load_scene(long_loop(tmp_path / "b", period="1000")))
    wa = next(i for i in a.items if i.name == "wind synthesis")
    wb = next(i for i in b.items if i.name == "wind synthesis")
    assert b.loop_frames == 100 * a.loop_frames and b.harmonics > 99 * a.harmonics
    assert 90 * wa.host < wb.host < 110 * wa.host
    assert "scene.period x scene.fps" in wb.cause and "30,000 loop frames" in wb.cause
    assert b.oscillator_steps == 100 * a.oscillator_steps


def test_one_estimator_for_check_and_render(tmp_path):
    sc = load_scene(write_tiny_scene(tmp_path / "s"))
    assert estimate_device_memory(sc) == budget.estimate(sc).device


def test_budget_refusal_names_key_figure_and_option(tmp_path):
    sc = load_scene(long_loop(tmp_path))
    est = budget.estimate(sc)
    with pytest.raises(InputError) as info:
        budget.check(est, max_memory="256M")
    msg = str(info.value)
    assert "scene.period x scene.fps = 1e+06 s x 30 = 30,000,000 loop frames" in msg
    # the wind is synthesised by segments: the checkpoints are what grows with the loop
    assert "dynamics plan needs ~" in msg and "GiB of device memory" in msg and "--max-memory" in msg
    budget.check(est, max_memory="1T")                      # raised: passes


def test_check_prints_estimates_and_refuses_a_huge_loop(tmp_path):
    p = run_cli("check", write_tiny_scene(tmp_path / "ok"))
    assert p.returncode == 0, p.stderr
    assert "wind synthesis: host" in p.stdout and "dynamics plan: host" in p.stdout and "texels after cropping" in p.stdout
    scene = long_loop(tmp_path / "big")
    p = run_cli("check", scene, "--max-memory", "256M")
    assert p.returncode == 2 and "Traceback" not in p.stderr and "valid" not in p.stdout.splitlines()[-1:]
    assert "30,000,000 loop frames" in p.stderr and "the budget is 0.25 GiB (--max-memory)" in p.stderr


def test_render_and_simulate_refuse_before_any_work(tmp_path):
    scene = long_loop(tmp_path)
    out = tmp_path / "out"
    p = run_cli("render", scene, "-o", out / "f.####.png", "--frames", "0", "--max-memory", "256M", timeout=60)
    assert p.returncode == 2 and "30,000,000 loop frames" in p.stderr, p.stderr
    assert not out.exists()
    p = run_cli("simulate", scene, "-o", out / "m.npz", "--max-memory", "256M", timeout=60)
    assert p.returncode == 2 and "30,000,000 loop frames" in p.stderr
    assert not out.exists()
    p = run_cli("check", scene, "--max-memory", "lots")
    assert p.returncode == 2 and "--max-memory: got 'lots'" in p.stderr


def test_textures_are_counted_after_cropping(tmp_path):
    scene = write_tiny_scene(tmp_path / "s")
    img = np.zeros((2000, 1500, 4), np.uint8)
    img[1200:1300, 700:740] = paint_bar(40, 100, 0, 40, 0, 100)
    write_image(tmp_path / "s" / "back.png", img, unassociated=True)
    sc = load_scene(scene)
    boxes = texture_boxes(sc)
    assert boxes[0] == 40 * 100
    cropped = budget.estimate(sc, texels=boxes)
    header = budget.estimate(sc)
    assert cropped.texels == 40 * 100 + boxes[1] < header.texels == 2000 * 1500 + 96 * 64
    tex = next(i for i in cropped.items if i.name == "textures")
    assert "layers[" in tex.cause


def test_default_host_budget_is_half_the_machine():
    host, device = budget.budgets()
    assert host == budget.physical_memory_bytes() // 2 and device is None
    assert budget.budgets("3G", 10) == (3 << 30, 3 << 30)
