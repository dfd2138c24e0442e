"""The HTTP side of ``dyntex preview``: the page, and the JSON API under a token (CONTRACT.md).

Every request but the page's own static files needs the token (query ``token`` or header
``X-Dyntex-Token``, compared in constant time): 403 without it. Request bodies over
``MAX_BODY`` are refused (413), malformed JSON is 400, an unknown path 404, a method not served 405
(with ``Allow``); every answer is JSON but the page, its static files and the frames; a failure inside a
request answers 500 and the server goes on. The static files are a fixed table read from the package at
start; the only file names a request carries are a PATCH's image paths, which the session confines to
the scene's folder.

Connections: one thread (:class:`_Heads`) reads the request head of every new connection, all of them at
once without blocking, and gives each ``HEAD_S`` seconds in all for it (a client that trickles header
bytes, or sends nothing, is closed then; past ``MAX_PENDING`` heads waiting, the oldest goes). A whole
head is then served on a thread of its own from one of two pools: a connection whose first request
shows the token takes one of ``MAX_CONNECTIONS`` slots and may keep its connection alive; any other
takes one of ``MAX_ANON`` slots, for one request (a static file, or a 403) on a short deadline. So no
number of clients without the token delays the token holder beyond a head read.
"""

from __future__ import annotations

import collections
import hmac
import io
import json
import re
import selectors
import socket
import threading
import time
import traceback
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs, urlsplit

from .frames import StaleRevision
from .session import PatchError, check_body, loads_body

MAX_BODY = 1 << 20
DRAIN_BODY = 16 << 20     # a refused body up to this size is read (and dropped) before the answer
MAX_FRAME = 10**15
IDLE_S = 30.0             # seconds a token holder's connection may send nothing (between requests, or within one)
MAX_CONNECTIONS = 64      # token holders' connections served at once; past it a new one is answered 503 and closed
MAX_ANON = 8              # connections without the token served at once (one request each); past it 503
HEAD_S = 3.0              # seconds in all a new connection has to send its whole request head
MAX_HEAD = 64 << 10       # bytes of a request head
MAX_PENDING = 1024        # new connections whose head is being read (fewer when the fd limit is low); past it
                          # the oldest is closed
ANON_S = 3.0              # send/receive deadline of a connection without the token
METHODS = ("GET", "HEAD", "PATCH", "POST")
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
        if self.session.is_empty(body):          # nothing to change: no new revision, the frames kept
            state = self.session.state()
            state["rebuilt"] = "nothing"
            state["timings"] = {"validate_s": 0.0, "update_s": 0.0, "device_wait_s": 0.0}
            return state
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

    def setup(self):
        super().setup()
        self.rfile.close()                 # the socket's own reader: this one reads what the head reader took first
        prefix, self.authed = self.server.heads_read.pop(self.request.fileno(), (b"", False))
        self.rfile = io.BufferedReader(_Prefixed(prefix, self.connection),
                                       self.rbufsize if self.rbufsize > 0 else 65536)
        if not self.authed:
            self.connection.settimeout(ANON_S)

    def handle(self):
        if self.authed:
            return super().handle()
        self.handle_one_request()          # one request without the token, then the connection closes
        self.close_connection = True

    def __getattr__(self, name):
        # every method the server does not serve (OPTIONS, TRACE, CONNECT, made-up ones) is a JSON 405
        if name.startswith("do_"):
            return lambda: self._handle(name[3:])
        raise AttributeError(name)

    def send_error(self, code, message=None, explain=None):
        """The standard library's errors (a malformed request line, headers too long, ...) as JSON."""
        self.close_connection = True
        if getattr(self, "request_version", "HTTP/0.9") == "HTTP/0.9":
            self.request_version = "HTTP/1.0"       # else no status line would be sent
        text = message or self.responses.get(code, ("error",))[0]
        try:
            self._json(code, {"error": f"{code} {text}", "key": ""}, {"Connection": "close"})
        except OSError:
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
        if not getattr(self, "authed", True) and "Connection" not in (headers or {}):
            self.send_header("Connection", "close")      # one request without the token per connection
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
        if method not in METHODS:
            self.close_connection = self.close_connection or self._body_pending()
            return self._json(405, {"error": f"{method[:40]} {path[:200]}: not served; this server answers "
                                    f"{_allow(path)}", "key": ""}, {"Allow": _allow(path)})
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
        if method not in _allow(path).split(", "):          # a path served, by other methods
            return self._json(405, {"error": f"{method} {path[:200]}: not served; {_allow(path)} are", "key": ""},
                              {"Allow": _allow(path)})
        return self._error(404, f"{path[:200]}: not found")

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
        if len(raw) < n:
            self.close_connection = True
            raise PatchError(f"request body of {len(raw)} bytes; Content-Length said {n}", "", 400)
        body = loads_body(raw)
        check_body(body)
        return body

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
            saved = self.app.session.save()
            self._json(200, {**saved, "revision": self.app.session.revision})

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
        if n > MAX_FRAME:
            raise PatchError(f"frame {n}: expected a frame number from 0 to {MAX_FRAME}", "frame")
        data, rev = self.app.frames.pose(n)
        self._send(200, data, "application/octet-stream", {"X-Dyntex-Revision": rev})

    def _motion(self, name: str):
        from urllib.parse import unquote

        name = unquote(name)
        index = self.app.session.scene.skeleton_index().get(name)
        if index is None:
            raise PatchError(f"{name!r} is not a skeleton of this scene", "name", 404)
        self._json(200, self.app.engine.motion(index))


