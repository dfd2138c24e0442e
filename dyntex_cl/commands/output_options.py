"""``--passes``, ``--motion-blur`` and ``--motion-samples`` of ``dyntex render``: checked before any work.

Shared by the image-sequence render (``commands.py``) and loop files (``loopfile.py``).
"""

from __future__ import annotations

from ..errors import InputError

DEFAULT_MOTION_SAMPLES = 16


def check_output_options(args) -> tuple:
    """``(passes, shutter, samples)`` of ``--passes``, ``--motion-blur`` and ``--motion-samples``;
    InputError (exit 2) naming the option and what it accepts, before any work."""
    from ..io.exr_passes import parse_passes

    passes = parse_passes(getattr(args, "passes", None))
    out = str(getattr(args, "output", ""))
    if passes and not out.lower().endswith(".exr"):
        raise InputError(f"--passes: the passes go into EXR frames (-o frame.####.exr); '{out}' cannot hold them")
    if passes and (getattr(args, "dask", None) or getattr(args, "overlay", False)):
        raise InputError("--passes: rendered on this machine without --overlay; drop --dask / --overlay")
    shutter, samples = 0.0, 1
    text = getattr(args, "motion_blur", None)
    if text is not None:
        try:
            shutter = float(text)
        except ValueError:
            shutter = float("nan")
        if not 0.0 < shutter <= 1.0:
            raise InputError(f"--motion-blur: got {text!r}; expected the shutter's fraction of a frame, "
                             "0 < SHUTTER <= 1")
        if getattr(args, "dask", None):
            raise InputError("--motion-blur: rendered on this machine; drop --dask")
    text = getattr(args, "motion_samples", None)
    if text is not None:
        try:
            samples = int(text)
        except ValueError:
            samples = 0
        if not 1 <= samples <= 256 or str(samples) != str(text).strip():
            raise InputError(f"--motion-samples: got {text!r}; expected a whole number 1 to 256")
        if shutter == 0.0:
            raise InputError("--motion-samples: applies with --motion-blur SHUTTER")
    elif shutter > 0.0:
        samples = DEFAULT_MOTION_SAMPLES
    return passes, shutter, samples
