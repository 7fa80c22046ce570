"""The OpenCL kernels' host side: the physics step's heavy parts on a device."""
