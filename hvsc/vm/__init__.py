"""The SocketCAN VM: test tooling for a host whose kernel has no vcan.

`hvsc vcan` and the Makefile's VM phase (``python -m hvsc.vm socketcan-tests``)
boot a small QEMU VM whose kernel has vcan (`run`), from a boot image built
in a cache folder (`image`), with the numba kernels compiled on the host
for the VM's CPU (`kernels`).
"""
