"""``dyntex serve``: one warm process that renders the chunks of a farm session (issue 11).

On a farm every chunk is a new process, and a new process pays for the interpreter, NumPy, PyOpenCL,
the OpenCL platform, the kernels and the device upload of the prepared rig before its first frame
(0.4-0.5 s on the CPU machine of the README, against ~30 ms a frame). A session's tasks run on one
node one after the other, so the OpenJD template starts one server per session (a step environment),
and every task's ``dyntex render ... --server SOCKET`` hands its command line to it
(:mod:`dyntex_cl.app.client`): the server runs exactly that render in its warm process, with the
task's working folder and environment, and relays its output and exit status. The files are those a
local render writes, bit for bit; a task that finds no server renders itself.

One job at a time, in the main thread (the render's own signal handling applies); a client that goes
away or is cancelled stops its job between frames, as a signal would. Device stages are kept per
prepared rig (at most ``commands.KEEP_RENDERERS``), so a scene's second chunk starts at its first
frame. The socket is a Unix socket made private to the user (0600 in a folder of its own choosing);
the server leaves after ``--idle-timeout`` seconds without a job, on ``dyntex serve --stop`` and on SIGTERM.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sys
import threading
import time

from ..errors import InputError
from .client import DEVICE_ENV, FORWARDED_ENV

SOCKET_PATH_MAX = 107           # bytes of sun_path, less its NUL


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


def _bind(path: str) -> socket.socket:
    raw = os.fsencode(path)
    if len(raw) > SOCKET_PATH_MAX:
        raise InputError(f"--socket: {path} is {len(raw)} bytes; a Unix socket path holds at most "
                         f"{SOCKET_PATH_MAX} (pick a shorter folder)")
    if os.path.exists(path):
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(path)
        except OSError:
            os.unlink(path)                       # a dead server's socket
        else:
            probe.close()
            raise InputError(f"--socket: a dyntex server already answers at {path}")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o177)                         # the socket is the user's alone
    try:
        sock.bind(path)
    except OSError as exc:
        raise InputError(f"--socket: cannot listen at {path}: {exc.strerror or exc}") from None
    finally:
        os.umask(old)
    sock.listen(16)
    return sock


@contextlib.contextmanager
def _job_context(req: dict, send):
    """The job's working folder, environment and output streams, restored afterwards."""
    cwd, env = os.getcwd(), {k: os.environ.get(k) for k in FORWARDED_ENV}
    out, err = sys.stdout, sys.stderr
    try:
        os.chdir(req.get("cwd") or cwd)
        for k in FORWARDED_ENV:
            v = (req.get("env") or {}).get(k)
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = str(v)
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


def _watch(conn_file, on_cancel) -> threading.Thread:
    """Read the client's further lines on a thread: a cancel, or its going away, stops the job."""

    def run():
        try:
            for line in conn_file:
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue
                if "cancel" in msg:
                    on_cancel(int(msg["cancel"]) if str(msg["cancel"]).isdigit() else signal.SIGTERM)
            on_cancel(signal.SIGTERM)             # end of stream: the client is gone
        except OSError:
            on_cancel(signal.SIGTERM)

    t = threading.Thread(target=run, name="dyntex-serve-watch", daemon=True)
    t.start()
    return t


def _run_job(req: dict, send, run) -> int:
    argv = req.get("argv")
    if not isinstance(argv, list) or not argv or argv[0] != "render" or not all(isinstance(a, str) for a in argv):
        return _refuse(send, "a dyntex server runs 'dyntex render ...' command lines only")
    mismatch = [k for k in DEVICE_ENV if (req.get("env") or {}).get(k) != os.environ.get(k)]
    if mismatch:
        send({"fallback": f"the job sets {', '.join(mismatch)} otherwise than the server"})
        return -1
    with _job_context(req, send):
        try:
            return int(run(argv) or 0)
        except SystemExit as exc:                 # --help and --version
            return exc.code if isinstance(exc.code, int) else 0


def _refuse(send, why: str) -> int:
    send({"err": f"dyntex: error: {why}\n"})
    return 2


def _handle(conn: socket.socket, run) -> bool:
    """Serve one connection; True when it asked the server to stop."""
    from ..io.writer import request_stop

    lock = threading.Lock()
    reader = conn.makefile("rb")

    def send(msg: dict) -> None:
        data = json.dumps(msg).encode() + b"\n"
        with lock:
            try:
                conn.sendall(data)
            except OSError:
                pass                              # the client left: its job stops between frames

    try:
        req = json.loads(reader.readline() or b"{}")
    except ValueError:
        req = {}
    if not isinstance(req, dict):
        req = {}
    if req.get("stop"):
        send({"exit": 0})
        return True
    job = object()
    _current[:] = [job]

    def cancel(signum):                           # only while this connection's job runs
        if _current and _current[0] is job:
            request_stop(signum)

    request_stop(None)
    _watch(reader, cancel)
    try:
        status = _run_job(req, send, run)
    finally:
        _current.clear()
        request_stop(None)
    if status >= 0:
        send({"exit": status})
    return False


_current: list = []               # the job running now (a watcher of an older one must not stop it)


def serve(path: str, *, idle_timeout: float, run, ready=None) -> int:
    """Listen at ``path`` and run render jobs until stopped, idle for ``idle_timeout`` s, or SIGTERM.

    ``run(argv)`` runs one command line and returns its exit status: the ``dyntex`` command's own
    ``main``, told (``cli.IN_SERVER``) not to hand the job to a server again.
    """
    from ..device.runtime import Runtime
    from ..io.writer import signal_received
    from . import commands

    Runtime.get()                                 # the platform and device, before the first job
    sock = _bind(path)
    stopping = []
    commands.RENDERER_CACHE = {}
    old_term = signal.signal(signal.SIGTERM, lambda s, f: stopping.append(s))
    try:
        if ready is not None:
            ready()
        last = time.monotonic()
        sock.settimeout(1.0)
        while not stopping and time.monotonic() - last < idle_timeout:
            try:
                conn, _ = sock.accept()
            except (socket.timeout, InterruptedError):
                continue
            except KeyboardInterrupt:             # Ctrl-C between jobs: leave quietly
                break
            with conn:
                conn.settimeout(None)
                if _handle(conn, run):
                    break
            last = time.monotonic()
            if signal_received():                 # a real SIGINT/SIGTERM reached a job: leave too
                break
    finally:
        signal.signal(signal.SIGTERM, old_term)
        sock.close()
        with contextlib.suppress(OSError):
            os.unlink(path)
    return 0


def start_detached(path: str, *, idle_timeout: float, run) -> int:
    """Fork a server into the background (its own session, no terminal, stdio on /dev/null) and return
    once it listens, so that a step environment's enter action ends when the server is ready."""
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
            s.connect(path)
            s.sendall(json.dumps({"stop": True}).encode() + b"\n")
            s.makefile("rb").readline()
    except OSError as exc:
        print(f"dyntex serve: no server at {path} ({exc.strerror or exc})")
        return 0
    print(f"dyntex serve: stopped the server at {path}")
    return 0
