"""dyntex-cl: physically based, seamlessly looping 2D plant animation, rendered with OpenCL.

The stages, in the order data flows (docs/DESIGN.md): scene -> rig -> dynamics -> pose -> skin ->
raster -> files. This is the small public face over them; benchmarks and scripts use these names.

Examples
--------
>>> import dyntex_cl as dt                                    # doctest: +SKIP
>>> scene = dt.load_scene("demo/scene.toml")                 # doctest: +SKIP
>>> renderer = dt.Renderer(dt.Runtime.get(), scene)          # doctest: +SKIP
>>> frames = renderer.render([0, 1, 2], "srgb8")             # (3, H, W, 4) uint8 straight sRGB
"""

from ._version import __version__
from .errors import DeviceError, DyntexError, InputError

# Every other name is loaded on first use (PEP 562), so that ``import dyntex_cl`` costs nothing
# heavy: the ``dyntex`` command imports this package before it knows whether it needs NumPy at all
# (a render handed to ``dyntex serve`` does not).
_LAZY = {
    "Scene": "dyntex_cl.scene.model",
    "load_scene": "dyntex_cl.scene.parse",
    "parse_scene": "dyntex_cl.scene.parse",
    "Runtime": "dyntex_cl.device.runtime",
    "Renderer": "dyntex_cl.pipeline",
    "PreparedRig": "dyntex_cl.pipeline",
    "prepare": "dyntex_cl.pipeline",
    "Motion": "dyntex_cl.dynamics.motion",
    "MotionPlan": "dyntex_cl.dynamics.plan",
    "plan_motion": "dyntex_cl.dynamics.plan",
    "Poser": "dyntex_cl.pose.pose",
    "build_rig": "dyntex_cl.scene.rig",
    "build_meshes": "dyntex_cl.mesh.meshes",
    "Skinner": "dyntex_cl.mesh.skin",
    "build_atlas": "dyntex_cl.raster.atlas",
    "Rasterizer": "dyntex_cl.raster.rasterizer",
    "read_layer": "dyntex_cl.io.layered",
    "write_demo": "dyntex_cl.demo.painter",
}

__all__ = ["__version__", "DyntexError", "InputError", "DeviceError", "Scene", "load_scene", "parse_scene",
           *_LAZY]


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'dyntex_cl' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
