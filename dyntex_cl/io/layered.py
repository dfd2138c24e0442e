"""Layered artwork files: every layer of a PSD, multi-page TIFF, multi-part EXR or OpenRaster file.

Artists paint in Photoshop, Krita or GIMP and save one file with many layers.
:func:`list_layers` tells what a file holds, back to front; :func:`read_layer`
reads one layer as float32 premultiplied linear RGBA with the layer's opacity
multiplied in, so that ``image = "art.psd#Bamboo"`` looks as it does in Photoshop.
Every reader of a scene layer goes through :func:`read_layer` (or :func:`read_layer_box`,
:func:`probe_layer`); this module uses :mod:`dyntex_cl.io.images` for the pixels of one
file, and that module never imports this one.

Formats
-------
PSD / PSB
    Through OpenImageIO: subimage 0 is the flattened composite, subimages 1..N
    are the layers bottom to top, each with its name (``oiio:subimagename``)
    and its position (``spec.x``, ``spec.y``). OpenImageIO does not report a
    layer's opacity, visibility or blend mode, so :func:`psd_layer_records`
    reads them from the file's layer records (Adobe's "Layer and Mask
    Information" section), including those of the groups that hold the layer.
Multi-page TIFF, multi-part EXR
    Through OpenImageIO: every subimage is a layer, in file order (page or part
    0 at the back). Names are the part names (EXR) or ``"<stem>-<k>"``;
    offsets are data-window origins relative to subimage 0's display window.
OpenRaster (``.ora``: Krita, MyPaint, GIMP)
    A zip holding ``stack.xml`` and one PNG per layer. ``stack.xml`` lists
    layers top first; nested ``<stack>`` elements add their ``x``/``y``,
    multiply their opacity and hide their children when hidden.

Layer references (``"file#ref"``): a name, or an index. Indices are those of
OpenImageIO's subimages for PSD (0 = composite, 1.. = layers bottom to top),
TIFF and EXR (0..); for OpenRaster, ``#0`` is ``mergedimage.png`` and ``#1``..
the layers bottom to top, as for PSD.

Only normal ("over") blending can be reproduced: a visible layer with another
blend mode is refused with a message rather than composited wrongly.

Examples
--------
>>> doc = list_layers("art.ora")                              # doctest: +SKIP
>>> [(l.name, l.offset, l.visible) for l in doc.layers]       # doctest: +SKIP
[('Sky', (0, 0), True), ('Bamboo', (120, 40), True)]
>>> rgba = read_layer("art.ora", "Bamboo")                    # doctest: +SKIP
"""

from __future__ import annotations

import struct
import tempfile
from functools import partial
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, did_you_mean
from .images import ImageTexels, _box, _open, check_input_file, probe, read_image_texels

LAYERED_SUFFIXES = (".psd", ".psb", ".ora", ".tif", ".tiff", ".exr")
_OIIO_MULTI = (".tif", ".tiff", ".exr")
_PSD = (".psd", ".psb")
_ORA_NORMAL_OPS = ("", "svg:src-over")           # OpenRaster's "over"
_PSD_NORMAL_KEYS = (b"norm", b"pass")            # normal; pass-through (groups only)


@dataclass(frozen=True)
class ArtLayer:
    """One layer of a layered file.

    Attributes
    ----------
    name : str
    ref : str
        What follows ``#`` in a scene's ``image = "file#ref"`` to pick this layer (an index).
    offset : tuple of int
        (x, y) of the layer's top-left pixel on the file's canvas.
    width, height : int
        Layer size in pixels (0 for an empty layer).
    opacity : float
        0..1, the layer's opacity times that of every group holding it.
    visible : bool
        False if the layer or a group holding it is hidden.
    blend : str
        The blend mode as the file names it (``"norm"``, ``"svg:src-over"``, ...).
    """

    name: str
    ref: str
    offset: tuple
    width: int
    height: int
    opacity: float = 1.0
    visible: bool = True
    blend: str = ""


