"""Rig sources: where a layer's skeletons come from, and the step that fetches them.

A layer's skeletons are typed into the scene file, found in its paint (``skeletons = "auto"``, see
:mod:`dyntex_cl.scene.skeletonize`), read from a drawn SVG rig (``skeletons = "rig.svg"``, see
:mod:`dyntex_cl.scene.svgrig`) or from the columns of a skeleton file (``skeletons = "blades.npz"``,
see :mod:`dyntex_cl.scene.skeleton_file`); ``[rig]`` gives defaults for "auto" and SVG rigs and
``[rig.layers.NAME]`` per-layer overrides (README, "Layered files and found skeletons").

:func:`dyntex_cl.scene.parse.parse_document` validates the file's tables into a :class:`SceneDraft`
without reading any paint or SVG; :func:`resolve_rig_sources` then turns every layer's source into
skeleton tables, returned unvalidated: the parser validates them as if the artist had typed them.
Every ``fail(key, message)`` here raises the scene's :class:`InputError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError, did_you_mean
from ..io.layered import read_layer
from .model import MAX_MODES, Wind, default_layer_name, default_skeleton_name
from .skeleton_file import is_skeleton_file, read_skeleton_file
from .skeletonize import RIG_DEFAULTS, RIG_RANGES, ROOT_SIDES, find_skeletons, kinematics
from .svgrig import read_svg_rig, skeletons_for_layer

RIG_KEYS = {"skeletons": 0, **{k: 0 for k in RIG_DEFAULTS}, "layers": 0}
_LAYER_OVERRIDE_KEYS = {"skeletons": 0, **{k: 0 for k in RIG_DEFAULTS}}


@dataclass(frozen=True)
class LayerDraft:
    """A layer as parsed: everything but its skeletons, which are still a source.

    ``table`` is the layer's table (its ``skeletons`` key and rig keys); ``skeleton_tables`` is None
    until :func:`resolve_rig_sources` fills it with the layer's skeleton tables (unvalidated), or the
    columns of its skeleton file (a :class:`~dyntex_cl.scene.skeleton_file.SkeletonColumns`).
    """

    name: str
    image: Path
    subimage: str | None
    offset: tuple
    canvas_offset: tuple
    width: int
    height: int
    key: str
    table: dict
    skeleton_tables: object = None
    rig_file: Path | None = None      # the SVG rig the skeletons come from (set with skeleton_tables)


@dataclass(frozen=True)
class SceneDraft:
    """A scene file's validated tables before its rig sources are resolved (see the module docstring)."""

    path: Path
    fail: Callable               # fail(key, message) raises the scene's InputError
    width: int
    height: int
    fps: float
    period_s: float
    background: object
    seed: int
    wind: Wind
    rig_doc: dict                # the [rig] table as written
    rig: dict                    # [rig]'s keys over RIG_DEFAULTS, validated
    layer_docs: list             # the layer tables (a layered file's, with [rig.layers.NAME] merged in)
    layers: tuple                # LayerDraft per layer


def resolve_rig_sources(draft: SceneDraft) -> SceneDraft:
    """Every layer's skeleton tables: its own, found in its paint, or read from an SVG rig.

    Parameters
    ----------
    draft : SceneDraft
        From :func:`dyntex_cl.scene.parse.parse_document`.

    Returns
    -------
    SceneDraft
        ``draft`` with each layer's ``skeleton_tables`` set (unvalidated).

    Raises
    ------
    InputError
        A bad rig key, an empty layer for ``"auto"``, a missing or malformed SVG rig.
    """
    svg_users = svg_users_of(draft.layer_docs, draft.rig_doc, draft.path)
    svg_cache: dict = {}
    layers = tuple(replace(lt, skeleton_tables=layer_skeletons(
        draft.fail, lt.key, lt.table, draft.rig_doc, draft.rig, draft.path, lt.image, lt.subimage, lt.name,
        lt.canvas_offset, svg_users, draft.fps, svg_cache), rig_file=svg_rig_of(lt.table, draft.rig_doc, draft.path))
        for lt in draft.layers)
    return replace(draft, layers=layers)


def svg_rig_of(table: dict, rig_doc: dict, scene_path: Path) -> Path | None:
    """The resolved SVG rig a layer's skeletons are read from (its ``skeletons``, else ``[rig]``'s), or None
    (typed tables, ``"auto"``, a skeleton file); as :func:`layer_skeletons` decides it."""
    src = table["skeletons"] if "skeletons" in table else rig_doc.get("skeletons", [])
    if not isinstance(src, str) or is_skeleton_file(src) or src == "auto":
        return None
    return (Path(scene_path).parent / src).resolve()


# ---------------------------------------------------------------------------
# the [rig] table and a layer's rig keys


