"""Stage 1, the scene: the TOML file parsed and validated into frozen dataclasses, the rig sources
(drawn SVG rigs, skeletons found in the paint) and the rig: every skeleton packed into flat arrays."""
