"""A CPU stand-in for the part of CuPy that psph's GPU backend uses, so that the CUDA
sources and psph.backends.gpu run, and their tests with them, on a machine without a
GPU (CI, a laptop). Test infrastructure only: psph never imports it.

    PSPH_CUDA_SIM=1 python -m pytest tests/test_gpu.py tests/test_gpu_driver.py
    PSPH_CUDA_SIM=1 PYTHONPATH=tests/simsite python -m psph.run sphere --backend gpu
    PSPH_CUDA_SIM=1 PYTHONPATH=$PWD/tests/simsite bash tools/gpu_check.sh

(tests/conftest.py, and tests/simsite/sitecustomize.py in every Python process started
with that directory on PYTHONPATH, call :func:`install` when the variable is set.)

What it does
- ``cupy`` becomes this module: arrays are numpy arrays of the subclass :class:`ndarray`
  (``.get()``, ``cupy.asnumpy``); ``cupy.<function>`` is numpy's, its array results
  turned into that subclass; ``argsort`` is stable (as CuPy's).
- ``RawModule(code=...)`` compiles the CUDA C source with g++ as C++17, after a header
  that defines the CUDA built-ins the sources use (``threadIdx``, ``blockIdx``,
  ``int2``, ``__longlong_as_double``, ...), and adds one launcher per ``extern "C"
  __global__`` function: blocks run in parallel (OpenMP), the threads of a block one
  after another. Shared libraries are cached by a hash of the source and options.
- Each launch is checked as CuPy does not check it: the number of arguments, every
  array argument a C-contiguous simulated device array whose element type matches the
  pointer's, every scalar argument of the C parameter's size and kind (a float64
  passed for a ``float`` parameter, which CuPy would pass as 8 bytes, is an error).

What it cannot show (say so wherever its results are quoted)
- Anything of the device: speed, memory, the GPU's rounding (the CUDA compiler fuses
  a * b + c unless ``--fmad=false``; here fused only where ``--fmad=true`` and the CPU
  has FMA), races between threads (threads of a block run in turn), warp-synchronous
  code (``__any_sync`` is evaluated for one lane: correct for code that, like
  common.cuh's compact walk, only uses it to decide when to flush per-lane lists;
  ``warpSize`` is 1 and ``__shfl_xor_sync`` is never reached, so a warp reduction
  written for any warp size, as step.cu's, reduces one lane: the device's warps of 32
  are not exercised).
- Kernels with ``__syncthreads`` are not simulated; a kernel may have a host stand-in
  (:data:`STANDINS`, the grid's bbox_partial), else its launch raises.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import re
import subprocess
import sys
import tempfile
import threading
import types
from pathlib import Path

import numpy as np

VERSION = "3"  # part of the cache key: bump when the header or launchers change
__version__ = "simulated (tests/cudasim.py)"
CACHE = Path(os.environ.get("PSPH_CUDA_SIM_CACHE",
                            Path(tempfile.gettempdir()) / f"psph_cudasim_{os.getuid()}"))

HEADER = r"""
// ---- psph cudasim: CUDA built-ins for g++ ----
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <type_traits>
struct dim3 { unsigned x, y, z; };
static thread_local dim3 threadIdx, blockIdx, blockDim, gridDim;
static int __sim_error = 0;  // 1: __syncthreads reached
#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __shared__ static thread_local
#define __launch_bounds__(...)
#define __align__(n)   // numpy's buffers are 16-byte aligned, CUDA's 256: no claim
#define __restrict__ __restrict
struct int2 { int x, y; };
inline int2 make_int2(int x, int y) { int2 r = {x, y}; return r; }
inline double __longlong_as_double(long long v) { double d; memcpy(&d, &v, 8); return d; }
inline long long __double_as_longlong(double v) { long long i; memcpy(&i, &v, 8); return i; }
inline void __syncthreads() { __sim_error = 1; }
inline bool __any_sync(unsigned, bool p) { return p; }   // a warp of one lane
inline bool __all_sync(unsigned, bool p) { return p; }
static const int warpSize = 1;  // (code correct for any warp size runs as on a device)
template <typename T> inline T __shfl_xor_sync(unsigned, T v, int) { return v; }
// IEEE operations that --fmad=true must not contract (volatile: nor may g++)
inline double __dadd_rn(double a, double b) { volatile double r = a + b; return r; }
inline double __dsub_rn(double a, double b) { volatile double r = a - b; return r; }
inline double __dmul_rn(double a, double b) { volatile double r = a * b; return r; }
inline int min(int a, int b) { return a < b ? a : b; }
inline int max(int a, int b) { return a > b ? a : b; }
inline long long min(long long a, long long b) { return a < b ? a : b; }
inline long long max(long long a, long long b) { return a > b ? a : b; }
inline unsigned min(unsigned a, unsigned b) { return a < b ? a : b; }
inline unsigned max(unsigned a, unsigned b) { return a > b ? a : b; }
inline float min(float a, float b) { return fminf(a, b); }
inline float max(float a, float b) { return fmaxf(a, b); }
inline double min(double a, double b) { return fmin(a, b); }
inline double max(double a, double b) { return fmax(a, b); }
inline float rsqrtf(float a) { return 1.0f / sqrtf(a); }
inline double rsqrt(double a) { return 1.0 / sqrt(a); }
template <typename T> struct __sim_scalar { typedef T type; };
template <> struct __sim_scalar<int2> { typedef int type; };
// ---- end of the header; the module's source follows ----
"""

_LB = r"(?:__launch_bounds__\s*\([^)]*\)\s*)?"
_KERNEL = re.compile(r'extern\s+"C"\s+__global__\s+' + _LB + r'void\s+' + _LB
                     + r'(\w+)\s*\(([^)]*)\)', re.S)


def _strip_comments(src: str) -> str:
    src = re.sub(r"/\*.*?\*/", " ", src, flags=re.S)
    return re.sub(r"//[^\n]*", "", src)


def _params(text: str):
    """[(type, name)] of a parameter list (no default values, no function pointers)."""
    out = []
    for p in (q.strip() for q in text.split(",")):
        if not p:
            continue
        m = re.match(r"(.*?)(\w+)\s*$", p, re.S)
        ctype = " ".join(m.group(1).replace("__restrict__", "").split())
        out.append((ctype, m.group(2)))
    return out


_FUNDAMENTAL = {"double", "float", "int", "long", "long long", "i64", "unsigned", "unsigned int",
                "char", "signed char", "unsigned char", "short", "bool", "int2", "void",
                "real", "preal", "uint8_t", "int8_t", "int32_t", "int64_t", "uint32_t"}


def _records(kernels) -> str:
    """__sim_scalar specialisations for the struct pointees of kernel parameters (their
    member x gives the element type)."""
    names = set()
    for params in kernels.values():
        for t, _ in params:
            if "*" in t:
                base = " ".join(t.replace("*", " ").replace("const", " ").split())
                if base not in _FUNDAMENTAL:
                    names.add(base)
    return "".join(f"template <> struct __sim_scalar<{b}> "
                   f"{{ typedef std::remove_cv_t<decltype((({b}*)0)->x)> type; }};\n"
                   for b in sorted(names))


def _launcher(name, params):
    casts = ", ".join(f"*({t}*)args[{i}]" for i, (t, _) in enumerate(params))
    sig = []
    for t, _ in params:
        base = f"std::remove_cv_t<std::remove_pointer_t<{t}>>"
        scal = f"__sim_scalar<{base}>::type"
        sig.append(f"(int)std::is_pointer<{t}>::value, "
                   f"(int)std::is_floating_point<{scal}>::value, (int)sizeof({scal}), "
                   f"(int)sizeof({base})")
    sig_txt = ", ".join(sig) if sig else "0"
    return f"""
