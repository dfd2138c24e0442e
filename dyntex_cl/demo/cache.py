"""The built-in demo scene (``dyntex render`` or ``dyntex preview`` without a SCENE): painted once
into the user's cache folder, keyed by the package version and the painter's source."""

from __future__ import annotations

import os
from pathlib import Path

from .._version import __version__
from ..errors import DyntexError


DEMO_ENTRY_LIMIT = 64          # files a demo folder holds (a scene, its layer images): past this it is not one


def demo_unusable(folder: Path) -> str | None:
    """Why the cached demo ``folder`` is not one dyntex wrote (None when it is absent or whole): it must be
    a real folder (not a link) holding regular files only (no link, FIFO or device), scene.toml among
    them. The cache is a hint (dyntex_cl/io/cachefile.py): anything else is made again."""
    import stat

    from ..io.cachefile import file_kind

    try:
        mode = os.lstat(folder).st_mode
    except FileNotFoundError:
        return None
    except OSError as exc:
        return exc.strerror or str(exc)
    if not stat.S_ISDIR(mode):
        return f"{file_kind(mode)}, not a folder"
    try:
        with os.scandir(folder) as it:
            entries = [e for _, e in zip(range(DEMO_ENTRY_LIMIT + 1), it)]
        if len(entries) > DEMO_ENTRY_LIMIT:
            return f"more than {DEMO_ENTRY_LIMIT} files"
        for e in entries:
            kind = e.stat(follow_symlinks=False).st_mode
            if not stat.S_ISREG(kind):
                return f"{e.name} is {file_kind(kind)}, not a regular file"
    except OSError as exc:
        return exc.strerror or str(exc)
    return None if any(e.name == "scene.toml" for e in entries) else "no scene.toml in it"


def demo_scene_path(quiet: bool) -> Path:
    """The built-in demo (1280x720), generated once into the user's cache folder (a hint: a folder that is
    not one dyntex wrote is written again)."""
    from . import painter as demo

    import hashlib

    from ..io.cachefile import cache_home, note_once
    from ..io.prepared import remove_tree

    root = cache_home()
    # Keyed by the painter's source too, so a changed demo is never served stale from the cache.
    src = hashlib.sha256(Path(demo.__file__).read_bytes()).hexdigest()[:12]
    folder = root / f"demo-{__version__}-{src}-1280x720-n{demo.DEMO_DEFAULT_SKELETONS}-s1"
    scene = folder / "scene.toml"
    problem = demo_unusable(folder)
    if problem is None and os.path.lexists(folder):
        return scene
    if problem is not None:
        note_once(("demo", str(folder)), f"ignoring the cached demo {folder} ({problem}); writing it again")
        if remove_tree(folder):
            raise DyntexError(f"the cached demo {folder} is not one dyntex wrote ({problem}) and cannot be "
                              "removed; remove it, or point the user cache folder elsewhere (XDG_CACHE_HOME on Linux)")
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".{folder.name}.partial-{os.getpid()}"
    if not quiet:
        print(f"writing the built-in demo scene to {folder}", flush=True)
    try:
        demo.write_demo(tmp, skeletons=demo.DEMO_DEFAULT_SKELETONS, size=(1280, 720), seed=1)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)   # a failed write leaves no half-made demo folder
        raise
    try:
        os.replace(tmp, folder)
    except OSError:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)  # another process made it first
    return scene
