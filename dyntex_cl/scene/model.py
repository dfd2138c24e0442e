"""The scene model (CONTRACT.md, "Scene file"): frozen dataclasses and the numeric ranges they obey.

:mod:`dyntex_cl.scene.parse` makes these from a scene file; every later stage reads them. The ranges
are those the physics and float32 can honour (docs/LIMITS.md, "Ranges and budgets").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

MAX_MODES = 4          # cantilever modes tabulated in METHOD.md section 2
MAX_SIZE_PX = 16384    # output frames larger than this are refused
# Numeric ranges that the physics and float32 can honour (docs/LIMITS.md, "Ranges and budgets").
# Coordinates: float32 keeps 1/16 px at 1e6 px, finer than the rasterizer's fixed point needs.
MAX_COORD_PX = 1.0e6
MAX_FPS = 1000.0
# The integrator indexes its steps (loop frames x up to 16 substeps) with 32-bit integers.
MAX_LOOP_FRAMES = (2**31 - 1) // 16
MIN_FREQ_HZ = 1.0e-3           # one sway in 17 minutes; slower is a still image
MIN_DAMPING_S, MAX_DAMPING_S = 1.0e-3, 1.0e4
# Damping ratio of mode 1, 1 / (2 pi f tau): above this a stem creeps so slowly back that its
# decay over a loop vanishes in float32 and the periodic state is undefined (plants: 0.01 to 0.3).
MAX_DAMPING_RATIO = 10.0
MAX_BASE_EXCITATION = 100.0
MAX_SPEED_PX_S = 1.0e7         # wind and gust figures: a pixel per 1000 s to a frame per 0.1 us
MIN_SPEED_PX_S = 1.0e-3
MAX_TURBULENCE = 10.0
MAX_STRENGTH = 1.0e3
MAX_DIRECTION_DEG = 1.0e6
MAX_BACKGROUND = 65504.0       # the largest half float: EXR frames are half by default


@dataclass(frozen=True)
class Range:
    """The values a key takes: from ``lo`` to ``hi`` (None: no bound there), both included unless
    ``lo_open``/``hi_open``; ``unit`` as messages name it."""

    lo: float | None
    hi: float | None
    unit: str = ""
    lo_open: bool = False
    hi_open: bool = False

    def holds(self, values, hi=None) -> bool:
        """Every value finite and within the range (``hi`` for a bound of the scene, e.g. fps / 2);
        NaN fails every comparison."""
        import numpy as np

        a = np.asarray(values, np.float64)
        top = self.hi if hi is None else hi
        ok = np.isfinite(a)
        if self.lo is not None:
            ok &= (a > self.lo) if self.lo_open else (a >= self.lo)
        if top is not None:
            ok &= (a < top) if self.hi_open else (a <= top)
        return bool(np.all(ok))


#: The one table of the scene's value ranges (docs/LIMITS.md, "Ranges", checked against it by
#: tests/test_scene_validation.py): the parser, the [rig] keys, a skeleton file's rows and the store's
#: validation of a prepared rig read it. ``skeletons.frequency`` is also below half the scene's fps.
RANGES = {
    "scene.width": Range(1, MAX_SIZE_PX, "px"),
    "scene.height": Range(1, MAX_SIZE_PX, "px"),
    "scene.fps": Range(0.0, MAX_FPS, "frames per second", lo_open=True),
    "scene.period": Range(0.0, None, "s", lo_open=True),
    "scene.background": Range(0.0, MAX_BACKGROUND),
    "wind.speed": Range(MIN_SPEED_PX_S, MAX_SPEED_PX_S, "px/s"),
    "wind.direction": Range(-MAX_DIRECTION_DEG, MAX_DIRECTION_DEG, "degrees"),
    "wind.turbulence": Range(0.0, MAX_TURBULENCE),
    "wind.gust_size": Range(MIN_SPEED_PX_S, MAX_SPEED_PX_S, "px"),
    "wind.strength": Range(0.0, MAX_STRENGTH),
    "skeletons.points": Range(-MAX_COORD_PX, MAX_COORD_PX, "px"),
    "skeletons.frequency": Range(MIN_FREQ_HZ, None, "Hz", hi_open=True),
    "skeletons.amplitude": Range(0.0, MAX_COORD_PX, "px"),
    "skeletons.damping_time": Range(MIN_DAMPING_S, MAX_DAMPING_S, "s"),
    "skeletons.lean": Range(-MAX_COORD_PX, MAX_COORD_PX, "px"),
    "skeletons.modes": Range(1, MAX_MODES),
    "skeletons.base_excitation": Range(0.0, MAX_BASE_EXCITATION),
    "rig.frequency": Range(1e-3, 1e3, "Hz"),
    "rig.amplitude": Range(0.0, MAX_COORD_PX, "px"),
    "rig.damping_time": Range(MIN_DAMPING_S, MAX_DAMPING_S, "s"),
    "rig.lean": Range(-MAX_COORD_PX, MAX_COORD_PX, "px"),
    "rig.base_excitation": Range(0.0, MAX_BASE_EXCITATION),
    "rig.reference_length": Range(1e-3, MAX_COORD_PX, "px"),
    "rig.length_exponent": Range(0.0, 4.0),
    "rig.min_length": Range(0.0, MAX_COORD_PX, "px"),
    "rig.simplify": Range(1e-3, MAX_COORD_PX, "px"),
}


def default_layer_name(index: int) -> str:
    """The name of ``layers[index]`` when its table has no ``name``."""
    return f"layer{index}"


def default_skeleton_name(layer_name: str, index: int) -> str:
    """The name of skeleton ``index`` of the layer ``layer_name`` when it has none: a table without
    ``name``, a found ("auto") skeleton, a skeleton file's row without a name column."""
    return f"{layer_name}-{index}"


