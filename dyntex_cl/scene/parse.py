"""The scene file (CONTRACT.md, "Scene file"): TOML parsed into the typed, immutable scene model.

Every key is validated. A message names the file, the key path
(``layers[1].skeletons[0].frequency``), the bad value and what is expected;
unknown keys are errors with a did-you-mean. Image paths are resolved
relative to the scene file and their headers read before any work starts.

Parsing is three steps: :func:`parse_document` decodes the TOML (rtoml; tomllib
words what rtoml refuses) and validates the file's tables into a
:class:`~dyntex_cl.scene.sources.SceneDraft` (no paint or SVG is read);
:func:`~dyntex_cl.scene.sources.resolve_rig_sources` turns skeleton sources
(``"auto"``, an SVG rig) into skeleton tables, and reads skeleton files
(``"blades.npz"``) into columns; :func:`build_scene` validates every skeleton,
typed, found or in a file, by the same rules into the :class:`Scene`.

Examples
--------
>>> scene = load_scene("demo/scene.toml")          # doctest: +SKIP
>>> scene.loop_frames, len(scene.skeletons)        # doctest: +SKIP
(240, 120)
"""

from __future__ import annotations

import math
import os
import re
import sys
from pathlib import Path

import tomllib

import numpy as np

from ..errors import InputError, SceneError, did_you_mean
from ..io.images import check_input_file, short_path
from ..io.layered import canvas_offset, layer_tables, probe_layer
from .model import (MAX_BACKGROUND, MAX_BASE_EXCITATION, MAX_COORD_PX, MAX_DAMPING_RATIO, MAX_DAMPING_S,  # noqa: F401
                    MAX_DIRECTION_DEG, MAX_FPS, MAX_LOOP_FRAMES, MAX_MODES, MAX_SIZE_PX, MAX_SPEED_PX_S,
                    MAX_STRENGTH, MAX_TURBULENCE, MIN_DAMPING_S, MIN_FREQ_HZ, MIN_SPEED_PX_S, RANGES, Layer, Scene,
                    Skeleton, Wind, default_layer_name, default_skeleton_name, depth_order, limits)
from .skeleton_file import SkeletonColumns, bad_rows
from .skeletonize import RIG_DEFAULTS
from .sources import LayerDraft, SceneDraft, check_rig_table, layer_docs, resolve_rig_sources, rig_defaults

# --------------------------------------------------------------------------
# validation helpers

