"""The scene file (CONTRACT.md, "Scene file"): TOML parsed into typed, immutable objects.

Every key is validated. A message names the file, the key path
(``layers[1].skeletons[0].frequency``), the bad value and what is expected;
unknown keys are errors with a did-you-mean. Image paths are resolved
relative to the scene file and their headers read before any work starts.

Examples
--------
>>> scene = load_scene("demo/scene.toml")          # doctest: +SKIP
>>> scene.loop_frames, len(scene.skeletons)        # doctest: +SKIP
(240, 120)
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import tomllib

from ..errors import InputError, did_you_mean
from .skeletonize import RIG_DEFAULTS as _RIG_DEFAULTS

MAX_MODES = 4          # cantilever modes tabulated in METHOD.md section 2
MAX_SIZE_PX = 16384    # output frames larger than this are refused
# Issue 9: numeric ranges that the physics and float32 can honour (README, "Scene file", "Ranges").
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
    canvas_offset: tuple = (0.0, 0.0)   # issue 6: position on its layered file's canvas (SVG rigs are drawn there)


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


# --------------------------------------------------------------------------
# validation helpers

class _Ctx:
    def __init__(self, path: Path):
        self.path = path

    def fail(self, key: str, msg: str):
        raise InputError(f"{self.path}: {key}: {msg}" if key else f"{self.path}: {msg}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(v) -> bool:
    """A finite float, or an int that fits one: tomllib's integers have no size limit,
    and ``math.isfinite`` raises OverflowError on an int past the float range."""
    if isinstance(v, int):
        return abs(v) <= sys.float_info.max      # int-float comparison is exact, never overflows
    return math.isfinite(v)


def _fmt(v) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _check_keys(ctx: _Ctx, table: dict, key: str, allowed: dict):
    for k in table:
        if k not in allowed:
            where = f"{key}.{k}" if key else k
            ctx.fail(where, f"unknown key{did_you_mean(k, allowed)}; expected one of: {', '.join(allowed)}")


def _number(ctx, table, key, name, default=None, *, positive=False, nonneg=False, below=None, integer=False,
            lo=None, hi=None, unit=""):
    where = f"{key}.{name}"
    if name not in table:
        if default is None:
            ctx.fail(where, "missing; this key is required")
        return default
    v = table[name]
    if integer:
        if not isinstance(v, int) or isinstance(v, bool):
            ctx.fail(where, f"got {_fmt(v)}; expected an integer")
    elif not _is_number(v):
        ctx.fail(where, f"got {_fmt(v)}; expected a number")
    if not _finite(v):
        ctx.fail(where, f"got {_fmt(v)}; expected a finite number")
    if positive and not v > 0:
        ctx.fail(where, f"got {_fmt(v)}; expected a number > 0")
    if nonneg and not v >= 0:
        ctx.fail(where, f"got {_fmt(v)}; expected a number >= 0")
    if below is not None and not v < below[0]:
        ctx.fail(where, f"got {_fmt(v)}; expected a number < {below[0]:g} ({below[1]})")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        ctx.fail(where, f"got {_fmt(v)}; expected {_range_text(lo, hi, unit)}")
    return v


def _range_text(lo, hi, unit="") -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"a number from {lo:g} to {hi:g}{u}"
    if lo is not None:
        return f"a number >= {lo:g}{u}"
    return f"a number <= {hi:g}{u}"


def _string(ctx, table, key, name, default=None, *, nonempty=False):
    where = f"{key}.{name}"
    if name not in table:
        if default is None:
            ctx.fail(where, "missing; this key is required")
        return default
    v = table[name]
    if not isinstance(v, str):
        ctx.fail(where, f"got {_fmt(v)}; expected a string")
    if nonempty and not v.strip():
        ctx.fail(where, "is empty; expected a non-empty string")
    return v


def _point(ctx, v, where):
    if not isinstance(v, list) or len(v) != 2 or not all(_is_number(c) for c in v):
        ctx.fail(where, f"got {_fmt(v)}; expected a point [x, y] of two numbers")
    if not all(_finite(c) for c in v):
        ctx.fail(where, f"got {_fmt(v)}; expected finite coordinates")
    if not all(abs(c) <= MAX_COORD_PX for c in v):
        ctx.fail(where, f"got {_fmt(v)}; expected coordinates within +-{MAX_COORD_PX:g} px")
    return (float(v[0]), float(v[1]))


def _table(ctx, doc, name, key=None):
    v = doc.get(name, {})
    if not isinstance(v, dict):
        ctx.fail(key or name, f"got {_fmt(v)}; expected a table [{name}]")
    return v


def resolve_ref(ctx: _Ctx, where: str, base: Path, ref: str) -> Path:
    """``base / ref`` made absolute; a path that cannot be resolved (a NUL, a symlink loop, too long) is
    an input error naming ``where``."""
    from ..io.images import check_input_file, short_path

    if "\0" in ref or len(os.fsencode(ref)) > 4095:
        try:
            check_input_file(ref)
        except InputError as exc:
            ctx.fail(where, str(exc))
    try:
        return (base / ref).resolve()
    except (OSError, RuntimeError, ValueError):     # RuntimeError: a symlink loop (Python 3.11)
        try:
            check_input_file(base / ref)
        except InputError as exc:
            ctx.fail(where, str(exc))
        ctx.fail(where, f"got {short_path(ref)!r}; cannot resolve the path")


def split_image_ref(ref: str):
    """``"art.psd#2"`` -> ``("art.psd", "2")``; ``"a.png"`` -> ``("a.png", None)``."""
    if "#" in ref:
        base, sub = ref.rsplit("#", 1)
        return base, sub
    return ref, None


def probe_image(ctx: _Ctx, where: str, path: Path, subimage: str | None):
    """Open the image header (no pixels); return (width, height, channels)."""
    from ..io.images import probe

    try:
        return probe(path, subimage)
    except InputError as exc:
        ctx.fail(where, str(exc))


# --------------------------------------------------------------------------

_SCENE_KEYS = {"width": 0, "height": 0, "fps": 0, "period": 0, "background": 0, "seed": 0}
_WIND_KEYS = {"speed": 0, "direction": 0, "turbulence": 0, "gust_size": 0, "strength": 0}
_LAYER_KEYS = {"name": 0, "image": 0, "offset": 0, "skeletons": 0}
_SKEL_KEYS = {"name": 0, "points": 0, "frequency": 0, "amplitude": 0, "damping_time": 0, "lean": 0,
              "modes": 0, "parent": 0, "base_excitation": 0}
_TOP_KEYS = {"scene": 0, "wind": 0, "layers": 0, "rig": 0}
# Issue 6: a layer table also takes the keys that say how its skeletons are made ("auto" or an SVG rig).
_LAYER_KEYS.update({k: 0 for k in _RIG_DEFAULTS})


def parse_scene(text: str, path: Path, *, check_images: bool = True) -> Scene:
    """Parse and validate scene TOML ``text`` that lives at ``path``."""
    path = Path(path)
    ctx = _Ctx(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        ctx.fail("", f"TOML syntax error: {exc}")
    except RecursionError:
        # tomllib parses nested arrays and inline tables recursively
        ctx.fail("", "TOML syntax error: arrays or inline tables nested too deeply")
    except ValueError as exc:
        # tomllib lets int() raise a plain ValueError for integers of more than 4300 digits
        ctx.fail("", f"TOML value error: {exc}")
    _check_keys(ctx, doc, "", _TOP_KEYS)
    # Issue 6: `layers = "art.ora"` takes every visible layer of a layered file; [rig] says how
    # skeletons are made for layers without their own (README, "Layered files and found skeletons").
    from ..io import layered as artwork
    from . import skeletonize

    rig_doc = _table(ctx, doc, "rig")
    skeletonize.check_rig_table(ctx.fail, rig_doc)
    rig = skeletonize.rig_defaults(ctx.fail, rig_doc, "rig")
    layered = artwork.layer_tables(ctx.fail, doc["layers"], path) if isinstance(doc.get("layers"), str) else None

    sc = _table(ctx, doc, "scene")
    if "scene" not in doc:
        ctx.fail("scene", "missing; the table [scene] with width, height, fps and period is required")
    _check_keys(ctx, sc, "scene", _SCENE_KEYS)
    width = _number(ctx, sc, "scene", "width", layered.canvas[0] if layered else None, integer=True, positive=True)
    height = _number(ctx, sc, "scene", "height", layered.canvas[1] if layered else None, integer=True, positive=True)
    for name, v in (("width", width), ("height", height)):
        if v > MAX_SIZE_PX:
            ctx.fail(f"scene.{name}", f"got {v}; expected at most {MAX_SIZE_PX} pixels")
    fps = float(_number(ctx, sc, "scene", "fps", positive=True, hi=MAX_FPS, unit="frames per second"))
    period = float(_number(ctx, sc, "scene", "period", positive=True))
    if not math.isfinite(period * fps):
        ctx.fail("scene.period", f"got {period:g} s at {fps:g} fps, which is more frames than can be counted; "
                 "expected a finite period * fps")
    if round(period * fps) < 1:
        ctx.fail("scene.period", f"got {period:g} s at {fps:g} fps, which is less than one frame; "
                 "expected period * fps >= 1")
    if round(period * fps) > MAX_LOOP_FRAMES:
        ctx.fail("scene.period", f"got {period:g} s at {fps:g} fps = {round(period * fps):,} loop frames; expected "
                 f"at most {MAX_LOOP_FRAMES:,} (the integrator counts its steps with 32-bit integers)")
    seed = _number(ctx, sc, "scene", "seed", 1, integer=True)
    if not 0 <= seed < 2**63:
        ctx.fail("scene.seed", f"got {seed}; expected an integer from 0 to 2**63-1")

    background: object = (0.0, 0.0, 0.0, 0.0)
    if "background" in sc:
        bg = sc["background"]
        if isinstance(bg, str):
            base, sub = split_image_ref(bg)
            bpath = resolve_ref(ctx, "scene.background", path.parent, base)
            probe_image(ctx, "scene.background", bpath, sub) if check_images else None
            background = bpath if sub is None else Path(f"{bpath}#{sub}")
        elif isinstance(bg, list) and len(bg) in (3, 4) and all(_is_number(c) for c in bg):
            if not all(_finite(c) and 0 <= c <= MAX_BACKGROUND for c in bg):
                ctx.fail("scene.background", f"got {_fmt(bg)}; expected finite values >= 0 and <= {MAX_BACKGROUND:g} "
                         "(the largest half float, which EXR frames store)")
            if len(bg) == 4 and bg[3] > 1:
                ctx.fail("scene.background", f"got alpha {bg[3]:g}; expected alpha in [0, 1]")
            rgba = [float(c) for c in bg] + ([1.0] if len(bg) == 3 else [])
            # Given as straight linear RGBA; stored premultiplied like everything else.
            background = (rgba[0] * rgba[3], rgba[1] * rgba[3], rgba[2] * rgba[3], rgba[3])
        else:
            ctx.fail("scene.background", f"got {_fmt(bg)}; expected [r, g, b, a] linear values or an image path")

    wt = _table(ctx, doc, "wind")
    _check_keys(ctx, wt, "wind", _WIND_KEYS)
    wind = Wind(
        speed_px_s=float(_number(ctx, wt, "wind", "speed", 400.0, positive=True, lo=MIN_SPEED_PX_S,
                                 hi=MAX_SPEED_PX_S, unit="px/s")),
        direction_deg=float(_number(ctx, wt, "wind", "direction", 0.0, lo=-MAX_DIRECTION_DEG, hi=MAX_DIRECTION_DEG,
                                    unit="degrees")),
        turbulence=float(_number(ctx, wt, "wind", "turbulence", 0.35, nonneg=True, lo=0.0, hi=MAX_TURBULENCE)),
        gust_size_px=float(_number(ctx, wt, "wind", "gust_size", 300.0, positive=True, lo=MIN_SPEED_PX_S,
                                   hi=MAX_SPEED_PX_S, unit="px")),
        strength=float(_number(ctx, wt, "wind", "strength", 1.0, nonneg=True, lo=0.0, hi=MAX_STRENGTH)),
    )

    if "layers" not in doc:
        ctx.fail("layers", "missing; expected at least one [[layers]] table")
    layers_doc = skeletonize.layer_docs(ctx.fail, layered, doc["layers"], rig_doc)
    if not isinstance(layers_doc, list) or not layers_doc:
        ctx.fail("layers", f"got {_fmt(layers_doc)}; expected a non-empty array of [[layers]] tables")

    layers = []
    skeletons = []
    layer_names: dict = {}
    skel_names: dict = {}
    nyquist = fps / 2.0
    svg_users = skeletonize.svg_users_of(layers_doc if isinstance(layers_doc, list) else [], rig_doc, path)
    svg_cache: dict = {}
    for il, lt in enumerate(layers_doc):
        lkey = f"layers[{il}]"
        if not isinstance(lt, dict):
            ctx.fail(lkey, f"got {_fmt(lt)}; expected a table")
        _check_keys(ctx, lt, lkey, _LAYER_KEYS)
        lname = _string(ctx, lt, lkey, "name", f"layer{il}", nonempty=True)
        if lname in layer_names:
            ctx.fail(f"{lkey}.name", f"'{lname}' is already the name of {layer_names[lname]}; expected unique layer names")
        layer_names[lname] = lkey
        ref = _string(ctx, lt, lkey, "image", nonempty=True)
        base, sub = split_image_ref(ref)
        ipath = resolve_ref(ctx, f"{lkey}.image", path.parent, base)
        if check_images:
            w, h, _ = probe_image(ctx, f"{lkey}.image", ipath, sub)
        else:
            w = h = 0
        # a layer of a layered file ("art.psd#Bamboo") lies where it lies on the file's canvas
        canvas_off = artwork.canvas_offset(ctx.fail, f"{lkey}.image", ipath, sub)
        off = canvas_off
        if "offset" in lt:
            off = _point(ctx, lt["offset"], f"{lkey}.offset")
        sk_doc = skeletonize.layer_skeletons(ctx.fail, lkey, lt, rig_doc, rig, path, ipath, sub, lname, canvas_off,
                                             svg_users, fps, svg_cache)
        if not isinstance(sk_doc, list):
            ctx.fail(f"{lkey}.skeletons", f"got {_fmt(sk_doc)}; expected an array of [[layers.skeletons]] tables")
        layer_skels = []
        for js, st in enumerate(sk_doc):
            skey = f"{lkey}.skeletons[{js}]"
            if not isinstance(st, dict):
                ctx.fail(skey, f"got {_fmt(st)}; expected a table")
            _check_keys(ctx, st, skey, _SKEL_KEYS)
            sname = _string(ctx, st, skey, "name", f"{lname}-{js}", nonempty=True)
            if sname in skel_names:
                ctx.fail(f"{skey}.name", f"'{sname}' is already the name of {skel_names[sname]}; "
                         "expected unique skeleton names")
            skel_names[sname] = skey
            if "points" not in st:
                ctx.fail(f"{skey}.points", "missing; expected [[x, y], ...] with at least two distinct points, root first")
            pts_doc = st["points"]
            if not isinstance(pts_doc, list) or len(pts_doc) < 2:
                ctx.fail(f"{skey}.points", f"got {_fmt(pts_doc)}; expected [[x, y], ...] with at least two points")
            pts = [_point(ctx, p, f"{skey}.points[{k}]") for k, p in enumerate(pts_doc)]
            for k in range(1, len(pts)):
                if pts[k] == pts[k - 1]:
                    ctx.fail(f"{skey}.points[{k}]", f"repeats the point before it {list(pts[k])}; "
                             "expected consecutive points to be distinct")
            freq = float(_number(ctx, st, skey, "frequency", positive=True, lo=MIN_FREQ_HZ, unit="Hz",
                                 below=(nyquist, f"half the frame rate {fps:g} fps; faster motion cannot be shown")))
            amp = float(_number(ctx, st, skey, "amplitude", 10.0, nonneg=True, lo=0.0, hi=MAX_COORD_PX, unit="px"))
            tau = float(_number(ctx, st, skey, "damping_time", 1.0, positive=True, lo=MIN_DAMPING_S,
                                hi=MAX_DAMPING_S, unit="s"))
            zeta = 1.0 / (2.0 * math.pi * freq * tau)
            if zeta > MAX_DAMPING_RATIO:
                ctx.fail(f"{skey}.damping_time", f"got {tau:g} s at frequency {freq:g} Hz, a damping ratio "
                         f"1 / (2 pi f tau) = {zeta:.3g}; expected at most {MAX_DAMPING_RATIO:g} (damping_time >= "
                         f"{1.0 / (2.0 * math.pi * freq * MAX_DAMPING_RATIO):.3g} s): a stem damped harder "
                         "creeps too slowly for its motion over a loop to be computed")
            lean = float(_number(ctx, st, skey, "lean", 0.0, lo=-MAX_COORD_PX, hi=MAX_COORD_PX, unit="px"))
            modes = _number(ctx, st, skey, "modes", 3, integer=True)
            if not 1 <= modes <= MAX_MODES:
                ctx.fail(f"{skey}.modes", f"got {modes}; expected an integer from 1 to {MAX_MODES}")
            parent = _string(ctx, st, skey, "parent", "")
            bex = float(_number(ctx, st, skey, "base_excitation", 1.0, nonneg=True, lo=0.0, hi=MAX_BASE_EXCITATION))
            sk = Skeleton(name=sname, points=tuple(pts), freq_hz=freq, amplitude_px=amp, damping_time_s=tau,
                          lean_px=lean, modes=int(modes), parent=parent, base_excitation=bex,
                          layer_index=il, key=skey)
            layer_skels.append(sk)
            skeletons.append(sk)
        layers.append(Layer(name=lname, image=ipath, subimage=sub, offset=off, skeletons=tuple(layer_skels),
                            width=int(w), height=int(h), key=lkey, canvas_offset=canvas_off))

    # Parents exist, are not the skeleton itself, and form no cycle.
    by_name = {s.name: s for s in skeletons}
    for s in skeletons:
        if s.parent:
            if s.parent not in by_name:
                ctx.fail(f"{s.key}.parent", f"'{s.parent}' is not a skeleton of this scene"
                         f"{did_you_mean(s.parent, by_name)}")
            if s.parent == s.name:
                ctx.fail(f"{s.key}.parent", f"'{s.parent}' is the skeleton itself; expected another skeleton")
    for s in skeletons:
        seen = [s.name]
        cur = s
        while cur.parent:
            cur = by_name[cur.parent]
            if cur.name in seen:
                chain = " -> ".join(seen + [cur.name])
                ctx.fail(f"{s.key}.parent", f"parents form a cycle: {chain}; expected a tree")
            seen.append(cur.name)

    return Scene(path=path, width=int(width), height=int(height), fps=fps, period_s=period,
                 background=background, seed=int(seed), wind=wind, layers=tuple(layers),
                 skeletons=tuple(skeletons))


def load_scene(path, *, check_images: bool = True) -> Scene:
    """Read and validate the scene file at ``path``; raise :class:`InputError` if it is bad."""
    from ..io.images import check_input_file, short_path

    path = Path(path)
    try:
        if path.is_dir() and (path / "scene.toml").is_file():
            path = path / "scene.toml"
        if path.is_dir():
            raise InputError(f"{short_path(path)}: is a folder without a scene.toml; expected a scene file")
    except (OSError, ValueError):
        pass                                       # a NUL or an over-long path: check_input_file says which
    path = check_input_file(path, "scene file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{short_path(path)}: cannot read the scene file: {exc}") from exc
    return parse_scene(text, path.resolve(), check_images=check_images)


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
