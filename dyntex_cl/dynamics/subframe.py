"""Modal coordinates between frames: the periodic motion at sub-frame times (true motion blur).

The dynamics record the modal coordinates ``q`` once per frame (:class:`~.motion.Motion`); a
shutter open over a fraction of a frame needs ``q`` at times between them. ``q(n + s)`` for an
integer frame ``n`` and an offset ``s`` in ``[-1/2, 1/2]`` is the cubic Lagrange interpolant of
``q`` at the four frames around the time (``floor(s) - 1 .. floor(s) + 2`` from ``n``), every frame
taken modulo the loop, so the motion between frames is as periodic as the frames are: the time
``F + s`` gives the bits of ``s``. The weights depend on ``s`` alone (never on ``n``, nor on the other
frames asked for), so chunked renders give the same bytes; ``s = 0`` gives the frame's own ``q``.

How exact: the interpolant's error is ``O(h^4 q'''')`` with ``h`` one frame; the oscillators are
slow against the frame rate (the demo's modes sway at 0.2 to 3 Hz at 24 to 30 fps), so it is a
small fraction of the sway; ``bench/bench_passes.py`` measures it against the band-limited
(trigonometric) interpolant of the whole loop on the demo and prints the figure.
"""

from __future__ import annotations

import numpy as np

from ..device.arrays import to_device


def lagrange_weights(s: float) -> tuple[int, np.ndarray]:
    """``(k0, w)``: ``q(n + s) = sum_j w[j] q(n + k0 + j)``, the cubic Lagrange weights (float64, sum 1)."""
    s = float(s)
    k = int(np.floor(s))
    t = s - k                                 # in [0, 1): between frames n + k and n + k + 1
    if t == 0.0:
        return k - 1, np.array([0.0, 1.0, 0.0, 0.0])
    nodes = np.array([-1.0, 0.0, 1.0, 2.0])
    w = np.ones(4)
    for j in range(4):
        for m in range(4):
            if m != j:
                w[j] *= (t - nodes[m]) / (nodes[j] - nodes[m])
    return k - 1, w


def modal_at(motion, frames, offset: float):
    """Modal coordinates of absolute ``frames`` at ``frame + offset``, on the device.

    Returns a ``(len(frames), S, R)`` float32 device array (``pose.Poser.pose`` reads it with
    rows ``0 .. n-1``).
    """
    frames = np.asarray(frames, np.int64).ravel()
    k0, w = lagrange_weights(offset)
    F = motion.loop_frames
    nodes = np.mod(frames[:, None] + (k0 + np.arange(4))[None, :], F)      # (n, 4)
    u, inv = np.unique(nodes.ravel(), return_inverse=True)
    rows = motion.modal_dev(u)
    q = (rows.get() if rows.size else np.zeros(rows.shape, np.float32)).astype(np.float64)
    q = q[inv.reshape(nodes.shape)]                                          # (n, 4, S, R)
    out = np.zeros(q.shape[:1] + q.shape[2:], np.float64)
    for j in range(4):                          # a fixed order of the sum: the same bits for any request
        if w[j] != 0.0:
            out += w[j] * q[:, j]
    return to_device(motion.rt, np.ascontiguousarray(out, np.float32), np.float32)


def shutter_offsets(shutter: float, samples: int) -> np.ndarray:
    """Times of ``samples`` sharp renders across a shutter ``shutter`` frames long centred on the frame:
    the centres of ``samples`` equal strata, ``shutter ((i + 1/2) / N - 1/2)`` frames from the frame's time."""
    n = int(samples)
    return float(shutter) * ((np.arange(n, dtype=np.float64) + 0.5) / n - 0.5)
