"""dyntex preview in headless Chromium: the page's own frame rate and the latency of an edit.

Writes a demo scene (``dyntex demo --skeletons N``, 1280x720 by default), starts ``dyntex preview`` on
it, opens the page in headless Chromium (Selenium) and measures, by the page's own count:

- the frame rate in ``#fps`` (medians of readings every 0.5 s): while the loop is first rendered,
  and once every frame of the loop is in the server's cache;
- the latency from an edit to its motion on screen: ``performance.now()`` in the page from sending
  the PATCH to drawing the first frame of the new revision, for a skeleton's frequency, the wind,
  and moved points (what a drag sends on mouse-up), medians of ``--repeats``; the edited skeleton
  is selected (its plots load after each edit, as they do for the artist), and the edits come 0.7 s
  apart, while the server is still rendering the loop of the edit before;
- the server's re-render rate after an edit (frames of the new revision per second).

Optionally saves a screenshot of the page (``--screenshot docs/preview.png``).

    PYTHONPATH=$PWD python3 bench/bench_preview.py --skeletons 1000 --screenshot docs/preview.png
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from preview_server import PreviewProcess, new_browser, wait_for  # noqa: E402 (not the tests' conftest: it pins PoCL)

EDIT = """
const [body] = arguments, done = arguments[arguments.length - 1], P = window.preview;
const t0 = performance.now();
P.patch(body).then((r) => {
  const t1 = performance.now(), rev = r.data.revision;
  const poll = () => {
    if (P.shownRev >= rev) done({ patch_ms: t1 - t0, shown_ms: performance.now() - t0, ok: r.ok,
                                  validate_ms: 1000 * r.data.timings.validate_s, update_ms: 1000 * r.data.timings.update_s,
                                  wait_ms: 1000 * r.data.timings.device_wait_s });
    else setTimeout(poll, 2);
  };
  poll();
});
"""


def fps_readings(driver, seconds: float) -> list:
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        time.sleep(0.5)
        out.append(int(driver.find_element("id", "fps").text.split()[0]))
    return out


def loop_cached(p, frames: int) -> bool:
    return p.json("GET", "/api/stats")[1]["cached"] >= frames


def measure_edits(driver, p, name, points, repeats: int) -> dict:
    driver.set_script_timeout(60)
    select(driver, name)                 # as the artist does: the plots of the edited skeleton load too
    rows = {"frequency": [], "wind": [], "points (drag)": []}
    for i in range(repeats):
        wait_for(driver, "return window.preview.shownRev === window.preview.rev", what="settled")
        time.sleep(1.0)
        edits = {"frequency": {"skeletons": {name: {"frequency": round(1.1 + 0.1 * i, 2)}}},
                 "wind": {"wind": {"speed": 150 + 10 * i}},
                 "points (drag)": {"skeletons": {name: {"points": [points[0]] + [[x + (2 + i) * (k > 0), y]
                                                                               for k, (x, y) in enumerate(points[1:], 1)]}}}}
        for kind, body in edits.items():
            r = driver.execute_async_script(EDIT, body)
            assert r["ok"], r
            rows[kind].append(r)
            time.sleep(0.7)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skeletons", type=int, default=1000)
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--seconds", type=float, default=5.0, help="seconds of #fps readings per phase [5]")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--screenshot", help="save a screenshot of the page here (PNG)")
    ap.add_argument("--device", help="the preview's OpenCL device ('P:D' or part of its name) [dyntex's default]")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "demo"
        subprocess.run([sys.executable, "-m", "dyntex_cl", "demo", str(folder), "--skeletons", str(args.skeletons),
                        "--size", args.size], check=True, capture_output=True)
        t0 = time.monotonic()
        extra = ["--device", args.device] if args.device else []
        with PreviewProcess(folder / "scene.toml", *extra, timeout=600) as p:
            start_s = time.monotonic() - t0
            st = p.json("GET", "/api/scene")[1]
            F = st["frames"]
            driver = new_browser(1500, 1000)
            try:
                t1 = time.monotonic()
                driver.get(f"{p.base}/?token={p.token}")
                wait_for(driver, "return window.preview && window.preview.shownRev === 0", timeout=120)
                first_s = time.monotonic() - t1
                filling = fps_readings(driver, args.seconds)
                t_fill = time.monotonic()
                while not loop_cached(p, F) and time.monotonic() - t_fill < 300:
                    time.sleep(0.5)
                steady = fps_readings(driver, args.seconds)
                layer = next(lay for lay in st["layers"] if len(lay["skeletons"]) > 3)
                sk = layer["skeletons"][len(layer["skeletons"]) // 2]
                rows = measure_edits(driver, p, sk["name"], sk["points"], args.repeats)
                r0 = p.json("GET", "/api/stats")[1]["rendered"]
                time.sleep(3.0)
                rerender = (p.json("GET", "/api/stats")[1]["rendered"] - r0) / 3.0
                if args.screenshot:
                    screenshot(driver, p, args.screenshot)
            finally:
                driver.quit()
    print(f"dyntex preview on {device_name(args.device)}, {args.skeletons} skeletons at {args.size}, {F} frames a loop, headless Chromium "
          f"(page scale {driver_scale(st)}); server start {start_s:.1f} s, first frame on the page {first_s:.1f} s; "
          f"load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end ({os.cpu_count()} CPUs)")
    print()
    print("| measure | median | readings |")
    print("| --- | --- | --- |")
    print(f"| page frame rate while the loop is first rendered (#fps) | {statistics.median(filling):g} fps | "
          f"{', '.join(map(str, filling))} |")
    print(f"| page frame rate, loop in the server's cache (#fps) | {statistics.median(steady):g} fps | "
          f"{', '.join(map(str, steady))} |")
    for kind, rs in rows.items():
        shown = [r["shown_ms"] for r in rs]
        patch = [r["patch_ms"] for r in rs]
        for label, field in (("validated", "validate_ms"), ("engine updated", "update_ms"),
                             ("of which waiting for a render under way", "wait_ms")):
            v = [r[field] for r in rs]
            print(f"| {kind}: {label} | {statistics.median(v):.0f} ms | {', '.join(f'{x:.0f}' for x in v)} |")
        print(f"| {kind}: PATCH answered | {statistics.median(patch):.0f} ms | {', '.join(f'{v:.0f}' for v in patch)} |")
        print(f"| {kind}: new motion on screen | {statistics.median(shown):.0f} ms | "
              f"{', '.join(f'{v:.0f}' for v in shown)} |")
    print(f"| server re-render after an edit | {rerender:.1f} frames/s | |")
    return 0


def device_name(spec) -> str:
    """The OpenCL implementation and device the preview takes for ``spec`` (dyntex's own choice)."""
    from dyntex_cl.device.choice import _select_device, implementation

    _, _, platform, device = _select_device(spec)
    return f"{implementation(platform)}, {device.name.strip()}"


def select(driver, name) -> None:
    """Select skeleton ``name`` in the page's list."""
    driver.execute_script("const s = document.getElementById('skeletons'); s.value = arguments[0];"
                          "s.dispatchEvent(new Event('change'));", name)


def driver_scale(st) -> str:
    return f"{min(1.0, 960 / st['scene']['width']):g}"


def screenshot(driver, p, path) -> None:
    """The page playing the cached loop, the longest skeleton selected (its plots shown)."""
    st = p.json("GET", "/api/scene")[1]
    longest = max((s for lay in st["layers"] for s in lay["skeletons"]),
                  key=lambda s: sum(abs(a[1] - b[1]) + abs(a[0] - b[0]) for a, b in zip(s["points"], s["points"][1:])))
    select(driver, longest["name"])
    t0 = time.monotonic()
    while not loop_cached(p, st["frames"]) and time.monotonic() - t0 < 300:
        time.sleep(0.5)
    time.sleep(4.0)
    driver.save_screenshot(str(path))


if __name__ == "__main__":
    sys.exit(main())
