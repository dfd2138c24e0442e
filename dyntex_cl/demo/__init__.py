"""The demo: a layered plant painting and its scene, made by code (no artist needed).

- ``painter``: ``write_demo(folder, skeletons, size, seed)``, the images, the skeletons and the
  scene file (through ``scene/write.py``; skeleton files past 2,000 skeletons);
- ``command``: ``dyntex demo DIR``;
- ``cache``: ``demo_scene_path``, the built-in demo that ``dyntex render`` and ``dyntex preview``
  use without a SCENE, painted once into the user's cache folder.
"""