extern "C" const int __sim_nparams_{name} = {len(params)};
extern "C" const int __sim_sig_{name}[] = {{{sig_txt}}};
extern "C" int __sim_launch_{name}(unsigned gx, unsigned gy, unsigned gz,
                                   unsigned bx, unsigned by, unsigned bz, void** args)
{{
    const long long nblocks = (long long)gx * gy * gz;
    #pragma omp parallel for schedule(dynamic, 4)
    for (long long b = 0; b < nblocks; ++b) {{
        gridDim = dim3{{gx, gy, gz}};
        blockDim = dim3{{bx, by, bz}};
        blockIdx = dim3{{(unsigned)(b % gx), (unsigned)((b / gx) % gy), (unsigned)(b / ((long long)gx * gy))}};
        for (unsigned tz = 0; tz < bz; ++tz)
            for (unsigned ty = 0; ty < by; ++ty)
                for (unsigned tx = 0; tx < bx; ++tx) {{
                    threadIdx = dim3{{tx, ty, tz}};
                    {name}({casts});
                }}
    }}
    return __sim_error;
}}
"""


_has_fma = None


def _cpu_has_fma() -> bool:
    global _has_fma
    if _has_fma is None:
        try:
            _has_fma = " fma " in f" {Path('/proc/cpuinfo').read_text()} ".replace("\n", " ")
        except OSError:
            _has_fma = False
    return _has_fma


_lock = threading.Lock()
_REAL = None  # the real CuPy, where installed


def _build(code: str, options) -> tuple:
    """(path of the shared library, {kernel: [(ctype, name)]})."""
    # the kernels that survive the preprocessor (#if ADAPTIVE ... drop some)
    pre = subprocess.run(["g++", "-std=c++17", "-E", "-P", "-w", "-x", "c++", "-"], input=code,
                         capture_output=True, text=True)
    if pre.returncode != 0:
        raise RuntimeError(f"cudasim: the preprocessor failed:\n{pre.stderr[-4000:]}")
    plain = _strip_comments(pre.stdout)
    kernels = {m.group(1): _params(m.group(2)) for m in _KERNEL.finditer(plain)}
    fmad = not any(str(o).replace(" ", "") == "--fmad=false" for o in options)
    flags = ["-O2", "-std=c++17", "-fPIC", "-shared", "-fopenmp", "-w"]
    flags += os.environ.get("PSPH_CUDA_SIM_FLAGS", "").split()  # e.g. "-O0 -g" to debug
    flags += ["-mfma", "-ffp-contract=fast"] if fmad and _cpu_has_fma() else ["-ffp-contract=off"]
    src = (HEADER + code + "\n" + _records(kernels)
           + "".join(_launcher(k, p) for k, p in kernels.items()))
    key = hashlib.sha256((VERSION + src + " ".join(flags)).encode()).hexdigest()[:24]
    lib = CACHE / f"{key}.so"
    with _lock:
        if not lib.exists():
            CACHE.mkdir(parents=True, exist_ok=True)
            cu = CACHE / f"{key}.{os.getpid()}.cpp"
            cu.write_text(src)
            tmp = CACHE / f"{key}.{os.getpid()}.so"
            res = subprocess.run(["g++", *flags, "-o", str(tmp), str(cu)],
                                 capture_output=True, text=True)
            if res.returncode != 0:
                raise RuntimeError(f"cudasim: g++ failed on a module ({cu}):\n{res.stderr[-4000:]}")
            os.replace(tmp, lib)
            cu.unlink()
    return lib, kernels


# -- arrays ---------------------------------------------------------------------------
class ndarray(np.ndarray):
    """A 'device' array: a numpy array with CuPy's ``get()``. As in CuPy, a reduction
    or an element index gives a 0-d device array, not a host scalar, so every value the
    host reads passes through :data:`HOST_READS` (``get``, ``float()``, ``int()``,
    ``bool()``, ``item``, ``tolist``): what a real device makes a synchronisation."""

    def __array_finalize__(self, obj):
        if self.base is None:  # a new buffer (not a view): device memory
            _track(self)

    def __array_wrap__(self, arr, context=None, return_scalar=False):
        return np.ndarray.__array_wrap__(self, arr, context, False)

    def __array_ufunc__(self, ufunc, method, *inputs, **kw):
        # as CuPy: a host array (ndim > 0) with a device array is an error; results are
        # device arrays, 0-d for reductions
        outs = kw.get("out", ())
        _refuse_host(ufunc.__name__, inputs + tuple(outs))
        args = [np.asarray(a) if isinstance(a, ndarray) else a for a in inputs]
        if outs:
            kw["out"] = tuple(np.asarray(o) if isinstance(o, ndarray) else o for o in outs)
        res = getattr(ufunc, method)(*args, **kw)
        if outs:
            return outs[0] if len(outs) == 1 else outs
        return _dev(res)

    def __getitem__(self, key):
        if _has_mask(key):  # a boolean-mask index: its size is read back (CuPy syncs)
            _host_read("mask index")
        out = np.ndarray.__getitem__(self, key)
        return out if isinstance(out, np.ndarray) else np.asarray(out).view(ndarray)

    def _read(self, name):
        _host_read(name)

    def __float__(self):
        self._read("float")
        return float(np.asarray(self).item())

    def __int__(self):
        self._read("int")
        return int(np.asarray(self).item())

    def __index__(self):
        self._read("index")
        return int(np.asarray(self).item())

    def __bool__(self):
        self._read("bool")
        return bool(np.asarray(self).item())

    def item(self, *a):
        self._read("item")
        return np.asarray(self).item(*a)

    def tolist(self):
        self._read("tolist")
        return np.asarray(self).tolist()

    def get(self, stream=None, out=None):
        self._read("get")
        a = np.array(self, copy=True).view(np.ndarray)
        if out is not None:
            out[...] = a
            return out
        return a


ndarray.__module__ = "cupy._simulated"
#: None, or a list that every host read of a device value appends (what, where) to
HOST_READS = None
#: functions whose result's size depends on the data: the host reads it (CuPy syncs)
_SIZED = {"flatnonzero", "nonzero", "argwhere", "unique", "extract", "compress"}


def _has_mask(key) -> bool:
    keys = key if isinstance(key, tuple) else (key,)
    return any(isinstance(k, np.ndarray) and k.dtype == np.bool_ for k in keys)


def _host_read(name):
    if HOST_READS is None:
        return
    import traceback
    site = "?"
    for fr in reversed(traceback.extract_stack()[:-2]):
        if "cudasim" not in fr.filename and "/numpy/" not in fr.filename and not fr.filename.endswith("particles.py"):
            site = f"{Path(fr.filename).name}:{fr.lineno} {(fr.line or '').strip()[:80]}"
            break
    HOST_READS.append((name, site))


#: bytes of the live simulated device arrays now and at most (reset_peak() sets the
#: peak to now): the device memory a run would hold, without CuPy's pool rounding
MEMORY = {"live": 0, "peak": 0}


def _free(nbytes):
    MEMORY["live"] -= nbytes


def _track(arr):
    import weakref
    n = int(arr.nbytes)
    MEMORY["live"] += n
    MEMORY["peak"] = max(MEMORY["peak"], MEMORY["live"])
    weakref.finalize(arr, _free, n)


def reset_peak():
    MEMORY["peak"] = MEMORY["live"]


def _refuse_host(what, args):
    """CuPy refuses host numpy arrays (ndim > 0) where device arrays are expected."""
    for a in args:
        if isinstance(a, (list, tuple)):
            _refuse_host(what, a)
        elif isinstance(a, np.ndarray) and not isinstance(a, ndarray) and a.ndim > 0:
            raise TypeError(f"cudasim: {what} got a host numpy array where CuPy needs a "
                            "device array (cupy.asarray it first)")


def _dev(x):
    if isinstance(x, np.generic):  # CuPy gives 0-d device arrays, not host scalars
        return np.asarray(x).view(ndarray)
    if isinstance(x, np.ndarray) and not isinstance(x, ndarray):
        if x.base is None:
            _track(x)  # a host buffer that becomes a device array
        return x.view(ndarray)
    if isinstance(x, tuple):
        return tuple(_dev(v) for v in x)
    if isinstance(x, list):
        return [_dev(v) for v in x]
    return x


def _wrap(fn):
    sized = getattr(fn, "__name__", "") in _SIZED

    def wrapped(*args, **kw):
        _refuse_host(f"cupy.{fn.__name__}", args)
        if sized:
            _host_read(fn.__name__)
        return _dev(fn(*args, **kw))
    wrapped.__name__ = getattr(fn, "__name__", "f")
    return wrapped


def asnumpy(a, stream=None):
    return np.array(a, copy=True).view(np.ndarray) if isinstance(a, np.ndarray) else np.asarray(a)


def asarray(a, dtype=None, order=None):
    """As CuPy's: a device array is kept (unless dtype or order need a copy), host data
    is copied (never a view of host memory: the host copy must not alias)."""
    if isinstance(a, ndarray):
        return _dev(np.asarray(a, dtype=dtype, order=order))
    return _dev(np.array(a, dtype=dtype, order=order or "K", copy=True))


def array(a, dtype=None, copy=True, order="K", ndmin=0):
    out = np.array(a, dtype=dtype, copy=copy or not isinstance(a, ndarray), order=order,
                   ndmin=ndmin)
    return out if isinstance(out, ndarray) else _dev(out)


def ascontiguousarray(a, dtype=None):
    if isinstance(a, ndarray):
        return _dev(np.ascontiguousarray(a, dtype=dtype))
    return _dev(np.array(a, dtype=dtype, order="C", copy=True))


def argsort(a, axis=-1, kind=None):
    return _dev(np.argsort(np.asarray(a), axis=axis, kind="stable"))


# -- kernels ----------------------------------------------------------------------------
_CT = {np.dtype(np.float64): ctypes.c_double, np.dtype(np.float32): ctypes.c_float,
       np.dtype(np.int64): ctypes.c_int64, np.dtype(np.int32): ctypes.c_int32,
       np.dtype(np.int16): ctypes.c_int16, np.dtype(np.int8): ctypes.c_int8,
       np.dtype(np.uint64): ctypes.c_uint64, np.dtype(np.uint32): ctypes.c_uint32,
       np.dtype(np.uint16): ctypes.c_uint16, np.dtype(np.uint8): ctypes.c_uint8,
       np.dtype(np.bool_): ctypes.c_bool}


def _host_bbox_partial(grid, block, args):
    """bbox_partial(n, x, out): block 0 holds the whole box, the others +-inf (the
    host's reduction over blocks gives the same box)."""
    n, x, out = int(args[0]), args[1], args[2]
    out[...] = np.inf
    out[:, 1] = -np.inf
    if n:
        # fmin, fmax as the kernel: NaN ignored
        out[0, 0] = np.fmin.reduce(np.asarray(x[:n]), axis=0, initial=np.inf)
        out[0, 1] = np.fmax.reduce(np.asarray(x[:n]), axis=0, initial=-np.inf)


#: kernels with __syncthreads, run on the host instead (name -> f(grid, block, args))
STANDINS = {"bbox_partial": _host_bbox_partial}


class RawKernel:
    def __init__(self, lib, name, params):
        self.name, self.params = name, params
        self._lib = lib
        self._fn = getattr(lib, f"__sim_launch_{name}")
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.c_uint] * 6 + [ctypes.c_void_p]
        npar = len(params)
        sig = (ctypes.c_int * max(4 * npar, 1)).in_dll(lib, f"__sim_sig_{name}")
        self.sig = [tuple(sig[4 * i:4 * i + 4]) for i in range(npar)]

    def _arg(self, i, a):
        ctype, pname = self.params[i]
        is_ptr, is_float, size, rec = self.sig[i]
        where = f"{self.name}: argument {i} ({ctype} {pname})"
        if is_ptr:
            if not isinstance(a, ndarray):
                raise TypeError(f"{where}: got {type(a).__name__}, needs a device array")
            if not a.flags.c_contiguous:
                raise ValueError(f"{where}: the array is not C-contiguous")
            if a.dtype.itemsize != size or (a.dtype.kind == "f") != bool(is_float):
                raise TypeError(f"{where}: array of {a.dtype}, the pointer is to "
                                f"{'float' if is_float else 'int'}{8 * size}")
            per = rec // size  # elements per record (Vec4: 4, int2: 2)
            if a.size % per:
                raise ValueError(f"{where}: {a.size} elements, not whole records of {per}")
            return ctypes.c_void_p(a.ctypes.data)
        if isinstance(a, ndarray) or isinstance(a, np.ndarray):
            raise TypeError(f"{where}: got an array for a scalar parameter")
        if isinstance(a, bool):
            dt = np.dtype(np.bool_)
        elif isinstance(a, int):
            dt = np.dtype(np.int64)   # CuPy passes a Python int as a 64-bit integer
        elif isinstance(a, float):
            dt = np.dtype(np.float64)
        elif isinstance(a, np.generic):
            dt = a.dtype
        else:
            raise TypeError(f"{where}: unsupported argument type {type(a).__name__}")
        if dt.itemsize != size or (dt.kind == "f") != bool(is_float):
            raise TypeError(f"{where}: {dt} passed, the parameter is "
                            f"{'float' if is_float else 'int'}{8 * size}")
        return _CT[dt](a)

    def __call__(self, grid, block, args, shared_mem=0, stream=None):
        if len(args) != len(self.params):
            raise TypeError(f"{self.name}: {len(args)} arguments, the kernel takes "
                            f"{len(self.params)}")
        vals = [self._arg(i, a) for i, a in enumerate(args)]
        ptrs = (ctypes.c_void_p * max(len(vals), 1))(
            *[ctypes.cast(ctypes.pointer(v), ctypes.c_void_p) for v in vals])
        g = tuple(int(v) for v in (grid if isinstance(grid, tuple) else (grid,))) + (1, 1)
        b = tuple(int(v) for v in (block if isinstance(block, tuple) else (block,))) + (1, 1)
        if self.name in STANDINS:
            STANDINS[self.name](g, b, [np.asarray(a) if isinstance(a, ndarray) else a
                                       for a in args])
            return
        if b[0] * b[1] * b[2] > 1024:
            raise ValueError(f"{self.name}: {b[:3]} threads per block (CUDA allows 1024)")
        if self._fn(*g[:3], *b[:3], ptrs) != 0:
            raise RuntimeError(f"{self.name} uses __syncthreads: not simulated (add a stand-in)")


