"""Physics read back from the motion cache, as an outside checker would, and the cost of a late frame.

User scenario: someone checks that a stem given frequency f, amplitude A, damping time tau and lean L
shows them in `dyntex simulate`'s output, and that frame 17,000 of a 10-minute loop costs what frame 17
costs (median of 20 single-frame requests each, same process).

    python bench/physics_check.py
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SCENE = """
[scene]
width = 400
height = 600
fps = 30
period = {period}
seed = 7
[wind]
speed = 400.0
direction = 0.0
turbulence = 0.35
gust_size = 300.0
[[layers]]
name = "stems"
image = "stem.png"
[[layers.skeletons]]
name = "a"
points = [[200, 580], [200, 400], [200, 250], [200, 100]]
frequency = 1.0
amplitude = 10.0
damping_time = 2.0
lean = 5.0
modes = 3
[[layers.skeletons]]
name = "c"
points = [[300, 580], [300, 400], [300, 250], [300, 100]]
frequency = 1.0
amplitude = 10.0
damping_time = 2.0
modes = 3
"""


def write_scene(folder: Path, period: float) -> Path:
    from dyntex_cl.io.writer import write_image

    img = np.zeros((600, 400, 4), np.uint8)
    img[100:580, 195:205] = (100, 180, 60, 255)
    img[100:580, 295:305] = (100, 180, 60, 255)
    write_image(folder / "stem.png", img, unassociated=True)
    (folder / "scene.toml").write_text(SCENE.format(period=period))
    return folder / "scene.toml"


def main():
    from dyntex_cl.dynamics.motion import Motion
    from dyntex_cl.pose.pose import Poser
    from dyntex_cl.scene.rig import build_rig
    from dyntex_cl.device.runtime import Runtime
    from dyntex_cl.scene.parse import load_scene

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = write_scene(tmp, 60.0)
        subprocess.run([sys.executable, "-m", "dyntex_cl", "simulate", str(scene), "-o", str(tmp / "m.npz"),
                        "--quiet"], check=True)
        z = np.load(tmp / "m.npz")
        off, pts, rest, fps = z["skeleton_offsets"], z["points"].astype(np.float64), z["rest_points"], float(z["fps"])
        tip = [pts[:, off[i + 1] - 1] for i in range(2)]
        d = tip[0] - tip[0].mean(0)
        rms = np.sqrt((d ** 2).sum(1).mean())
        power = np.abs(np.fft.rfft(d[:, 0])) ** 2
        freq = np.fft.rfftfreq(len(d), 1 / fps)
        smooth = np.convolve(power, np.ones(15) / 15, "same")
        peak = freq[np.argmax(smooth[5:]) + 5]
        lean = (tip[0].mean(0) - rest[off[1] - 1])[0]
        xa, xc = (t[:, 0] - t[:, 0].mean() for t in tip)
        cc = np.fft.irfft(np.fft.rfft(xc) * np.conj(np.fft.rfft(xa)), len(xa))
        lag = int(np.argmax(cc))
        lag = lag if lag < len(xa) // 2 else lag - len(xa)
        print(f"device: {Runtime.get().description}")
        print(f"{'quantity':34s} {'asked':>8s} {'measured':>9s}")
        print(f"{'RMS posed tip sway (px)':34s} {10.0:8.3f} {rms:9.3f}")
        print(f"{'mean tip along the wind (px)':34s} {5.0:8.3f} {lean:9.3f}")
        print(f"{'spectral peak of the sway (Hz)':34s} {1.0:8.3f} {peak:9.3f}")
        print(f"{'gust delay, stems 100 px apart (s)':34s} {100 / 400:8.3f} {lag / fps:9.3f}  (1 frame = {1 / fps:.3f} s)")

        scene = load_scene(write_scene(tmp, 600.0))
        rt = Runtime.get()
        rig = build_rig(scene)
        motion = Motion.from_scene(rt, scene, rig)
        poser = Poser(rt, rig, motion.r_max)

        def cost(frame):
            poser.points(motion, np.array([frame]))           # warm-up
            ts = []
            for _ in range(20):
                t0 = time.perf_counter()
                poser.points(motion, np.array([frame]))
                ts.append(time.perf_counter() - t0)
            return statistics.median(ts)

        early, late = cost(17), cost(17000)
        print(f"10-minute loop: frame 17 {early * 1e3:.2f} ms, frame 17000 {late * 1e3:.2f} ms, "
              f"ratio {late / early:.2f}")


if __name__ == "__main__":
    main()
