"""With this directory on PYTHONPATH and PSPH_CUDA_SIM=1, every Python process (and the
ones it starts) gets the simulated CuPy of tests/cudasim.py: e.g. tools/gpu_check.sh or
a tools/ benchmark tried on the CPU before a device call (their timings mean nothing)."""
import os
import sys

if os.environ.get("PSPH_CUDA_SIM", "") not in ("", "0"):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import cudasim

    cudasim.install()
