"""``dyntex demo DIR``: paint the demo scene into a folder (never over an artist's files unasked)."""

from __future__ import annotations

import time
from pathlib import Path

from ..errors import InputError


def demo_command(args) -> int:
    from . import painter as demo

    n = args.skeletons if args.skeletons is not None else demo.DEMO_DEFAULT_SKELETONS
    out = Path(args.dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not args.force:
        # a demo over an artist's scene would replace its images without asking
        raise InputError(f"{out}: the folder is not empty; use --force to write the demo into it "
                         "(files of the same names are replaced)")
    t0 = time.perf_counter()
    scene = demo.write_demo(out, skeletons=n, size=args.size, seed=args.seed)
    print(f"wrote {scene} ({n} skeletons, {args.size[0]}x{args.size[1]}) in {time.perf_counter() - t0:.1f} s")
    return 0