@dataclass(frozen=True)
class ArtDocument:
    """A layered file: canvas size and layers back to front (``layers[0]`` is the bottom one)."""

    path: Path
    canvas: tuple          # (width, height) in pixels
    layers: tuple          # ArtLayer, back to front


def is_layered(path) -> bool:
    """True for the file types whose layers :func:`list_layers` can list."""
    return Path(path).suffix.lower() in LAYERED_SUFFIXES


# ---------------------------------------------------------------------------
# PSD layer records


@dataclass(frozen=True)
class PsdRecord:
    """One record of a PSD's layer info, as stored (bottom to top), group markers included."""

    name: str              # the Unicode name ('luni') where there is one, else the Pascal name
    pascal_name: str       # the legacy name field
    rect: tuple            # (top, left, bottom, right) in canvas pixels
    opacity: int           # 0..255
    hidden: bool           # flags bit 1
    blend_key: bytes
    section: int           # 'lsct' type: 0 layer, 1/2 group (open/closed), 3 end-of-group marker


class _Reader:
    """Big-endian reads from bytes that raise InputError, not struct.error, past the end."""

    def __init__(self, data: bytes, path: Path):
        self.data, self.pos, self.path = data, 0, path

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise InputError(f"{self.path}: PSD file is truncated or damaged (needs {n} bytes at offset "
                             f"{self.pos}, the file has {len(self.data)})")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def u(self, fmt: str):
        return struct.unpack(">" + fmt, self.take(struct.calcsize(">" + fmt)))[0]


