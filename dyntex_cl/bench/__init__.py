"""The throughput benchmark: ``dyntex bench``.

- ``command``: the command (standard cases, per-stage medians and spread, frames/s, megapixels/s,
  fragments/s, the fraction of the machine's measured peak, the table, ``--json`` and ``--plot``);
- ``timing``: the timing helpers ``dyntex bench`` and the deeper scripts in the repository's
  ``bench/`` share (the standard demo scenes, a render timed per stage, medians and spreads);
- ``peer``: Mesa's llvmpipe through moderngl drawing the same meshes, the peer row;
- ``plot``: the frames/s plot, drawn with NumPy and OpenImageIO (no plotting dependency).

The calibration kernel of the peak lives with the device layer (``device/peak.py``,
``kernels/device/peak.cl``). docs/BENCHMARKS.md describes the cases and the JSON schema.
"""
