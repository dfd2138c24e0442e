"""Writing scene files: the one TOML writer of the scene files dyntex-cl makes (tomli-w).

``dyntex demo`` (:mod:`dyntex_cl.demo.painter`), ``dyntex skeletonize``
(:func:`dyntex_cl.scene.skeletonize.write_scene`) and the preview's validation of an edited document
(:mod:`dyntex_cl.preview.session`) write their TOML here. tomli-w writes a document's values in
the shortest form that reads back to the same values, in the document's key order, and nothing else
(the same text for the same document). The preview's Save is not a writer of new files: it edits the
scene file in place with tomlkit (:mod:`dyntex_cl.preview.tomledit`), keeping its comments and layout.
"""

from __future__ import annotations

from pathlib import Path

import tomli_w


def toml_text(doc: dict, header: str = "") -> str:
    """``doc`` (plain dicts, lists, strings, ints, floats, bools) as TOML text, after the comment lines
    of ``header`` (each written ``# line``; none when empty).

    Raises TypeError for a value TOML cannot hold (None, an object).
    """
    lead = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    return (lead + "\n" if lead else "") + tomli_w.dumps(doc)


def write_scene_file(path, doc: dict, header: str = "") -> Path:
    """Write :func:`toml_text` of ``doc`` to ``path``: whole and checked under its name, or not at all."""
    from ..io.writer import write_bytes_atomic

    path = Path(path)
    write_bytes_atomic(path, toml_text(doc, header).encode("utf-8"))
    return path
