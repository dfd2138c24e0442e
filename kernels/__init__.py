"""OpenCL C sources of dyntex-cl, shipped as package data (``dyntex_cl.kernels``)."""
