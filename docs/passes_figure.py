"""Make docs/passes.png: one frame of the demo with its passes, read back from the EXR dyntex writes.

Left to right: the beauty; one layer pass (over a grey checkerboard, so its transparency shows);
one skeleton's Cryptomatte matte (decoded from the ranked ID/coverage channels by the manifest);
the forward motion vectors as colours (hue: direction, saturation: speed up to the frame's largest).

    python docs/passes_figure.py [--skeletons 120] [--size 640x360] [--frame 20] [-o docs/passes.png]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def srgb8(premul):
    from dyntex_cl.color import encode_srgb8

    return encode_srgb8(np.ascontiguousarray(premul, np.float32))[..., :3]


def checker(h, w, n=12):
    yy, xx = np.mgrid[0:h, 0:w]
    return np.where(((yy // n) + (xx // n)) % 2 == 0, 0.55, 0.35)[..., None] * np.ones(3)


def flow_colours(u, v):
    """Hue from the direction, value 1, saturation from the speed (the largest speed: full)."""
    import colorsys

    speed = np.hypot(u, v)
    s = speed / max(float(speed.max()), 1e-6)
    hue = (np.arctan2(v, u) / (2 * np.pi)) % 1.0
    rgb = np.array([colorsys.hsv_to_rgb(hh, ss, 1.0) for hh, ss in zip(hue.ravel(), s.ravel())])
    return (rgb.reshape(u.shape + (3,)) * 255).round().astype(np.uint8)


def main(argv=None) -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--skeletons", type=int, default=120)
    p.add_argument("--size", default="640x360")
    p.add_argument("--frame", type=int, default=20)
    p.add_argument("--layer", default=None, help="layer pass shown (default: the bamboo's)")
    p.add_argument("-o", "--output", default=str(Path(__file__).with_name("passes.png")))
    args = p.parse_args(argv)
    import OpenImageIO as oiio
    from dyntex_cl.demo.painter import write_demo
    from dyntex_cl.io.exr_passes import crypto_id
    from dyntex_cl.io.writer import write_image

    w, h = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        scene = write_demo(Path(tmp) / "demo", skeletons=args.skeletons, size=(w, h), seed=1)
        out = Path(tmp) / "f.####.exr"
        subprocess.run([sys.executable, "-m", "dyntex_cl", "render", str(scene), "-o", str(out), "--frames",
                        str(args.frame), "--passes", "layers,cryptomatte,motion", "--quiet"], check=True)
        buf = oiio.ImageBuf(str(out).replace("####", f"{args.frame:04d}"))
        spec, px = buf.spec(), buf.get_pixels(oiio.FLOAT)
    names = list(spec.channelnames)
    order = json.loads(spec.getattribute("dyntex/layers"))
    layer = args.layer or next((n for n in order if "bamboo" in n), order[-1])
    beauty = srgb8(px[..., :4])
    lay = px[..., [names.index(f"{layer}.{c}") for c in "RGBA"]]
    lay_rgb = srgb8(lay[..., :4] + (1 - lay[..., 3:4]) * np.concatenate([checker(h, w) ** 2.2, np.ones((h, w, 1))], -1))
    man = {}
    for a in spec.extra_attribs:
        if a.name.endswith("/name") and a.value == "CryptoSkeleton":
            man = json.loads(spec.getattribute(a.name.replace("/name", "/manifest")))
    # the skeleton with the largest matte in view
    mattes = {}
    for name, hexid in man.items():
        want = np.uint32(int(hexid, 16)).view(np.float32)
        m = np.zeros((h, w))
        for r in range(4):
            for ci, cc in (("R", "G"), ("B", "A")):
                i, c = names.index(f"CryptoSkeleton{r:02d}.{ci}"), names.index(f"CryptoSkeleton{r:02d}.{cc}")
                m += np.where(px[..., i] == want, px[..., c], 0.0)
        mattes[name] = m
    pick = [k for k in mattes if "bamboo" in k] or list(mattes)       # a bamboo stalk, the largest in view
    skel = max(pick, key=lambda k: mattes[k].sum())
    assert np.uint32(int(man[skel], 16)) == crypto_id(skel)
    matte = (np.clip(mattes[skel], 0, 1)[..., None] * 255).round().astype(np.uint8).repeat(3, -1)
    u, v = px[..., names.index("forward.u")], px[..., names.index("forward.v")]
    flow = flow_colours(u, v)
    gap = np.full((h, 6, 3), 255, np.uint8)
    strip = np.concatenate([beauty, gap, lay_rgb, gap, matte, gap, flow], axis=1)
    write_image(args.output, strip, unassociated=True)
    print(f"{args.output}: beauty | layer '{layer}' | skeleton '{skel}' matte | forward motion "
          f"(largest {float(np.hypot(u, v).max()):.2f} px/frame)")


if __name__ == "__main__":
    main()
