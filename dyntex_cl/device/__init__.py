"""The OpenCL device: context, queue, memoized builds, per-device tunables, ``common.h``."""
