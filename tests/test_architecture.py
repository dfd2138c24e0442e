"""The shape of the code (issue 10): stages import one way, no import cycle (imports inside functions
count), units small enough to hold in one's head, every kernel beside the module that launches it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "dyntex_cl"
MAX_FUNCTION_LINES = 100
MAX_CLASS_LINES = 300
# A stage may import the stages before it, never those after (docs/DESIGN.md). Shared utilities
# (errors, env, color, geometry, _version) and io/ (files in and out) sit below every stage. Above the
# stages, the application's rooms (docs/DESIGN.md, "The house"): the store and the demo, which the
# others build on; the farm, the export and the preview; the commands (which hand chunks to the farm);
# and on top the command line, which only parses and dispatches.
LAYERS = [
    {"_version", "errors", "env", "color", "geometry"},
    {"device", "io"},
    {"scene"},
    {"dynamics"},
    {"pose"},
    {"mesh"},
    {"raster"},
    {"budget", "pipeline"},
    {"store", "demo"},
    {"farm", "export", "preview", "bench"},
    {"commands"},
    {"cli"},
]
ROOMS = {"store", "demo", "farm", "export", "preview", "bench", "commands", "cli"}


def modules() -> dict:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        name = ".".join(rel.parts)
        if name.endswith(".__init__"):
            name = name[: -len(".__init__")]
        out[name] = path
    return out


def imports_of(name: str, path: Path) -> set:
    """Every dyntex_cl module ``name`` imports, at any depth of the file (functions included)."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.startswith("dyntex_cl"):
                found.add(mod)
                for alias in node.names:
                    found.add(f"{mod}.{alias.name}")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("dyntex_cl"):
                    found.add(alias.name)
    return found


def graph() -> dict:
    mods = modules()
    g = {}
    for name, path in mods.items():
        g[name] = {m for m in imports_of(name, path) if m in mods and m != name}
    return g


def layer_of(module: str) -> int:
    part = module.split(".")[1] if module.count(".") else ""
    for i, layer in enumerate(LAYERS):
        if part in layer:
            return i
    return -1


def test_the_import_graph_has_no_cycle():
    g = graph()
    state, stack, cycles = {}, [], []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(g[n]):
            if state.get(m) == 1:
                cycles.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(g):
        if n not in state:
            visit(n)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_stages_import_only_the_stages_before_them():
    bad = []
    for name, deps in graph().items():
        if name == "dyntex_cl" or name == "dyntex_cl.__main__":
            continue                           # the public face and the entry point see everything
        for dep in deps:
            if dep == "dyntex_cl":
                bad.append(f"{name} imports the package face")
            elif layer_of(dep) > layer_of(name):
                bad.append(f"{name} imports {dep}")
    assert not bad, "\n".join(sorted(bad))


def test_rooms_of_one_layer_do_not_import_each_other():
    """The farm, the export and the preview know nothing of each other (nor the store of the demo):
    what two of them share belongs in a room or a stage below both."""
    bad = []
    for name, deps in graph().items():
        for dep in deps:
            a, b = package_of(name), package_of(dep)
            if a != b and a in ROOMS and b in ROOMS and layer_of(name) == layer_of(dep):
                bad.append(f"{name} imports {dep}")
    assert not bad, "\n".join(sorted(bad))


def package_of(module: str) -> str:
    """The package a module belongs to: ``dyntex_cl.X...`` -> X (a top-level module is its own)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _imported_from(name: str, path: Path) -> dict:
    """Local name -> the package it was imported from, for the names a module imports from dyntex_cl."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = {}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                mod = ".".join(base[: len(base) - (node.level - 1)] + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.startswith("dyntex_cl"):
                for alias in node.names:
                    full = f"{mod}.{alias.name}"
                    out[alias.asname or alias.name] = package_of(full if mod == "dyntex_cl" else mod)
    return out