def psd_layer_records(path) -> tuple:
    """The layer records of a PSD/PSB file, bottom to top, as :class:`PsdRecord` s.

    Raises
    ------
    InputError
        If the file is not a PSD, or is truncated.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc}") from exc
    r = _Reader(data, path)
    if r.take(4) != b"8BPS":
        raise InputError(f"{path}: not a Photoshop file (no '8BPS' signature)")
    version = r.u("H")
    if version not in (1, 2):
        raise InputError(f"{path}: Photoshop file version {version}; expected 1 (PSD) or 2 (PSB)")
    big = "Q" if version == 2 else "I"       # PSB widens section and channel lengths
    r.take(6 + 2 + 4 + 4 + 2 + 2)            # reserved, channels, height, width, depth, mode
    r.take(r.u("I"))                         # colour mode data
    r.take(r.u("I"))                         # image resources
    lmi_len = r.u(big)
    if lmi_len == 0:
        return ()
    lmi_end = r.pos + lmi_len
    li_len = r.u(big)
    if li_len == 0:
        return ()
    if lmi_end > len(data):
        r.take(lmi_end - r.pos)              # raises: the section runs past the end
    count = abs(r.u("h"))                    # negative: the first alpha channel is the merged transparency
    records = []
    for _ in range(count):
        top, left, bottom, right = (r.u("i") for _ in range(4))
        nch = r.u("H")
        r.take(nch * (2 + (8 if version == 2 else 4)))
        if r.take(4) != b"8BIM":
            raise InputError(f"{path}: PSD layer record is damaged (no '8BIM' blend signature)")
        key = r.take(4)
        opacity, _clipping, flags, _filler = r.take(4)
        extra_end = r.u("I")
        extra_end += r.pos
        r.take(r.u("I"))                     # layer mask data
        r.take(r.u("I"))                     # blending ranges
        nlen = r.u("B")
        name = pascal = r.take(nlen).decode("latin-1")
        r.take((4 - (1 + nlen) % 4) % 4)     # the Pascal name is padded to a multiple of 4 bytes
        section = 0
        while r.pos + 12 <= extra_end:       # additional layer information blocks
            sig, tag, n = r.take(4), r.take(4), r.u("I")
            if sig not in (b"8BIM", b"8B64"):
                raise InputError(f"{path}: PSD layer '{name}' has a damaged additional-info block")
            block = r.take(n)
            if tag == b"luni" and len(block) >= 4:          # the full Unicode name
                nchar = struct.unpack(">I", block[:4])[0]
                name = block[4:4 + 2 * nchar].decode("utf-16-be", errors="replace").rstrip("\x00")
            elif tag in (b"lsct", b"lsdk") and len(block) >= 4:
                section = struct.unpack(">I", block[:4])[0]
        if extra_end > len(data):
            r.take(extra_end - r.pos)
        r.pos = extra_end
        records.append(PsdRecord(name=name, pascal_name=pascal, rect=(top, left, bottom, right), opacity=opacity,
                                 hidden=bool(flags & 0x02), blend_key=key, section=section))
    return tuple(records)


def _psd_effective(records) -> list:
    """Per pixel-layer record (bottom to top): (record, opacity 0..1, visible), groups applied.

    Records run bottom to top, so an end-of-group marker (section 3) opens a
    group and the group's own record (section 1 or 2) closes it.
    """
    stack = [[]]
    for rec in records:
        if rec.section == 3:
            stack.append([])
        elif rec.section in (1, 2):
            if len(stack) == 1:
                raise InputError("PSD group records do not nest (a group closes that was never opened)")
            children = stack.pop()
            op, vis = rec.opacity / 255.0, not rec.hidden
            stack[-1].extend((c, o * op, v and vis) for c, o, v in children)
        else:
            stack[-1].append((rec, rec.opacity / 255.0, not rec.hidden))
    if len(stack) != 1:
        raise InputError("PSD group records do not nest (a group is never closed)")
    return stack[0]


# ---------------------------------------------------------------------------
# OpenImageIO-backed formats


def _oiio_specs(path: Path) -> list:
    inp = _open(path, None)
    specs = []
    k = 0
    while inp.seek_subimage(k, 0):
        specs.append(inp.spec().copy())
        k += 1
    inp.close()
    return specs


def _subimage_name(spec) -> str:
    return spec.get_string_attribute("oiio:subimagename") or spec.get_string_attribute("name") or ""


def _list_psd(path: Path) -> ArtDocument:
    records = _psd_effective(psd_layer_records(path))   # first: it says "truncated" where OpenImageIO is vaguer
    specs = _oiio_specs(path)
    # OpenImageIO makes a subimage of every layer record with pixels; group
    # markers have an empty rectangle. Match them and check the names agree.
    with_pixels = [e for e in records if e[0].rect[2] > e[0].rect[0] and e[0].rect[3] > e[0].rect[1]]
    subs = specs[1:]
    if len(with_pixels) != len(subs):
        with_pixels = records if len(records) == len(subs) else None
    if with_pixels is None or any(_subimage_name(s) not in ("", e[0].name, e[0].pascal_name)
                                  for s, e in zip(subs, with_pixels)):
        raise InputError(f"{path}: cannot match the PSD's {len(records)} layer records to the {len(subs)} "
                         "layers OpenImageIO reads; re-save the file (or export an .ora)")
    canvas = (specs[0].full_width or specs[0].width, specs[0].full_height or specs[0].height)
    layers = []
    for k, (spec, (rec, opacity, visible)) in enumerate(zip(subs, with_pixels), start=1):
        layers.append(ArtLayer(name=_subimage_name(spec) or rec.name, ref=str(k),
                               offset=(spec.x - specs[0].full_x, spec.y - specs[0].full_y),
                               width=spec.width, height=spec.height, opacity=opacity, visible=visible,
                               blend=rec.blend_key.decode("latin-1")))
    return ArtDocument(path=path, canvas=canvas, layers=tuple(layers))


def _list_oiio(path: Path) -> ArtDocument:
    specs = _oiio_specs(path)
    s0 = specs[0]
    canvas = (s0.full_width or s0.width, s0.full_height or s0.height)
    layers = tuple(ArtLayer(name=_subimage_name(s) or f"{path.stem}-{k}", ref=str(k),
                            offset=(s.x - s0.full_x, s.y - s0.full_y), width=s.width, height=s.height)
                   for k, s in enumerate(specs))
    return ArtDocument(path=path, canvas=canvas, layers=layers)


# ---------------------------------------------------------------------------
# OpenRaster


def _ora_zip(path: Path) -> zipfile.ZipFile:
    check_input_file(path)
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise InputError(f"{path}: not an OpenRaster file (it is not a valid zip archive: {exc})") from exc


# stack.xml figures that float32 layer positions and the renderer's budgets can honour.
ORA_MAX_COORD_PX = 1.0e6
ORA_MAX_CANVAS_PX = 1 << 20
ORA_MAX_DEPTH = 64          # nested <stack>s; deeper is no painting but a hostile file


def _ora_float(el, attr: str, default: float, path: Path) -> float:
    text = el.get(attr)
    if text is None or text.strip() == "":
        return default
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{path}: stack.xml: <{el.tag} name='{el.get('name', '')}'> has {attr}='{text[:40]}'; "
                         "expected a number") from None
    limit = 1.0 if attr == "opacity" else ORA_MAX_COORD_PX
    lo = 0.0 if attr == "opacity" else -limit
    if not lo <= v <= limit:                    # also refuses nan and inf
        raise InputError(f"{path}: stack.xml: <{el.tag} name='{el.get('name', '')}'> has {attr}='{text[:40]}'; "
                         f"expected a finite number from {lo:g} to {limit:g}")
    return v


def _ora_stack(path: Path, zf: zipfile.ZipFile):
    """(canvas, [(name, src, offset, opacity, visible, op)] top first) from ``stack.xml``."""
    try:
        text = zf.read("stack.xml")
    except KeyError:
        raise InputError(f"{path}: not an OpenRaster file: the archive has no stack.xml "
                         f"(it holds {', '.join(zf.namelist()[:5]) or 'nothing'})") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise InputError(f"{path}: stack.xml is not valid XML: {exc}") from exc
    if root.tag != "image":
        raise InputError(f"{path}: stack.xml: the root element is <{root.tag}>; expected <image>")
    try:
        canvas = (int(root.get("w")), int(root.get("h")))
    except (TypeError, ValueError):
        raise InputError(f"{path}: stack.xml: <image> needs integer w and h attributes "
                         f"(got w={root.get('w')!r}, h={root.get('h')!r})") from None
    if not all(1 <= v <= ORA_MAX_CANVAS_PX for v in canvas):
        raise InputError(f"{path}: stack.xml: <image> is {canvas[0]}x{canvas[1]} px (w={root.get('w')!r}, "
                         f"h={root.get('h')!r}); expected a canvas from 1 to {ORA_MAX_CANVAS_PX} px on each side")
    top = root.find("stack")
    if top is None:
        raise InputError(f"{path}: stack.xml: <image> holds no <stack>")
    out = []

    def walk(stack, ox, oy, opacity, visible, depth=1):
        if depth > ORA_MAX_DEPTH:
            raise InputError(f"{path}: stack.xml: <stack> elements nested more than {ORA_MAX_DEPTH} deep; "
                             "expected a layer tree of at most that depth")
        for el in stack:
            x = ox + int(round(_ora_float(el, "x", 0.0, path)))
            y = oy + int(round(_ora_float(el, "y", 0.0, path)))
            op = opacity * min(max(_ora_float(el, "opacity", 1.0, path), 0.0), 1.0)
            vis = visible and el.get("visibility", "visible") != "hidden"
            if el.tag == "stack":
                walk(el, x, y, op, vis, depth + 1)
            elif el.tag == "layer":
                src = el.get("src")
                if not src:
                    raise InputError(f"{path}: stack.xml: layer '{el.get('name', '')}' has no src attribute")
                out.append((el.get("name") or Path(src).stem, src, (x, y), op, vis,
                            el.get("composite-op", "")))
            # other elements (<text>, <filter>) carry no pixels of their own

    walk(top, 0, 0, 1.0, True)
    return canvas, out


def _png_size(data: bytes, where: str) -> tuple:
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise InputError(f"{where}: not a PNG image")
    return struct.unpack(">II", data[16:24])


def _list_ora(path: Path) -> ArtDocument:
    with _ora_zip(path) as zf:
        canvas, entries = _ora_stack(path, zf)
        layers = []
        for k, (name, src, offset, opacity, visible, op) in enumerate(reversed(entries), start=1):
            try:
                head = zf.open(src).read(24)
            except KeyError:
                raise InputError(f"{path}: stack.xml names layer '{name}' at '{src}', which the archive "
                                 "does not hold") from None
            w, h = _png_size(head, f"{path}#{name} ({src})") if src.lower().endswith(".png") else (0, 0)
            layers.append(ArtLayer(name=name, ref=str(k), offset=offset, width=int(w), height=int(h),
                                   opacity=opacity, visible=visible, blend=op))
    return ArtDocument(path=path, canvas=canvas, layers=tuple(layers))


# ---------------------------------------------------------------------------


_CACHE: dict = {}          # (path, mtime_ns, size) -> ArtDocument: a scene lists a file once per layer
_CACHE_MAX = 16


def list_layers(path) -> ArtDocument:
    """Every layer of a layered file, back to front.

    Parameters
    ----------
    path : str or Path
        A ``.psd``/``.psb``, ``.tif``/``.tiff`` (pages), ``.exr`` (parts) or
        ``.ora`` file; any other image counts as one layer.

    Returns
    -------
    ArtDocument

    Raises
    ------
    InputError
        If the file is missing, damaged or not what its extension says.
    """
    path = check_input_file(Path(path))     # a FIFO would block the zip or PSD reader forever
    try:
        st = path.stat()
    except OSError:
        raise InputError(f"image file not found: {path}") from None
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _CACHE:
        suffix = path.suffix.lower()
        doc = _list_ora(path) if suffix == ".ora" else _list_psd(path) if suffix in _PSD else _list_oiio(path)
        if len(_CACHE) >= _CACHE_MAX:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = doc
    return _CACHE[key]


def find_layer(doc: ArtDocument, ref: str) -> ArtLayer:
    """The layer of ``doc`` that ``ref`` (a name, or an index as :attr:`ArtLayer.ref`) names.

    Raises
    ------
    InputError
        If no layer, or several layers, answer to ``ref``.
    """
    by_ref = [l for l in doc.layers if l.ref == ref]
    if by_ref:
        return by_ref[0]
    by_name = [l for l in doc.layers if l.name == ref]
    if len(by_name) > 1:
        raise InputError(f"{doc.path} has {len(by_name)} layers named '{ref}' (indices "
                         f"{', '.join(l.ref for l in by_name)}); pick one by index, '#{by_name[0].ref}'")
    if not by_name:
        names = [l.name for l in doc.layers]
        raise InputError(f"{doc.path} has no layer '{ref}'{did_you_mean(ref, names)}; it has: "
                         f"{', '.join(repr(n) for n in names) or 'none'}")
    return by_name[0]


def check_blend(doc: ArtDocument, layer: ArtLayer) -> None:
    """Refuse a layer whose blend mode is not normal "over" compositing (it cannot be reproduced)."""
    normal = _ORA_NORMAL_OPS if doc.path.suffix.lower() == ".ora" else \
        tuple(k.decode() for k in _PSD_NORMAL_KEYS) if doc.path.suffix.lower() in _PSD else (layer.blend,)
    if layer.blend not in normal:
        raise InputError(f"{doc.path}#{layer.name}: blend mode '{layer.blend}' cannot be reproduced "
                         "(layers are composited with normal 'over'); set the layer to Normal, merge it "
                         "down or hide it")


def _probe_ora(path, ref: str) -> tuple:
    """(width, height, channels) of one layer of an OpenRaster file, without decoding pixels."""
    path = Path(path)
    doc = list_layers(path)
    if ref == "0":
        with _ora_zip(path) as zf:
            try:
                w, h = _png_size(zf.open("mergedimage.png").read(24), f"{path}#0 (mergedimage.png)")
            except KeyError:
                raise InputError(f"{path}#0: the file has no mergedimage.png; pick a layer by name or "
                                 "by index 1..") from None
        return int(w), int(h), 4
    layer = find_layer(doc, ref)
    if layer.width <= 0 or layer.height <= 0:
        raise InputError(f"{path}#{layer.name} is {layer.width}x{layer.height}; expected at least 1x1 pixels")
    return layer.width, layer.height, 4


def _read_ora(path: Path, ref: str | None) -> ImageTexels:
    doc = list_layers(path)
    if ref is None or ref == "0":
        src, opacity, where = "mergedimage.png", 1.0, f"{path}#0"
    else:
        layer = find_layer(doc, ref)
        with _ora_zip(path) as zf:
            _, entries = _ora_stack(path, zf)
        src = list(reversed(entries))[int(layer.ref) - 1][1]
        opacity, where = layer.opacity, f"{path}#{layer.name}"
    with _ora_zip(path) as zf:
        try:
            data = zf.read(src)
        except KeyError:
            raise InputError(f"{where}: the archive has no '{src}'") from None
    # OpenImageIO reads files, not zip members: decode from a private temporary copy so that the
    # layer goes through exactly the colour and alpha handling of every other image.
    with tempfile.TemporaryDirectory(prefix="dyntex-ora-") as tmp:
        member = Path(tmp) / ("layer" + (Path(src).suffix or ".png"))
        member.write_bytes(data)
        try:
            read = read_image_texels(member)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from exc
    if opacity == 1.0:
        return read
    rgba = _apply_opacity(read.texels, opacity)
    return ImageTexels(rgba, _box(np.any(rgba.view(np.uint32) != 0, axis=-1), 0))


def _apply_opacity(rgba: np.ndarray, opacity: float) -> np.ndarray:
    # Premultiplied: opacity scales colour and alpha alike.
    if opacity != 1.0:
        rgba *= np.float32(opacity)
    return rgba


def layer_opacity(path, subimage_index: int) -> float:
    """Opacity (0..1, groups included) of OpenImageIO subimage ``subimage_index`` of a PSD (0: composite)."""
    if subimage_index == 0:
        return 1.0
    doc = list_layers(Path(path))
    return doc.layers[subimage_index - 1].opacity


def read_layer_texels(path, ref: str | None = None) -> ImageTexels:
    """:func:`read_layer` with its box of texels that are not +0.0 and, for an 8-bit sRGB layer whose
    opacity is 1, its 8-bit codes (:class:`dyntex_cl.io.images.ImageTexels`)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ora":
        return _read_ora(path, ref)
    # OpenImageIO ignores a PSD layer's opacity; a layer should look as it does in Photoshop
    return read_image_texels(path, ref, opacity_of=partial(layer_opacity, path) if suffix in _PSD else None)


