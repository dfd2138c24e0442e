"""The scene as edited in ``dyntex preview``: the document, its partial updates, validation and Save.

The edited scene is a plain TOML document (the dicts a TOML reader gives). A PATCH applies to a copy;
the copy is written as TOML text and validated by :func:`dyntex_cl.scene.parse.parse_scene` and
:func:`dyntex_cl.dynamics.plan.check_plan`, the rules and error texts of ``dyntex check``; only a valid
copy replaces the document. The edit an artist makes most, new values for some skeletons or for the
wind, takes a shorter way to the same result: only the edited tables are written as TOML, read back
and validated by the parser's own functions for those tables, and the parsed scene takes them in
place of the old ones (the other tables are unchanged, and were valid); the scene-wide rules (parents,
the periodic solution, the budgets) run whole as before. Save rewrites the scene file with tomlkit, a style-preserving TOML library:
only the values that differ from the file are replaced, so comments, key order and untouched lines stay.
"""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import tomllib

from ..errors import InputError, SceneError
from ..scene.model import default_layer_name, default_skeleton_name
from ..scene.write import toml_text

SKELETON_KEYS = ("frequency", "amplitude", "damping_time", "lean", "modes", "base_excitation", "parent", "points")
SCENE_KEYS = ("fps", "period", "seed")
MAX_ADD = 10000                    # skeletons one PATCH may add


class PatchError(Exception):
    """A refused PATCH: ``error`` is the message (``dyntex check``'s for a bad value), ``key`` the key path."""

    def __init__(self, error: str, key: str, status: int = 400):
        super().__init__(error)
        self.error, self.key, self.status = error, key, status


def _toml_text_of(path: Path, doc: dict) -> str:
    """``doc`` as TOML text (the scene writer, :func:`dyntex_cl.scene.write.toml_text`), or
    :class:`PatchError` for a value TOML cannot hold."""
    try:
        return toml_text(doc)
    except (TypeError, ValueError, OverflowError) as exc:
        raise PatchError(f"{path}: {exc}; expected TOML values (numbers, strings, arrays)", "") from None


def _read_back(path: Path, table: dict) -> dict:
    """``table`` as the parser meets it in the scene file: written as TOML and read again."""
    return tomllib.loads(_toml_text_of(path, {"t": table}))["t"]


def _copy_for(doc: dict, patch: dict) -> dict:
    """A copy of ``doc`` that ``patch`` may change without touching ``doc``: the tables it can edit are
    copied, everything else is shared (values are replaced, never changed in place)."""
    new = dict(doc)
    for table in ("scene", "wind"):
        if table in patch and isinstance(doc.get(table), dict):
            new[table] = dict(doc[table])
    if any(k in patch for k in ("skeletons", "add", "remove")) and isinstance(doc.get("layers"), list):
        new["layers"] = [dict(lt) if isinstance(lt, dict) else lt for lt in doc["layers"]]
        for lt in new["layers"]:
            if isinstance(lt, dict) and isinstance(lt.get("skeletons"), list):
                lt["skeletons"] = [dict(st) if isinstance(st, dict) else st for st in lt["skeletons"]]
    return new


def edited_scene(old, path: Path, doc: dict, patch: dict):
    """The :class:`Scene` of ``doc`` made from ``old`` (the scene of the document ``patch`` edited, at
    ``path``) when ``patch`` gives new values to skeleton tables and ``[wind]`` only: those tables
    written as TOML, read back, and validated by the parser's functions for them, in the order
    ``dyntex check`` meets them; None for any other edit (the whole document is parsed then).
    :class:`InputError` as the parser raises it."""
    from dataclasses import replace

    from ..scene import parse as P

    if set(patch) - {"skeletons", "wind"} or not isinstance(patch.get("skeletons", {}), dict):
        return None
    tables = skeleton_tables(doc)
    edits = []
    for name in patch.get("skeletons", {}):
        il, js, table = tables.get(name, (len(old.layers), 0, None))
        # a table of the document at the place of the parsed scene's skeleton of that name
        if il >= len(old.layers) or js >= len(old.layers[il].skeletons) or old.layers[il].skeletons[js].name != name:
            return None
        edits.append((il, js, table))
    ctx = P.SceneContext(path)
    wind = old.wind
    if "wind" in patch:
        wind = P.wind_table(ctx, {"wind": _read_back(path, doc["wind"])})
    layers = [list(layer.skeletons) for layer in old.layers]
    for il, js, table in sorted(edits, key=lambda e: e[:2]):
        layer = old.layers[il]
        layers[il][js] = P.skeleton_table(ctx, _read_back(path, table), f"{layer.key}.skeletons[{js}]",
                                          default_skeleton_name(layer.name, js), il, old.fps)
    skeletons = tuple(s for sk in layers for s in sk)
    if any("parent" in change for change in patch.get("skeletons", {}).values()):
        P.check_parents(ctx, skeletons)
    return replace(old, wind=wind, skeletons=skeletons,
                   layers=tuple(replace(layer, skeletons=tuple(sk)) for layer, sk in zip(old.layers, layers)))