def _allow(path: str) -> str:
    """The methods served at ``path`` (all of the server's for a path it does not serve)."""
    if path == "/api/scene":
        return "GET, HEAD, PATCH"
    if path == "/api/save":
        return "POST"
    if path in STATIC or path in ("/", "/index.html", "/api/stats") or \
            re.fullmatch(r"/api/(frame|pose|motion)/[^/]+", path):
        return "GET, HEAD"
    return ", ".join(METHODS)


class _Prefixed(io.RawIOBase):
    """A connection's bytes: those its head reader took first, then the socket's."""

    def __init__(self, prefix: bytes, sock):
        self.prefix, self.pos, self.sock = memoryview(prefix), 0, sock

    def readable(self):
        return True

    def readinto(self, b):
        if self.pos < len(self.prefix):
            n = min(len(b), len(self.prefix) - self.pos)
            b[:n] = self.prefix[self.pos:self.pos + n]
            self.pos += n
            return n
        return self.sock.recv_into(b)


def _has_token(head: bytes, token: str) -> bool:
    """Whether a request head shows ``token`` (query ``token`` or header ``X-Dyntex-Token``), in constant time."""
    lines = head.split(b"\n")
    parts = lines[0].split()
    given = []
    if len(parts) >= 2:
        given += parse_qs(urlsplit(parts[1].decode("latin-1")).query).get("token", [])[:1]
    for line in lines[1:101]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"x-dyntex-token":
            given.append(value.strip().decode("latin-1"))
    ok = False
    for g in given[:2]:
        ok |= hmac.compare_digest(g.encode("utf-8", "replace"), token.encode())
    return ok


