"""Drawn rigs: skeletons read from an SVG drawn over the artwork in any vector editor.

A layer with ``skeletons = "rig.svg"`` takes its skeletons from the
``<polyline>``, ``<line>`` and ``<path>`` elements of that file: one skeleton
per (sub)path, named by the element's ``id`` (``name-0``, ``name-1``... when a
path has several subpaths), root at its first point. Curves (C/S/Q/T/A) are
flattened to within ``FLATTEN_TOL_PX`` of the true curve.

Coordinates
-----------
SVG user units are mapped to pixels the way a browser maps them to CSS
pixels: ``viewBox`` onto ``width`` x ``height`` (``px``, ``mm``, ``in``... at
96 px per inch) with ``preserveAspectRatio``, then every ``transform`` of the
element and its groups (``matrix``, ``translate``, ``scale``, ``rotate``,
``skewX``, ``skewY``). The result is in pixels of the artwork the rig was drawn
over: the image itself for a single image, the canvas for a layer of a PSD,
OpenRaster or EXR file; the scene subtracts the layer's position on that
canvas to get layer pixels.

Which elements belong to which layer
------------------------------------
A ``<g>`` whose ``id`` or ``inkscape:label`` is a layer's name (an Inkscape
layer named after it, say) holds that layer's skeletons. An SVG without such
groups belongs whole to the one layer that uses it. Hidden elements
(``display:none``, as Inkscape hides layers) and everything inside ``<defs>``,
``<clipPath>``, ``<mask>``, ``<symbol>``, ``<marker>`` and ``<pattern>`` are
not skeletons; neither are images, text or closed shapes (``<rect>``,
``<circle>``...).

Kinematic parameters
--------------------
``data-frequency``, ``data-amplitude``, ``data-damping-time``, ``data-lean``,
``data-modes``, ``data-base-excitation`` and ``data-parent`` (a skeleton name)
on an element, or on a group holding it (the nearest wins), set that
skeleton's parameters; what they leave out comes from the layer's defaults
(see :mod:`dyntex_cl.scene.skeletonize`).

Examples
--------
>>> rig = read_svg_rig("rig.svg")                          # doctest: +SKIP
>>> [(s.name, len(s.points)) for s in rig.skeletons]       # doctest: +SKIP
[('stem', 7), ('twig', 2)]
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, did_you_mean
from ..geometry import simplify_polyline

FLATTEN_TOL_PX = 0.2      # curves are flattened to within this distance, in pixels
_MAX_SAMPLES = 4096       # per curve segment

SVG_NS = "http://www.w3.org/2000/svg"
INKSCAPE_NS = "http://www.inkscape.org/namespaces/inkscape"
_LABEL = f"{{{INKSCAPE_NS}}}label"
_SKIP_CONTAINERS = {"defs", "clipPath", "mask", "symbol", "marker", "pattern", "metadata", "title", "desc"}
_CSS_PX = {"": 1.0, "px": 1.0, "in": 96.0, "cm": 96.0 / 2.54, "mm": 96.0 / 25.4, "q": 96.0 / 101.6,
           "pt": 96.0 / 72.0, "pc": 16.0}

# data-* attribute -> (scene key, type)
DATA_ATTRS = {
    "data-frequency": ("frequency", float),
    "data-amplitude": ("amplitude", float),
    "data-damping-time": ("damping_time", float),
    "data-lean": ("lean", float),
    "data-modes": ("modes", int),
    "data-base-excitation": ("base_excitation", float),
    "data-parent": ("parent", str),
}


@dataclass(frozen=True)
class SvgSkeleton:
    """One skeleton drawn in an SVG.

    Attributes
    ----------
    name : str
    points : ndarray (N, 2) float64
        Root first, in pixels of the artwork the SVG was drawn over.
    params : dict
        Scene keys (``frequency``, ``parent``...) set by ``data-*`` attributes.
    groups : tuple of frozenset
        For each enclosing ``<g>``, outermost first, the names it answers to (id, label).
    where : str
        ``file: <path id="...">`` for messages.
    """

    name: str
    points: np.ndarray
    params: dict
    groups: tuple
    where: str


@dataclass(frozen=True)
class SvgRig:
    path: Path
    size_px: tuple                      # viewport (width, height) in pixels
    skeletons: tuple = field(default=())

    def group_names(self) -> set:
        """Every name a group holding a skeleton answers to."""
        return {n for s in self.skeletons for g in s.groups for n in g}


# ---------------------------------------------------------------------------
# small parsers


_NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


# Figures a drawn rig may use. Coordinates, lengths and transform arguments within
# SVG_MAX_NUMBER; the accumulated transform scales by at most SVG_MAX_SCALE and moves by at most
# SVG_MAX_TRANSLATE px, so that a curve's samples (which grow with its size in pixels) stay few and
# every point stays finite; the scene then holds the points to its own +-1e6 px.
SVG_MAX_NUMBER = 1.0e6
SVG_MAX_SCALE = 1.0e4
SVG_MAX_TRANSLATE = 1.0e7
SVG_MAX_DEPTH = 64          # nested <g>/<svg>/<a>/<switch>; deeper is a hostile file, not a drawing


def _fail(path, msg):
    raise InputError(f"{path}: {msg}")


def _bounded(values, where: str) -> list:
    """``values`` if every one is finite and within +-SVG_MAX_NUMBER, else an InputError naming them."""
    for v in values:
        if not -SVG_MAX_NUMBER <= v <= SVG_MAX_NUMBER:          # also refuses nan and inf
            raise InputError(f"{where}: got the number {v!r}; expected finite numbers within "
                             f"+-{SVG_MAX_NUMBER:g}")
    return values


def _length_px(text, path, what) -> float | None:
    """An SVG length in CSS pixels; None for a missing or percentage length (no absolute size)."""
    if text is None or not text.strip() or text.strip().endswith("%"):
        return None
    m = re.fullmatch(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([a-zA-Z]*)\s*", text)
    if not m or m.group(2).lower() not in _CSS_PX:
        _fail(path, f"<svg {what}='{text}'>: expected a length in px, mm, cm, in, pt or pc")
    _bounded([float(m.group(1))], f"{path}: <svg {what}='{text.strip()[:40]}'>")
    return float(m.group(1)) * _CSS_PX[m.group(2).lower()]


def _numbers(text: str, where: str = "SVG") -> list:
    return _bounded([float(t) for t in _NUM.findall(text or "")], where)


def _matrix(a, b, c, d, e, f) -> np.ndarray:
    return np.array([[a, c, e], [b, d, f], [0.0, 0.0, 1.0]])


def parse_transform(text: str | None, where: str = "transform") -> np.ndarray:
    """The 3x3 matrix of an SVG ``transform`` attribute (a list of transform functions, applied right to left).

    Read here rather than by svgelements' ``Matrix``: that one takes an unknown function or
    trailing junk as the identity where a rig drawn wrong must be refused, and composes a list
    in another order of operations, which moves rig points in their last bits.

    >>> parse_transform("translate(10, 5) scale(2)") @ [1, 1, 1]
    array([12.,  7.,  1.])
    """
    m = np.eye(3)
    if not text or not text.strip():
        return m
    pos = 0
    for fn in re.finditer(r"\s*,?\s*([a-zA-Z]+)\s*\(([^)]*)\)\s*", text):
        if fn.start() != pos:
            break
        pos = fn.end()
        name, args = fn.group(1), _numbers(fn.group(2), f"{where}: transform '{fn.group(0).strip()[:60]}'")
        n = len(args)
        if name == "matrix" and n == 6:
            t = _matrix(*args)
        elif name == "translate" and n in (1, 2):
            t = _matrix(1, 0, 0, 1, args[0], args[1] if n == 2 else 0.0)
        elif name == "scale" and n in (1, 2):
            t = _matrix(args[0], 0, 0, args[1] if n == 2 else args[0], 0, 0)
        elif name == "rotate" and n in (1, 3):
            a = math.radians(args[0])
            t = _matrix(math.cos(a), math.sin(a), -math.sin(a), math.cos(a), 0, 0)
            if n == 3:
                cx, cy = args[1], args[2]
                t = _matrix(1, 0, 0, 1, cx, cy) @ t @ _matrix(1, 0, 0, 1, -cx, -cy)
        elif name == "skewX" and n == 1:
            t = _matrix(1, 0, math.tan(math.radians(args[0])), 1, 0, 0)
        elif name == "skewY" and n == 1:
            t = _matrix(1, math.tan(math.radians(args[0])), 0, 1, 0, 0)
        else:
            raise InputError(f"{where}: '{name}({fn.group(2).strip()})' is not an SVG transform "
                             "(matrix(6), translate(1-2), scale(1-2), rotate(1 or 3), skewX(1), skewY(1))")
        m = m @ t
    if text[pos:].strip():
        raise InputError(f"{where}: cannot read the transform '{text.strip()}' from '{text[pos:].strip()}'")
    return m


def _viewport(root, path) -> tuple:
    """(matrix from user units to pixels, (width_px, height_px)) of the outermost <svg>.

    As a browser maps them (SVG 1.1, 7.8 and 7.10); written here for the checked lengths and the
    messages of the range checks, and for the matrix of :func:`parse_transform`'s form.
    """
    w = _length_px(root.get("width"), path, "width")
    h = _length_px(root.get("height"), path, "height")
    vb = root.get("viewBox")
    if vb is None:
        if w is None or h is None:
            _fail(path, "the <svg> element has neither width and height nor a viewBox, so its size in pixels "
                  "is unknown")
        return np.eye(3), (w, h)
    vals = _numbers(vb, f"{path}: <svg viewBox>")
    if len(vals) != 4 or vals[2] <= 0 or vals[3] <= 0:
        _fail(path, f"<svg viewBox='{vb}'>: expected four numbers 'min-x min-y width height', width and height > 0")
    vx, vy, vw, vh = vals
    if w is None and h is None:
        w, h = vw, vh                          # no size: one user unit is one pixel
    elif w is None:
        w = h * vw / vh
    elif h is None:
        h = w * vh / vw
    sx, sy = w / vw, h / vh
    par = (root.get("preserveAspectRatio") or "xMidYMid meet").split()
    align = par[0] if par else "xMidYMid"
    if align != "none":
        s = max(sx, sy) if len(par) > 1 and par[1] == "slice" else min(sx, sy)
        fx = {"xMin": 0.0, "xMid": 0.5, "xMax": 1.0}.get(align[:4], 0.5)
        fy = {"YMin": 0.0, "YMid": 0.5, "YMax": 1.0}.get(align[4:], 0.5)
        tx, ty = fx * (w - s * vw), fy * (h - s * vh)
        sx = sy = s
    else:
        tx = ty = 0.0
    return _matrix(sx, 0, 0, sy, tx - sx * vx, ty - sy * vy), (w, h)


def _hidden(el) -> bool:
    style = (el.get("style") or "").replace(" ", "")
    return el.get("display") == "none" or el.get("visibility") == "hidden" or "display:none" in style


# ---------------------------------------------------------------------------
# path data


def _path_tokens(d: str, where: str):
    """Commands and numbers of path data; arc flags may be written without separators ("a1 1 0 01 5 5")."""
    tokens = []
    i, n = 0, len(d)
    num = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
    while i < n:
        c = d[i]
        if c in " \t\r\n,":
            i += 1
        elif c.isalpha():
            if c not in "MmLlHhVvCcSsQqTtAaZz":
                raise InputError(f"{where}: path command '{c}' is not SVG path data")
            tokens.append(c)
            i += 1
        else:
            m = num.match(d, i)
            if not m:
                raise InputError(f"{where}: cannot read path data at '{d[i:i + 12]}'")
            tokens.append(m.group(0))
            i = m.end()
    return tokens


_ARGS = {"M": 2, "L": 2, "H": 1, "V": 1, "C": 6, "S": 4, "Q": 4, "T": 2, "A": 7, "Z": 0}


def _cubic(p0, p1, p2, p3, t):
    u = 1 - t
    return (u ** 3)[:, None] * p0 + (3 * u * u * t)[:, None] * p1 + (3 * u * t * t)[:, None] * p2 + (t ** 3)[:, None] * p3


def _arc_points(p0, rx, ry, phi_deg, large, sweep, p1, t):
    """Points of an elliptical arc (SVG implementation notes F.6: endpoint to centre parameterisation)."""
    rx, ry = abs(rx), abs(ry)
    if rx == 0 or ry == 0 or np.allclose(p0, p1):
        return np.outer(1 - t, p0) + np.outer(t, p1)
    phi = math.radians(phi_deg)
    c, s = math.cos(phi), math.sin(phi)
    dx, dy = (p0 - p1) / 2
    x1, y1 = c * dx + s * dy, -s * dx + c * dy
    lam = (x1 / rx) ** 2 + (y1 / ry) ** 2
    if lam > 1:                                  # radii too small: scale them up (F.6.6)
        rx, ry = rx * math.sqrt(lam), ry * math.sqrt(lam)
    num = rx * rx * ry * ry - rx * rx * y1 * y1 - ry * ry * x1 * x1
    den = rx * rx * y1 * y1 + ry * ry * x1 * x1
    k = math.sqrt(max(num, 0.0) / den) * (-1 if large == sweep else 1)
    cx1, cy1 = k * rx * y1 / ry, -k * ry * x1 / rx
    cx = c * cx1 - s * cy1 + (p0[0] + p1[0]) / 2
    cy = s * cx1 + c * cy1 + (p0[1] + p1[1]) / 2

    def angle(ux, uy, vx, vy):
        return math.atan2(ux * vy - uy * vx, ux * vx + uy * vy)

    th1 = angle(1, 0, (x1 - cx1) / rx, (y1 - cy1) / ry)
    dth = angle((x1 - cx1) / rx, (y1 - cy1) / ry, (-x1 - cx1) / rx, (-y1 - cy1) / ry)
    if not sweep and dth > 0:
        dth -= 2 * math.pi
    elif sweep and dth < 0:
        dth += 2 * math.pi
    th = th1 + dth * t
    return np.stack([cx + rx * c * np.cos(th) - ry * s * np.sin(th),
                     cy + rx * s * np.cos(th) + ry * c * np.sin(th)], axis=1)


def _sample(fn, n: int) -> np.ndarray:
    """``n`` uniform parameter steps of a curve; the first point (the current point) is left out."""
    return fn(np.linspace(0.0, 1.0, int(min(max(n, 1), _MAX_SAMPLES)) + 1)[1:])


def _cubic_steps(ctrl: np.ndarray, m: np.ndarray) -> int:
    """Uniform steps that keep a cubic within FLATTEN_TOL_PX / 2 of its chords, in pixels (Wang's bound:
    n = sqrt(3 * 2 / 8 * max |P_i - 2 P_i+1 + P_i+2| / tol))."""
    cp = ctrl @ m[:2, :2].T
    dd = np.hypot(*(cp[:-2] - 2 * cp[1:-1] + cp[2:]).T).max()
    return int(math.ceil(math.sqrt(0.75 * dd / (FLATTEN_TOL_PX / 2)))) if dd > 0 else 1


def _arc_steps(rx: float, ry: float, sweep_rad: float, m: np.ndarray) -> int:
    """Uniform steps that keep an arc within FLATTEN_TOL_PX / 2 of its chords: sagitta r (1 - cos(a / 2))."""
    r = max(abs(rx), abs(ry)) * float(np.linalg.norm(m[:2, :2], 2))
    if r <= FLATTEN_TOL_PX / 2:
        return 1
    step = 2.0 * math.acos(1.0 - (FLATTEN_TOL_PX / 2) / r)
    return int(math.ceil(abs(sweep_rad) / step))


class _Pen:
    """The state of path data being drawn: subpaths done, the current one, the pen and its last curve."""

    def __init__(self):
        self.subpaths, self.cur = [], []
        self.pos = np.zeros(2)
        self.start = np.zeros(2)
        self.last_ctrl, self.last_cmd = None, ""

    def close(self):
        """``Z``: back to the subpath's start, which ends it."""
        if self.cur:
            self.cur.append(self.start.copy())
            self.subpaths.append(np.array(self.cur))
            self.cur = []
        self.pos = self.start.copy()
        self.last_ctrl, self.last_cmd = None, "Z"

    def move(self, p):
        """``M``: a new subpath at ``p``; one of a single point draws nothing."""
        if len(self.cur) > 1:
            self.subpaths.append(np.array(self.cur))
        self.pos = p
        self.start = p.copy()
        self.cur = [p.copy()]
        self.last_ctrl, self.last_cmd = None, "M"

    def finish(self) -> list:
        if len(self.cur) > 1:
            self.subpaths.append(np.array(self.cur))
        return self.subpaths


