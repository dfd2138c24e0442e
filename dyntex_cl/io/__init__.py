"""Files in and out: image codec, layered artwork (PSD, OpenRaster, multi-page TIFF, multi-part EXR),
frame patterns and ranges, the safe frame writer, loop videos and the motion cache."""
