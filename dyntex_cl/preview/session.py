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
import errno
import hashlib
import math
import os
import re
import secrets
import stat
from pathlib import Path, PurePosixPath

import tomllib

from ..errors import InputError, SceneError
from ..scene.model import default_layer_name, default_skeleton_name
from ..scene.write import toml_text

SKELETON_KEYS = ("frequency", "amplitude", "damping_time", "lean", "modes", "base_excitation", "parent", "points")
SCENE_KEYS = ("fps", "period", "seed")
MAX_TABLES = 256                   # skeletons one PATCH may add, remove or edit (each of the three)
MAX_DEPTH = 8                      # nesting of a PATCH body (points: body, add, [k], points, [j], x is 6)
INT_RANGE = (-2**63, 2**63 - 1)    # TOML's integers
NOT_OWNED = ("expected the path of an image file inside the scene's folder, relative to it (the preview "
             "opens no file elsewhere: no absolute path, no '..', no link out of the folder)")


class _BigInt(str):
    """An integer of the body too long to be read (Python's int-str limit): its digits, named later by key."""


class _Constant(str):
    """``NaN``, ``Infinity`` or ``-Infinity`` in the body: not a JSON value, named later by key."""


def loads_body(raw: bytes):
    """The JSON of a request body; a number no TOML value holds is kept as a marker that
    :func:`check_body` names by key. :class:`PatchError` for text that is not JSON."""
    import json

    def parse_int(text):
        return int(text) if len(text) <= 20 else _BigInt(text)

    try:
        return json.loads(raw.decode("utf-8"), parse_int=parse_int, parse_constant=_Constant)
    except RecursionError:
        raise PatchError("malformed JSON: nested too deep", "") from None
    except (UnicodeDecodeError, ValueError) as exc:       # JSONDecodeError is a ValueError
        raise PatchError(f"malformed JSON: {exc}", "") from None


def check_body(body) -> None:
    """:class:`PatchError` 400 naming the key of the first value of ``body`` that no scene key takes:
    null, an integer outside 64 bits, NaN or an infinity, nesting deeper than ``MAX_DEPTH``."""
    stack = [(body, "", 0)]
    while stack:
        v, key, depth = stack.pop()
        where = key or "the body"
        if depth > MAX_DEPTH:
            raise PatchError(f"{where}: nested deeper than {MAX_DEPTH} levels; expected the values of scene keys",
                             key)
        if v is None:
            raise PatchError(f"{where}: got null; expected a value (a number, a string, an array or an object)", key)
        if isinstance(v, _BigInt):
            raise PatchError(f"{where}: got an integer of {len(v.lstrip('-'))} digits; expected an integer from "
                             f"{INT_RANGE[0]} to {INT_RANGE[1]}", key)
        if isinstance(v, _Constant):
            raise PatchError(f"{where}: got {v}; expected a finite number", key)
        if isinstance(v, bool) or isinstance(v, str):
            continue
        if isinstance(v, int) and not INT_RANGE[0] <= v <= INT_RANGE[1]:
            got = v if v.bit_length() <= 128 else f"an integer of about {int(v.bit_length() * 0.30103) + 1} digits"
            raise PatchError(f"{where}: got {got}; expected an integer from {INT_RANGE[0]} to {INT_RANGE[1]}", key)
        if isinstance(v, float) and not math.isfinite(v):
            raise PatchError(f"{where}: got {v}; expected a finite number", key)
        if isinstance(v, dict):
            stack.extend((x, f"{key}.{k}" if key else str(k), depth + 1) for k, x in reversed(v.items()))
        elif isinstance(v, list):
            stack.extend((x, f"{key}[{j}]", depth + 1) for j, x in reversed(list(enumerate(v))))


