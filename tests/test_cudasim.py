"""tests/cudasim.py, the CPU stand-in for CuPy that runs the GPU tests without a GPU
(PSPH_CUDA_SIM=1): its launches compute what CUDA computes for thread-independent
kernels, and its checks catch the argument errors CuPy lets through (a float64 scalar
for a ``float`` parameter, a numpy array, a strided array, a wrong count)."""
import shutil

import numpy as np
import pytest

import cudasim

pytestmark = pytest.mark.skipif(shutil.which("g++") is None, reason="needs g++")

SRC = r"""
extern "C" __global__ void axpy(long long n, float a, const double* __restrict__ x,
                                double* __restrict__ y)
{
    const long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x;
    if (i < n)
        y[i] += (double)a * x[i];
}
struct Vec4 { double x, y, z, w; };
extern "C" __global__ void norms(int n, const Vec4* __restrict__ P, int2* __restrict__ out)
{
    const int i = blockIdx.x * blockDim.x + threadIdx.x;
    if (i < n)
        out[i] = make_int2(i, (int)(P[i].x + P[i].y + P[i].z + P[i].w));
}
extern "C" __global__ void barrier(int n) { __syncthreads(); }
"""


@pytest.fixture(scope="module")
def mod():
    return cudasim.RawModule(code=SRC, options=("--std=c++17",))


def test_launch_covers_every_thread_of_every_block(mod):
    n = 1000
    x = cudasim.asarray(np.arange(n, dtype=np.float64))
    y = cudasim.zeros(n)
    mod.get_function("axpy")(((n + 127) // 128,), (128,), (np.int64(n), np.float32(2.0), x, y))
    np.testing.assert_array_equal(y.get(), 2.0 * np.arange(n))
    P = cudasim.asarray(np.ones((n, 4)))
    out = cudasim.empty((n, 2), np.int32)
    mod.get_function("norms")((8,), (128,), (np.int32(n), P, out))
    np.testing.assert_array_equal(out.get()[:, 0], np.arange(n))
    assert (out.get()[:, 1] == 4).all()


@pytest.mark.parametrize("bad, match", [
    ((np.int64(4), np.float64(2.0), "x", "y"), "float64 passed, the parameter is float32"),
    ((np.int32(4), np.float32(2.0), "x", "y"), "int32 passed, the parameter is int64"),
    ((np.int64(4), np.float32(2.0), "host", "y"), "needs a device array"),
    ((np.int64(4), np.float32(2.0), "x32", "y"), "array of float32, the pointer is to float64"),
    ((np.int64(4), np.float32(2.0), "strided", "y"), "not C-contiguous"),
    ((np.int64(4), np.float32(2.0), "x"), "3 arguments, the kernel takes 4"),
])
def test_bad_arguments_are_refused(mod, bad, match):
    arrays = {"x": cudasim.zeros(4), "y": cudasim.zeros(4), "host": np.zeros(4),
              "x32": cudasim.zeros(4, np.float32), "strided": cudasim.zeros(8)[::2]}
    args = tuple(arrays[a] if isinstance(a, str) else a for a in bad)
    with pytest.raises((TypeError, ValueError), match=match):
        mod.get_function("axpy")((1,), (4,), args)


def test_records_must_be_whole(mod):
    with pytest.raises(ValueError, match="whole records of 4"):
        mod.get_function("norms")((1,), (4,), (np.int32(1), cudasim.zeros(6),
                                              cudasim.empty((1, 2), np.int32)))


def test_block_barriers_are_not_simulated(mod):
    with pytest.raises(RuntimeError, match="__syncthreads"):
        mod.get_function("barrier")((1,), (4,), (np.int32(1),))


def test_host_data_is_copied_to_the_device():
    h = np.zeros(3)
    d = cudasim.asarray(h)
    d[:] = 1.0
    assert (h == 0).all() and isinstance(d, cudasim.ndarray)
    assert cudasim.asarray(d) is not None and np.shares_memory(cudasim.asarray(d), d)


def test_host_and_device_arrays_do_not_mix():
    """As CuPy: a host numpy array where a device array is needed is an error (so a
    psph path that mixes them fails on the simulation as on a GPU); reductions give 0-d
    device arrays, whose float() is a host read."""
    d, h = cudasim.zeros(3), np.zeros(3)
    with pytest.raises(TypeError, match="host numpy array"):
        d + h
    with pytest.raises(TypeError, match="host numpy array"):
        cudasim.concatenate([d, h])
    s = d.sum()
    assert isinstance(s, cudasim.ndarray) and s.ndim == 0
    cudasim.HOST_READS = []
    try:
        float(s)
        assert [w for w, _ in cudasim.HOST_READS] == ["float"]
    finally:
        cudasim.HOST_READS = None
    assert isinstance(cudasim.count_nonzero(d), cudasim.ndarray)