def _answer_and_close(sock, status: str, error: str) -> None:
    """A short JSON answer, sent without waiting (best effort), and the connection closed."""
    body = json.dumps({"error": error, "key": ""}).encode()
    try:
        sock.setblocking(False)
        sock.send(f"HTTP/1.1 {status}\r\nContent-Type: application/json\r\nConnection: close\r\n"
                  f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
    except OSError:
        pass
    try:
        sock.close()
    except OSError:
        pass


class _Heads(threading.Thread):
    """Reads the request heads of new connections, all at once without blocking, each within ``HEAD_S``
    seconds in all; a whole head goes to ``done(sock, addr, head bytes)``."""

    def __init__(self, done):
        super().__init__(name="dyntex-preview-heads", daemon=True)
        self.done = done
        self.sel = selectors.DefaultSelector()
        self.pending: collections.OrderedDict = collections.OrderedDict()   # sock -> [bytearray, deadline, addr]
        self.new: collections.deque = collections.deque()
        self.wake_r, self.wake_w = socket.socketpair()
        self.wake_r.setblocking(False)
        self.wake_w.setblocking(False)
        self.sel.register(self.wake_r, selectors.EVENT_READ, None)
        self.stopping = False
        try:                # leave file descriptors for the served connections and the rest of the process
            import resource

            soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
            self.max_pending = MAX_PENDING if soft < 0 else max(16, min(MAX_PENDING, (soft - 256) // 2))
        except (ImportError, OSError, ValueError):
            self.max_pending = MAX_PENDING

    def add(self, sock, addr) -> None:
        self.new.append((sock, addr, time.monotonic() + HEAD_S))
        self._wake()

    def _wake(self):
        try:
            self.wake_w.send(b"x")
        except OSError:          # full (it is woken already) or closed
            pass

    def stop(self) -> None:
        self.stopping = True
        self._wake()
        if self.is_alive() and self is not threading.current_thread():
            self.join(5)

    def _drop(self, sock, status: str | None = None, error: str = "") -> None:
        self.pending.pop(sock, None)
        try:
            self.sel.unregister(sock)
        except (KeyError, ValueError, OSError):
            pass
        if status:
            _answer_and_close(sock, status, error)
        else:
            try:
                sock.close()
            except OSError:
                pass

    def _read(self, sock) -> None:
        entry = self.pending.get(sock)
        if entry is None:
            return
        try:
            data = sock.recv(MAX_HEAD)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return self._drop(sock)
        if not data:
            return self._drop(sock)
        buf = entry[0]
        buf += data
        end = buf.find(b"\r\n\r\n")
        end = end + 4 if end >= 0 else (buf.find(b"\n\n") + 2 if b"\n\n" in buf else -1)
        if end < 0:
            if len(buf) > MAX_HEAD:
                self._drop(sock, "431 Request Header Fields Too Large",
                           f"the request head is over {MAX_HEAD} bytes")
            return
        self.pending.pop(sock)
        self.sel.unregister(sock)
        try:
            sock.setblocking(True)
            self.done(sock, entry[2], bytes(buf))
        except Exception:            # noqa: BLE001 -- one connection's failure is not the server's
            _answer_and_close(sock, "500 Internal Server Error", "internal error")

    def run(self) -> None:
        try:
            while not self.stopping:
                now = time.monotonic()
                wait = min([e[1] for e in self.pending.values()][:1] + [now + 0.5]) - now
                for key, _ in self.sel.select(max(0.0, wait)):
                    if key.data is None:
                        try:
                            while self.wake_r.recv(4096):
                                pass
                        except OSError:
                            pass
                    else:
                        self._read(key.fileobj)
                while self.new:
                    sock, addr, deadline = self.new.popleft()
                    try:
                        sock.setblocking(False)
                        self.sel.register(sock, selectors.EVENT_READ, addr)
                    except (OSError, ValueError):
                        self._drop(sock)
                        continue
                    self.pending[sock] = [bytearray(), deadline, addr]
                    while len(self.pending) > self.max_pending:      # the oldest, nearest its deadline anyway
                        self._drop(next(iter(self.pending)))
                now = time.monotonic()
                # deadlines come in the order of arrival: the oldest first
                while self.pending:
                    sock, entry = next(iter(self.pending.items()))
                    if entry[1] > now:
                        break
                    self._drop(sock, "408 Request Timeout", f"the request head took over {HEAD_S:g} s")
        finally:
            for sock in list(self.pending):
                self._drop(sock)
            while self.new:
                self.new.popleft()[0].close()
            self.sel.close()
            self.wake_r.close()
            self.wake_w.close()


class _Capped(ThreadingHTTPServer):
    """Heads read by :class:`_Heads`, then a thread per connection from one of two pools: the token
    holders' ``MAX_CONNECTIONS`` slots and the others' ``MAX_ANON``; past a pool's size, 503."""

    request_queue_size = 256

    def __init__(self, *args, **kwargs):
        self._slots = threading.Semaphore(MAX_CONNECTIONS)
        self._anon = threading.Semaphore(MAX_ANON)
        self.heads_read: dict = {}                 # socket fd -> (head bytes, shows the token)
        self.heads = _Heads(self._head_done)
        super().__init__(*args, **kwargs)
        self.heads.start()

    def process_request(self, request, client_address):
        self.heads.add(request, client_address)

    def _head_done(self, sock, addr, head: bytes) -> None:
        authed = _has_token(head, self.RequestHandlerClass.app.token)
        slots = self._slots if authed else self._anon
        if not slots.acquire(blocking=False):
            n = MAX_CONNECTIONS if authed else MAX_ANON
            return _answer_and_close(sock, "503 Service Unavailable", f"busy: {n} connections "
                                     f"{'with' if authed else 'without'} the token are open; try again")
        self.heads_read[sock.fileno()] = (head, authed)

        def serve():
            try:
                self.finish_request(sock, addr)
            except Exception:           # noqa: BLE001
                self.handle_error(sock, addr)
            finally:
                self.heads_read.pop(sock.fileno(), None)
                self.shutdown_request(sock)
                slots.release()

        try:
            threading.Thread(target=serve, name="dyntex-preview-request", daemon=True).start()
        except BaseException:
            slots.release()
            self.heads_read.pop(sock.fileno(), None)
            raise

    def handle_error(self, request, client_address):
        import sys

        if not isinstance(sys.exc_info()[1], OSError):     # a client gone is not worth a traceback
            super().handle_error(request, client_address)

    def server_close(self):
        self.heads.stop()
        super().server_close()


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
