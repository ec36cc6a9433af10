"""tools/bench_ceiling.py, the bare pair-loop ceiling: its lattice loops compute psph's
fixed-H density and KD right-hand side (the numba backend's on the same lattice, interior
particles, to rounding), so the ceiling it times is that of psph's own pair work. Runs
on a GPU, or on the CPU simulation (PSPH_CUDA_SIM=1, tests/cudasim.py); skips otherwise."""
import sys
from pathlib import Path

import numpy as np
import pytest

from psph.backends import gpu_available

needs_gpu = [pytest.mark.gpu,
             pytest.mark.skipif(not gpu_available(), reason="needs CuPy and a CUDA device")]
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))


@pytest.mark.parametrize("dtype", ["float64", "float32", "mixed"])
def test_ceiling_source_compiles(dtype):
    """tools/ceiling.cu compiles with NVRTC (no device needed; skipped without NVRTC,
    failed where CI is set, as tests/test_gpu.py's compile tests)."""
    import os
    import bench_ceiling as bc
    from psph.backends import gpu
    from psph.kernels import get_kernel
    try:
        gpu.nvrtc_version()
    except Exception as exc:  # noqa: BLE001
        if os.environ.get("CI"):
            pytest.fail(f"NVRTC not usable: {exc}")
        pytest.skip(f"NVRTC not usable: {exc}")
    src = (gpu._prefix(3, 2, dtype, get_kernel("C6O4", 3), True, True, av_kernel="base")
           + gpu._inline_common(bc.SOURCE.read_text()))
    gpu._nvrtc_compile(src, "ceiling.cu", gpu.nvrtc_options(True) + ("--gpu-architecture=sm_90",))


def test_offsets_count_the_lattice_shells():
    import bench_ceiling as bc
    assert len(bc.offsets(2.7)) == 81  # |n|^2 <= 6: 1 + 6 + 12 + 8 + 6 + 24 + 24
    assert len(bc.offsets(1.01)) == 7


@pytest.mark.parametrize("kernel", ["C2O2", "C4O4"])
@needs_gpu[0]
@needs_gpu[1]
def test_ceiling_loops_are_psph_density_and_kd_rhs(kernel):
    import cupy
    import bench_ceiling as bc
    from psph.backends.cpu import CPUBackend
    from psph.kernels import get_kernel
    from psph.parallel.comm import SerialComm
    from psph.parallel.domain import Domain
    from psph.particles import ParticleSet
    from helpers import make_cfg

    n_side, hdx = 14, 2.7
    out = bc.run(n_side, hdx, kernel, repeats=1, warmup=0, keep=True)
    A = {k: (cupy.asnumpy(v) if isinstance(v, cupy.ndarray) else v) for k, v in out["arrays"].items()}
    H, w = A["H"], A["w"]
    cfg = make_cfg(kernel=kernel, scheme="KD", H=H, av=True, ac=True, alpha=1.0, beta=2.0,
                   eps=0.01, alpha_tc=0.5, av_kernel="base")
    cpu = CPUBackend(get_kernel(kernel, 3), cfg)
    ps = ParticleSet(3, x=A["x"], v=A["v"], m=A["m"], e=A["e"])
    Domain(SerialComm(), 3, np.zeros(3), np.ones(3), (False,) * 3, H).exchange_halos(ps)
    cpu.neighbours(ps)
    cpu.density(ps)
    i = np.arange(n_side ** 3)
    ix, iy, iz = i % n_side, (i // n_side) % n_side, i // n_side ** 2
    inner = ((ix >= w) & (ix < n_side - w) & (iy >= w) & (iy < n_side - w)
             & (iz >= w) & (iz < n_side - w))
    assert inner.sum() == out["n"] == (n_side - 2 * w) ** 3
    np.testing.assert_allclose(A["rho_out"][inner], ps.rho[inner], rtol=1e-12)
    ps.rho[:], ps.p[:], ps.c[:] = A["rho"], A["p"], A["c"]   # the ceiling's state
    diag = cpu.rhs(ps)
    scale = np.abs(ps.dv[inner]).max()
    assert np.abs(A["dv"][inner] - ps.dv[inner]).max() <= 1e-12 * scale
    assert np.abs(A["de"][inner] - ps.de[inner]).max() <= 1e-12 * np.abs(ps.de[inner]).max()
    np.testing.assert_allclose(A["vsig"][inner], diag["vsig"][inner], rtol=1e-12)
    assert out["ngb"] == 80 and out["updates_per_s"] > 0