def _draw(pen: _Pen, up: str, rel: bool, a: list, m: np.ndarray) -> None:
    """Draw one command ``up`` (L/H/V/C/S/Q/T/A) with its numbers ``a``; curves sampled for matrix ``m``."""
    pos = pen.pos
    base = pos if rel else np.zeros(2)
    if not pen.cur:
        pen.cur = [pos.copy()]
    cur = pen.cur
    last_ctrl, last_cmd = pen.last_ctrl, pen.last_cmd
    if up == "L":
        pos = base + a
        cur.append(pos.copy())
        last_ctrl = None
    elif up == "H":
        pos = np.array([(pos[0] if rel else 0.0) + a[0], pos[1]])
        cur.append(pos.copy())
        last_ctrl = None
    elif up == "V":
        pos = np.array([pos[0], (pos[1] if rel else 0.0) + a[0]])
        cur.append(pos.copy())
        last_ctrl = None
    elif up in ("C", "S"):
        if up == "C":
            c1, c2, p = base + a[0:2], base + a[2:4], base + a[4:6]
        else:
            # SVG 1.1, 8.3.6: S reflects the last control point of a C or S only, else it is the pen
            c1 = 2 * pos - last_ctrl if last_ctrl is not None and last_cmd in "CS" else pos.copy()
            c2, p = base + a[0:2], base + a[2:4]
        p0 = pos.copy()
        cur.extend(_sample(lambda t: _cubic(p0, c1, c2, p, t), _cubic_steps(np.array([p0, c1, c2, p]), m)))
        pos, last_ctrl = p, c2
    elif up in ("Q", "T"):
        if up == "Q":
            q, p = base + a[0:2], base + a[2:4]
        else:
            # SVG 1.1, 8.3.7: T reflects the control point of a Q or T only, else it is the pen
            q = 2 * pos - last_ctrl if last_ctrl is not None and last_cmd in "QT" else pos.copy()
            p = base + a[0:2]
        p0 = pos.copy()
        c1, c2 = p0 + 2 / 3 * (q - p0), p + 2 / 3 * (q - p)   # the same curve as a cubic
        cur.extend(_sample(lambda t: _cubic(p0, c1, c2, p, t), _cubic_steps(np.array([p0, c1, c2, p]), m)))
        pos, last_ctrl = p, q
    elif up == "A":
        p = base + a[5:7]
        p0 = pos.copy()
        # the arc's own sweep sets the steps; radii are scaled up as in _arc_points when too small
        chord = math.hypot(*(p - p0))
        scale = max(1.0, chord / (2 * max(abs(a[0]), abs(a[1]), 1e-300)))
        cur.extend(_sample(lambda t: _arc_points(p0, a[0], a[1], a[2], bool(a[3]), bool(a[4]), p, t),
                           _arc_steps(a[0] * scale, a[1] * scale, 2 * math.pi, m)))
        pos, last_ctrl = p, None
    pen.pos, pen.last_ctrl, pen.last_cmd = pos, last_ctrl, up


