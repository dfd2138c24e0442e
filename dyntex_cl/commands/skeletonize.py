"""``dyntex skeletonize``: a scene with every skeleton spelled out (found or read from an SVG rig)."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError


def skeletonize_command(args) -> int:
    from ..scene.parse import load_scene
    from ..scene.skeletonize import svg_layers, write_scene
    from ..scene.svgrig import write_svg_rig

    scene = load_scene(args.scene)
    out = Path(args.output) if args.output else scene.path.with_name(f"{scene.path.stem}.rig.toml")
    targets = [out] + ([Path(args.svg)] if args.svg else [])
    from ..io.writer import refuse_folder, refuse_inputs

    for path, option in zip(targets, ("-o", "--svg")):
        refuse_folder(option, path)
    # never over the scene, its images or its SVG rig, even with --force
    refuse_inputs(scene, list(zip(("-o", "--svg"), targets)))
    for path in targets:
        if path.exists() and not args.force:
            raise InputError(f"{path}: exists; pass --force to overwrite it")
        if not path.parent.is_dir():
            raise InputError(f"{path}: the folder {path.parent} does not exist")
    write_scene(scene, out)
    if args.svg:
        write_svg_rig(args.svg, (scene.width, scene.height), svg_layers(scene))
    per_layer = ", ".join(f"{layer.name} {len(layer.skeletons)}" for layer in scene.layers)
    print(f"wrote {out}: {len(scene.skeletons)} skeletons ({per_layer})" + (f"; and {args.svg}" if args.svg else ""))
    return 0
