"""Style-preserving rewrite of a scene file: the edited values put into the file's own TOML document.

tomlkit keeps comments, key order, blank lines and the way each untouched value is written; only the
keys whose values differ between the document as the file holds it (``old``) and the edited one
(``new``) are set, removed or added, each in the form the file gives its table: a ``[table]``, an
inline table ``{...}``, dotted keys ``scene.fps = 12``. Skeleton tables are matched by name, an unnamed
one by its default name ``LAYER-J`` (the preview never renames one; removing or adding one names them
all first): a removed skeleton's table goes, a new one is appended to its layer's array, as a
``[[layers.skeletons]]`` table or an inline ``{...}`` as the array is written.
"""

from __future__ import annotations

import tomlkit
from tomlkit.items import AoT, Array, InlineTable

from ..scene.model import default_skeleton_name


def _inline(v):
    """``v`` as a tomlkit value for an inline position: tables as ``{...}``, arrays on one line."""
    if isinstance(v, dict):
        it = tomlkit.inline_table()
        for k, x in v.items():
            it[k] = _inline(x)
        return it
    if isinstance(v, list):
        arr = tomlkit.array()
        for x in v:
            arr.append(_inline(x))
        arr.multiline(False)
        return arr
    return tomlkit.item(v)


def _value(v, inline: bool):
    """A tomlkit item for a plain value set in a table (``inline``: a table written ``{...}``)."""
    if isinstance(v, dict) and not inline:
        return _new_table(v)
    return _inline(v)


def _new_table(values: dict):
    tb = tomlkit.table()
    for k, v in values.items():
        tb[k] = _inline(v)
    tb.add(tomlkit.nl())
    return tb


def _is_inline(target) -> bool:
    return isinstance(target, InlineTable)


def _same(a, b) -> bool:
    """Equal values of equal types, arrays and tables element by element (1 and 1.0 differ in a file)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _sync_table(target, old: dict, new: dict, layer_name: str | None = None) -> None:
    """Make the tomlkit table ``target`` (whose values are ``old``) hold ``new``. ``layer_name``: set when
    ``target`` is a ``[[layers]]`` table, whose ``skeletons`` array is matched by name."""
    for k in [k for k in old if k not in new]:
        del target[k]
    for k, v in new.items():
        o = old.get(k)
        if k in old and _same(o, v):
            continue
        if isinstance(v, dict) and isinstance(o, dict):
            _sync_table(target[k], o, v)
        elif layer_name is not None and k == "skeletons" and isinstance(v, list):
            _sync_skeletons(target, o if isinstance(o, list) else None, v, layer_name)
        elif k == "layers" and layer_name is None and isinstance(v, list) and isinstance(o, list) and \
                len(v) == len(o) and all(isinstance(t, dict) for t in v + o):
            for il, (t, ot, nt) in enumerate(zip(target[k], o, v)):
                _sync_table(t, ot, nt, nt.get("name", f"layer{il}"))
        else:
            target[k] = _value(v, _is_inline(target))


def _names(tables, layer_name: str) -> list:
    return [t.get("name", default_skeleton_name(layer_name, j)) if isinstance(t, dict) else None
            for j, t in enumerate(tables)]


def _sync_skeletons(layer_target, old: list | None, new: list, layer_name: str) -> None:
    arr = layer_target.get("skeletons") if old is not None else None
    if not isinstance(arr, (AoT, Array)):
        # no array yet (or not one the file writes as such): a new one, as the layer's table is written
        if _is_inline(layer_target):
            layer_target["skeletons"] = _inline(new)
        else:
            aot = tomlkit.aot()
            for t in new:
                aot.append(_new_table(t))
            layer_target["skeletons"] = aot
        return
    old_names, new_names = _names(old, layer_name), _names(new, layer_name)
    kept = set(new_names)
    for j in reversed(range(len(old))):
        if old_names[j] not in kept:
            del arr[j]
    by_name = {n: t for n, t in zip(old_names, old) if n in kept}
    j = 0
    for t, name in zip(new, new_names):
        if name in by_name:
            _sync_table(arr[j], by_name.pop(name), t)
            j += 1
        elif isinstance(arr, AoT):
            arr.append(_new_table(t))
        else:
            arr.append(_inline(t))


def rewrite(text: str, old: dict, new: dict) -> str:
    """``text`` (a TOML document whose values are ``old``) with the values of ``new`` put in place."""
    doc = tomlkit.parse(text)
    _sync_table(doc, old, new)
    return tomlkit.dumps(doc)