def limits(name: str) -> dict:
    """``lo``, ``hi`` and ``unit`` of :data:`RANGES` ``[name]``, as the parser's number checks take them."""
    r = RANGES[name]
    return {"lo": r.lo, "hi": r.hi, "unit": r.unit}


@dataclass(frozen=True)
class Wind:
    speed_px_s: float = 400.0      # convection speed U_c of the gusts
    direction_deg: float = 0.0     # 0 = towards +x, 90 = towards +y (image rows grow downwards)
    turbulence: float = 0.35       # intensity I = std / mean of the wind speed
    gust_size_px: float = 300.0    # correlation length of the gusts
    strength: float = 1.0          # scales every skeleton's sway and lean


@dataclass(frozen=True)
class Skeleton:
    name: str
    points: tuple            # ((x, y), ...) root first, in layer pixels
    freq_hz: float
    amplitude_px: float
    damping_time_s: float
    lean_px: float
    modes: int
    parent: str              # "" for none
    base_excitation: float   # gain on the parent's root acceleration (0 = none, 1 = physical)
    layer_index: int
    key: str                 # key path in the scene file, for messages


@dataclass(frozen=True)
class Layer:
    name: str
    image: Path              # resolved absolute path
    subimage: str | None     # the part after '#', an index or a layer name
    offset: tuple            # (x, y) of the image's top-left pixel in the output frame
    skeletons: tuple
    width: int               # image size, read from its header
    height: int
    key: str
    canvas_offset: tuple = (0.0, 0.0)   # position on its layered file's canvas (SVG rigs are drawn there)
    skeleton_file: Path | None = None   # the .npz its skeletons are read from, if any (an input of the scene)
    rig_file: Path | None = None        # the SVG rig its skeletons are read from, if any (an input of the scene)


@dataclass(frozen=True)
class Scene:
    path: Path
    width: int
    height: int
    fps: float
    period_s: float
    background: object       # (r, g, b, a) linear premultiplied, or a Path
    seed: int
    wind: Wind
    layers: tuple
    skeletons: tuple = field(default=())   # all skeletons in scene order

    @property
    def loop_frames(self) -> int:
        """F = round(period * fps): the number of frames of one loop."""
        return int(round(self.period_s * self.fps))

    def skeleton_index(self) -> dict:
        return {s.name: i for i, s in enumerate(self.skeletons)}


def depth_order(scene: Scene) -> list:
    """Skeleton indices grouped by depth in the parent tree: roots first (parents before children)."""
    idx = scene.skeleton_index()
    depth = []
    for s in scene.skeletons:
        d, cur = 0, s
        while cur.parent:
            cur = scene.skeletons[idx[cur.parent]]
            d += 1
        depth.append(d)
    levels = [[] for _ in range(max(depth, default=-1) + 1)]
    for i, d in enumerate(depth):
        levels[d].append(i)
    return levels