def skeleton_tables(doc: dict) -> dict:
    """Skeleton name -> (layer index, index in the layer's array, the table) of ``doc``'s TOML skeletons."""
    out = {}
    layers = doc.get("layers")
    if not isinstance(layers, list):
        return out
    for il, lt in enumerate(layers):
        sk = lt.get("skeletons") if isinstance(lt, dict) else None
        if isinstance(sk, list):
            lname = lt.get("name", default_layer_name(il))
            for js, st in enumerate(sk):
                if isinstance(st, dict):
                    out[st.get("name", default_skeleton_name(lname, js))] = (il, js, st)
    return out


class SceneSession:
    """The edited document of one scene file, its revision, and what Save compares the file with.

    Parameters
    ----------
    path : Path
        The scene file (resolved).
    read_only : str or None
        When set, the message Save answers (the built-in demo).
    """

    def __init__(self, path: Path, read_only: str | None = None):
        self.path = Path(path)
        self.read_only = read_only
        data = self.path.read_bytes()
        self.base_text = data.decode("utf-8")
        self.disk_sha = hashlib.sha256(data).hexdigest()
        self.saved = tomllib.loads(self.base_text)   # the document as the file holds it
        self.doc = copy.deepcopy(self.saved)
        self.revision = 0
        from ..io.layered import texture_boxes
        from ..scene.parse import parse_scene

        self.scene = parse_scene(self.base_text, self.path)
        self.texels = texture_boxes(self.scene)      # the layers' images are not edited: read once
        self._check(self.scene)

    def _check(self, scene):
        """What ``dyntex check`` asks of a parsed scene: a periodic solution, the memory budgets; returns
        the scene's rig (built once for both, and for the engine)."""
        from ..budget import check_scene
        from ..dynamics.plan import check_plan
        from ..scene.rig import build_rig

        rig = build_rig(scene)
        check_plan(scene, rig)
        check_scene(scene, rig, texels=self.texels)
        return rig

    # ------------------------------------------------------------------ validation

    def validate(self, doc: dict, patch: dict | None = None):
        """(:class:`Scene`, its rig) of ``doc``, or :class:`PatchError` with ``dyntex check``'s message (the
        parser's, then the periodic solution's and the memory budgets', as ``dyntex check`` runs them).
        ``patch``: the edit that made ``doc`` from the current document, when only its tables need
        parsing again (:func:`edited_scene`)."""
        from ..scene.parse import parse_scene

        try:
            scene = edited_scene(self.scene, self.path, doc, patch) if patch is not None else None
            if scene is None:
                scene = parse_scene(_toml_text_of(self.path, doc), self.path)
            rig = self._check(scene)
        except InputError as exc:
            raise PatchError(str(exc), exc.key if isinstance(exc, SceneError) else "") from None
        return scene, rig

    # ------------------------------------------------------------------ edits

    def _not_editable(self, name: str, key: str):
        for layer in self.scene.layers:
            if any(s.name == name for s in layer.skeletons):
                raise PatchError(f"{self.path}: {layer.key}.skeletons: the skeletons of layer '{layer.name}' come "
                                 "from 'auto', an SVG rig or a side file; the preview edits [[layers.skeletons]] "
                                 f"tables: write them out with 'dyntex skeletonize {self.path.name} -o OUT.toml' "
                                 "and preview OUT.toml", key)
        raise PatchError(f"{self.path}: {key}: '{name}' is not a skeleton of this scene", key)

    @staticmethod
    def _name_all(doc: dict) -> None:
        """Give every TOML skeleton its (default) name, so removing one renames none of the others."""
        for il, lt in enumerate(doc.get("layers") or []):
            sk = lt.get("skeletons") if isinstance(lt, dict) else None
            if isinstance(sk, list):
                lname = lt.get("name", default_layer_name(il))
                for js, st in enumerate(sk):
                    if isinstance(st, dict) and "name" not in st:
                        st["name"] = default_skeleton_name(lname, js)

    def _apply_tables(self, doc: dict, patch: dict) -> None:
        for table, allowed in (("scene", SCENE_KEYS + ("width", "height", "background")),
                               ("wind", None)):
            part = patch.get(table)
            if part is None:
                continue
            if not isinstance(part, dict):
                raise PatchError(f"{table}: expected an object of keys and values", table)
            target = doc.setdefault(table, {})
            if not isinstance(target, dict):
                raise PatchError(f"{self.path}: {table}: expected a table [{table}]", table)
            for k, v in part.items():
                if allowed is not None and k not in allowed:
                    raise PatchError(f"{table}.{k}: the preview edits {', '.join(allowed)} of [{table}]",
                                     f"{table}.{k}")
                target[k] = v

    def _apply_skeletons(self, doc: dict, patch: dict) -> None:
        edits = patch.get("skeletons")
        if edits is None:
            return
        if not isinstance(edits, dict):
            raise PatchError("skeletons: expected an object {NAME: {key: value}}", "skeletons")
        tables = skeleton_tables(doc)
        for name, change in edits.items():
            key = f"skeletons.{name}"
            if name not in tables:
                self._not_editable(name, key)
            if not isinstance(change, dict):
                raise PatchError(f"{key}: expected an object of skeleton keys", key)
            st = tables[name][2]
            for k, v in change.items():
                if k not in SKELETON_KEYS:
                    raise PatchError(f"{key}.{k}: unknown skeleton key; expected one of: "
                                     f"{', '.join(SKELETON_KEYS)}", f"{key}.{k}")
                st[k] = v

    def _apply_structure(self, doc: dict, patch: dict) -> None:
        remove, add = patch.get("remove") or [], patch.get("add") or []
        if not isinstance(remove, list) or not isinstance(add, list):
            raise PatchError("add, remove: expected arrays", "add" if not isinstance(add, list) else "remove")
        if not remove and not add:
            return
        if len(add) > MAX_ADD:
            raise PatchError(f"add: {len(add)} skeletons; expected at most {MAX_ADD} in one request", "add")
        self._name_all(doc)
        tables = skeleton_tables(doc)
        for name in remove:
            if not isinstance(name, str):
                raise PatchError(f"remove: got {name!r}; expected skeleton names", "remove")
            if name not in tables:
                self._not_editable(name, f"remove.{name}")
            il, _, st = tables.pop(name)
            doc["layers"][il]["skeletons"].remove(st)
        for k, item in enumerate(add):
            self._add_one(doc, item, f"add[{k}]")

    def _add_one(self, doc: dict, item, key: str) -> None:
        if not isinstance(item, dict):
            raise PatchError(f"{key}: expected an object with 'layer' and the skeleton's keys", key)
        layers = doc.get("layers")
        if not isinstance(layers, list):
            raise PatchError(f"{key}.layer: the layers come from a layered file; the preview adds skeletons to "
                             "[[layers]] tables only", f"{key}.layer")
        want = item.get("layer", 0)
        names = [lt.get("name", default_layer_name(i)) for i, lt in enumerate(layers)]
        il = names.index(want) if isinstance(want, str) and want in names else want
        if not isinstance(il, int) or isinstance(il, bool) or not 0 <= il < len(layers):
            raise PatchError(f"{key}.layer: got {want!r}; expected a layer name or index ({', '.join(names)})",
                             f"{key}.layer")
        lt = layers[il]
        rig = doc.get("rig")
        found = "skeletons" not in lt and isinstance(rig, dict) and isinstance(rig.get("skeletons"), str)
        sk = lt.setdefault("skeletons", []) if not found else None
        if not isinstance(sk, list):
            layer = self.scene.layers[il]
            raise PatchError(f"{self.path}: {layer.key}.skeletons: the skeletons of layer '{layer.name}' come from "
                             "'auto', an SVG rig or a side file; the preview adds skeletons to [[layers.skeletons]] "
                             f"tables only: write them out with 'dyntex skeletonize {self.path.name} -o OUT.toml' "
                             "and preview OUT.toml", f"{key}.layer")
        table = {k: v for k, v in item.items() if k != "layer"}
        if "name" not in table:
            taken = set(skeleton_tables(doc)) | {s.name for s in self.scene.skeletons}
            n = 1
            while f"{names[il]}-new-{n}" in taken:
                n += 1
            table["name"] = f"{names[il]}-new-{n}"
        table.setdefault("frequency", 1.0)
        sk.append(table)

    def patch(self, patch) -> tuple:
        """Apply ``patch`` to a copy of the document; (new document, its Scene, its rig) or
        :class:`PatchError`."""
        if not isinstance(patch, dict):
            raise PatchError("expected a JSON object {\"scene\", \"wind\", \"skeletons\", \"add\", \"remove\"}", "")
        unknown = [k for k in patch if k not in ("scene", "wind", "skeletons", "add", "remove")]
        if unknown:
            raise PatchError(f"{unknown[0]}: unknown part; expected scene, wind, skeletons, add or remove",
                             str(unknown[0]))
        doc = _copy_for(self.doc, patch)
        self._apply_tables(doc, patch)
        self._apply_skeletons(doc, patch)
        self._apply_structure(doc, patch)
        return (doc,) + self.validate(doc, patch)

    def commit(self, doc: dict, scene) -> None:
        self.doc, self.scene = doc, scene
        self.revision += 1

    # ------------------------------------------------------------------ state

    def state(self) -> dict:
        """The JSON state: ``scene``, ``wind``, ``layers`` with their ``skeletons``, ``frames``, ``revision``."""
        sc = self.scene
        w = sc.wind
        layers = []
        for layer in sc.layers:
            layers.append({
                "name": layer.name, "key": layer.key,
                "image": str(layer.image) + (f"#{layer.subimage}" if layer.subimage is not None else ""),
                "offset": list(layer.offset), "width": layer.width,
                "height": layer.height, "editable": self._layer_editable(layer),
                "skeletons": [{"name": s.name, "key": s.key, "points": [list(p) for p in s.points],
                               "frequency": s.freq_hz, "amplitude": s.amplitude_px,
                               "damping_time": s.damping_time_s, "lean": s.lean_px, "modes": s.modes,
                               "parent": s.parent, "base_excitation": s.base_excitation}
                              for s in layer.skeletons]})
        sc_doc = self.doc.get("scene") if isinstance(self.doc.get("scene"), dict) else {}
        bg = sc_doc.get("background", [0.0, 0.0, 0.0, 0.0])     # as written: straight linear RGBA, or a path
        return {
            "path": str(sc.path), "read_only": bool(self.read_only), "revision": self.revision,
            "frames": sc.loop_frames, "dirty": self.doc != self.saved,
            "scene": {"width": sc.width, "height": sc.height, "fps": sc.fps, "period": sc.period_s,
                      "seed": sc.seed, "background": bg},
            "wind": {"speed": w.speed_px_s, "direction": w.direction_deg, "turbulence": w.turbulence,
                     "gust_size": w.gust_size_px, "strength": w.strength},
            "layers": layers,
        }

    def _layer_editable(self, layer) -> bool:
        layers = self.doc.get("layers")
        if not isinstance(layers, list):
            return False
        il = int(layer.key[len("layers["):-1]) if layer.key.startswith("layers[") else -1
        lt = layers[il] if 0 <= il < len(layers) else None
        return isinstance(lt, dict) and isinstance(lt.get("skeletons", []), list) and \
            ("skeletons" in lt or not isinstance(self.doc.get("rig", {}).get("skeletons"), str))

    # ------------------------------------------------------------------ save

    def save(self) -> str:
        """Rewrite the scene file in place (tomlkit, temp + rename); return its path. :class:`PatchError`
        409 when the file changed on disk since it was loaded or last saved, or the scene is read-only."""
        if self.read_only:
            raise PatchError(self.read_only, "", 409)
        try:
            disk = self.path.read_bytes()
        except OSError as exc:
            raise PatchError(f"{self.path}: cannot read the scene file: {exc}", "", 409) from None
        if hashlib.sha256(disk).hexdigest() != self.disk_sha:
            raise PatchError(f"{self.path}: the file changed on disk since the preview loaded or saved it; "
                             "nothing written (restart the preview to edit the new file)", "", 409)
        from .tomledit import rewrite

        text = rewrite(self.base_text, self.saved, self.doc)
        if tomllib.loads(text) != self.doc:          # the rewrite holds exactly the edited values
            raise PatchError(f"{self.path}: the edited scene cannot be written back in place; nothing written",
                             "", 409)
        from ..io.writer import write_bytes_atomic

        data = text.encode("utf-8")
        write_bytes_atomic(self.path, data)
        self.base_text, self.disk_sha = text, hashlib.sha256(data).hexdigest()
        self.saved = copy.deepcopy(self.doc)
        return str(self.path)