def parse_path(d: str, m: np.ndarray = None, where: str = "path") -> list:
    """Subpaths of SVG path data as point arrays in user units, curves sampled densely.

    Read here rather than by svgelements, which reflects the control point of a smooth curve
    that follows one of the other kind (``T`` after ``C``, ``S`` after ``Q``) against SVG 1.1
    (8.3.6, 8.3.7), and reads malformed data silently up to its first error; a rig drawn wrong
    is refused here with a message.

    Parameters
    ----------
    d : str
        The ``d`` attribute: M/L/H/V/C/S/Q/T/A/Z commands, absolute and relative.
    m : ndarray (3, 3), optional
        User units to pixels; sets the sampling density of curves.
    where : str
        For messages.

    Returns
    -------
    list of ndarray (N, 2)
    """
    m = np.eye(3) if m is None else m
    tokens = _path_tokens(d, where)
    pen = _Pen()
    i = 0
    cmd = None
    while i < len(tokens):
        if tokens[i].isalpha():
            cmd = tokens[i]
            i += 1
        elif cmd is None:
            raise InputError(f"{where}: path data starts with a number, not a command")
        up = cmd.upper()
        if up == "Z":
            if i < len(tokens) and not tokens[i].isalpha():
                # a number after Z belongs to no command: refused (it once left this loop spinning forever)
                raise InputError(f"{where}: command '{cmd}' takes no numbers; got '{tokens[i]}' after it")
            pen.close()
            continue
        nargs = _ARGS[up]
        if up == "A":
            # arc flags are single digits that may touch what follows ("a5 5 0 015 5")
            for f in (i + 3, i + 4):
                if f < len(tokens) and len(tokens[f]) > 1 and tokens[f][0] in "01" and tokens[f][1] != ".":
                    tokens[f:f + 1] = [tokens[f][0], tokens[f][1:]]
        if i + nargs > len(tokens) or any(t.isalpha() for t in tokens[i:i + nargs]):
            raise InputError(f"{where}: command '{cmd}' needs {nargs} numbers")
        a = _bounded([float(t) for t in tokens[i:i + nargs]], f"{where}: command '{cmd}'")
        i += nargs
        if up == "M":
            pen.move((pen.pos if cmd.islower() else np.zeros(2)) + a)
            cmd = "l" if cmd.islower() else "L"            # further pairs after M are lines
            continue
        _draw(pen, up, cmd.islower(), a, m)
    return pen.finish()


