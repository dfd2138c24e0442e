"""dyntex preview's page in a real browser (headless Chromium driven by Selenium): it plays the demo's
frames and counts its rate, a slider changes the motion, a drag moves a skeleton, and Save writes a
scene that dyntex check accepts and whose dyntex render equals the served frame."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
import tomllib
from PIL import Image

from conftest import run_cli
from preview_server import CHROMEDRIVER, CHROMIUM, PreviewProcess, new_browser, wait_for

pytestmark = pytest.mark.skipif(not (CHROMEDRIVER and CHROMIUM),
                                reason="needs Debian's chromium and chromium-driver (.ci/run installs them)")


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    folder = tmp_path_factory.mktemp("preview-browser") / "demo"
    run_cli("demo", folder, "--skeletons", "12", "--size", "256x144", check=True)
    scene = folder / "scene.toml"
    with PreviewProcess(scene) as p:
        driver = new_browser()
        try:
            driver.get(f"{p.base}/?token={p.token}")
            p.scene, p.driver = scene, driver
            yield p
        finally:
            driver.quit()


def canvas_pixels(driver) -> np.ndarray:
    data = driver.execute_script(
        "const c = document.getElementById('frame');"
        "return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data);")
    w, h = driver.execute_script("const c = document.getElementById('frame'); return [c.width, c.height];")
    return np.array(data, np.uint8).reshape(h, w, 4)


def motion_of(p, name):
    return np.array(p.json("GET", f"/api/motion/{name}")[1]["sway"])


def test_page_plays_the_demo_and_counts_its_rate(page):
    d = page.driver
    wait_for(d, "return window.preview && window.preview.shownRev === 0", what="a frame shown")
    wait_for(d, "return parseInt(document.getElementById('fps').textContent) >= 5", timeout=60, what="#fps >= 5")
    assert d.find_element("id", "fps").text.endswith(" fps")
    # the canvas shows the served frame (the JPEG at the page's scale), and playback moves on
    f0 = d.execute_script("return window.preview.frame")
    img = canvas_pixels(d)
    assert img.shape[:2] == (144, 256) and img[..., :3].std() > 5
    # the next frames may still be rendering on a loaded machine: wait for playback to move on
    wait_for(d, f"return window.preview.frame !== {int(f0)}", timeout=30, what="playback moving on")
    d.find_element("id", "play").click()             # pause: the frame stays
    time.sleep(0.3)
    f1 = d.execute_script("return window.preview.frame")
    time.sleep(0.5)
    assert d.execute_script("return window.preview.frame") == f1
    served = np.asarray(Image.open(io.BytesIO(page.request("GET", f"/api/frame/{f1}.jpg?scale=1")[2])).convert("RGB"))
    assert np.abs(canvas_pixels(d)[..., :3].astype(float) - served).mean() < 4
    d.find_element("id", "play").click()


def test_no_selection_shows_no_values_and_the_overlay_is_two_tone(page):
    d = page.driver
    wait_for(d, "return window.preview && window.preview.shownRev >= 0 && window.preview.pose", what="the rig drawn")
    assert d.execute_script("return window.preview.selected") is None
    fields = d.execute_script("return Array.from(document.querySelectorAll('#skeleton-fields input[type=number]'))"
                              ".map((e) => [e.value, e.disabled]);")
    assert len(fields) == 6 and all(v == "" and disabled for v, disabled in fields), fields
    assert "No skeleton selected" in d.find_element("id", "skeleton-hint").text
    # the rig: a bright line over a dark one, so it shows on any colour (yellow-green plants too)
    data = d.execute_script(
        "const c = document.getElementById('overlay');"
        "return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data);")
    px = np.array(data, np.uint8).reshape(-1, 4).astype(int)
    drawn = px[px[:, 3] > 120]
    dark = (drawn[:, :3].max(axis=1) < 60).sum()
    bright = ((drawn[:, 0] > 200) & (drawn[:, 1] > 200) & (drawn[:, 2] < 120) & (drawn[:, 3] > 200)).sum()
    assert dark > 20 and bright > 20, (dark, bright)


def select_first(d, p):
    name = p.json("GET", "/api/scene")[1]["layers"][0]["skeletons"][0]["name"]
    d.execute_script("const s = document.getElementById('skeletons'); s.value = arguments[0];"
                     "s.dispatchEvent(new Event('change'));", name)
    assert d.execute_script("return window.preview.selected") == name
    return name


def test_slider_changes_the_motion(page):
    d, p = page.driver, page
    name = select_first(d, p)
    rev = p.json("GET", "/api/scene")[1]["revision"]
    before = motion_of(p, name)
    old = d.find_element("id", "skeleton-frequency").get_attribute("value")
    d.execute_script("const s = document.getElementById('skeleton-frequency-slider'); s.value = '4.2';"
                     "s.dispatchEvent(new Event('input')); s.dispatchEvent(new Event('change'));")
    wait_for(d, f"return window.preview.shownRev === {rev + 1}", what="the new motion on screen")
    st = p.json("GET", "/api/scene")[1]
    sk = st["layers"][0]["skeletons"][0]
    assert sk["frequency"] == 4.2 and float(old) != 4.2
    after = motion_of(p, name)
    assert not np.allclose(before, after)
    m = p.json("GET", f"/api/motion/{name}")[1]
    assert abs(m["peak"] - 4.2) < 0.15 * 4.2             # the resonance peak follows the new frequency
    spec, freqs = np.array(m["spectrum"]), np.array(m["freqs"])
    near = (freqs > 3.0) & (freqs < 6.0)
    assert spec[near].max() > 2 * np.median(spec[(freqs > 1.0) & (freqs < m["fps"] / 2)])
    # a refused value: dyntex check's text beside the field, nothing changed
    d.execute_script("const n = document.getElementById('skeleton-frequency'); n.value = '99';"
                     "n.dispatchEvent(new Event('change'));")
    err = wait_for(d, "return document.getElementById('err-skeleton-frequency').textContent", what="the error")
    assert "frequency: got 99; expected a number <" in err
    assert p.json("GET", "/api/scene")[1]["revision"] == rev + 1


def test_drag_moves_a_skeleton(page):
    from selenium.webdriver.common.action_chains import ActionChains

    d, p = page.driver, page
    name = select_first(d, p)
    st = p.json("GET", "/api/scene")[1]
    layer = st["layers"][0]
    sk = layer["skeletons"][0]
    tip = [sk["points"][-1][0] + layer["offset"][0], sk["points"][-1][1] + layer["offset"][1]]
    ov = d.find_element("id", "overlay")
    rect = d.execute_script("const r = arguments[0].getBoundingClientRect(); return [r.width, r.height];", ov)
    k = rect[0] / st["scene"]["width"]
    # Selenium offsets are from the element's centre
    x, y = tip[0] * k - rect[0] / 2, tip[1] * k - rect[1] / 2
    ActionChains(d).move_to_element_with_offset(ov, int(round(x)), int(round(y))).click_and_hold() \
        .move_by_offset(int(round(10 * k)), int(round(-4 * k))).release().perform()
    wait_for(d, f"return window.preview.rev === {st['revision'] + 1}", what="the drag's PATCH")
    moved = p.json("GET", "/api/scene")[1]["layers"][0]["skeletons"][0]
    assert moved["name"] == name
    assert moved["points"][:-1] == sk["points"][:-1]
    dx, dy = moved["points"][-1][0] - sk["points"][-1][0], moved["points"][-1][1] - sk["points"][-1][1]
    assert abs(dx - 10) < 2 and abs(dy + 4) < 2, (dx, dy)
    wait_for(d, f"return window.preview.shownRev === {st['revision'] + 1}", what="the dragged motion on screen")


def test_draw_and_delete(page):
    from selenium.webdriver.common.action_chains import ActionChains

    d, p = page.driver, page
    st = p.json("GET", "/api/scene")[1]
    n0 = sum(len(layer["skeletons"]) for layer in st["layers"])
    d.find_element("id", "draw").click()
    ov = d.find_element("id", "overlay")
    ActionChains(d).move_to_element_with_offset(ov, 0, 40).click().move_by_offset(3, -40).click().perform()
    d.find_element("id", "draw").click()              # Finish
    wait_for(d, f"return window.preview.rev === {st['revision'] + 1}", what="the new skeleton")
    st2 = p.json("GET", "/api/scene")[1]
    assert sum(len(layer["skeletons"]) for layer in st2["layers"]) == n0 + 1
    new = d.execute_script("return window.preview.selected")
    assert new and new.endswith("-new-1")
    d.find_element("id", "delete").click()
    wait_for(d, f"return window.preview.rev === {st['revision'] + 2}", what="the deletion")
    st3 = p.json("GET", "/api/scene")[1]
    assert new not in [s["name"] for layer in st3["layers"] for s in layer["skeletons"]]


def test_save_from_the_page(page, tmp_path):
    d, p = page.driver, page
    d.execute_script("const n = document.getElementById('wind-speed'); n.value = '77';"
                     "n.dispatchEvent(new Event('change'));")
    wait_for(d, "return window.preview.state.wind.speed === 77", what="the wind change")
    d.find_element("id", "save").click()
    wait_for(d, "return document.getElementById('message').textContent.startsWith('saved')", what="saved")
    doc = tomllib.loads(p.scene.read_text())
    assert doc["wind"]["speed"] == 77
    assert p.scene.read_text().startswith("# dyntex-cl demo scene")
    assert run_cli("check", p.scene).returncode == 0
    run_cli("render", p.scene, "-o", tmp_path / "f.####.png", "--frames", "9", "--quiet", check=True)
    assert p.request("GET", "/api/frame/9.png")[2] == (tmp_path / "f.0009.png").read_bytes()