def rig_defaults(fail, table: dict, key: str, base: dict | None = None) -> dict:
    """Validate the rig keys of ``table`` (``[rig]`` or a layer table) over ``base``; return all of them.

    ``fail(key, message)`` raises the scene's InputError.
    """
    out = dict(RIG_DEFAULTS if base is None else base)
    for name in RIG_DEFAULTS:
        if name not in table:
            continue
        v, where = table[name], f"{key}.{name}"
        if name == "root":
            if v not in ROOT_SIDES:
                fail(where, f"got {v!r}; expected one of {', '.join(map(repr, ROOT_SIDES))}")
        elif name == "modes":
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= MAX_MODES:
                fail(where, f"got {v!r}; expected an integer from 1 to {MAX_MODES}")
        else:
            # an int past the float range: math.isfinite would raise OverflowError
            if not isinstance(v, (int, float)) or isinstance(v, bool) or \
                    (isinstance(v, int) and abs(v) > 1e308) or not math.isfinite(v):
                fail(where, f"got {str(v)[:40]}; expected a finite number")
            positive = name in ("frequency", "damping_time", "reference_length", "simplify")
            if positive and not v > 0:
                fail(where, f"got {v!r}; expected a number > 0")
            if name in ("amplitude", "base_excitation", "length_exponent", "min_length") and v < 0:
                fail(where, f"got {v!r}; expected a number >= 0")
            if name == "alpha_threshold" and not 0 < v <= 1:
                fail(where, f"got {v!r}; expected a number in (0, 1]")
            lo, hi, unit = RIG_RANGES.get(name, (None, None, ""))
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                fail(where, f"got {v!r}; expected a number from {lo:g} to {hi:g}{unit}")
        out[name] = v
    return out


def skeleton_source(fail, v, where: str):
    """Check a layer's ``skeletons`` value: an array of tables, ``"auto"``, an ``.svg`` rig or an ``.npz``
    skeleton file (by the extension)."""
    if isinstance(v, str):
        if v != "auto" and not v.lower().endswith(".svg") and not is_skeleton_file(v):
            fail(where, f"got {v!r}; expected \"auto\", the path of an .svg rig or of an .npz skeleton file, "
                 "or [[layers.skeletons]] tables")
    elif not isinstance(v, list):
        fail(where, f"got {v!r}; expected an array of [[layers.skeletons]] tables, \"auto\", \"rig.svg\" or "
             "\"skeletons.npz\"")
    return v


def skeleton_file_columns(fail, where: str, scene_path: Path, ref: str):
    """The :class:`~dyntex_cl.scene.skeleton_file.SkeletonColumns` of the skeleton file ``ref`` (relative to
    the scene), its layout checked; every problem is an input error at ``where``."""
    path = Path(scene_path).parent / ref
    try:
        path = path.resolve()
    except (OSError, RuntimeError, ValueError):     # a symlink loop (RuntimeError in Python 3.11), a NUL
        pass                                        # read_skeleton_file words it
    try:
        return read_skeleton_file(path, ref)
    except InputError as exc:
        fail(where, str(exc))


def auto_skeleton_tables(fail, where: str, alpha: np.ndarray, image_ref: str, layer_name: str,
                         defaults: dict, fps: float) -> list:
    """Skeleton tables (scene keys) found in a layer's alpha; an empty alpha is an input error."""
    alpha = np.asarray(alpha, np.float64)
    peak = float(alpha.max()) if alpha.size else 0.0
    if not peak > 0:
        fail(where, f"\"auto\": {image_ref} is fully transparent (its alpha is empty), so no skeleton can "
             "be found; paint the layer's shapes on a transparent background (with an alpha channel)")
    # relative to the most opaque texel, so that a layer's opacity does not change its shape
    found = find_skeletons(alpha / peak, root=defaults["root"], min_length=defaults["min_length"],
                           simplify=defaults["simplify"], alpha_threshold=defaults["alpha_threshold"])
    if not found:
        fail(where, f"\"auto\": found no skeleton of at least min_length = {defaults['min_length']:g} px in "
             f"{image_ref}; lower min_length or draw the skeletons")
    tables = []
    for k, sk in enumerate(found):
        t = {"name": default_skeleton_name(layer_name, k), "points": [[float(x), float(y)] for x, y in sk.points],
             **kinematics(sk.length_px, defaults, fps)}
        if sk.parent >= 0:
            t["parent"] = default_skeleton_name(layer_name, sk.parent)
        tables.append(t)
    return tables


def svg_skeleton_tables(rig, layer_name: str, users, canvas_offset, defaults: dict, fps: float) -> list:
    """Skeleton tables of layer ``layer_name`` from an :class:`svgrig.SvgRig` (layer pixels)."""
    tables = []
    off = np.asarray(canvas_offset, np.float64)
    for sk in skeletons_for_layer(rig, layer_name, users):
        pts = sk.points - off
        length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
        t = {"name": sk.name, "points": [[float(x), float(y)] for x, y in pts], **kinematics(length, defaults, fps)}
        t.update(sk.params)                  # data-* attributes win over the layer's defaults
        tables.append(t)
    return tables



# ---------------------------------------------------------------------------
# the layer tables and their sources



