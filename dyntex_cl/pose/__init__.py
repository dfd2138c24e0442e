"""Stage 3, the pose: modal coordinates to deformed polylines, parents before children
(docs/METHOD.md section 6)."""
