"""The built-in demo scene (``dyntex render`` or ``dyntex preview`` without a SCENE): painted once
into the user's cache folder, keyed by the package version and the painter's source."""

from __future__ import annotations

import os
from pathlib import Path

from .._version import __version__


def demo_scene_path(quiet: bool) -> Path:
    """The built-in demo (1280x720), generated once into the user's cache folder."""
    from . import painter as demo

    import hashlib

    root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dyntex-cl"
    # Keyed by the painter's source too, so a changed demo is never served stale from the cache.
    src = hashlib.sha256(Path(demo.__file__).read_bytes()).hexdigest()[:12]
    folder = root / f"demo-{__version__}-{src}-1280x720-n{demo.DEMO_DEFAULT_SKELETONS}-s1"
    scene = folder / "scene.toml"
    if scene.is_file():
        return scene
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
