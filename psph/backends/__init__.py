"""Compute backends: the neighbour grid and the pair loops of a step.

Every backend offers the same methods (see :class:`psph.backends.cpu.CPUBackend`):
``neighbours(ps)``, ``density(ps)``, ``eos(ps)``, ``rhs(ps)``. The numba CPU backend is
the reference; a GPU backend computes the same equations to rounding.
"""
from __future__ import annotations

BACKENDS = ("auto", "cpu", "gpu")


def gpu_available() -> bool:
    try:
        import cupy
        return bool(cupy.cuda.is_available())
    except Exception:  # no cupy, no driver, no device: all mean "no GPU"
        return False


def make_backend(name: str, kernel, cfg):
    """The backend ``name`` (auto, cpu or gpu) for this kernel and config; ``auto`` takes
    the GPU when CuPy sees one."""
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; allowed: {', '.join(BACKENDS)}")
    if name == "auto":
        name = "gpu" if gpu_available() else "cpu"
    if name == "gpu":
        if not gpu_available():
            raise RuntimeError("backend 'gpu' needs CuPy and a CUDA device; none found "
                               "(use --backend cpu)")
        from .gpu import GPUBackend
        return GPUBackend(kernel, cfg)
    from .cpu import CPUBackend
    return CPUBackend(kernel, cfg)