def _owned(name: str, path: Path) -> set:
    """The private names a module defines: functions, classes, module and class variables, attributes it
    assigns (``self._x = ...``). A subclass of another package's class owns none of what it assigns or
    overrides: those are the other package's names."""
    foreign = {k for k, pkg in _imported_from(name, path).items() if pkg != package_of(name)}
    owned = set()

    def visit(node, in_foreign):
        if isinstance(node, ast.ClassDef):
            roots = []
            for base in node.bases:
                while isinstance(base, ast.Attribute):
                    base = base.value
                roots.append(getattr(base, "id", None))
            in_foreign = in_foreign or any(r in foreign for r in roots)
        if not in_foreign:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and _private(node.name):
                owned.add(node.name)
            elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store) and _private(node.id):
                owned.add(node.id)
            elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store) and _private(node.attr):
                owned.add(node.attr)
        for child in ast.iter_child_nodes(node):
            visit(child, in_foreign)

    visit(ast.parse(path.read_text()), False)
    return owned


def private_crossings() -> set:
    """Every ``_name`` imported from another package of dyntex_cl, and every ``._name`` attribute a
    module reaches that its own package does not define but another one does."""
    mods = modules()
    owned = {}
    for name, path in mods.items():
        owned.setdefault(package_of(name), set()).update(_owned(name, path))
    found = set()
    for name, path in mods.items():
        pkg = package_of(name)
        tree = ast.parse(path.read_text())
        here = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here.split(".")
                    mod = ".".join(base[: len(base) - (node.level - 1)] + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                if mod.startswith("dyntex_cl") and package_of(mod) != pkg:
                    found.update(f"{name} imports {mod}.{a.name}" for a in node.names if _private(a.name))
            elif isinstance(node, ast.Attribute) and _private(node.attr) and node.attr not in owned[pkg]:
                others = sorted(p for p, names in owned.items() if p != pkg and node.attr in names)
                if others:
                    found.add(f"{name} reaches .{node.attr} of {'/'.join(others)}")
    return found


# Issue 28's debts: private names of a stage that the application reaches today. Each one is a seam
# to make public (or a forged one to remove); the list may only shrink. A new crossing fails
# test_no_private_name_crosses_a_package_boundary; a paid debt left here fails the test after it.
PRIVATE_CROSSING_DEBTS: set = set()


def test_no_private_name_crosses_a_package_boundary():
    new = private_crossings() - PRIVATE_CROSSING_DEBTS
    assert not new, ("private names used across a package boundary (make the seam public instead):\n"
                     + "\n".join(sorted(new)))


def test_the_list_of_private_crossing_debts_only_names_open_ones():
    paid = PRIVATE_CROSSING_DEBTS - private_crossings()
    assert not paid, "paid debts, remove them from PRIVATE_CROSSING_DEBTS:\n" + "\n".join(sorted(paid))

def test_units_are_small():
    big = []
    for name, path in modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                lines = node.end_lineno - node.lineno + 1
                limit = MAX_CLASS_LINES if isinstance(node, ast.ClassDef) else MAX_FUNCTION_LINES
                if lines > limit:
                    big.append(f"{name}.{node.name}: {lines} lines (limit {limit})")
    assert not big, "\n".join(big)


KERNELS = PACKAGE.parent / "kernels"


@pytest.mark.parametrize("source", sorted(p.relative_to(KERNELS).as_posix() for p in KERNELS.rglob("*")
                                          if p.suffix in (".cl", ".h")) or ["none"])
def test_each_kernel_is_built_by_a_module_of_its_stage(source):
    """kernels/<stage>/X.cl is built by a module of dyntex_cl/<stage>/ (it names "<stage>/X.cl");
    a header is included by a kernel of its stage, or is common.h (every build's include path)."""
    path = KERNELS / source
    stage = path.parent.name
    assert (PACKAGE / stage / "__init__.py").is_file(), f"kernels/{stage}/ names no stage of dyntex_cl"
    if source.endswith(".h"):
        if source != "device/common.h":
            users = [p for p in KERNELS.rglob("*.c[lh]") if p != path and f'#include "{path.name}"' in p.read_text()]
            assert users, f"no kernel includes {source}"
        return
    users = [p for p in (PACKAGE / stage).glob("*.py") if f'"{source}"' in p.read_text()]
    assert users, f"no module in dyntex_cl/{stage}/ builds kernels/{source}"


def test_no_kernel_source_inside_the_package():
    stray = sorted(str(p) for p in PACKAGE.rglob("*") if p.suffix in (".cl", ".h"))
    assert not stray, f"kernel sources belong in kernels/<stage>/: {stray}"


def test_setup_cfg_lists_every_subpackage():
    import configparser

    cfg = configparser.ConfigParser()
    cfg.read(PACKAGE.parent / "setup.cfg")
    listed = set(cfg["options"]["packages"].split())
    found = {".".join(p.parent.relative_to(PACKAGE.parent).parts) for p in PACKAGE.rglob("__init__.py")}
    assert found | {"dyntex_cl.kernels"} == listed


def test_no_path_outside_the_repository_is_cited():
    bad = [str(p) for p in list(PACKAGE.rglob("*.py")) + list(KERNELS.rglob("*.cl")) + list(KERNELS.rglob("*.h"))
           if "shared/docs" in p.read_text() or "STYLE.md" in p.read_text()]
    assert not bad, bad


# One declaration per kernel of its arguments (issue 28): every kernel's signature in kernels/ against its
# KernelArgs (device/kernels.py) in the module that launches it, so that the two cannot drift.
_CL_SCALARS = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
               "long": "i8", "ulong": "u8", "half": "f2", "float": "f4", "double": "f8"}


