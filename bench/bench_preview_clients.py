"""dyntex preview under slow clients: how long the token holder waits for an answer.

Starts ``dyntex preview`` on a tiny scene (tests/conftest.py's), caches one JPEG frame, then for each
count of hostile clients (half silent, half sending a header line every 0.2 s, never a whole head;
127.0.0.1 only) asks ``GET /api/scene`` and ``GET /api/frame/0.jpg`` in a loop for ``--seconds``, and
prints the median and largest answer time beside the run without hostile clients (the baseline, in
the same process: the machine is shared and noisy).

    PYTHONPATH=$PWD python3 bench/bench_preview_clients.py [--clients 0,100,300] [--seconds 4]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

from conftest import write_tiny_scene  # noqa: E402
from preview_server import PreviewProcess  # noqa: E402


def _hostile(port: int, k: int, stop: threading.Event, socks: list) -> None:
    try:
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
    except OSError:
        return
    socks.append(s)
    try:
        if k % 2:
            s.sendall(b"GET /api/scene HTTP/1.1\r\n")
            while not stop.wait(0.2):
                s.sendall(b"X-Slow: 1\r\n")
        else:
            stop.wait(60)
    except OSError:
        pass


def measure(p: PreviewProcess, clients: int, seconds: float) -> list:
    stop, socks = threading.Event(), []
    threads = [threading.Thread(target=_hostile, args=(p.port, k, stop, socks), daemon=True) for k in range(clients)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 5
    while len(socks) < clients and time.monotonic() < deadline:
        time.sleep(0.02)
    took, failed = [], 0
    t_end = time.monotonic() + seconds
    try:
        while time.monotonic() < t_end:
            for path in ("/api/scene", "/api/frame/0.jpg?scale=0.5"):
                t0 = time.monotonic()
                if p.request("GET", path, timeout=30)[0] != 200:
                    failed += 1
                took.append(time.monotonic() - t0)
            time.sleep(0.05)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
        for s in socks:
            s.close()
    return took, failed, len(socks)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", default="0,100,300", help="counts of hostile clients, the first the baseline")
    ap.add_argument("--seconds", type=float, default=4.0)
    args = ap.parse_args()
    counts = [int(c) for c in args.clients.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        scene = write_tiny_scene(Path(tmp) / "scene")
        with PreviewProcess(scene) as p:
            p.request("GET", "/api/frame/0.jpg?scale=0.5")
            rows = [(n, *measure(p, n, args.seconds)) for n in counts]
    base = statistics.median(rows[0][1])
    print(f"dyntex preview, token holder's answers while hostile clients hold connections "
          f"(load average {os.getloadavg()[0]:.1f}, {os.cpu_count()} CPUs)\n")
    print("| hostile clients (connected) | requests | not 200 | median ms | max ms | median / baseline |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n, took, failed, connected in rows:
        med = statistics.median(took)
        print(f"| {n} ({connected}) | {len(took)} | {failed} | {med * 1e3:.1f} | {max(took) * 1e3:.1f} | "
              f"{med / base:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
