"""The application: the command line, its commands, farm back-ends, the rig overlay and the demo."""
