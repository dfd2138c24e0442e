"""``dyntex preview``: a local web page that shows the loop while the scene is edited.

- ``command``: the subcommand's options and ``preview_command`` (one device, one scene, the server);
- ``http``: the HTTP server: token, limits, routes (``Preview``, ``make_server``);
- ``session``: the edited document: PATCH validated by the parser's public validators, Save;
- ``tomledit``: Save's in-place rewrite of the scene file with tomlkit (comments and layout kept);
- ``engine``: the renderer, updated part by part (parameters, some layers' geometry, textures);
- ``frames``: the JPEG frames rendered ahead, dropped on a new revision;
- ``page/``: the page itself (HTML, JS, CSS; package data). docs/PREVIEW.md.
"""
