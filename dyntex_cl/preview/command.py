"""``dyntex preview [SCENE]``: the loop live in a browser, the rig edited in place (CONTRACT.md).

The scene is loaded and validated, its stages built on the device, then a local HTTP server
(loopback unless ``--host``; a free port unless ``--port``) serves the page and the JSON API under a
random token. The first line of output is the page's address, ``preview: http://HOST:PORT/?token=T``.
SIGINT or SIGTERM stops the server: exit status 128 + the signal. Without SCENE, the built-in demo,
which Save does not overwrite.
"""

from __future__ import annotations

import secrets
import signal
import sys
import threading

from ..errors import InputError

# The preview takes the device `dyntex render` takes (unless --device): its frames are then the
# rendered frames bit for bit. (PoCL showed an edit's motion a little sooner than Intel's CPU runtime
# beside the browser, docs/PREVIEW.md, but the two differ by a code in a few pixels.)

DEMO_READ_ONLY = ("the built-in demo is read-only; write a scene of your own with 'dyntex demo DIR' "
                  "(or 'dyntex demo DIR --skeletons 1000'), then 'dyntex preview DIR/scene.toml' to edit and save it")


def add_parser(sub) -> None:
    """The ``preview`` subcommand's options."""
    pv = sub.add_parser("preview", help="the loop live in a browser, the rig edited in place (no SCENE: the "
                        "built-in demo, read-only)")
    pv.add_argument("scene", nargs="?", help="scene.toml (or a folder holding one); default: the built-in demo")
    pv.add_argument("--port", type=int, default=0, help="port to listen on [a free one]")
    pv.add_argument("--host", default="127.0.0.1", help="address to listen on [127.0.0.1, this machine only]")
    pv.add_argument("--no-open", action="store_true", help="do not open a browser")
    pv.add_argument("--device", help="OpenCL device: 'PLATFORM:DEVICE' indices or part of its name [the one "
                    "'dyntex render' takes, so that the frames are its frames]")


def _url_host(host: str) -> str:
    if host in ("", "0.0.0.0"):
        return "127.0.0.1"
    if host == "::":
        return "[::1]"
    return f"[{host}]" if ":" in host else host


def is_loopback(host: str) -> bool:
    """Whether ``host`` is an address of this machine only (127.0.0.0/8, ::1, localhost)."""
    import ipaddress

    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_warning(host: str) -> str:
    return (f"dyntex: warning: --host {host}: the preview listens beyond this machine: anyone who can reach "
            "the address and has the token (the printed URL) can see the scene's frames, edit it and Save "
            "it, over plain HTTP (the token travels unencrypted); use it on a network you trust")


def start(scene_path, *, host: str = "127.0.0.1", port: int = 0, device=None, read_only: str | None = None):
    """Load the scene, build the engine, bind the server; returns (server, app, url). Not yet serving."""
    from ..device.runtime import Runtime
    from ..scene.parse import load_scene
    from .engine import Engine
    from .frames import FrameCache
    from .http import Preview, make_server
    from .session import SceneSession

    if not 0 <= port <= 65535:
        raise InputError(f"--port: got {port}; expected 0 (a free port) to 65535")
    scene = load_scene(scene_path)               # exit 2 with check's message for a bad scene
    session = SceneSession(scene.path, read_only=read_only)     # and check's other rules
    app = Preview(session, None, None, secrets.token_urlsafe(24))
    try:
        server = make_server(app, host, port)
    except (OSError, OverflowError) as exc:
        raise InputError(f"--host {host} --port {port}: cannot listen there: "
                         f"{getattr(exc, 'strerror', None) or exc}") from None
    try:
        app.engine = Engine(Runtime.get(device), session.scene)
        app.frames = FrameCache(app.engine, session.scene.loop_frames)
    except BaseException:
        server.server_close()
        raise
    url = f"http://{_url_host(host)}:{server.server_address[1]}/?token={app.token}"
    return server, app, url


def preview_command(args, demo_path=None) -> int:
    """Serve until SIGINT or SIGTERM; return 128 + the signal."""
    read_only = DEMO_READ_ONLY if args.scene is None else None
    scene_path = args.scene if args.scene is not None else demo_path()
    server, app, url = start(scene_path, host=args.host, port=args.port, device=args.device, read_only=read_only)
    stop = threading.Event()
    got = []

    def on_signal(signum, frame):
        got.append(signum)
        stop.set()

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                              name="dyntex-preview-http", daemon=True)
    thread.start()
    print(f"preview: {url}", flush=True)
    if not is_loopback(args.host):
        print(host_warning(args.host), file=sys.stderr, flush=True)
    rt = app.engine.runtime
    print(f"scene {app.session.path} ({len(app.session.scene.skeletons)} skeletons, "
          f"{app.session.scene.loop_frames} frames) on {rt.description} ({rt.short_implementation}); "
          "Ctrl-C stops", flush=True)
    if not args.no_open:
        import webbrowser

        threading.Thread(target=webbrowser.open, args=(url,), daemon=True).start()
    try:
        while not stop.wait(0.5):
            pass
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        app.frames.stop()
        server.shutdown()
        server.server_close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    sys.stdout.flush()
    return 128 + got[0]