def cl_signatures() -> dict:
    """(file, kernel) -> [(name, is_buffer, element type or None for a -D macro / struct name)] of every
    ``__kernel`` in kernels/, parsed from the source (comments dropped)."""
    import re

    out = {}
    for path in sorted(KERNELS.rglob("*.cl")):
        text = re.sub(r"//[^\n]*|/\*.*?\*/", " ", path.read_text(), flags=re.S)
        for m in re.finditer(r"__kernel\s+(?:__attribute__\s*\(\(.*?\)\)\s*)*void\s+(\w+)\s*\((.*?)\)", text, re.S):
            params = []
            for part in m.group(2).split(","):
                words = part.replace("*", " * ").split()
                buffer = "*" in words
                words = [w for w in words if w not in ("__global", "global", "const", "restrict", "*")]
                *types, name = words
                assert len(types) == 1, f"{path.name}:{m.group(1)}: cannot read parameter {part.strip()!r}"
                params.append((name, buffer, types[0]))
            out[(path.relative_to(KERNELS).as_posix(), m.group(1))] = params
    return out


def declared_kernel_args() -> dict:
    import importlib

    for name in modules():
        path = PACKAGE.parent / (name.replace(".", "/") + ".py")
        if not path.is_file():
            path = path.with_suffix("") / "__init__.py"
        if "KernelArgs(" in path.read_text():
            importlib.import_module(name)
    from dyntex_cl.device.kernels import DECLARED

    return dict(DECLARED)


def test_every_kernel_declares_its_arguments_as_its_source_names_them():
    import re

    import numpy as np

    from dyntex_cl.device.kernels import Buf

    sigs, decls = cl_signatures(), declared_kernel_args()
    assert len(sigs) >= 18                                     # the parser finds them all
    assert sorted(sigs) == sorted(decls), "kernels without a KernelArgs, or KernelArgs of no kernel"
    bad = []
    for key, params in sigs.items():
        decl = decls[key]
        where = f"{key[0]}:{key[1]}"
        if [p[0] for p in params] != list(decl.names):
            bad.append(f"{where}: the kernel takes {[p[0] for p in params]}, declared {list(decl.names)}")
            continue
        for (name, buffer, ctype), (_, kind) in zip(params, decl.args):
            base = re.sub(r"\d+$", "", ctype)                     # float2 -> float: the element's scalar
            scalar = _CL_SCALARS.get(base)
            if buffer != isinstance(kind, Buf):
                bad.append(f"{where}: {name} is {'a buffer' if buffer else 'a scalar'} in the kernel")
            elif buffer:
                want = np.dtype(scalar) if scalar else None        # a -D macro type: unchecked
                if kind.dtype != want:
                    bad.append(f"{where}: {name} is {ctype} *, declared {kind}")
            elif scalar is not None:
                if kind != np.dtype(scalar):
                    bad.append(f"{where}: {name} is {ctype}, declared {kind}")
            elif kind.names is None:
                bad.append(f"{where}: {name} is the struct {ctype}, declared {kind}")
    assert not bad, "\n".join(bad)
