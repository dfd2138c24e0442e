"""The ``dyntex`` command line (CONTRACT.md, "Commands"): argparse and dispatch, nothing else.

Each ``cmd_X`` hands its parsed arguments to the room that does the work, imported on first use
(``commands/``, ``preview/``, ``export/``, ``farm/``, ``demo/``; docs/DESIGN.md, "The house"), so
``dyntex render --server`` forwards a job before NumPy or OpenCL is loaded.

Exit status: 0 done; 2 bad input (scene, paths, options) with a message naming
the file, the key and what is wrong, and nothing written; 1 any other failure.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from pathlib import Path

from ._version import __version__
from .errors import DyntexError, InputError


class _Parser(argparse.ArgumentParser):
    """argparse, but bad options raise InputError (exit 2, one clear line)."""

    def error(self, message):
        raise InputError(f"{self.prog}: {message} (see '{self.prog} --help')")


def _size(text: str):
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise InputError(f"--size: got '{text}'; expected WIDTHxHEIGHT, e.g. 1280x720") from None


def memory_opt(sp):    # budgets checked before any work (dyntex_cl/budget.py)
    sp.add_argument("--max-memory", metavar="SIZE", help="memory budget, e.g. 8G or 512M, for the host and "
                    "the device (default: half the physical memory; the device's memory)")


def cache_opt(sp):     # prepared rigs kept, keyed by content (store/rigcache.py)
    sp.add_argument("--cache", metavar="DIR", help="prepared-rig store (default: DYNTEX_CACHE, else the "
                    "user cache folder); shared farm storage is fine")
    sp.add_argument("--no-cache", action="store_true", help="neither read nor write the prepared-rig store")


def device_opt(sp):
    sp.add_argument("--device", help="OpenCL device: 'PLATFORM:DEVICE' indices or part of its name "
                    "(default: PYOPENCL_CTX, else the first usable GPU, else the fastest usable CPU "
                    "implementation; 'dyntex devices' lists them)")
    sp.add_argument("--verbose", action="store_true", help="print the device chosen and the compilers' "
                    "output (also DYNTEX_VERBOSE=1)")


def _render_parser(sub) -> None:
    """``dyntex render`` and its options."""
    r = sub.add_parser("render", help="render frames of the loop (no SCENE: the built-in demo)")
    r.add_argument("scene", nargs="?", help="scene.toml (or a folder holding one); default: the built-in demo")
    r.add_argument("-o", "--output", default="dyntex_out/frame.####.png",
                   help="output pattern with the frame number as '####', '%%04d' or '$F4'; the extension "
                   "picks the format (exr, png, tif, jpg); or a loop file: loop.mp4, .webm, .gif, .mov (ProRes 4444 "
                   "with alpha), .mkv (FFV1, lossless, with alpha) [default: %(default)s]")
    r.add_argument("--frames", help="frames to render: 'A-B', 'A', 'A,B,C', 'A-BxS' (default: one loop, 0-(F-1))")
    r.add_argument("--loops", type=int, default=None, metavar="N", help="loop files (mp4, webm, mov, mkv): "
                   "the loop N times in one file, encoded once and repeated by stream copy")
    r.add_argument("--duration", default=None, metavar="LENGTH", help="loop files: this long, in seconds or "
                   "with a unit (90, 90s, 1.5m, 1h), rounded to the nearest whole number of loops")
    r.add_argument("--skip-existing", action="store_true", help="leave frames whose files exist; render the rest")
    r.add_argument("--quiet", action="store_true", help="print nothing but errors")
    r.add_argument("--report", metavar="FILE", help="write a JSON run report")
    r.add_argument("--batch", type=int, default=0, help="frames per device launch (default: from memory)")
    r.add_argument("--workers", type=int, default=0, help="encoder threads (default: min(4, cores))")
    r.add_argument("--exr-compression", default="zip", help="EXR compression (zip, piz, dwaa, none...) [zip]")
    r.add_argument("--exr-float", action="store_true", help="write 32-bit float EXR (default: half)")
    r.add_argument("--png-level", type=int, default=None, metavar="N",
                   help="PNG: write with OpenImageIO's zlib at level N, 0-9, for files 2-20%% smaller at "
                   "10-40x the default's CPU time per frame. Default: fpng, one fixed fast level for 8-bit "
                   "frames (under 10 ms per 1280x720 frame), the same bytes every run; see docs/BENCHMARKS.md, "
                   "'Output formats: size and speed'")
    r.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality 1-100 [95]")
    r.add_argument("--tiff-compression", default="lzw",
                   help="TIFF compression: lzw, zip, packbits, none [lzw: 40%% of zip's CPU time, 10%% larger]")
    r.add_argument("--dask", metavar="ADDRESS", help="send frame chunks to the Dask scheduler at ADDRESS "
                   "(e.g. tcp://10.0.0.5:8786); workers write the frames")
    r.add_argument("--chunk", type=int, default=24, help="frames per Dask task [24]")
    r.add_argument("--overlay", action="store_true", help="draw the rig over each frame: mesh edges, deformed "
                   "skeletons (coloured by depth) and roots, to check a rig at a glance")
    r.add_argument("--passes", metavar="LIST", help="EXR only: compositing passes beside the beauty, a comma-"
                   "separated subset of layers,cryptomatte,motion (docs/CONTRACT.md names the channels)")
    r.add_argument("--motion-blur", metavar="SHUTTER", help="true motion blur: the shutter is open this fraction "
                   "of a frame (0 < SHUTTER <= 1), centred on the frame's time")
    r.add_argument("--motion-samples", metavar="N", help="sharp renders averaged per frame with --motion-blur, "
                   "1 to 256 [16]")
    r.add_argument("--server", metavar="SOCKET", help="hand this render to the warm 'dyntex serve' at SOCKET "
                   "(default: DYNTEX_SERVER); without one answering there, render here")
    device_opt(r)
    memory_opt(r)
    cache_opt(r)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="dyntex", description="Physically based, seamlessly looping 2D plant animation on OpenCL.")
    p.add_argument("--version", action="version", version=f"dyntex-cl {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    _render_parser(sub)

    s = sub.add_parser("simulate", help="write the motion cache (.npz) of a scene")
    s.add_argument("scene")
    s.add_argument("-o", "--output", required=True, help="MOTION.npz")
    s.add_argument("--frames", help="frames (default: one loop)")
    s.add_argument("--with-mesh", action="store_true", help="also export each layer's mesh and its vertices per frame")
    s.add_argument("--quiet", action="store_true")
    device_opt(s)
    memory_opt(s)
    cache_opt(s)

    x = sub.add_parser("export", help="write the loop as a glTF 2.0 skinned, animated asset (.glb or .gltf)")
    x.add_argument("scene")
    x.add_argument("-o", "--output", required=True, help="LOOP.glb (binary) or LOOP.gltf (JSON + .bin + PNGs)")
    x.add_argument("--frames", help="frames (default: one loop); a last key repeats the first after the range")
    x.add_argument("--fps", type=float, default=None, help="keyframe rate (default: the scene's)")
    x.add_argument("--quiet", action="store_true")
    device_opt(x)
    memory_opt(x)
    cache_opt(x)

    pr = sub.add_parser("prepare", help="build and store the prepared rig of a scene (everything "
                        "frame-independent), keyed by content; prints its size")
    pr.add_argument("scene")
    pr.add_argument("--quiet", action="store_true")
    device_opt(pr)
    memory_opt(pr)
    cache_opt(pr)

    sv = sub.add_parser("serve", help="a warm process that renders the 'dyntex render --server SOCKET' jobs of "
                        "a farm session, one after the other")
    sv.add_argument("--socket", required=True, metavar="SOCKET", help="the Unix socket to listen at")
    sv.add_argument("--detach", action="store_true", help="run in the background; return once it listens")
    sv.add_argument("--stop", action="store_true", help="stop the server listening at SOCKET")
    sv.add_argument("--idle-timeout", type=float, default=1800.0, metavar="SECONDS",
                    help="leave after this long without a job [1800]")

    ca = sub.add_parser("cache", help="manage the prepared-rig store")
    ca_sub = ca.add_subparsers(dest="cache_command", metavar="ACTION", required=True)
    cp = ca_sub.add_parser("prune", help="remove least recently used prepared rigs (and compiled kernels unused "
                                         "for --older-than days, default 30)")
    cp.add_argument("--max-size", metavar="SIZE", help="keep at most SIZE (e.g. 5G) [DYNTEX_CACHE_MAX or 20G]")
    cp.add_argument("--older-than", metavar="DAYS", type=float,
                    help="remove entries (and compiled kernels) unused for DAYS days")
    cp.add_argument("--cache", metavar="DIR", help="the store (default: DYNTEX_CACHE, else the user cache folder)")
    ci = ca_sub.add_parser("info", help="where the store is, its entries and size")
    ci.add_argument("--cache", metavar="DIR", help="the store (default: DYNTEX_CACHE, else the user cache folder)")

    d = sub.add_parser("demo", help="write a procedural demo scene (layer images + scene.toml; past 2,000 "
                       "skeletons, one .npz skeleton file per layer) to DIR")
    d.add_argument("dir")
    d.add_argument("--skeletons", type=int, default=None, help="number of skeletons, 10 to 20000 [120]")
    d.add_argument("--size", type=_size, default=(1280, 720), help="WIDTHxHEIGHT [1280x720]")
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--force", action="store_true", help="write into a folder that is not empty (its files of "
                   "the same names are replaced)")

    k = sub.add_parser("skeletonize", help="write a scene with every skeleton spelled out (those found with "
                       "skeletons = \"auto\" or read from an SVG rig), for the artist to edit")
    k.add_argument("scene")
    k.add_argument("-o", "--output", help="scene file to write [default: SCENE's folder/<name>.rig.toml]")
    k.add_argument("--svg", metavar="RIG.svg", help="also write the skeletons as an SVG rig (one group per layer)")
    k.add_argument("--force", action="store_true", help="overwrite existing output files")

    c = sub.add_parser("check", help="validate a scene and print what it holds")
    c.add_argument("scene")
    memory_opt(c)

    v = sub.add_parser("devices", help="list OpenCL platforms and devices and which one is used")
    device_opt(v)
    from .preview.command import add_parser as preview_parser

    preview_parser(sub)
    from .bench.command import add_parser as bench_parser

    bench_parser(sub)
    return p


# --------------------------------------------------------------------------

def _demo_scene_path(quiet: bool) -> Path:
    from .demo.cache import demo_scene_path

    return demo_scene_path(quiet)


def cmd_check(args) -> int:
    from .commands.check import check_command

    return check_command(args)


def cmd_devices(args) -> int:
    from .commands.check import devices_command

    return devices_command(args)


def cmd_demo(args) -> int:
    from .demo.command import demo_command

    return demo_command(args)


def cmd_render(args) -> int:
    from .commands.output_options import check_output_options
    from .commands.render import render_command

    check_output_options(args)                  # exit 2 before any work (the demo included)
    scene_path = args.scene if args.scene is not None else _demo_scene_path(args.quiet)
    if args.overlay:
        # the same render, with the rig drawn over each frame on the host
        from .io.frames import VIDEO_FORMATS
        from .commands.overlay import OverlayRenderer

        if args.dask:
            raise InputError("--overlay: renders on this machine only; drop --dask")
        if str(args.output).lower().endswith(VIDEO_FORMATS):
            raise InputError("--overlay: writes image sequences (frame.####.png), not loop files")
        return render_command(scene_path, args, wrap=OverlayRenderer)
    return render_command(scene_path, args)


def cmd_skeletonize(args) -> int:
    from .commands.skeletonize import skeletonize_command

    return skeletonize_command(args)


def cmd_simulate(args) -> int:
    from .commands.render import simulate_command

    return simulate_command(args)


def cmd_export(args) -> int:
    from .export.gltf import export_command

    return export_command(args)


def cmd_prepare(args) -> int:
    from .commands.render import prepare_command

    return prepare_command(args)


def cmd_cache(args) -> int:
    from .commands.render import cache_command

    return cache_command(args)


def cmd_serve(args) -> int:
    from .farm import server

    if args.stop:
        return server.stop(args.socket)
    if not args.idle_timeout > 0:
        raise InputError(f"--idle-timeout: got {args.idle_timeout:g}; expected seconds > 0")
    server.check_socket_path(args.socket)
    from .commands import render

    global IN_SERVER
    IN_SERVER = True                 # its jobs run here, never handed to a server again
    render.RENDERER_CACHE = {}       # and keep their device stages (at most render.KEEP_RENDERERS rigs)
    from .store import rigcache

    rigcache.LOADED = {}             # a task's prepared rig decoded once per server, not per job
    if args.detach:
        return server.start_detached(args.socket, idle_timeout=args.idle_timeout, run=main)
    print(f"dyntex server on {args.socket} (pid {os.getpid()}); Ctrl-C or 'dyntex serve --socket "
          f"{args.socket} --stop' to stop", flush=True)
    return server.serve(args.socket, idle_timeout=args.idle_timeout, run=main)


def cmd_bench(args) -> int:
    from .bench.command import bench_command

    return bench_command(args)


def cmd_preview(args) -> int:
    from .preview.command import preview_command

    return preview_command(args, demo_path=lambda: _demo_scene_path(True))


COMMANDS = {"preview": cmd_preview, "serve": cmd_serve, "render": cmd_render, "simulate": cmd_simulate, "export": cmd_export, "demo": cmd_demo, "check": cmd_check,
            "devices": cmd_devices, "skeletonize": cmd_skeletonize, "prepare": cmd_prepare, "cache": cmd_cache,
            "bench": cmd_bench}


def _run_command(args) -> int:
    """The command of ``args``; once more when the device it chose on a cached verdict failed to build
    (a forged or stale record: the device is probed again, so the second choice is a fresh probe's)."""
    from .device.runtime import Runtime, StaleVerdict

    try:
        return COMMANDS[args.command](args) or 0
    except StaleVerdict as exc:
        from .io.cachefile import printable

        print(f"dyntex: note: {printable(exc)}", file=sys.stderr)
        Runtime.forget()
    return COMMANDS[args.command](args) or 0


IN_SERVER = False       # set by dyntex serve, whose jobs must not be handed to a server again
_PARSER: list = []


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        from .env import check_all

        check_all()          # a malformed DYNTEX_* variable: exit 2 before anything is done
    except InputError as exc:
        print(f"dyntex: error: {exc}", file=sys.stderr)
        return 2
    if argv[:1] == ["render"] and not IN_SERVER:
        from .farm.client import forward, server_path

        path = server_path(argv)
        if path is not None:
            status = forward(path, argv)            # None: no server took it, render here
            if status is not None:
                return status
    parser = _PARSER[0] if IN_SERVER and _PARSER else build_parser()
    if IN_SERVER:
        _PARSER[:] = [parser]           # a server's jobs share one parser (argparse keeps no state)
    try:
        args = parser.parse_args(argv)
        if not args.command:
            parser.print_help()
            return 2
        if getattr(args, "verbose", False):
            os.environ["DYNTEX_VERBOSE"] = "1"     # read by the device layer (and the processes it starts)
        if args.command in ("render", "demo"):
            from .io.images import date_time_attribute

            date_time_attribute()   # a malformed SOURCE_DATE_EPOCH: exit 2 before libraries trip on it
        status = _run_command(args)
        sys.stdout.flush()   # inside the try: a reader that left shows here, not at exit
        return status
    except InputError as exc:
        print(f"dyntex: error: {exc}", file=sys.stderr)
        return 2
    except DyntexError as exc:
        print(f"dyntex: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # `dyntex check | head -3`: the reader left; stop quietly, as shell tools do
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141   # 128 + SIGPIPE
    except KeyboardInterrupt as exc:
        print("dyntex: interrupted", file=sys.stderr)
        # a second signal during a render: 128 + the first one (output.Stopped), else SIGINT's
        return 128 + int(getattr(exc, "signum", 2))
    except Exception:  # an internal failure: show where, exit 1
        traceback.print_exc()
        print("dyntex: internal error (exit 1); please report it with the traceback above", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
