"""Demo scene generation time against a same-run I/O floor (cv2.imwrite of the very PNGs it wrote).

User scenario: `dyntex demo DIR --skeletons N --size WxH` to make a benchmark or test scene.

    python bench/bench_demo.py
"""
import statistics, time, tempfile
from pathlib import Path
import cv2
from dyntex_cl.demo.painter import write_demo

def med(fn, n):
    fn()                                   # warm-up
    ts = []
    for _ in range(n):
        t = time.perf_counter(); fn(); ts.append(time.perf_counter() - t)
    return statistics.median(ts)

cases = [(120, (1280, 720)), (2000, (1280, 720)), (20000, (1280, 720)), (20000, (1920, 1080))]
print(f"{'case':<26} {'device':<22} {'write_demo s':>12} {'cv2 PNG floor s':>15} {'ratio':>6} {'layers':>6}")
for n, size in cases:
    d = Path(tempfile.mkdtemp(prefix="h3bench"))
    t_demo = med(lambda: write_demo(d, skeletons=n, size=size), 3)
    imgs = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in sorted(d.glob("*.png"))]
    o = Path(tempfile.mkdtemp(prefix="h3bench_cv"))
    t_io = med(lambda: [cv2.imwrite(str(o / f"{i}.png"), im) for i, im in enumerate(imgs)], 3)
    print(f"N={n} {size[0]}x{size[1]:<14} {'CPU NumPy (2 cores)':<22} {t_demo:12.2f} {t_io:15.2f} {t_demo / t_io:6.1f} {len(imgs) - 1:6d}")
