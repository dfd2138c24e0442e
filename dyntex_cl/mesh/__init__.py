"""Stage 4, meshes and skinning: per-layer triangle meshes bound to the skeletons, and the kernel that
moves their vertices with the deformed polylines (docs/METHOD.md section 7)."""
