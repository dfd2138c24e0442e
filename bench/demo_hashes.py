"""Pixel hashes of demo frames: the proof that a behaviour-preserving change preserved behaviour.

User scenario: a refactor must render the same pixels, bit for bit. Run before and after and
diff the two outputs:

    python bench/demo_hashes.py > before.txt   # ... change ... then
    python bench/demo_hashes.py > after.txt && diff before.txt after.txt

Each line: demo size, frame, format, sha256 of the decoded pixels (OpenImageIO, native type), not of the
file bytes (headers may legitimately change).
"""
import hashlib, os, subprocess, sys, tempfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

FRAMES = "0-2,37,211"
# The reference (demo_hashes.pocl.txt) is PoCL's: pin it, whatever else is installed (the [cpu] extra's
# Intel runtime is the default where usable); DEMO_HASH_DEVICE names another device.
ENV = dict(os.environ, PYOPENCL_CTX=os.environ.get("DEMO_HASH_DEVICE", "Portable Computing Language"))


def decoded_sha(path: Path) -> str:
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise SystemExit(f"cannot open {path}: {oiio.geterror()}")
    px = inp.read_image(inp.spec().format)
    inp.close()
    return hashlib.sha256(np.ascontiguousarray(px).tobytes()).hexdigest()


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="dyntex-hash") as tmp:
        tmp = Path(tmp)
        for n in (120, 1000):
            scene_dir = tmp / f"demo{n}"
            subprocess.run([sys.executable, "-m", "dyntex_cl", "demo", str(scene_dir), "--skeletons", str(n)],
                           check=True, stdout=subprocess.DEVNULL)
            for ext in ("png", "exr"):
                out = tmp / f"out{n}" / f"f.####.{ext}"
                subprocess.run([sys.executable, "-m", "dyntex_cl", "render", str(scene_dir / "scene.toml"),
                                "-o", str(out), "--frames", FRAMES, "--quiet"], check=True, env=ENV)
                for f in sorted(out.parent.glob(f"*.{ext}")):
                    print(f"demo{n} {f.name} {decoded_sha(f)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
