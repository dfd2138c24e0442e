"""The rig: every skeleton of a scene packed into flat arrays with offsets (METHOD.md section 8).

Stage order (docs/DESIGN.md): scene -> **rig** -> dynamics -> pose -> skin -> raster -> output.
The rig knows the scene and nothing after it.

Layout
------
``rest_points[offsets[s]:offsets[s+1]]`` is skeleton ``s``'s rest polyline in
*output-frame* pixels (layer points plus the layer offset), root first.
Per-skeleton arrays are indexed by ``s`` in scene order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import nearest_on_polyline
from .model import Scene, depth_order


@dataclass(frozen=True)
class Rig:
    names: tuple                 # (S,) skeleton names in scene order
    offsets: np.ndarray          # (S+1,) int64
    rest_points: np.ndarray      # (P, 2) float64, output-frame pixels
    layer: np.ndarray            # (S,) int32 layer index of each skeleton
    freq_hz: np.ndarray          # (S,) float64 first natural frequency
    amplitude_px: np.ndarray     # (S,) RMS tip sway
    damping_time_s: np.ndarray   # (S,)
    lean_px: np.ndarray          # (S,)
    modes: np.ndarray            # (S,) int32, 1..4
    base_excitation: np.ndarray  # (S,) gain on the parent's root acceleration
    parent: np.ndarray           # (S,) int32, -1 for a root skeleton
    attach_segment: np.ndarray   # (S,) int32 segment of the parent's rest polyline the root rides on
    attach_t: np.ndarray         # (S,) float64 position along that segment, 0..1
    levels: tuple                # tuple of int arrays: skeleton indices by depth, roots first
    length_px: np.ndarray        # (S,) arc length L of each rest polyline

    @property
    def count(self) -> int:
        return len(self.names)

    @property
    def point_count(self) -> int:
        return int(self.offsets[-1])

    @property
    def max_modes(self) -> int:
        return int(self.modes.max()) if self.count else 1

    def polyline(self, s: int) -> np.ndarray:
        return self.rest_points[self.offsets[s]:self.offsets[s + 1]]


def build_rig(scene: Scene) -> Rig:
    """Pack the skeletons of ``scene`` into a :class:`Rig`."""
    skels = scene.skeletons
    S = len(skels)
    counts = [len(s.points) for s in skels]
    offsets = np.zeros(S + 1, np.int64)
    offsets[1:] = np.cumsum(counts)
    pts = np.zeros((int(offsets[-1]), 2), np.float64)
    for i, s in enumerate(skels):
        off = scene.layers[s.layer_index].offset
        pts[offsets[i]:offsets[i + 1]] = np.asarray(s.points, np.float64) + np.asarray(off, np.float64)
    index = scene.skeleton_index()
    parent = np.array([index[s.parent] if s.parent else -1 for s in skels], np.int32)
    att_seg = np.zeros(S, np.int32)
    att_t = np.zeros(S, np.float64)
    for i in range(S):
        if parent[i] >= 0:
            pp = pts[offsets[parent[i]]:offsets[parent[i] + 1]]
            hit = nearest_on_polyline(pp, pts[offsets[i]])
            att_seg[i], att_t[i] = hit.segment, hit.t
    lengths = np.array([np.hypot(*np.diff(pts[offsets[i]:offsets[i + 1]], axis=0).T).sum() for i in range(S)])
    f = lambda attr, dt=np.float64: np.array([getattr(s, attr) for s in skels], dt)  # noqa: E731
    return Rig(
        names=tuple(s.name for s in skels), offsets=offsets, rest_points=pts,
        layer=f("layer_index", np.int32), freq_hz=f("freq_hz"), amplitude_px=f("amplitude_px"),
        damping_time_s=f("damping_time_s"), lean_px=f("lean_px"), modes=f("modes", np.int32),
        base_excitation=f("base_excitation"), parent=parent, attach_segment=att_seg, attach_t=att_t,
        levels=tuple(np.array(lv, np.int32) for lv in depth_order(scene)), length_px=lengths,
    )
