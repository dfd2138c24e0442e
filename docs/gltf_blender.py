"""Render one frame of an exported loop in Blender, headless (the picture of the README's glTF section).

    dyntex demo /tmp/demo && dyntex export /tmp/demo/scene.toml -o /tmp/demo/loop.glb
    python3 docs/gltf_blender.py /tmp/demo/loop.glb docs/gltf_blender.png --frame 80 --fps 30

Needs Blender as a Python module (``pip install "bpy>=4.2,<4.3"``, Python 3.11). Cycles on the CPU
through the asset's own orthographic camera "frame"; the importer turns KHR_materials_unlit into an
emission-like shader, so the picture shows the layer colours as painted, not relit.
"""

import argparse

import bpy

ap = argparse.ArgumentParser()
ap.add_argument("asset")
ap.add_argument("output")
ap.add_argument("--frame", type=int, default=0)
ap.add_argument("--fps", type=int, default=30, help="the scene's fps: glTF time t is Blender frame t * fps")
ap.add_argument("--width", type=int, default=640)
ap.add_argument("--height", type=int, default=360)
ap.add_argument("--samples", type=int, default=16)
args = ap.parse_args()

bpy.ops.wm.read_factory_settings(use_empty=True)
for o in list(bpy.data.objects):
    bpy.data.objects.remove(o)
sc = bpy.context.scene
sc.render.fps, sc.render.fps_base = args.fps, 1.0
bpy.ops.import_scene.gltf(filepath=args.asset)
sc.camera = bpy.data.objects["frame"]
sc.render.engine = "CYCLES"
sc.cycles.device = "CPU"
sc.cycles.samples = args.samples
sc.cycles.use_denoising = False
sc.cycles.transparent_max_bounces = 64        # many overlapping blended layers
sc.render.resolution_x, sc.render.resolution_y = args.width, args.height
sc.render.resolution_percentage = 100
sc.view_settings.view_transform = "Standard"  # no filmic tone curve: sRGB as painted
sc.render.image_settings.file_format = "PNG"
sc.render.image_settings.color_mode = "RGB"
sc.render.image_settings.compression = 100
sc.frame_set(args.frame)
sc.render.filepath = args.output
bpy.ops.render.render(write_still=True)
print(f"wrote {args.output}: frame {args.frame} of {args.asset}, {args.width}x{args.height}, Cycles CPU")