class SceneContext:
    """The scene file whose tables are validated: ``fail(key, message)`` raises its :class:`SceneError`."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, key: str, msg: str):
        raise SceneError(self.path, key, msg)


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


def _check_keys(ctx: SceneContext, table: dict, key: str, allowed: dict):
    for k in table:
        if k not in allowed:
            where = f"{key}.{k}" if key else k
            ctx.fail(where, f"unknown key{did_you_mean(k, allowed)}; expected one of: {', '.join(allowed)}")


_DEFAULT = object()     # a key left out that has a default


def _given(ctx, table, key, name, default):
    """(key path, value) of ``table[name]``: ``_DEFAULT`` when left out with a default, an error without."""
    where = f"{key}.{name}"
    if name not in table:
        if default is None:
            ctx.fail(where, "missing; this key is required")
        return where, _DEFAULT
    return where, table[name]


def _number(ctx, table, key, name, default=None, *, positive=False, nonneg=False, below=None, integer=False,
            lo=None, hi=None, unit=""):
    where, v = _given(ctx, table, key, name, default)
    if v is _DEFAULT:
        return default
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
    where, v = _given(ctx, table, key, name, default)
    if v is _DEFAULT:
        return default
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


_COORD_TYPES = (int, float)      # exact types: a bool is an int to isinstance, not here


def _valid_points(pts_doc):
    """``pts_doc`` as float pairs when every point passes :func:`_point`, else None.

    One tight loop for the common case of a big scene's many valid points: the same test (two
    numbers, finite, within +-MAX_COORD_PX; a bound comparison is False for NaN and infinity), so
    None exactly when :func:`_point` would fail on some point, and then it words the error.
    """
    lim = MAX_COORD_PX
    out = []
    for p in pts_doc:
        if type(p) is not list or len(p) != 2:
            return None
        x, y = p
        if type(x) not in _COORD_TYPES or type(y) not in _COORD_TYPES or not (-lim <= x <= lim and -lim <= y <= lim):
            return None
        out.append((float(x), float(y)))
    return out


def _table(ctx, doc, name, key=None):
    v = doc.get(name, {})
    if not isinstance(v, dict):
        ctx.fail(key or name, f"got {_fmt(v)}; expected a table [{name}]")
    return v


def resolve_ref(ctx: SceneContext, where: str, base: Path, ref: str) -> Path:
    """``base / ref`` made absolute; a path that cannot be resolved (a NUL, a symlink loop, too long) is
    an input error naming ``where``."""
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


def probe_image(ctx: SceneContext, where: str, path: Path, subimage: str | None):
    """Open the image header (no pixels); return (width, height, channels)."""
    try:
        return probe_layer(path, subimage)
    except InputError as exc:
        ctx.fail(where, str(exc))


# --------------------------------------------------------------------------
# the tables, one step each

_SCENE_KEYS = {"width": 0, "height": 0, "fps": 0, "period": 0, "background": 0, "seed": 0}
_WIND_KEYS = {"speed": 0, "direction": 0, "turbulence": 0, "gust_size": 0, "strength": 0}
_LAYER_KEYS = {"name": 0, "image": 0, "offset": 0, "skeletons": 0}
_SKEL_KEYS = {"name": 0, "points": 0, "frequency": 0, "amplitude": 0, "damping_time": 0, "lean": 0,
              "modes": 0, "parent": 0, "base_excitation": 0}
_TOP_KEYS = {"scene": 0, "wind": 0, "layers": 0, "rig": 0}
# A layer table also takes the keys that say how its skeletons are made ("auto" or an SVG rig).
_LAYER_KEYS.update({k: 0 for k in RIG_DEFAULTS})


# Offset date-times (whose tzinfo classes differ between the parsers) hold a time of day; one anywhere
# in the text (in a string too: a false alarm only costs speed) sends the text to tomllib.
_DATETIME = re.compile(r":\d\d:")     # a time of day (hh:mm:ss): a literal first, so a quick scan


def _decode(ctx: SceneContext, text: str) -> dict:
    """The TOML document; a syntax error names the file.

    rtoml (Rust) parses first: a big scene's tables in a fraction of tomllib's time, the same
    values in the same order. Whatever it refuses (a syntax error, an integer past 64 bits or
    Python's digit limit, nesting past its depth 100) goes to tomllib, whose verdict and message
    (with the line number) are the contract; so do dates and times, whose tzinfo classes differ.
    """
    if not _DATETIME.search(text):
        import rtoml

        try:
            return rtoml.loads(text)
        except (rtoml.TomlParsingError, ValueError):
            pass                                   # tomllib below decides, and words the error
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        ctx.fail("", f"TOML syntax error: {exc}")
    except RecursionError:
        # tomllib parses nested arrays and inline tables recursively
        ctx.fail("", "TOML syntax error: arrays or inline tables nested too deeply")
    except ValueError as exc:
        # tomllib lets int() raise a plain ValueError for integers of more than 4300 digits
        ctx.fail("", f"TOML value error: {exc}")


def _scene_table(ctx: SceneContext, doc: dict, layered) -> tuple:
    """``[scene]``: (width, height, fps, period_s, seed); a layered file's canvas is the default size."""
    sc = _table(ctx, doc, "scene")
    if "scene" not in doc:
        ctx.fail("scene", "missing; the table [scene] with width, height, fps and period is required")
    _check_keys(ctx, sc, "scene", _SCENE_KEYS)
    width = _number(ctx, sc, "scene", "width", layered.canvas[0] if layered else None, integer=True, positive=True)
    height = _number(ctx, sc, "scene", "height", layered.canvas[1] if layered else None, integer=True, positive=True)
    for name, v in (("width", width), ("height", height)):
        if v > RANGES[f"scene.{name}"].hi:
            ctx.fail(f"scene.{name}", f"got {v}; expected at most {RANGES[f'scene.{name}'].hi} pixels")
    fps = float(_number(ctx, sc, "scene", "fps", positive=True, **limits("scene.fps")))
    period = float(_number(ctx, sc, "scene", "period", positive=True, **limits("scene.period")))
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
    return int(width), int(height), fps, period, int(seed)


def _background(ctx: SceneContext, sc: dict, path: Path, check_images: bool):
    """``scene.background``: (r, g, b, a) linear premultiplied, or the Path of an image."""
    if "background" not in sc:
        return (0.0, 0.0, 0.0, 0.0)
    bg = sc["background"]
    if isinstance(bg, str):
        base, sub = split_image_ref(bg)
        bpath = resolve_ref(ctx, "scene.background", path.parent, base)
        if check_images:
            probe_image(ctx, "scene.background", bpath, sub)
        return bpath if sub is None else Path(f"{bpath}#{sub}")
    if not (isinstance(bg, list) and len(bg) in (3, 4) and all(_is_number(c) for c in bg)):
        ctx.fail("scene.background", f"got {_fmt(bg)}; expected [r, g, b, a] linear values or an image path")
    if not all(_finite(c) and 0 <= c <= MAX_BACKGROUND for c in bg):
        ctx.fail("scene.background", f"got {_fmt(bg)}; expected finite values >= 0 and <= {MAX_BACKGROUND:g} "
                 "(the largest half float, which EXR frames store)")
    if len(bg) == 4 and bg[3] > 1:
        ctx.fail("scene.background", f"got alpha {bg[3]:g}; expected alpha in [0, 1]")
    rgba = [float(c) for c in bg] + ([1.0] if len(bg) == 3 else [])
    # Given as straight linear RGBA; stored premultiplied like everything else.
    return (rgba[0] * rgba[3], rgba[1] * rgba[3], rgba[2] * rgba[3], rgba[3])


def wind_table(ctx: SceneContext, doc: dict) -> Wind:
    """``[wind]`` of ``doc``, every key optional; :class:`SceneError` (its ``key``: ``wind.speed``...)."""
    wt = _table(ctx, doc, "wind")
    _check_keys(ctx, wt, "wind", _WIND_KEYS)
    return Wind(
        speed_px_s=float(_number(ctx, wt, "wind", "speed", 400.0, positive=True, **limits("wind.speed"))),
        direction_deg=float(_number(ctx, wt, "wind", "direction", 0.0, **limits("wind.direction"))),
        turbulence=float(_number(ctx, wt, "wind", "turbulence", 0.35, nonneg=True, **limits("wind.turbulence"))),
        gust_size_px=float(_number(ctx, wt, "wind", "gust_size", 300.0, positive=True, **limits("wind.gust_size"))),
        strength=float(_number(ctx, wt, "wind", "strength", 1.0, nonneg=True, **limits("wind.strength"))),
    )


def _layer_table(ctx: SceneContext, il: int, lt, path: Path, check_images: bool, layer_names: dict) -> LayerDraft:
    """``layers[il]`` but its skeletons: name, image (header read), offset on the frame and on its canvas."""
    lkey = f"layers[{il}]"
    if not isinstance(lt, dict):
        ctx.fail(lkey, f"got {_fmt(lt)}; expected a table")
    _check_keys(ctx, lt, lkey, _LAYER_KEYS)
    lname = _string(ctx, lt, lkey, "name", default_layer_name(il), nonempty=True)
    if lname in layer_names:
        ctx.fail(f"{lkey}.name", f"'{lname}' is already the name of {layer_names[lname]}; expected unique layer names")
    layer_names[lname] = lkey
    ref = _string(ctx, lt, lkey, "image", nonempty=True)
    base, sub = split_image_ref(ref)
    ipath = resolve_ref(ctx, f"{lkey}.image", path.parent, base)
    w, h = probe_image(ctx, f"{lkey}.image", ipath, sub)[:2] if check_images else (0, 0)
    # a layer of a layered file ("art.psd#Bamboo") lies where it lies on the file's canvas
    canvas_off = canvas_offset(ctx.fail, f"{lkey}.image", ipath, sub)
    off = _point(ctx, lt["offset"], f"{lkey}.offset") if "offset" in lt else canvas_off
    return LayerDraft(name=lname, image=ipath, subimage=sub, offset=off, canvas_offset=canvas_off, width=int(w),
                      height=int(h), key=lkey, table=lt)


def skeleton_table(ctx: SceneContext, st, skey: str, default_name: str, il: int, fps: float) -> Skeleton:
    """One ``[[layers.skeletons]]`` table at key path ``skey``, typed or found (names are checked for
    uniqueness by the caller); :class:`SceneError` with the key of the first bad value."""
    if not isinstance(st, dict):
        ctx.fail(skey, f"got {_fmt(st)}; expected a table")
    _check_keys(ctx, st, skey, _SKEL_KEYS)
    sname = _string(ctx, st, skey, "name", default_name, nonempty=True)
    if "points" not in st:
        ctx.fail(f"{skey}.points", "missing; expected [[x, y], ...] with at least two distinct points, root first")
    pts_doc = st["points"]
    if not isinstance(pts_doc, list) or len(pts_doc) < 2:
        ctx.fail(f"{skey}.points", f"got {_fmt(pts_doc)}; expected [[x, y], ...] with at least two points")
    pts = _valid_points(pts_doc)
    if pts is None:
        pts = [_point(ctx, p, f"{skey}.points[{k}]") for k, p in enumerate(pts_doc)]
    for k in range(1, len(pts)):
        if pts[k] == pts[k - 1]:
            ctx.fail(f"{skey}.points[{k}]", f"repeats the point before it {list(pts[k])}; "
                     "expected consecutive points to be distinct")
    freq = float(_number(ctx, st, skey, "frequency", positive=True, **limits("skeletons.frequency"),
                         below=(fps / 2.0, f"half the frame rate {fps:g} fps; faster motion cannot be shown")))
    amp = float(_number(ctx, st, skey, "amplitude", 10.0, nonneg=True, **limits("skeletons.amplitude")))
    tau = float(_number(ctx, st, skey, "damping_time", 1.0, positive=True, **limits("skeletons.damping_time")))
    zeta = 1.0 / (2.0 * math.pi * freq * tau)
    if zeta > MAX_DAMPING_RATIO:
        ctx.fail(f"{skey}.damping_time", f"got {tau:g} s at frequency {freq:g} Hz, a damping ratio "
                 f"1 / (2 pi f tau) = {zeta:.3g}; expected at most {MAX_DAMPING_RATIO:g} (damping_time >= "
                 f"{1.0 / (2.0 * math.pi * freq * MAX_DAMPING_RATIO):.3g} s): a stem damped harder "
                 "creeps too slowly for its motion over a loop to be computed")
    lean = float(_number(ctx, st, skey, "lean", 0.0, **limits("skeletons.lean")))
    modes = _number(ctx, st, skey, "modes", 3, integer=True)
    if not RANGES["skeletons.modes"].holds(modes):
        ctx.fail(f"{skey}.modes", f"got {modes}; expected an integer from 1 to {RANGES['skeletons.modes'].hi}")
    parent = _string(ctx, st, skey, "parent", "")
    bex = float(_number(ctx, st, skey, "base_excitation", 1.0, nonneg=True, **limits("skeletons.base_excitation")))
    return Skeleton(name=sname, points=tuple(pts), freq_hz=freq, amplitude_px=amp, damping_time_s=tau,
                    lean_px=lean, modes=int(modes), parent=parent, base_excitation=bex, layer_index=il, key=skey)


def _layer_skeletons(ctx: SceneContext, il: int, layer: LayerDraft, fps: float, skel_names: dict) -> tuple:
    """The validated skeletons of one layer from its resolved skeleton tables."""
    sk_doc = layer.skeleton_tables
    if isinstance(sk_doc, SkeletonColumns):
        return _file_skeletons(ctx, il, layer, fps, skel_names)
    if not isinstance(sk_doc, list):
        ctx.fail(f"{layer.key}.skeletons", f"got {_fmt(sk_doc)}; expected an array of [[layers.skeletons]] tables")
    out = []
    for js, st in enumerate(sk_doc):
        skey = f"{layer.key}.skeletons[{js}]"
        sk = skeleton_table(ctx, st, skey, default_skeleton_name(layer.name, js), il, fps)
        out.append(_unique(ctx, sk, skey, skel_names))
    return tuple(out)


def _file_skeletons(ctx: SceneContext, il: int, layer: LayerDraft, fps: float, skel_names: dict) -> tuple:
    """The validated skeletons of a layer's skeleton file: the rules and messages of the tables.

    Row ``j`` has the key ``layers[i].skeletons: FILE: row j ('name')``, so a message reads
    ``... row 17 ('grass-5').frequency: got 40.0; expected a number < 15 ...``. The rules run over
    whole columns (:func:`~dyntex_cl.scene.skeleton_file.bad_rows`); a row they flag goes through
    :func:`skeleton_table`, which words the error.
    """
    cols = layer.skeleton_tables
    a, n = cols.arrays, cols.count
    names = a["name"].tolist() if "name" in a else [default_skeleton_name(layer.name, j) for j in range(n)]
    bad = bad_rows(cols, fps).tolist()
    off = a["offsets"].tolist()
    flat = a["points"].astype(np.float64).ravel().tolist()
    pairs = list(zip(flat[0::2], flat[1::2]))              # (x, y) tuples, as skeleton_table makes them

    def column(name, default):
        return a[name].astype(np.float64).tolist() if name in a else [default] * n

    freq, amp, tau = column("frequency", None), column("amplitude", 10.0), column("damping_time", 1.0)
    lean, bex = column("lean", 0.0), column("base_excitation", 1.0)
    modes = a["modes"].tolist() if "modes" in a else [3] * n
    parent = a["parent"].tolist() if "parent" in a else [""] * n
    prefix = f"{layer.key}.skeletons: {cols.ref}: row"
    out = []
    for j in range(n):
        skey = f"{prefix} {j} ({_fmt(names[j])})"
        if bad[j]:
            sk = skeleton_table(ctx, cols.row_table(j), skey, default_skeleton_name(layer.name, j), il,
                                fps)
        else:
            sk = Skeleton(name=names[j], points=tuple(pairs[off[j]:off[j + 1]]), freq_hz=freq[j],
                          amplitude_px=amp[j], damping_time_s=tau[j], lean_px=lean[j], modes=int(modes[j]),
                          parent=parent[j], base_excitation=bex[j], layer_index=il, key=skey)
        out.append(_unique(ctx, sk, skey, skel_names))
    return tuple(out)


def _unique(ctx: SceneContext, sk: Skeleton, skey: str, skel_names: dict) -> Skeleton:
    """``sk``, its name recorded in ``skel_names``; an error when another skeleton has it already."""
    if sk.name in skel_names:
        ctx.fail(f"{skey}.name", f"'{sk.name}' is already the name of {skel_names[sk.name]}; "
                 "expected unique skeleton names")
    skel_names[sk.name] = skey
    return sk


def check_parents(ctx: SceneContext, skeletons) -> None:
    """Parents exist, are not the skeleton itself, and form no cycle (:class:`SceneError`, key ``...parent``)."""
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


# --------------------------------------------------------------------------
# the steps


def parse_document(text: str, path: Path, *, check_images: bool = True) -> SceneDraft:
    """Validate every table of scene TOML ``text`` at ``path`` but the skeletons; read no paint or SVG.

    Image headers are read (unless ``check_images`` is False) for the layers' sizes.

    Returns
    -------
    SceneDraft
        For :func:`~dyntex_cl.scene.sources.resolve_rig_sources`, then :func:`build_scene`.
    """
    path = Path(path)
    ctx = SceneContext(path)
    doc = _decode(ctx, text)
    _check_keys(ctx, doc, "", _TOP_KEYS)
    # `layers = "art.ora"` takes every visible layer of a layered file; [rig] says how
    # skeletons are made for layers without their own (README, "Layered files and found skeletons").
    rig_doc = _table(ctx, doc, "rig")
    check_rig_table(ctx.fail, rig_doc)
    rig = rig_defaults(ctx.fail, rig_doc, "rig")
    layered = layer_tables(ctx.fail, doc["layers"], path) if isinstance(doc.get("layers"), str) else None
    width, height, fps, period, seed = _scene_table(ctx, doc, layered)
    background = _background(ctx, doc["scene"], path, check_images)
    wind = wind_table(ctx, doc)
    if "layers" not in doc:
        ctx.fail("layers", "missing; expected at least one [[layers]] table")
    layers_doc = layer_docs(ctx.fail, layered, doc["layers"], rig_doc)
    if not isinstance(layers_doc, list) or not layers_doc:
        ctx.fail("layers", f"got {_fmt(layers_doc)}; expected a non-empty array of [[layers]] tables")
    layer_names: dict = {}
    layers = tuple(_layer_table(ctx, il, lt, path, check_images, layer_names) for il, lt in enumerate(layers_doc))
    return SceneDraft(path=path, fail=ctx.fail, width=width, height=height, fps=fps, period_s=period,
                      background=background, seed=seed, wind=wind, rig_doc=rig_doc, rig=rig,
                      layer_docs=layers_doc, layers=layers)


def build_scene(draft: SceneDraft) -> Scene:
    """The :class:`Scene` of a draft whose rig sources are resolved: every skeleton table validated."""
    ctx = SceneContext(draft.path)
    skel_names: dict = {}
    layers, skeletons = [], []
    for il, lt in enumerate(draft.layers):
        skels = _layer_skeletons(ctx, il, lt, draft.fps, skel_names)
        skeletons.extend(skels)
        sfile = lt.skeleton_tables.path if isinstance(lt.skeleton_tables, SkeletonColumns) else None
        layers.append(Layer(name=lt.name, image=lt.image, subimage=lt.subimage, offset=lt.offset, skeletons=skels,
                            width=lt.width, height=lt.height, key=lt.key, canvas_offset=lt.canvas_offset,
                            skeleton_file=sfile, rig_file=lt.rig_file))
    check_parents(ctx, skeletons)
    return Scene(path=draft.path, width=draft.width, height=draft.height, fps=draft.fps, period_s=draft.period_s,
                 background=draft.background, seed=draft.seed, wind=draft.wind, layers=tuple(layers),
                 skeletons=tuple(skeletons))


def parse_scene(text: str, path: Path, *, check_images: bool = True) -> Scene:
    """Parse and validate scene TOML ``text`` that lives at ``path``.

    The tables (:func:`parse_document`), then the rig sources
    (:func:`~dyntex_cl.scene.sources.resolve_rig_sources`: skeletons found in the
    paint or read from SVG rigs), then the skeletons (:func:`build_scene`).
    """
    return build_scene(resolve_rig_sources(parse_document(text, path, check_images=check_images)))


def scene_file_of(path) -> Path:
    """``path``, or the ``scene.toml`` inside it when it is a folder holding one."""
    path = Path(path)
    try:
        if path.is_dir() and (path / "scene.toml").is_file():
            return path / "scene.toml"
    except (OSError, ValueError):
        pass                                       # a NUL or an over-long path: check_input_file says which
    return path


def load_scene(path, *, check_images: bool = True) -> Scene:
    """Read and validate the scene file at ``path``; raise :class:`InputError` if it is bad."""
    path = scene_file_of(path)
    try:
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
