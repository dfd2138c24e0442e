"""dyntex-cl: physically based, seamlessly looping 2D plant animation, rendered with OpenCL.

Stages (METHOD.md): scene -> rig -> dynamics -> pose -> skin -> raster -> output.
"""

from ._version import __version__
from .errors import DeviceError, DyntexError, InputError
from .scene import Scene, load_scene, parse_scene

__all__ = ["__version__", "DyntexError", "InputError", "DeviceError", "Scene", "load_scene", "parse_scene"]