# ---------------------------------------------------------------------------


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _data_params(el, where: str, path) -> dict:
    out = {}
    for k, v in el.attrib.items():
        if not k.startswith("data-"):
            continue
        if k not in DATA_ATTRS:
            raise InputError(f"{path}: {where}: unknown attribute {k}{did_you_mean(k, DATA_ATTRS)}; "
                             f"expected one of: {', '.join(DATA_ATTRS)}")
        key, typ = DATA_ATTRS[k]
        try:
            val = typ(v) if typ is not int else int(v.strip())
        except ValueError:
            raise InputError(f"{path}: {where}: {k}='{v}'; expected {'an integer' if typ is int else 'a number'}") \
                from None
        if typ is float and not math.isfinite(val):
            raise InputError(f"{path}: {where}: {k}='{v}'; expected a finite number")
        out[key] = val
    return out


def read_svg_rig(path) -> SvgRig:
    """Read every skeleton drawn in an SVG file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    SvgRig
        Its skeletons in document order, points in pixels (see the module docstring).

    Raises
    ------
    InputError
        A missing or malformed file, an unreadable transform, path or length,
        a bad ``data-*`` attribute, or two skeletons with the same name.
    """
    from ..io.images import check_input_file

    path = check_input_file(Path(path), "SVG rig")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise InputError(f"{path}: not a valid SVG (XML) file: {exc}") from exc
    if _local(root.tag) != "svg":
        raise InputError(f"{path}: the root element is <{_local(root.tag)}>; expected <svg>")
    vp, size = _viewport(root, path)
    skeletons = []
    names: dict = {}

    def visit(el, m, groups, params, depth=1):
        if depth > SVG_MAX_DEPTH:
            raise InputError(f"{path}: groups nested more than {SVG_MAX_DEPTH} deep; expected at most that depth")
        for child in el:
            tag = _local(child.tag)
            if tag in _SKIP_CONTAINERS or _hidden(child):
                continue
            ident = child.get("id") or child.get(_LABEL) or ""
            where = f"<{tag} id='{ident}'>" if ident else f"<{tag}>"
            cm = m @ parse_transform(child.get("transform"), f"{path}: {where}")
            if not (np.abs(cm[:2, :2]).max() <= SVG_MAX_SCALE and np.abs(cm[:2, 2]).max() <= SVG_MAX_TRANSLATE):
                raise InputError(f"{path}: {where}: its transforms (with its groups' and the viewBox) scale by "
                                 f"{np.abs(cm[:2, :2]).max():.3g} and move by {np.abs(cm[:2, 2]).max():.3g} px; "
                                 f"expected at most {SVG_MAX_SCALE:g} times and {SVG_MAX_TRANSLATE:g} px")
            cparams = {**params, **_data_params(child, where, path)}
            if tag in ("g", "svg", "a", "switch"):
                names_here = frozenset(n for n in (child.get("id"), child.get(_LABEL)) if n)
                visit(child, cm, groups + (names_here,) if tag == "g" else groups, cparams, depth + 1)
                continue
            if tag == "path":
                subs = parse_path(child.get("d", ""), cm, f"{path}: {where}")
            elif tag == "polyline":
                nums = _numbers(child.get("points", ""), f"{path}: {where}: points")
                subs = [np.array(nums[:len(nums) // 2 * 2]).reshape(-1, 2)] if len(nums) >= 4 else []
            elif tag == "line":
                try:
                    xy = [float(child.get(k, 0) or 0) for k in ("x1", "y1", "x2", "y2")]
                except ValueError:
                    raise InputError(f"{path}: {where}: x1, y1, x2 and y2 must be numbers") from None
                subs = [np.array(_bounded(xy, f"{path}: {where}")).reshape(2, 2)]
            else:
                continue                      # images, text, closed shapes: not skeletons
            base = ident or f"{tag}{len(skeletons)}"
            for j, sub in enumerate(subs):
                px = np.c_[sub, np.ones(len(sub))] @ cm.T
                # sampled within tol / 2 of the curve, simplified within tol / 2 of the samples
                pts = simplify_polyline(px[:, :2], FLATTEN_TOL_PX / 2)
                if len(pts) < 2:
                    continue                  # a single point draws nothing
                name = base if len(subs) == 1 else f"{base}-{j}"
                if name in names:
                    raise InputError(f"{path}: two skeletons are named '{name}' ({names[name]} and {where}); "
                                     "expected unique ids")
                names[name] = where
                skeletons.append(SvgSkeleton(name=name, points=pts, params=dict(cparams), groups=groups,
                                             where=f"{path}: {where}"))

    visit(root, vp, (), _data_params(root, "<svg>", path))
    return SvgRig(path=path, size_px=size, skeletons=tuple(skeletons))


def skeletons_for_layer(rig: SvgRig, layer_name: str, layer_names_using_it) -> list:
    """The skeletons of ``rig`` that belong to layer ``layer_name`` (module docstring, "Which elements").

    Parameters
    ----------
    rig : SvgRig
    layer_name : str
    layer_names_using_it : collection of str
        Every layer of the scene whose skeletons come from this SVG.

    Raises
    ------
    InputError
        The SVG holds no skeleton for the layer; or several layers use an SVG
        that has no group named after them; or skeletons lie outside every
        layer group.
    """
    using = list(layer_names_using_it)
    kinds = "<path>, <polyline> or <line>"
    named = rig.group_names() & set(using)
    if not named:
        if len(using) > 1:
            raise InputError(f"{rig.path}: {len(using)} layers ({', '.join(using)}) take their skeletons from "
                             "this SVG but it has no group named after any of them; put each layer's skeletons "
                             "in a <g> (an Inkscape layer) whose id or label is the layer's name")
        if not rig.skeletons:
            raise InputError(f"{rig.path}: holds no {kinds} with at least two distinct points, so layer "
                             f"'{layer_name}' gets no skeleton; draw its skeletons as paths or polylines")
        return list(rig.skeletons)
    outside = [s.name for s in rig.skeletons if not any(g & named for g in s.groups)]
    if outside:
        raise InputError(f"{rig.path}: skeletons {', '.join(outside[:5])} lie outside the groups named after "
                         f"layers ({', '.join(sorted(named))}); move them into their layer's group")
    if layer_name not in named:
        return []
    mine = [s for s in rig.skeletons if any(layer_name in g for g in s.groups)]
    if not mine:
        raise InputError(f"{rig.path}: the group '{layer_name}' holds no {kinds}; draw the layer's skeletons in it")
    return mine


def write_svg_rig(path, size_px, layers) -> None:
    """Write skeletons as an SVG that :func:`read_svg_rig` reads back (and an editor opens).

    Parameters
    ----------
    path : str or Path
    size_px : (int, int)
        Canvas width and height in pixels (``width``, ``height`` and ``viewBox``).
    layers : list of (str, list of dict)
        Per layer, its name and skeletons: dicts with ``name``, ``points``
        ((N, 2) pixels on the canvas) and any of the scene keys of
        :data:`DATA_ATTRS` (written as ``data-*`` attributes).
    """
    ET.register_namespace("", SVG_NS)
    ET.register_namespace("inkscape", INKSCAPE_NS)
    w, h = (float(v) for v in size_px)
    root = ET.Element(f"{{{SVG_NS}}}svg", {"width": f"{w:g}px", "height": f"{h:g}px", "viewBox": f"0 0 {w:g} {h:g}",
                                           "version": "1.1"})
    back = {key: attr for attr, (key, _) in DATA_ATTRS.items()}
    for lname, skels in layers:
        g = ET.SubElement(root, f"{{{SVG_NS}}}g", {"id": lname, _LABEL: lname,
                                                   f"{{{INKSCAPE_NS}}}groupmode": "layer"})
        for sk in skels:
            pts = " ".join(f"{x:.9g},{y:.9g}" for x, y in np.asarray(sk["points"], np.float64))
            attrs = {"id": sk["name"], "points": pts, "fill": "none", "stroke": "#ff2a2a", "stroke-width": "1.5"}
            for key, attr in back.items():
                if key in sk and sk[key] not in (None, ""):
                    attrs[attr] = f"{sk[key]:.9g}" if isinstance(sk[key], float) else str(sk[key])
            ET.SubElement(g, f"{{{SVG_NS}}}polyline", attrs)
    ET.indent(root)
    import io

    from ..io.writer import write_bytes_atomic

    buf = io.BytesIO()
    ET.ElementTree(root).write(buf, encoding="utf-8", xml_declaration=True)
    write_bytes_atomic(path, buf.getvalue())   # checked writes, fsync, rename; nothing left on failure