def read_layer_box(path, ref: str | None = None) -> tuple:
    """:func:`read_layer` and its box ``(x0, y0, x1, y1)`` of texels that are not +0.0 (None if none)."""
    read = read_layer_texels(path, ref)
    return read.texels, read.box


def read_layer(path, ref: str | None = None) -> np.ndarray:
    """One layer as float32 (H, W, 4) premultiplied linear RGBA, its opacity multiplied in.

    Every image a scene names (a layer, a background) is read here: a plain image file, one
    subimage of it, or a layer of a layered file (PSD with its opacity, OpenRaster).

    Parameters
    ----------
    path : str or Path
    ref : str or None
        A layer name or index (see the module docstring); None: the composite
        (PSD, OpenRaster ``mergedimage.png``) or the first subimage.
    """
    return read_layer_box(path, ref)[0]


def probe_layer(path, ref: str | None = None) -> tuple:
    """(width, height, channels) of what :func:`read_layer` reads, from headers only."""
    if Path(path).suffix.lower() == ".ora":
        # OpenRaster is a zip of PNGs that OpenImageIO cannot open
        return _probe_ora(path, "0" if ref is None else ref)
    return probe(path, ref)


def texture_boxes(scene) -> list:
    """Per layer of ``scene``, the texels of its box of non-zero texels, as read (budget.estimate)."""
    out = []
    for layer in scene.layers:
        _, box = read_layer_box(layer.image, layer.subimage)
        out.append(0 if box is None else (box[2] - box[0]) * (box[3] - box[1]))
    return out


