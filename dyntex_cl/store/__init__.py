"""The prepared-rig store as the commands use it: where it is, the key of a scene, and the one way a
command opens a scene and its renderer.

``rigcache``: ``open_scene(path, args)`` (parse, or load the stored prepared rig: ``--cache``,
``--no-cache``, ``DYNTEX_CACHE``), ``open_renderer`` (device, budgets, a server's kept stages),
``prepared_rig`` / ``finish_store`` (build and store once), ``check_loaded`` (a loaded rig's values
against ``scene.model.RANGES``), ``cache_root``, ``max_bytes``, ``describe``, ``print_note``. Used by
the commands, the export, the farm's Dask workers. The store's format, its checks of what it reads
and its files are ``io/prepared.py`` (``RigStore``).
"""
