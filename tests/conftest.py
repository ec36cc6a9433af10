"""pytest set-up shared by every test module.

PSPH_CUDA_SIM=1: ``import cupy`` gives tests/cudasim.py, a CPU stand-in that compiles
the CUDA sources with g++ and runs them (see that module for what it can and cannot
show), so the GPU tests run without a GPU.
"""
import os
import sys
from pathlib import Path

if os.environ.get("PSPH_CUDA_SIM", "") not in ("", "0"):
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import cudasim

    cudasim.install()

    from psph.backends import gpu_available

    if not gpu_available():  # the GPU tests would all skip: a tier that cannot fail
        raise RuntimeError("PSPH_CUDA_SIM is set but psph does not see the simulated GPU")
