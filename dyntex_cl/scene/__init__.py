"""Stage 1, the scene: the TOML file parsed and validated into frozen dataclasses (``model``, ``parse``),
the rig sources (drawn SVG rigs, skeletons found in the paint: ``sources``) and the rig: every skeleton
packed into flat arrays (``rig``).

Examples
--------
>>> from dyntex_cl.scene import build_rig, load_scene       # doctest: +SKIP
>>> rig = build_rig(load_scene("demo/scene.toml"))          # doctest: +SKIP
"""

from .model import Layer, Scene, Skeleton, depth_order
from .parse import load_scene, parse_scene
from .rig import Rig, build_rig

__all__ = ["Layer", "Rig", "Scene", "Skeleton", "build_rig", "depth_order", "load_scene", "parse_scene"]