def check_rig_table(fail, table: dict) -> None:
    """Fail on unknown keys of ``[rig]``, or a ``skeletons`` that is not ``"auto"`` or an SVG path."""
    for k in table:
        if k not in RIG_KEYS:
            fail(f"rig.{k}", f"unknown key{did_you_mean(k, RIG_KEYS)}; expected one of: {', '.join(RIG_KEYS)}")
    if "skeletons" in table and not isinstance(table["skeletons"], str) and table["skeletons"] != []:
        fail("rig.skeletons", f"got {table['skeletons']!r}; expected \"auto\", the path of an .svg rig, or [] "
             "for none")
    if isinstance(table.get("skeletons"), str):
        skeleton_source(fail, table["skeletons"], "rig.skeletons")
        if is_skeleton_file(table["skeletons"]):
            fail("rig.skeletons", f"got {table['skeletons']!r}; a skeleton file holds the skeletons of one layer: "
                 "name it on that layer's table (or in [rig.layers.NAME])")
    per_layer = table.get("layers", {})
    if not isinstance(per_layer, dict) or not all(isinstance(v, dict) for v in per_layer.values()):
        fail("rig.layers", f"got {per_layer!r}; expected tables [rig.layers.NAME] of per-layer keys")
    for name, t in per_layer.items():
        for k in t:
            if k not in _LAYER_OVERRIDE_KEYS:
                fail(f"rig.layers.{name}.{k}", f"unknown key{did_you_mean(k, _LAYER_OVERRIDE_KEYS)}; expected "
                     f"one of: {', '.join(_LAYER_OVERRIDE_KEYS)}")


def layer_docs(fail, layered, layers_value, rig_doc: dict):
    """The scene's layer tables: a layered file's, with ``[rig.layers.NAME]`` merged in, or the scene's own."""
    per_layer = rig_doc.get("layers", {})
    if layered is None:
        if per_layer:
            fail("rig.layers", "applies to layers = \"FILE\" only; with [[layers]] tables, give the keys on "
                 "each layer's table")
        return layers_value
    names = [t["name"] for t in layered.tables]
    for name in per_layer:
        if name not in names:
            fail(f"rig.layers.{name}", f"'{name}' is not a visible layer of {layers_value}"
                 f"{did_you_mean(name, names)}; it has: {', '.join(map(repr, names))}")
    return [{**t, **per_layer.get(t["name"], {})} for t in layered.tables]


def svg_users_of(layers_doc, rig_doc: dict, scene_path: Path) -> dict:
    """Resolved SVG path -> names of the layers whose skeletons come from it."""
    users: dict = {}
    for il, lt in enumerate(layers_doc):
        if not isinstance(lt, dict):
            continue
        src = lt.get("skeletons", rig_doc.get("skeletons"))
        if isinstance(src, str) and src.lower().endswith(".svg"):
            users.setdefault((Path(scene_path).parent / src).resolve(), []).append(
                lt.get("name", default_layer_name(il)))
    return users


def layer_skeletons(fail, lkey: str, table: dict, rig_doc: dict, rig: dict, scene_path: Path, image_path: Path,
                    subimage, layer_name: str, canvas_offset, svg_users: dict, fps: float, svg_cache: dict):
    """A layer's skeleton tables: its own array, found (``"auto"``) or read from an SVG rig; or the columns
    of its skeleton file (``"blades.npz"``).

    The layer's ``skeletons`` key wins over ``[rig]``'s. Tables and columns are returned
    unvalidated: the scene validates them as if the artist had typed them.
    """
    own = "skeletons" in table
    src = table["skeletons"] if own else rig_doc.get("skeletons", [])
    where = f"{lkey}.skeletons" if own else "rig.skeletons"
    if not isinstance(src, str) or is_skeleton_file(src):
        for k in RIG_DEFAULTS:
            if k in table:
                instead = ("as an array of the skeleton file" if isinstance(src, str)
                           else "on each [[layers.skeletons]] table")
                fail(f"{lkey}.{k}", "sets how skeletons are made, which applies only with skeletons = \"auto\" "
                     f"or an .svg rig; give it {instead} instead")
        if isinstance(src, str):
            return skeleton_file_columns(fail, where, scene_path, src)
        return src
    skeleton_source(fail, src, where)
    defaults = rig_defaults(fail, table, lkey, base=rig)
    if src == "auto":
        try:
            rgba = read_layer(image_path, subimage)
        except InputError as exc:
            fail(f"{lkey}.image", str(exc))
        ref = image_path.name + (f"#{subimage}" if subimage is not None else "")
        return auto_skeleton_tables(fail, where, rgba[..., 3], ref, layer_name, defaults, fps)
    svg_path = (Path(scene_path).parent / src).resolve()
    try:
        if svg_path not in svg_cache:
            svg_cache[svg_path] = read_svg_rig(svg_path)
        return svg_skeleton_tables(svg_cache[svg_path], layer_name, svg_users.get(svg_path, [layer_name]),
                                   canvas_offset, defaults, fps)
    except InputError as exc:
        fail(where, str(exc))
