"""The commands that render and prepare: what ``dyntex render``, ``simulate``, ``prepare``, ``cache``,
``check``, ``devices`` and ``skeletonize`` do once ``cli.py`` has parsed their options.

- ``render``: ``render_command`` (check every option and path, then frames through the checked
  writer; ``--dask`` hands the chunks to :mod:`dyntex_cl.farm.dask`), ``simulate_command``,
  ``prepare_command``, ``cache_command``; the device stages a warm server keeps (``RENDERER_CACHE``);
- ``loopfile``: a render into one seamless loop file (ffmpeg, ``io/video.py``);
- ``overlay``: ``--overlay``, the rig drawn over each frame on the host;
- ``progress``: the progress line;
- ``check``: ``dyntex check`` (the scene, its estimates against the budgets) and ``dyntex devices``;
- ``skeletonize``: ``dyntex skeletonize``.

Every command opens its scene and renderer through the store room (:mod:`dyntex_cl.store.rigcache`).
"""
