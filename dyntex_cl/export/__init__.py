"""Export: the loop as another program's asset.

- ``fit``: the skin fitting, an algorithm of its own: the joints, weights and keyframes of a
  linear-blend skin that reproduces the skinning kernel within ``TOLERANCE_PX`` (``Plan``), and its
  check as a glTF client evaluates it (``joint_matrices``, ``evaluate_keys``);
- ``gltf``: ``dyntex export``: the output names checked, the fitted skin and the textures written as
  one glTF 2.0 set (``.gltf`` + ``.bin`` + PNGs, or ``.glb``), replaced whole (``export_command``,
  ``export_estimate``).
"""
