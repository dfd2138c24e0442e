"""The farm: rendering one loop's frames on many processes or machines.

- ``server``: ``dyntex serve``, one warm process per farm session that runs the session's
  ``dyntex render ... --server SOCKET`` jobs one at a time, device stages kept;
- ``client``: the light side a task runs (no NumPy, no OpenCL): hand a render to a server, or
  return None so the task renders itself;
- ``dask``: ``dyntex render --dask ADDRESS``, frame chunks on a Dask distributed cluster, each worker
  process holding one renderer opened from the prepared-rig store.

The job templates that drive the same farm from a render manager are in the repository's top-level
``farm/openjd/`` (``dyntex-render.yaml``: one ``dyntex serve`` per session as a step environment,
each task a ``dyntex render ... --server``; README.md, "On a render farm").
"""
