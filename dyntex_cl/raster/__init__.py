"""Stage 5, the rasterizer: warped layer textures composited into frames, one kernel per stage
(setup, bin, tile, resolve), triangle order kept for ordered alpha compositing."""
