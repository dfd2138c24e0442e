"""The light side of ``dyntex serve``: send one ``dyntex render`` to a warm server, relay its output.

A farm task that finds a server (``--server SOCKET`` or ``DYNTEX_SERVER``) pays for a Python start,
this module and a socket, not for NumPy, PyOpenCL, the device and the kernels: the server has them
warm, and renders the chunk as ``dyntex render`` would here, the same files bit for bit.
This module imports nothing heavy and nothing else of dyntex-cl, so that ``dyntex`` can call it
before it imports the rest.

Protocol: one JSON object per line, over a Unix socket. The client sends ``{"argv", "cwd", "env"}``
and, when a signal asks it to stop, ``{"cancel": 15}``; the server answers ``{"accepted": true}`` once
it has read and checked the request, ``{"out": text}`` and ``{"err": text}`` as the render prints,
then ``{"exit": status}``, or ``{"fallback": reason}`` when it cannot take the job (another device
set, a server going down): the task then renders here, as it does when the server does not connect
or answer within ``DYNTEX_SERVER_TIMEOUT`` (10) seconds. A malformed request is answered ``{"err"}``
and ``{"exit": 2}``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sys

from ..env import get as env_get, raw as env_raw

#: environment variables that change what a render does: sent with the job, set on the server for it
FORWARDED_ENV = ("DYNTEX_CACHE", "DYNTEX_CACHE_MAX", "SOURCE_DATE_EPOCH", "CI", "DYNTEX_RASTER_TILE",
                 "DYNTEX_WIND_BLOCKED_NODES", "DYNTEX_WIND_SEGMENT_NODES")
#: those that pick the device or its program store: a server started with others does not take the job
DEVICE_ENV = ("PYOPENCL_CTX", "DYNTEX_KERNEL_CACHE", "PYOPENCL_NO_CACHE", "DYNTEX_OPENCL_ICD", "OCL_ICD_VENDORS",
              "DYNTEX_TEST_REFUSE_BUILD")


def server_path(argv: list) -> str | None:
    """The server socket a ``render`` command line names (``--server PATH``), else ``DYNTEX_SERVER``."""
    for i, a in enumerate(argv):
        if a == "--":
            break
        if a == "--server" and i + 1 < len(argv):
            return argv[i + 1] or None
        if a.startswith("--server="):
            return a.split("=", 1)[1] or None
    return env_raw("DYNTEX_SERVER")


#: seconds a server has to connect and to take a job (its first reply) before the task renders itself
ANSWER_S = 10.0


def answer_limit() -> float:
    """``DYNTEX_SERVER_TIMEOUT`` seconds when set (a number > 0; else exit 2), else :data:`ANSWER_S`."""
    return env_get("DYNTEX_SERVER_TIMEOUT", ANSWER_S)


def env_of_job() -> dict:
    return {k: os.environ.get(k) for k in FORWARDED_ENV + DEVICE_ENV}


def forward(path: str, argv: list) -> int | None:
    """Run ``dyntex ARGV`` on the server at ``path``; its exit status, or None to render here instead.

    None when no server answers there (none started, or it went away); a note says so unless
    ``--quiet``. SIGINT and SIGTERM are passed on as a cancel, and the exit status is the server's
    (128 + the signal, as a local render's).
    """
    quiet = "--quiet" in argv
    limit = answer_limit()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.settimeout(limit)
        sock.connect(path)
    except OSError as exc:
        sock.close()
        if not quiet:
            print(f"note: no dyntex server at {path} ({exc.strerror or exc}); rendering in this process",
                  file=sys.stderr)
        return None
    stream = sock.makefile("rwb", buffering=0)

    def cancel(signum, frame):
        try:
            stream.write(json.dumps({"cancel": signum}).encode() + b"\n")
        except OSError:
            pass

    old = {sig: signal.signal(sig, cancel) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        stream.write(json.dumps({"argv": argv, "cwd": os.getcwd(), "env": env_of_job()}).encode() + b"\n")
        return _relay(stream, sock, path, quiet, limit)
    except (socket.timeout, TimeoutError):
        if not quiet:
            print(f"note: the dyntex server at {path} did not answer within {limit:g} s; rendering in this process",
                  file=sys.stderr)
        return None
    except OSError as exc:
        if not quiet:
            print(f"note: the dyntex server at {path} failed ({exc.strerror or exc}); rendering in this process",
                  file=sys.stderr)
        return None
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        sock.close()


def _relay(stream, sock, path: str, quiet: bool, limit: float) -> int | None:
    """Relay the server's replies; the first within ``limit`` seconds (socket.timeout otherwise), the
    rest, once it took the job, as long as the render takes."""
    for line in stream:
        sock.settimeout(None)
        try:
            msg = json.loads(line)
        except ValueError:
            continue
        if not isinstance(msg, dict):
            continue
        if "out" in msg:
            sys.stdout.write(msg["out"])
            sys.stdout.flush()
        elif "err" in msg:
            sys.stderr.write(msg["err"])
            sys.stderr.flush()
        elif "exit" in msg:
            return int(msg["exit"])
        elif "fallback" in msg:
            if not quiet:
                print(f"note: the dyntex server at {path} did not take this job ({msg['fallback']}); "
                      "rendering in this process", file=sys.stderr)
            return None
    # the server went away mid-job (killed): every frame it wrote is whole; the rest are rendered here
    if not quiet:
        print(f"note: the dyntex server at {path} stopped before the job ended; rendering in this process",
              file=sys.stderr)
    return None