# ---------------------------------------------------------------------------
# scene hooks (scene.py calls these; ``fail(key, message)`` raises its InputError)


@dataclass(frozen=True)
class LayerTables:
    """``layers = "file"`` expanded: one scene layer table per visible layer, and the canvas size."""

    tables: list
    canvas: tuple


def layer_tables(fail, ref, scene_path: Path) -> LayerTables:
    """Scene layer tables (``name``, ``image``, ``offset``) for every visible, non-empty layer of ``ref``.

    Hidden layers are skipped; so are empty ones (0 x 0, they draw nothing).
    """
    if not isinstance(ref, str) or not ref.strip():
        fail("layers", f"got {ref!r}; expected a layered file (\"art.ora\", \"art.psd\") or [[layers]] tables")
    if "#" in ref:
        fail("layers", f"got {ref!r}; 'layers = FILE' takes every layer of FILE: drop '#...' (or pick one "
             "layer with image = \"FILE#NAME\" in a [[layers]] table)")
    path = (Path(scene_path).parent / ref).resolve()
    try:
        doc = list_layers(path)
    except InputError as exc:
        fail("layers", str(exc))
    tables, seen = [], {}
    for layer in doc.layers:
        if not layer.visible or layer.width <= 0 or layer.height <= 0:
            continue
        try:
            check_blend(doc, layer)
        except InputError as exc:
            fail("layers", str(exc))
        if layer.name in seen:
            fail("layers", f"{ref} has two visible layers named '{layer.name}' (indices {seen[layer.name]} and "
                 f"{layer.ref}); layer names become scene layer names and must be unique: rename one")
        seen[layer.name] = layer.ref
        tables.append({"name": layer.name, "image": f"{ref}#{layer.ref}",
                       "offset": [float(layer.offset[0]), float(layer.offset[1])]})
    if not tables:
        fail("layers", f"{ref} has no visible layer with pixels ({len(doc.layers)} layers in all)")
    return LayerTables(tables=tables, canvas=tuple(int(v) for v in doc.canvas))


