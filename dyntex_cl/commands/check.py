"""``dyntex check`` (what a scene holds, its estimates against the budgets) and ``dyntex devices``."""

from __future__ import annotations

import sys
from pathlib import Path


def check_command(args) -> int:
    from ..scene.parse import depth_order, load_scene

    scene = load_scene(args.scene)
    F = scene.loop_frames
    print(f"scene     {scene.path}")
    print(f"frame     {scene.width}x{scene.height} px, {scene.fps:g} fps")
    print(f"loop      {scene.period_s:g} s = {F} frames (0-{F - 1}); frame F shows frame 0")
    bg = scene.background
    print(f"background {bg if isinstance(bg, Path) else 'linear RGBA premultiplied ' + str(tuple(round(c, 4) for c in bg))}")
    w = scene.wind
    print(f"wind      speed {w.speed_px_s:g} px/s towards {w.direction_deg:g} deg, turbulence {w.turbulence:g}, "
          f"gusts {w.gust_size_px:g} px, strength {w.strength:g}")
    print(f"layers    {len(scene.layers)}")
    for i, layer in enumerate(scene.layers):
        sub = f"#{layer.subimage}" if layer.subimage is not None else ""
        src = f" from {layer.skeleton_file.name}" if layer.skeleton_file is not None else ""
        print(f"  [{i}] {layer.name}: {layer.image.name}{sub} {layer.width}x{layer.height} at "
              f"({layer.offset[0]:g}, {layer.offset[1]:g}), {len(layer.skeletons)} skeletons{src}")
    from ..io.layered import read_layer_texels
    from ..raster.atlas import texel_report

    reads = [read_layer_texels(layer.image, layer.subimage) for layer in scene.layers]
    print(f"texels    {texel_report(reads)}")
    sk = scene.skeletons
    levels = depth_order(scene)
    print(f"skeletons {len(sk)} ({sum(s.modes for s in sk)} modes; {len(levels)} level(s) of parents)")
    if sk:
        fr = [s.freq_hz for s in sk]
        print(f"  frequency {min(fr):g}-{max(fr):g} Hz, amplitude {min(s.amplitude_px for s in sk):g}-"
              f"{max(s.amplitude_px for s in sk):g} px, damping time {min(s.damping_time_s for s in sk):g}-"
              f"{max(s.damping_time_s for s in sk):g} s")
    from ..budget import budgets, check, estimate, gib
    from ..dynamics.plan import check_plan
    from ..io.layered import texture_boxes

    check_plan(scene)                    # the periodic solution exists for every mode
    est = estimate(scene, texels=texture_boxes(scene))
    host_budget, _ = budgets(args.max_memory)
    print(f"device memory (estimate) {est.device / 2**20:.0f} MiB")
    print(f"budget    host {gib(host_budget)}; loop {est.loop_frames:,} frames x {est.substeps} substeps, "
          f"{est.harmonics:,} wind harmonics, {est.texels:,} texels after cropping")
    for line in est.lines():
        print(line)
    check(est, args.max_memory)
    print("valid")
    return 0


def devices_command(args) -> int:
    """Every device, usable or not (and why), the chosen one marked; exit 1 with the fix when none is."""
    from ..device.runtime import describe_devices

    text, problem = describe_devices(args.device)
    print(text)
    if problem is not None:
        sys.stdout.flush()
        raise problem
    return 0