class RawModule:
    def __init__(self, code=None, options=(), path=None, name_expressions=None, **kw):
        if code is None:
            raise ValueError("cudasim.RawModule needs code=")
        path, self.kernels = _build(code, tuple(options))
        self._lib = ctypes.CDLL(str(path))
        self._fns = {}

    def get_function(self, name):
        if name not in self.kernels:
            raise AttributeError(f"no extern \"C\" __global__ function {name!r} in the module")
        if name not in self._fns:
            self._fns[name] = RawKernel(self._lib, name, self.kernels[name])
        return self._fns[name]


_CTYPE = {"float64": "double", "float32": "float", "int64": "long long", "int32": "int",
          "uint8": "unsigned char", "int8": "signed char", "bool": "bool"}


class ElementwiseKernel:
    """cupy.ElementwiseKernel for arrays of one size and scalars (no broadcasting of
    arrays of other shapes): ``operation`` runs once per element ``i``, each array
    parameter bound to its element i."""

    def __init__(self, in_params, out_params, operation, name="kernel", **kw):
        def parse(text):
            return [tuple(p.split()) for p in text.split(",") if p.strip()]
        self.ins, self.outs = parse(in_params), parse(out_params)
        self.operation, self.name = operation, name
        self._mods = {}

    def __call__(self, *args, **kw):
        params = self.ins + self.outs
        if len(args) != len(params):
            raise TypeError(f"{self.name}: {len(args)} arguments, takes {len(params)}")
        is_arr = tuple(isinstance(a, np.ndarray) for a in args)
        sizes = {a.size for a, arr in zip(args, is_arr) if arr}
        if len(sizes) != 1:
            raise ValueError(f"{self.name}: arrays of sizes {sorted(sizes)} (the simulation "
                             "takes one size)")
        n = sizes.pop()
        if is_arr not in self._mods:
            decl, bind = [], []
            for k, ((ty, nm), arr) in enumerate(zip(params, is_arr)):
                ct = _CTYPE[ty]
                out = k >= len(self.ins)
                if arr:
                    decl.append(f"{'' if out else 'const '}{ct}* {nm}_p")
                    bind.append(f"{'' if out else 'const '}{ct}& {nm} = {nm}_p[i];")
                else:
                    decl.append(f"{ct} {nm}")
            src = (f'extern "C" __global__ void {self.name}(long long n, {", ".join(decl)})\n'
                   "{\n    const long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x;\n"
                   "    if (i >= n) return;\n    " + "\n    ".join(bind)
                   + f"\n    {self.operation};\n}}\n")
            self._mods[is_arr] = RawModule(code=src).get_function(self.name)
        conv = [a if arr else np.dtype(ty).type(a) for a, arr, (ty, _) in zip(args, is_arr, params)]
        self._mods[is_arr](((n + 127) // 128,), (128,), (np.int64(n), *conv))


class _Pool:
    """The memory pool's interface: used_bytes the live simulated device bytes,
    total_bytes their peak (a pool keeps freed blocks), free_all_blocks resets it."""

    def total_bytes(self):
        return MEMORY["peak"]

    def used_bytes(self):
        return MEMORY["live"]

    def free_all_blocks(self):
        reset_peak()


_POOL = _Pool()


def get_default_memory_pool():
    return _POOL


# -- cupy.cuda ------------------------------------------------------------------------
class _Device:
    compute_capability = "90"
    # (cupy.cuda.Device.attributes; a warp of one lane, see the module doc)
    attributes = {"WarpSize": 1, "MultiProcessorCount": 4}

    def __init__(self, i=0):
        self.id = int(i)

    def use(self):
        return None

    def synchronize(self):
        return None

    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def _mem_info():
    total = 16 * 2 ** 30
    return total, total


class _Event:
    """A CUDA event: the host time of its record() (the simulation's stream is the host)."""

    def __init__(self, *a, **k):
        self.t = None

    def record(self, stream=None):
        import time
        self.t = time.perf_counter()

    def synchronize(self):
        return None


def _elapsed_ms(start, end):
    return 1e3 * (end.t - start.t)


def _props(i=0):
    return {"name": b"simulated GPU (tests/cudasim.py)", "multiProcessorCount": os.cpu_count(),
            "totalGlobalMem": _mem_info()[1], "major": 9, "minor": 0}


_runtime = types.SimpleNamespace(getDeviceCount=lambda: 1, memGetInfo=_mem_info,
                                 deviceSynchronize=lambda: None, getDeviceProperties=_props)
_memory = types.SimpleNamespace(OutOfMemoryError=type("OutOfMemoryError", (MemoryError,), {}))
cuda = types.SimpleNamespace(is_available=lambda: True, Device=_Device, runtime=_runtime,
                             memory=_memory,
                             get_device_id=lambda: 0, Event=_Event,
                             get_elapsed_time=_elapsed_ms)



def __getattr__(name):
    """cupy.<name>: numpy's, with array results as simulated device arrays (private
    names: the real CuPy's, for its nvrtc module)."""
    if name.startswith("_"):
        sub = sys.modules.get(f"cupy.{name}")
        if sub is not None:
            return sub
        if _REAL is not None and hasattr(_REAL, name):
            return getattr(_REAL, name)
        raise AttributeError(name)
    obj = getattr(np, name)
    if isinstance(obj, type) or not callable(obj):
        return obj
    if isinstance(obj, np.ufunc):
        return obj  # ufuncs keep the subclass of their inputs
    return _wrap(obj)


def install():
    """Make ``import cupy`` return this module (a real CuPy's ``cupy.cuda.nvrtc``, where
    installed, stays importable for the NVRTC compile tests)."""
    me = sys.modules[__name__]
    if sys.modules.get("cupy") is me:
        return me
    global _REAL
    try:  # keep the real cupy.cuda submodules (nvrtc) importable
        import cupy as real
        import cupy.cuda.nvrtc as nvrtc
        cuda.nvrtc = nvrtc
        _REAL = real
    except Exception:
        pass
    sys.modules["cupy"] = me
    return me