def canvas_offset(fail, where: str, path: Path, subimage) -> tuple:
    """(x, y) of a layer on its file's canvas: (0, 0) unless ``path#subimage`` is a layer of a layered file."""
    if subimage is None or not is_layered(path):
        return (0.0, 0.0)
    try:
        doc = list_layers(path)
        if subimage == "0" and path.suffix.lower() in (".ora",) + _PSD:
            return (0.0, 0.0)                  # the composite covers the canvas
        layer = find_layer(doc, subimage)
    except InputError as exc:
        fail(where, str(exc))
    return (float(layer.offset[0]), float(layer.offset[1]))


def load_background(scene) -> np.ndarray | None:
    """The background image of ``scene`` as float32 (H, W, 4) premultiplied linear, or None for a colour.

    Raises
    ------
    InputError
        When the image is not ``scene.width`` x ``scene.height`` (no resizing is done).
    """
    bg = scene.background
    if not isinstance(bg, Path):
        return None
    # "art.psd#2": layer 2 of art.psd (scene.parse.split_image_ref; io does not import scene)
    ref = str(bg)
    base, sub = ref.rsplit("#", 1) if "#" in ref else (ref, None)
    img = read_layer(base, sub)
    if img.shape[:2] != (scene.height, scene.width):
        raise InputError(f"{scene.path}: scene.background: image {bg} is {img.shape[1]}x{img.shape[0]} pixels; "
                         f"expected the output size {scene.width}x{scene.height} (backgrounds are not resized)")
    return img
