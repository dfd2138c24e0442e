"""The HTTP side of ``dyntex preview``: the page, and the JSON API under a token (CONTRACT.md).

Every request but the page's own static files needs the token (query ``token`` or header
``X-Dyntex-Token``, compared in constant time): 403 without it. Request bodies over
``MAX_BODY`` are refused (413), malformed JSON is 400, an unknown path 404; a failure inside a
request answers 500 and the server goes on. No request names a file: the static files are a fixed
table read from the package at start.
"""

from __future__ import annotations

import hmac
import json
import re
import threading
import time
import traceback
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs, urlsplit

from .frames import StaleRevision
from .session import PatchError

MAX_BODY = 1 << 20
DRAIN_BODY = 16 << 20     # a refused body up to this size is read (and dropped) before the answer
MAX_FRAME = 10**15
IDLE_S = 30.0             # seconds a connection may send nothing (between requests, or within one)
MAX_CONNECTIONS = 64      # connections served at once; past it a new one is answered 503 and closed
STATIC = {"/static/preview.js": ("preview.js", "text/javascript; charset=utf-8"),
          "/static/preview.css": ("preview.css", "text/css; charset=utf-8")}
PAGE = ("index.html", "text/html; charset=utf-8")


def page_files() -> dict:
    """File name -> bytes of the page (package data ``dyntex_cl/preview/page``)."""
    root = resources.files("dyntex_cl.preview").joinpath("page")
    return {name: root.joinpath(name).read_bytes() for name, _ in list(STATIC.values()) + [PAGE]}


class Preview:
    """The edited scene, its engine and frame cache: what the handler serves."""

    def __init__(self, session, engine, frames, token: str):
        self.session, self.engine, self.frames, self.token = session, engine, frames, token
        self.files = page_files()
        self.edit_lock = threading.Lock()

    def state(self) -> dict:
        return self.session.state()

    def patch(self, body, first: int | None = None) -> dict:
        """Apply a PATCH. ``first``: the frame the page wants first (it holds the one before while the
        edit is made), where the new revision's frames start."""
        with self.edit_lock:
            t0 = time.perf_counter()
            self.frames.hold(True)
            try:
                doc, scene, rig = self.session.patch(body)
                t1 = time.perf_counter()
                rebuilt = self.engine.update(scene, self.session.revision + 1, rig)
                t2 = time.perf_counter()
            except BaseException:
                self.frames.hold(False)
                raise
            self.session.commit(doc, scene)
            self.frames.new_revision(self.session.revision, scene.loop_frames, first)
            state = self.session.state()
            state["rebuilt"] = rebuilt["rebuilt"]
            state["timings"] = {"validate_s": round(t1 - t0, 4), "update_s": round(t2 - t1, 4),
                                "device_wait_s": rebuilt["wait_s"]}
            return state


class Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "dyntex-preview"
    app: Preview = None           # set on the subclass made per server
    timeout = IDLE_S              # a connection that sends nothing for this long is closed

    def log_message(self, format, *args):      # quiet: the terminal shows the first line only
        pass

    # ---------------------------------------------------------------- replies

    def _send(self, status: int, body: bytes, ctype: str, headers: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (headers or {}).items():
            self.send_header(k, str(v))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj, headers: dict | None = None) -> None:
        self._send(status, json.dumps(obj, allow_nan=False).encode(), "application/json", headers)

    def _error(self, status: int, error: str, key: str = "") -> None:
        self._json(status, {"error": error, "key": key})

    # ---------------------------------------------------------------- dispatch

    def _authorised(self, query: dict) -> bool:
        given = self.headers.get("X-Dyntex-Token") or (query.get("token") or [""])[0]
        return hmac.compare_digest(given.encode("utf-8", "replace"), self.app.token.encode())

    def _dispatch(self, method: str) -> None:
        url = urlsplit(self.path)
        path, query = url.path, parse_qs(url.query)
        if method == "GET" and path in STATIC:
            name, ctype = STATIC[path]
            return self._send(200, self.app.files[name], ctype)
        if not self._authorised(query):
            self.close_connection = self._body_pending()
            return self._error(403, "forbidden: the preview's token is missing or wrong (see the URL it printed)")
        routes = {("GET", "/"): self._page, ("GET", "/index.html"): self._page,
                  ("GET", "/api/scene"): self._get_scene, ("PATCH", "/api/scene"): self._patch_scene,
                  ("POST", "/api/save"): self._save, ("GET", "/api/stats"): self._stats}
        handler = routes.get((method, path))
        if handler is not None:
            return handler(query)
        m = re.fullmatch(r"/api/frame/(\d{1,16})\.(png|jpg)", path)
        if m and method == "GET":
            return self._frame(int(m.group(1)), m.group(2), query)
        m = re.fullmatch(r"/api/pose/(\d{1,16})\.bin", path)
        if m and method == "GET":
            return self._pose(int(m.group(1)))
        m = re.fullmatch(r"/api/motion/([^/]{1,1000})", path)
        if m and method == "GET":
            return self._motion(m.group(1))
        known = {p for _, p in routes} | {"/api/frame", "/api/pose", "/api/motion"}
        if path in known or any(path.startswith(p + "/") for p in ("/api/frame", "/api/pose", "/api/motion")):
            return self._error(405 if path in {p for _, p in routes} else 404, f"{method} {path}: not served")
        return self._error(404, f"{path}: not found")

    def _body_pending(self) -> bool:
        length = (self.headers.get("Content-Length") or "").strip()
        return bool(self.headers.get("Transfer-Encoding")) or (length != "" and length != "0")

    def _handle(self, method: str) -> None:
        self._body_read = False
        try:
            self._dispatch(method)
            if self._body_pending() and not self._body_read:
                self.close_connection = True      # an unread body would be taken for the next request
        except PatchError as exc:
            self._error(exc.status, exc.error, exc.key)
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True
        except TimeoutError as exc:
            self._error(503, str(exc))
        except Exception as exc:      # the server goes on; the client learns what failed
            traceback.print_exc()
            try:
                self._error(500, f"internal error: {type(exc).__name__}: {exc}")
            except OSError:
                self.close_connection = True

    def do_GET(self):
        self._handle("GET")

    def do_HEAD(self):
        self._handle("GET")

    def do_PATCH(self):
        self._handle("PATCH")

    def do_POST(self):
        self._handle("POST")

    def do_PUT(self):
        self._handle("PUT")

    def do_DELETE(self):
        self._handle("DELETE")

    # ---------------------------------------------------------------- routes

    def _read_json(self):
        if self.headers.get("Transfer-Encoding"):
            self.close_connection = True
            raise PatchError("chunked bodies are not accepted; send Content-Length", "", 411)
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            self.close_connection = True
            raise PatchError("malformed Content-Length", "", 400) from None
        if n < 0:
            self.close_connection = True
            raise PatchError(f"Content-Length {n}; expected a size in bytes", "", 400)
        if n > MAX_BODY:
            self.close_connection = True
            if 0 < n <= DRAIN_BODY:            # read, so that the client gets the answer, not a broken pipe
                self._discard(n)
            raise PatchError(f"request body of {n} bytes; at most {MAX_BODY} accepted", "", 413)
        raw = self.rfile.read(n)
        self._body_read = True
        try:
            return json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise PatchError(f"malformed JSON: {exc}", "", 400) from None

    def _discard(self, n: int) -> None:
        self.connection.settimeout(10)
        while n > 0:
            chunk = self.rfile.read(min(n, 1 << 16))
            if not chunk:
                break
            n -= len(chunk)
        self._body_read = True

    def _page(self, query):
        name, ctype = PAGE
        self._send(200, self.app.files[name], ctype)

    def _get_scene(self, query):
        self._json(200, self.app.state())

    def _patch_scene(self, query):
        body = self._read_json()
        self._json(200, self.app.patch(body, _frame_number(query.get("next"))))

    def _save(self, query):
        if self._body_pending():
            self._read_json()           # a body is allowed (and ignored) when it is JSON
        with self.app.edit_lock:
            path = self.app.session.save()
            self._json(200, {"saved": path, "revision": self.app.session.revision})

    def _stats(self, query):
        self._json(200, {"revision": self.app.session.revision, "rendered": self.app.frames.rendered,
                         "cached": len(self.app.frames.jpegs), **self.app.engine.counts})

    def _frame(self, n: int, kind: str, query):
        if n > MAX_FRAME:
            raise PatchError(f"frame {n}: expected a frame number from 0 to {MAX_FRAME}", "frame")
        if kind == "png":
            rev = self.app.session.revision
            return self._send(200, self.app.engine.png(n), "image/png", {"X-Dyntex-Revision": rev})
        try:
            scale = float((query.get("scale") or ["1"])[0])
        except ValueError:
            scale = float("nan")
        if not 0.05 <= scale <= 1.0:
            raise PatchError(f"scale: got {(query.get('scale') or [''])[0]!r}; expected a number from 0.05 to 1",
                             "scale")
        try:
            data, rev = self.app.frames.jpeg(n, round(scale, 4), _frame_number(query.get("next")), "rev" in query)
        except StaleRevision as exc:
            raise PatchError(f"frame {n}: the scene was edited (revision {exc.args[0]} -> "
                             f"{self.app.session.revision}) while the frame waited to be rendered; ask again",
                             "frame", 409) from None
        self._send(200, data, "image/jpeg", {"X-Dyntex-Revision": rev})

    def _pose(self, n: int):
        data, rev = self.app.frames.pose(n)
        self._send(200, data, "application/octet-stream", {"X-Dyntex-Revision": rev})

    def _motion(self, name: str):
        from urllib.parse import unquote

        name = unquote(name)
        index = self.app.session.scene.skeleton_index().get(name)
        if index is None:
            raise PatchError(f"{name!r} is not a skeleton of this scene", "name", 404)
        self._json(200, self.app.engine.motion(index))


class _Capped(ThreadingHTTPServer):
    """A thread per connection, at most MAX_CONNECTIONS at once: a flood of connections (silent ones
    are closed after IDLE_S) cannot take every thread; the one past the cap is answered 503."""

    def __init__(self, *args, **kwargs):
        self._slots = threading.Semaphore(MAX_CONNECTIONS)
        super().__init__(*args, **kwargs)

    def process_request(self, request, client_address):
        if not self._slots.acquire(blocking=False):
            body = json.dumps({"error": f"busy: {MAX_CONNECTIONS} connections are open; try again",
                               "key": ""}).encode()
            try:
                request.settimeout(1.0)
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                                b"Connection: close\r\nContent-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()


def _frame_number(values) -> int | None:
    """The frame number a query parameter (``next``) gives, or None when absent or not a frame number."""
    text = (values or [""])[0]
    return int(text) if text.isascii() and text.isdigit() and len(text) < 16 else None


def make_server(app: Preview, host: str, port: int) -> ThreadingHTTPServer:
    import socket

    handler = type("PreviewHandler", (Handler,), {"app": app})
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    server_class = type("PreviewServer", (_Capped,), {"address_family": family})
    server = server_class((host, port), handler)
    server.daemon_threads = True
    return server
