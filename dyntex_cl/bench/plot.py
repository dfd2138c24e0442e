"""``dyntex bench --plot FILE.png``: frames/s per case (skeletons and frame size) and device, as bars.

Drawn with NumPy and OpenImageIO (already required: its ``render_text`` and the fonts it ships), so
the benchmark needs no plotting library; written whole or not at all (:func:`..io.writer.write_image`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

W, H = 960, 540
LEFT, RIGHT, TOP, BOTTOM = 80, 20, 60, 110
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
PEER_COLOUR = (127, 127, 127)


def _ticks(top: float) -> list:
    """Round tick values from 0 to at least ``top``."""
    if top <= 0:
        return [0.0, 1.0]
    step = 10 ** math.floor(math.log10(top / 4))
    for m in (1, 2, 5, 10):
        if top / (m * step) <= 6:
            step *= m
            break
    return [k * step for k in range(int(math.ceil(top / step)) + 1)]


def _series(doc: dict) -> tuple:
    """(case labels in order of work, [(label, colour, {case: frames/s})])"""
    records = doc["records"]
    cases = []
    for r in sorted(records, key=lambda r: (r["skeletons"] * r["width"] * r["height"], r["case"])):
        label = f"{r['skeletons']:,} skeletons, {r['width']}x{r['height']}"
        if label not in cases:
            cases.append(label)
    series, peer = {}, {}
    for r in records:
        label = f"{r['skeletons']:,} skeletons, {r['width']}x{r['height']}"
        key = f"{r['implementation']} [{r['device']}]"
        series.setdefault(key, {})[label] = r["overall"]["frames_per_s"]
        if r.get("peer"):
            peer[label] = r["peer"]["frames_per_s"]
    out = [(k, PALETTE[i % len(PALETTE)], v) for i, (k, v) in enumerate(series.items())]
    if peer:
        out.append(("llvmpipe 8-bit UNORM (peer)", PEER_COLOUR, peer))
    return cases, out


def _text(buf, x, y, text, size=14, colour=(0, 0, 0)):
    import OpenImageIO as oiio

    oiio.ImageBufAlgo.render_text(buf, int(x), int(y), text, size, "", [c / 255 for c in colour])


def plot(doc: dict, path: Path) -> None:
    """Draw ``doc`` (the ``--json`` document) into the PNG ``path``."""
    import OpenImageIO as oiio

    from ..io.writer import write_image

    cases, series = _series(doc)
    buf = oiio.ImageBuf(oiio.ImageSpec(W, H, 3, oiio.FLOAT))
    oiio.ImageBufAlgo.fill(buf, [1.0, 1.0, 1.0])
    top = max([v for _, _, d in series for v in d.values()] + [0.0])
    ticks = _ticks(top * 1.05)
    scale = (H - TOP - BOTTOM) / ticks[-1]
    y0 = H - BOTTOM
    for t in ticks:
        y = y0 - t * scale
        oiio.ImageBufAlgo.render_line(buf, LEFT, int(y), W - RIGHT, int(y), [0.85, 0.85, 0.85])
        _text(buf, 8, y + 5, f"{t:g}", 13)
    oiio.ImageBufAlgo.render_line(buf, LEFT, TOP, LEFT, y0, [0, 0, 0])
    oiio.ImageBufAlgo.render_line(buf, LEFT, y0, W - RIGHT, y0, [0, 0, 0])
    group_w = (W - LEFT - RIGHT) / max(1, len(cases))
    bar_w = max(4.0, 0.8 * group_w / max(1, len(series)))
    for ci, case in enumerate(cases):
        gx = LEFT + ci * group_w + 0.1 * group_w
        for si, (_, colour, values) in enumerate(series):
            if case not in values:
                continue
            x = gx + si * bar_w
            y = y0 - values[case] * scale
            roi = oiio.ROI(int(x), int(x + bar_w - 2), int(min(y, y0 - 1)), int(y0))
            oiio.ImageBufAlgo.fill(buf, [c / 255 for c in colour], roi)
            _text(buf, x, min(y, y0 - 1) - 4, f"{values[case]:.1f}", 12)
        _text(buf, LEFT + ci * group_w + 8, y0 + 22, case, 14)
    machine = doc.get("machine", {})
    _text(buf, LEFT, 28, "dyntex bench: frames/s (8-bit frames to host memory), by case and device", 18)
    _text(buf, LEFT, 48, f"{machine.get('cpu', '')}, {machine.get('cores', '?')} cores; median of "
          f"{doc.get('repeats', '?')} runs of {doc.get('frames', '?')} frames", 13, (80, 80, 80))
    ly = H - 60
    lx = LEFT
    for label, colour, _ in series:
        oiio.ImageBufAlgo.fill(buf, [c / 255 for c in colour], oiio.ROI(lx, lx + 14, ly, ly + 14))
        _text(buf, lx + 20, ly + 12, label, 13)
        lx += 30 + 8 * len(label)
        if lx > W - 200:
            lx, ly = LEFT, ly + 22
    pixels = np.clip(np.rint(buf.get_pixels(oiio.FLOAT) * 255), 0, 255).astype(np.uint8)
    write_image(path, pixels, unassociated=True)