def owned_file(folder: Path, ref: str) -> bool:
    """Whether ``ref`` (``"a.png"``, ``"art.psd#2"``) names, relative to ``folder``, a regular file that
    lies inside ``folder`` once every link is followed."""
    if not isinstance(ref, str) or not ref or "\0" in ref or len(ref) > 4096:
        return False
    base = ref.rsplit("#", 1)[0] if "#" in ref else ref
    pp = PurePosixPath(base)
    if not base or pp.is_absolute() or ".." in pp.parts or base.startswith(("\\", "~")) or \
            re.match(r"[A-Za-z]:", base):
        return False
    try:
        root = folder.resolve(strict=True)
        real = (root / base).resolve(strict=True)
        real.relative_to(root)
        return stat.S_ISREG(os.stat(real).st_mode)
    except (OSError, ValueError, RuntimeError):
        return False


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
                if table == "scene" and k == "background" and isinstance(v, str):
                    self._check_owned(v, f"{table}.{k}", (self.saved.get("scene") or {}).get(k))
                target[k] = v

    def _check_owned(self, ref: str, key: str, as_saved) -> None:
        """A file a PATCH names: inside the scene's folder (or the one the file on disk names there
        already); the same message whatever is, or is not, at the path."""
        if ref == as_saved or owned_file(self.path.parent, ref):
            return
        raise PatchError(f"{key}: {NOT_OWNED}", key)

    def _apply_skeletons(self, doc: dict, patch: dict) -> None:
        edits = patch.get("skeletons")
        if edits is None:
            return
        if not isinstance(edits, dict):
            raise PatchError("skeletons: expected an object {NAME: {key: value}}", "skeletons")
        if len(edits) > MAX_TABLES:
            raise PatchError(f"skeletons: {len(edits)} skeletons; expected at most {MAX_TABLES} in one request",
                             "skeletons")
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
        for part, items in (("add", add), ("remove", remove)):
            if len(items) > MAX_TABLES:
                raise PatchError(f"{part}: {len(items)} skeletons; expected at most {MAX_TABLES} in one request",
                                 part)
        self._name_all(doc)
        tables = skeleton_tables(doc)
        for k, name in enumerate(remove):
            if not isinstance(name, str):
                raise PatchError(f"remove: got {name!r}; expected skeleton names", "remove")
            if name in remove[:k]:
                raise PatchError(f"remove.{name}: named twice; expected each skeleton once", f"remove.{name}")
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

    @staticmethod
    def is_empty(patch) -> bool:
        """Whether ``patch`` (checked by :func:`check_body`) changes nothing: ``{}``, or only empty parts."""
        kinds = {"scene": dict, "wind": dict, "skeletons": dict, "add": list, "remove": list}
        return isinstance(patch, dict) and all(isinstance(v, kinds.get(k, ())) and not v for k, v in patch.items())

    def patch(self, patch) -> tuple:
        """Apply ``patch`` to a copy of the document; (new document, its Scene, its rig) or
        :class:`PatchError`."""
        check_body(patch)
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

    def save(self) -> dict:
        """Rewrite the scene file (tomlkit; a temporary beside it with the file's mode, owner and group,
        renamed over it); returns ``{"saved": PATH}`` and, when the file had other hard links, a
        ``note`` saying they keep the old text. :class:`PatchError` 409 when the file changed on disk
        since it was loaded or last saved, or the scene is read-only; 409 or 507 naming the OS error
        when it cannot be written: the file is as it was and the edits stay, for a later Save."""
        if self.read_only:
            raise PatchError(self.read_only, "", 409)
        try:
            disk = self.path.read_bytes()
        except OSError as exc:
            raise PatchError(f"{self.path}: cannot read the scene file: {exc.strerror or exc}; nothing written, "
                             "the edits are kept: Save again once it is back", "", 409) from None
        if hashlib.sha256(disk).hexdigest() != self.disk_sha:
            raise PatchError(f"{self.path}: the file changed on disk since the preview loaded or saved it; "
                             "nothing written (restart the preview to edit the new file)", "", 409)
        from .tomledit import rewrite

        try:
            text = rewrite(self.base_text, self.saved, self.doc)
            same = tomllib.loads(text) == self.doc       # the rewrite holds exactly the edited values
        except Exception as exc:         # noqa: BLE001 -- a layout the rewrite does not know: refused, kept
            same, text = False, f"{type(exc).__name__}: {exc}"
        if not same:
            raise PatchError(f"{self.path}: the edited scene cannot be written back in place; nothing written, "
                             "the edits are kept", "", 409)
        data = text.encode("utf-8")
        links = _write_keeping(self.path, data)
        self.base_text, self.disk_sha = text, hashlib.sha256(data).hexdigest()
        self.saved = copy.deepcopy(self.doc)
        out = {"saved": str(self.path)}
        if links > 1:
            out["note"] = (f"{self.path} had {links - 1} other hard link(s); Save wrote a new file under this "
                           "name (written whole, then renamed over the old one), so the other links keep the "
                           "text as it was")
        return out


def _write_keeping(path: Path, data: bytes) -> int:
    """Write ``data`` to ``path`` by a temporary in its folder that takes the file's mode, owner and
    group, fsync, then rename over it; return the old file's link count. :class:`PatchError` naming
    the OS error (nothing changed, the temporary removed) when any step fails."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.save-tmp")
    fd = None
    try:
        st = os.stat(path)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            if n <= 0:
                raise OSError(errno.EIO, "the system wrote no bytes")
            view = view[n:]
        if (st.st_uid, st.st_gid) != (os.fstat(fd).st_uid, os.fstat(fd).st_gid):
            try:
                os.fchown(fd, st.st_uid, st.st_gid)
            except PermissionError:
                raise PatchError(f"{path}: cannot keep the file's owner and group (uid {st.st_uid}, gid "
                                 f"{st.st_gid}) on a new file as uid {os.geteuid()}; nothing written, the edits "
                                 "are kept", "", 409) from None
        os.fchmod(fd, stat.S_IMODE(st.st_mode))     # after chown, which clears set-id bits
        os.fsync(fd)
        if os.fstat(fd).st_size != len(data):
            raise OSError(errno.EIO, "the written file has another size")
        fd, _fd = None, fd
        os.close(_fd)
        os.replace(tmp, path)
        tmp = None
        try:
            dfd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass
        return st.st_nlink
    except OSError as exc:
        code = errno.errorcode.get(exc.errno, "")
        status = 507 if exc.errno in (errno.ENOSPC, errno.EDQUOT) else 409
        raise PatchError(f"{path}: cannot write the scene file: {exc.strerror or exc}"
                         f"{f' ({code})' if code else ''}; nothing written: the file is as it was and the "
                         "edits are kept; Save again once it can be written", "", status) from None
    finally:
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
