"""``dyntex serve``: one warm process that renders the chunks of a farm session.

On a farm every chunk is a new process, and a new process pays for the interpreter, NumPy, PyOpenCL,
the OpenCL platform, the kernels and the device upload of the prepared rig before its first frame
(0.4-0.5 s on the CPU machine of the README, against ~30 ms a frame). A session's tasks run on one
node one after the other, so the OpenJD template starts one server per session (a step environment),
and every task's ``dyntex render ... --server SOCKET`` hands its command line to it
(:mod:`dyntex_cl.app.client`): the server runs exactly that render in its warm process, with the
task's working folder and environment, and relays its output and exit status. The files are those a
local render writes, bit for bit; a task that finds no server renders itself.

Each connection is read on a thread of its own, which has ``FIRST_LINE_S`` to send one request line;
every field is checked there and a bad request answered (exit 2) without waiting for anything, so a
silent, slow or malformed client delays no one. Renders run one job at a time, in the main thread (a
render sets the process's folder, environment, output streams and signal handlers, and the device
and its caches are not shared between threads); a client that goes away or is cancelled stops its
job between frames, as a signal would, and any other line it sends is ignored. Device stages are kept per
prepared rig (at most ``commands.KEEP_RENDERERS``), so a scene's second chunk starts at its first
frame. The socket is a Unix socket made private to the user (0600 in a folder of its own choosing);
the server leaves after ``--idle-timeout`` seconds without a job, on ``dyntex serve --stop`` and on SIGTERM.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import socket
import stat
import sys
import threading
import time

from ..errors import InputError
from .client import DEVICE_ENV, FORWARDED_ENV

SOCKET_PATH_MAX = 107           # bytes of sun_path, less its NUL
FIRST_LINE_S = 10.0             # a client has this long to send its request line
LINE_MAX = 1 << 20              # bytes: a longer request line is refused
MAX_READING = 64               # connections still sending their request line; past it, "fallback" at once


class _Relay:
    """A text stream that sends what is written to the client as ``{"out"|"err": text}`` lines."""

    def __init__(self, send, kind: str):
        self.send, self.kind = send, kind

    def write(self, text: str) -> int:
        if text:
            self.send({self.kind: text})
        return len(text)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


def check_socket_path(path: str) -> None:
    """Refuse (InputError, exit 2) a socket path the server may not take: empty, abstract, too long, or
    with anything but a dead socket there. A regular file, a link, a folder or anything else there is
    left alone, as is a socket a live server answers at."""
    if not path:
        raise InputError("--socket: an empty path; expected the path of a Unix socket file")
    if path[0] in ("\0", "@"):
        raise InputError(f"--socket: {path!r} names an abstract socket, which has no file permissions (any "
                         "local user could connect); expected the path of a socket file")
    if "\0" in path:
        raise InputError(f"--socket: {path!r} holds a NUL byte")
    raw = os.fsencode(path)
    if len(raw) > SOCKET_PATH_MAX:
        raise InputError(f"--socket: {path} is {len(raw)} bytes; a Unix socket path holds at most "
                         f"{SOCKET_PATH_MAX} (pick a shorter folder)")
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    except OSError as exc:
        raise InputError(f"--socket: cannot look at {path}: {exc.strerror or exc}") from None
    if not stat.S_ISSOCK(mode):
        from ..io.prepared import file_kind

        raise InputError(f"--socket: {path} is {file_kind(mode)}, not a socket; it is left alone (pick another path)")
    alive = _answers(path)
    if alive is True:
        raise InputError(f"--socket: a dyntex server already answers at {path}")
    if alive is not False:
        raise InputError(f"--socket: {path} is a socket that may be in use ({alive}); it is left alone")


def _answers(path: str):
    """True when something listens at the socket ``path``, False when nothing does (connection
    refused: a dead server's socket), else the error that leaves it unknown (busy, no permission)."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(2.0)
    try:
        probe.connect(path)
    except ConnectionRefusedError:
        return False
    except OSError as exc:
        return exc.strerror or str(exc) or type(exc).__name__
    finally:
        probe.close()
    return True


def _bind(path: str) -> tuple:
    """``(listening socket, (st_dev, st_ino) of its file)`` at ``path`` (see :func:`check_socket_path`)."""
    check_socket_path(path)
    if os.path.lexists(path):
        os.unlink(path)                           # a dead server's socket (checked: a socket, nobody answers)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o177)                         # the socket is the user's alone
    try:
        sock.bind(path)
    except OSError as exc:
        sock.close()
        raise InputError(f"--socket: cannot listen at {path}: {exc.strerror or exc}") from None
    finally:
        os.umask(old)
    st = os.lstat(path)
    sock.listen(64)
    return sock, (st.st_dev, st.st_ino)


@contextlib.contextmanager
def _job_context(req: dict, send):
    """The job's working folder, environment and output streams, restored afterwards."""
    cwd, env = os.getcwd(), {k: os.environ.get(k) for k in FORWARDED_ENV}
    out, err = sys.stdout, sys.stderr
    try:
        os.chdir(req["cwd"])
        for k in FORWARDED_ENV:
            v = req["env"].get(k)
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        sys.stdout, sys.stderr = _Relay(send, "out"), _Relay(send, "err")
        yield
    finally:
        sys.stdout, sys.stderr = out, err
        os.chdir(cwd)
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def check_request(req) -> str | None:
    """What is wrong with a request line's object (None: a valid job or stop request)."""
    if type(req) is not dict:
        return f"a request is a JSON object, not a JSON {type(req).__name__}"
    if "stop" in req:
        return None if len(req) == 1 and req["stop"] is True else "a stop request is {\"stop\": true} alone"
    if set(req) != {"argv", "cwd", "env"}:
        return f"a request holds the keys argv, cwd and env; got {sorted(map(str, req))[:6]}"
    argv, cwd, env = req["argv"], req["cwd"], req["env"]
    if type(argv) is not list or not argv or not all(type(a) is str and "\0" not in a for a in argv):
        return "argv: expected a list of strings"
    if argv[0] != "render":
        return "argv: a dyntex server runs 'dyntex render ...' command lines only"
    if type(cwd) is not str or not cwd or "\0" in cwd or not os.path.isdir(cwd):
        return f"cwd: {str(cwd)[:200]!r} is not an existing folder"
    if type(env) is not dict or not all(type(k) is str and (v is None or type(v) is str and "\0" not in v)
                                        for k, v in env.items()):
        return "env: expected an object of strings (or null for unset)"
    return None


class _Job:
    """One connection: its request, its replies (one writer at a time) and its cancel."""

    def __init__(self, conn: socket.socket):
        self.conn, self.req, self.lock = conn, None, threading.Lock()
        self.cancelled = None            # the signal its client asked to stop with (or went away)
        self.running = self.done = False

    def send(self, msg: dict) -> None:
        data = json.dumps(msg).encode() + b"\n"
        with self.lock:
            try:
                self.conn.sendall(data)
            except OSError:
                pass                     # the client left: its job stops between frames

    def refuse(self, why: str) -> None:
        self.send({"err": f"dyntex: error: {why}\n"})
        self.send({"exit": 2})
        self.close()

    def cancel(self, signum: int) -> None:
        from ..io.writer import request_stop

        with self.lock:
            if self.done or self.cancelled is not None:
                return
            self.cancelled = signum
            if self.running:
                request_stop(signum)

    def close(self) -> None:
        with self.lock:
            self.done = True
        with contextlib.suppress(OSError):
            self.conn.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.conn.close()


def _read_line(conn: socket.socket, limit: int) -> tuple:
    """``(line, rest)``: the first line (without its newline) and what followed it; OSError or
    socket.timeout when the client is silent, ValueError when the line is too long or missing."""
    buf = b""
    while b"\n" not in buf:
        chunk = conn.recv(65536)
        if not chunk:
            raise ValueError("the client sent no whole request line")
        buf += chunk
        if len(buf) > limit and b"\n" not in buf[:limit + 1]:
            raise ValueError(f"a request line longer than {limit} bytes")
    line, _, rest = buf.partition(b"\n")
    return line, rest


def _watch(job: _Job, rest: bytes) -> None:
    """Read a queued or running job's further lines: only ``{"cancel": N}`` counts; the client's going
    away cancels too. Anything else is ignored; nothing here can end the server."""
    buf = rest
    while True:
        while b"\n" in buf:
            line, _, buf = buf.partition(b"\n")
            try:
                msg = json.loads(line)
                sig = msg["cancel"] if type(msg) is dict and "cancel" in msg else None
            except (ValueError, RecursionError):
                continue
            if sig is not None:
                job.cancel(sig if type(sig) is int and sig in (signal.SIGINT, signal.SIGTERM) else signal.SIGTERM)
        if len(buf) > LINE_MAX:
            buf = b""
        try:
            chunk = job.conn.recv(65536)
        except OSError:
            chunk = b""
        if not chunk:
            job.cancel(signal.SIGTERM)            # end of stream: the client is gone (a done job ignores it)
            return
        buf += chunk


def _reader(conn: socket.socket, jobs: queue.Queue, reading: threading.Semaphore) -> None:
    """A connection's thread: read and check its request within FIRST_LINE_S, refuse a bad one (exit 2),
    queue a good one for the main thread, then watch for its cancel. ``reading`` is released once the
    request line is read (or not, in time)."""
    job = _Job(conn)
    read = []

    def done_reading():
        if not read:
            read.append(True)
            reading.release()

    try:
        conn.settimeout(FIRST_LINE_S)
        try:
            line, rest = _read_line(conn, LINE_MAX)
        except (socket.timeout, TimeoutError):
            return job.refuse(f"no request line within {FIRST_LINE_S:g} s")
        except ValueError as exc:
            return job.refuse(str(exc))
        finally:
            done_reading()
        try:
            req = json.loads(line)
        except (ValueError, RecursionError):
            return job.refuse("a request is one line of JSON")
        why = check_request(req)
        if why is not None:
            return job.refuse(why)
        conn.settimeout(None)
        job.req = req
        if "argv" in req:
            job.send({"accepted": True})          # the client knows the server took it
        jobs.put(job)
        if "argv" in req:
            _watch(job, rest)
    except Exception as exc:                      # never the server's end
        with contextlib.suppress(Exception):
            job.refuse(f"the server could not read the request ({type(exc).__name__})")
    finally:
        done_reading()


def _run_job(job: _Job, run) -> int:
    """Run a queued job in the main thread (the render's signals, folder and environment are the
    process's own); its exit status, or -1 when it went back to the client (a fallback)."""
    from ..io.writer import request_stop

    req = job.req
    mismatch = [k for k in DEVICE_ENV if req["env"].get(k) != os.environ.get(k)]
    if mismatch:
        job.send({"fallback": f"the job sets {', '.join(mismatch)} otherwise than the server"})
        return -1
    request_stop(None)
    with job.lock:
        if job.cancelled is not None:
            return 128 + int(job.cancelled)       # cancelled while queued: never started
        job.running = True
    try:
        with _job_context(req, job.send):
            try:
                return int(run(req["argv"]) or 0)
            except SystemExit as exc:             # --help and --version
                return exc.code if isinstance(exc.code, int) else 0
    except OSError as exc:                        # its folder went away before it started
        job.send({"err": f"dyntex: error: cwd: {req['cwd']}: {exc.strerror or exc}\n"})
        return 2
    except Exception as exc:                      # one job's failure is never the server's end
        job.send({"err": f"dyntex: internal error in the server ({type(exc).__name__}: {exc})\n"})
        return 1
    finally:
        with job.lock:
            job.running = False
        request_stop(None)


def _busy(conn: socket.socket) -> None:
    """Tell a client the server will not read its request now: it renders the job itself."""
    with contextlib.suppress(OSError):
        conn.settimeout(1.0)
        conn.sendall(json.dumps({"fallback": f"{MAX_READING} other connections are still sending their "
                                             "request"}).encode() + b"\n")
    with contextlib.suppress(OSError):
        conn.close()


def _accept(sock: socket.socket, jobs: queue.Queue, closing: threading.Event) -> None:
    """The listening thread: a reader thread per connection, so no client waits behind another's request;
    at most MAX_READING of them still reading a request line (silent clients cannot take every thread)."""
    reading = threading.Semaphore(MAX_READING)
    while not closing.is_set():
        try:
            conn, _ = sock.accept()
        except (socket.timeout, InterruptedError):
            continue
        except OSError:
            if closing.is_set():
                return
            time.sleep(0.1)                       # out of descriptors: try again shortly
            continue
        if not reading.acquire(blocking=False):
            _busy(conn)
            continue
        try:
            threading.Thread(target=_reader, args=(conn, jobs, reading), name="dyntex-serve-conn",
                             daemon=True).start()
        except RuntimeError:                      # no thread to be had: the client renders itself
            reading.release()
            _busy(conn)


def serve(path: str, *, idle_timeout: float, run, ready=None) -> int:
    """Listen at ``path`` and run render jobs until stopped, idle for ``idle_timeout`` s, or SIGTERM.

    ``run(argv)`` runs one command line and returns its exit status: the ``dyntex`` command's own
    ``main``, told (``cli.IN_SERVER``) not to hand the job to a server again. Connections are read
    on their own threads; renders run one at a time, here, in the main thread.
    """
    from ..device.runtime import Runtime
    from ..io.writer import signal_received
    from . import commands, rigcache

    check_socket_path(path)
    Runtime.get()                                 # the platform and device, before the first job
    sock, ident = _bind(path)
    stopping, jobs, closing = [], queue.Queue(), threading.Event()
    commands.RENDERER_CACHE = {}
    rigcache.LOADED = {}                          # a task's prepared rig decoded once per server, not per job
    old_term = signal.signal(signal.SIGTERM, lambda s, f: stopping.append(s))
    sock.settimeout(1.0)
    acceptor = threading.Thread(target=_accept, args=(sock, jobs, closing), name="dyntex-serve-accept", daemon=True)
    acceptor.start()
    try:
        if ready is not None:
            ready()
        last = time.monotonic()
        while not stopping and time.monotonic() - last < idle_timeout:
            try:
                job = jobs.get(timeout=1.0)
            except queue.Empty:
                continue
            except KeyboardInterrupt:             # Ctrl-C between jobs: leave quietly
                break
            if "stop" in job.req:
                job.send({"exit": 0})
                job.close()
                break
            try:
                status = _run_job(job, run)
                if status >= 0:
                    job.send({"exit": status})
            finally:
                job.close()
            last = time.monotonic()
            if signal_received():                 # a real SIGINT/SIGTERM reached a job: leave too
                break
    finally:
        closing.set()
        signal.signal(signal.SIGTERM, old_term)
        sock.close()
        _drain(jobs)
        with contextlib.suppress(OSError):
            st = os.lstat(path)
            if (st.st_dev, st.st_ino) == ident:   # still this server's socket file: nothing else is removed
                os.unlink(path)
    return 0


def _drain(jobs: queue.Queue) -> None:
    """Jobs still queued when the server leaves go back to their clients, which render them."""
    while True:
        try:
            job = jobs.get_nowait()
        except queue.Empty:
            return
        if "argv" in job.req:
            job.send({"fallback": "the server is going down"})
        else:
            job.send({"exit": 0})
        job.close()


def start_detached(path: str, *, idle_timeout: float, run) -> int:
    """Fork a server into the background (its own session, no terminal, stdio on /dev/null) and return
    once it listens, so that a step environment's enter action ends when the server is ready."""
    check_socket_path(path)                       # exit 2 here, before the fork, for a path it may not take
    r, w = os.pipe()
    pid = os.fork()                               # before any OpenCL: a forked OpenCL is undefined
    if pid == 0:
        os.close(r)
        os.setsid()
        null = os.open(os.devnull, os.O_RDWR)
        for fd in (0, 1, 2):
            os.dup2(null, fd)
        status = 1
        try:
            status = serve(path, idle_timeout=idle_timeout, run=run, ready=lambda: os.write(w, b"ready\n"))
        except BaseException as exc:              # told to the parent, which prints it
            with contextlib.suppress(OSError):
                os.write(w, f"{type(exc).__name__}: {exc}\n".encode()[:4000])
        finally:
            os._exit(status)
    os.close(w)
    with os.fdopen(r, "rb") as pipe:
        first = pipe.readline().decode(errors="replace").strip()
    if first == "ready":
        print(f"dyntex server on {path} (pid {pid})")
        return 0
    os.waitpid(pid, 0)
    raise InputError(f"the dyntex server did not start: {first or 'it exited'}")


def stop(path: str) -> int:
    """Ask the server at ``path`` to leave; 0 also when none answers there (nothing to stop)."""
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(60.0)
            s.connect(path)
            s.sendall(json.dumps({"stop": True}).encode() + b"\n")
            s.makefile("rb").readline()
    except OSError as exc:
        print(f"dyntex serve: no server at {path} ({exc.strerror or exc})")
        return 0
    print(f"dyntex serve: stopped the server at {path}")
    return 0
