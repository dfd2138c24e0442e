"""Style-preserving rewrite of a scene file: the edited values put into the file's own TOML document.

tomlkit keeps comments, key order, blank lines and the way each untouched value is written; only the
keys whose values differ between the document as the file holds it (``old``) and the edited one
(``new``) are set, removed or added. Skeleton tables are matched by name (the preview never renames
one): a removed skeleton's table goes, a new one is appended to its layer's array.
"""

from __future__ import annotations

import tomlkit

from ..scene.model import default_skeleton_name


def _value(v):
    """A tomlkit item for a plain value: arrays inline (``points = [[x, y], ...]``)."""
    item = tomlkit.item(v)
    if isinstance(v, list) and hasattr(item, "multiline"):
        item.multiline(False)
    return item


def _new_table(values: dict):
    tb = tomlkit.table()
    for k, v in values.items():
        tb[k] = _value(v)
    tb.add(tomlkit.nl())
    return tb


def _sync_table(target, old: dict, new: dict) -> None:
    for k in [k for k in old if k not in new]:
        del target[k]
    for k, v in new.items():
        if k in old and old[k] == v and type(old[k]) is type(v):
            continue
        if k in old and isinstance(v, dict) and isinstance(old[k], dict):
            _sync_table(target[k], old[k], v)
        elif k == "skeletons" and isinstance(v, list) and isinstance(old.get(k), list):
            _sync_skeletons(target, old[k], v)
        elif k == "layers" and isinstance(v, list) and isinstance(old.get(k), list) and len(v) == len(old[k]):
            for t, o, n in zip(target[k], old[k], v):
                _sync_table(t, o, n)
        elif isinstance(v, dict):
            target[k] = _new_table(v)
        else:
            target[k] = _value(v)


def _names(tables, layer_name: str) -> list:
    return [t.get("name", default_skeleton_name(layer_name, j)) if isinstance(t, dict) else None
            for j, t in enumerate(tables)]


def _sync_skeletons(layer_target, old: list, new: list) -> None:
    layer_name = layer_target.get("name", "")
    if not old:
        aot = tomlkit.aot()
        for t in new:
            aot.append(_new_table(t))
        layer_target["skeletons"] = aot
        return
    aot = layer_target["skeletons"]
    old_names = _names(old, layer_name)
    new_names = [t.get("name") for t in new]
    kept = set(new_names)
    for j in reversed(range(len(old))):
        if old_names[j] not in kept:
            del aot[j]
    by_name = {n: t for n, t in zip(old_names, old) if n in kept}
    j = 0
    for t, name in zip(new, new_names):
        if name in by_name:
            _sync_table(aot[j], by_name[name], t)
            j += 1
        else:
            aot.append(_new_table(t))


def rewrite(text: str, old: dict, new: dict) -> str:
    """``text`` (a TOML document whose values are ``old``) with the values of ``new`` put in place."""
    doc = tomlkit.parse(text)
    _sync_table(doc, old, new)
    return tomlkit.dumps(doc)
