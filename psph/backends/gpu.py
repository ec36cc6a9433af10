"""GPU backend (CuPy RawModule, CUDA C): neighbour grid, density, EOS, rhs.

The CUDA sources live beside their numba twins: ``psph/backends/grid.cu`` (the grid of
:mod:`psph.backends.cpu`), ``psph/schemes/common.cuh`` (kernel_w, kernel_f,
viscosity_pi, conductivity_theta of :mod:`psph.schemes.common`),
``psph/schemes/density.cu`` (density, eos, neighbour count), ``psph/schemes/kd.cu`` and
``psph/schemes/df.cu`` (the right-hand sides of :mod:`psph.schemes.kd` / ``df``). They
are specialised at compile time by a source prefix (:func:`build_sources`): dimension,
the kernel's exponent and polynomial coefficients (from :meth:`Kernel.packed`, the one
source of truth), scheme, AV and AC on/off, float type. Runtime parameters (H, alpha,
beta, eps, alpha_tc, eps_df, s_floor, gamma) are kernel arguments.

Neighbour grid: cells of size H / NSUB over the bounding box of all particles (NSUB =
1 is the CPU's grid; the default 2 examines about 290 candidates per neighbour sum
instead of 520 in 3D); keys ``ix + nx (iy + ny iz)`` (int32 when the box has fewer than
2^31 cells, else int64); particles sorted by key (``cupy.argsort``, stable: with NSUB =
1 the order, and so the order of every sum, is the numba backend's); a table of
OCCUPIED cells only (sorted unique keys, first sorted index) and, per occupied cell,
the sorted-index ranges of its (2 NSUB + 1)^(d-1) rows of neighbour cells, found by
binary search in the unique keys. Memory is O(N), whatever the bounding box: a ball in
vacuum or a particle far astray costs nothing. The pair kernels run one thread per
SORTED particle, so the lanes of a warp read neighbouring cells (coherent, cached
loads), and write their results to the particle's own ParticleSet index.

Adaptive H: the grid's cells follow the search radius (h_grow x the largest H_a), so
a particle of small H_a has many more candidates than neighbours. The closure's first
pass therefore writes each particle's neighbour list (every candidate with r <
max(top_a, top_b), top = the closure's bracket top min(h_grow H_a, width), which bounds
the H_a it can reach) and its later passes and the rhs walk the list: the same pairs in
the same order (common.cuh), so the same sums as the grid walk.

Arrays: every method accepts a ParticleSet whose arrays are numpy (copied to the
device, computed, results copied back into the numpy arrays: the tests against the CPU
do this) or cupy (everything stays on the device; no host copy but a few scalars per
step: the bounding box and the number of occupied cells, or, on the driver's device
path, none of its own: see :meth:`GPUBackend.neighbours`). The ParticleSet's arrays are
always float64; ``dtype="float32"`` makes the sorted copies and the pair arithmetic
float32 (positions stored relative to the box corner), the results are float64 arrays.
``dtype="mixed"``: sorted copies, sums over pairs and everything per particle in
float64, the pair arithmetic in float32 (r_ab, v_ab, p_a - p_b and e_a - e_b formed in
float64 and rounded: the geometry relative to particle a), so the neighbour sets are
those of float64 up to pairs within one float32 rounding of the support radius, whose
kernel values are ~0.

Agreement with the numba backend (tests/test_gpu.py): float64 to rounding: the CUDA
compiler contracts a * b + c to fused multiply-adds, numba does not, and NSUB = 2 sums
in another order; with ``nsub=1, fmad=False`` every operation is the numba loop's.
float32 within the tolerances stated there. Speed: tools/bench_gpu.py and
tools/NOTES.md ("GPU backend").
"""
from __future__ import annotations

import contextlib

import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..particles import array_module
from .cpu import MAX_CELLS_PER_AXIS

_BACKENDS_DIR = Path(__file__).resolve().parent
_SCHEMES_DIR = _BACKENDS_DIR.parent / "schemes"
SOURCE_FILES = {
    "grid": _BACKENDS_DIR / "grid.cu",
    "density": _SCHEMES_DIR / "density.cu",
    "KD": _SCHEMES_DIR / "kd.cu",
    "DF": _SCHEMES_DIR / "df.cu",
    "step": _BACKENDS_DIR / "step.cu",
}
COMMON_HEADER = _SCHEMES_DIR / "common.cuh"
#: dtype -> (real: sorted copies and sums, preal: pair arithmetic)
DTYPES = {"float64": ("double", "double"), "float32": ("float", "float"),
          "mixed": ("double", "float")}
BLOCK = 128  # threads per block of every kernel
#: step.cu's slots before the box terms (tail_partial, tail_combine)
TAIL_SLOTS = ("bad_state", "bad_rhs", "n_fb", "n_fluid", "t_c", "t_f", "vsig", "amax2",
              "t_e", "h_max", "kept_bad", "n_wider", "n_stuck", "iters", "n_guard")


class NVRTCCompileError(RuntimeError):
    """A CUDA source failed to compile; the message holds the NVRTC log."""


# -- sources ---------------------------------------------------------------------------
def _read(path: Path) -> str:
    return path.read_text()


def _inline_common(text: str) -> str:
    """Replace ``#include "common.cuh"`` by the header's text: the compiled string is
    self-contained, so CuPy's cache (keyed by source text) sees header changes."""
    header = _read(COMMON_HEADER).replace("#pragma once", "")
    return text.replace('#include "common.cuh"', header)


def _c_list(coefs) -> str:
    # repr(float) round-trips exactly; PR() casts to the pair arithmetic's type at
    # compile time (the kernel polynomials are evaluated in it)
    return "{" + ", ".join(f"PR({float(c)!r})" for c in coefs) + "}"


def _prefix(dim, nsub=2, dtype=None, kernel=None, av=None, ac=None, compact=False,
            cap=32, av_kernel="same", df_norm="S", adaptive=False, av_switch=False) -> str:
    """The #define lines of one module: the grid needs DIM and NSUB only, density adds
    the float type and kernel, the rhs adds the AV and AC switches."""
    if dim not in (1, 2, 3):
        raise ValueError(f"dim={dim!r}; allowed: 1, 2, 3")
    if int(nsub) != nsub or nsub < 1:
        raise ValueError(f"nsub={nsub!r}; allowed: integers >= 1")
    lines = [
        "// generated by psph.backends.gpu.build_sources",
        f"#define DIM {dim}",
        f"#define NSUB {int(nsub)}",
        f"#define NROWS {(2 * int(nsub) + 1) ** (dim - 1)}",
    ]
    if dtype is not None:
        if dtype not in DTYPES:
            raise ValueError(f"dtype={dtype!r}; allowed: {', '.join(DTYPES)}")
        lines += [f"typedef {DTYPES[dtype][0]} real;",
                  f"typedef {DTYPES[dtype][1]} preal;",
                  f"#define MIXED {1 if dtype == 'mixed' else 0}",
                  f"#define SHIFT_X {1 if dtype == 'float32' else 0}",
                  f"#define BLOCK {BLOCK}",
                  f"#define NB_COMPACT {1 if compact else 0}",
                  f"#define NB_CAP {int(cap)}"]
    if kernel is not None:
        n, _sigma, qc, gc = kernel.packed()
        lines += [
            f"// kernel {kernel.name}, d = {kernel.dim}: (1 - q)^n Q(q), (1 - q)^(n-1) G(q)",
            f"#define KERNEL_N {int(n)}",
            f"#define KERNEL_NQ {len(qc)}",
            f"#define KERNEL_QC {_c_list(qc)}",
            f"#define KERNEL_NG {len(gc)}",
            f"#define KERNEL_GC {_c_list(gc)}",
            f"#define KERNEL_Q0 {float(qc[0])!r}",
            f"#define ADAPTIVE {1 if adaptive else 0}",
            f"#define AV_SWITCH {1 if av_switch else 0}",
            f"#define HIGH_ORDER {0 if kernel.name.endswith('O2') else 1}",
        ]
        if adaptive or av_switch:  # the closure's / the switch's base kernel CkO2
            from ..kernels import get_kernel
            _, _, qcb, gcb = get_kernel(kernel.name[:3] + "2", kernel.dim).packed()
            lines += [f"#define KERNEL_NQB {len(qcb)}", f"#define KERNEL_QCB {_c_list(qcb)}",
                      f"#define KERNEL_Q0B {float(qcb[0])!r}",
                      f"#define KERNEL_NGB {len(gcb)}", f"#define KERNEL_GCB {_c_list(gcb)}"]
    if av is not None:
        own_av, gc_av = av_gradient(kernel, av_kernel)
        if df_norm not in ("S", "moment"):
            raise ValueError(f"df_norm={df_norm!r}; allowed: S, moment")
        lines += [f"#define USE_AV {1 if av else 0}", f"#define USE_AC {1 if ac else 0}",
                  f"#define OWN_AV {1 if own_av else 0}",
                  f"#define KERNEL_NGA {len(gc_av)}",
                  f"#define KERNEL_GCA {_c_list(gc_av)}",
                  f"#define DF_MOMENT {1 if df_norm == 'moment' else 0}"]
    return "\n".join(lines) + "\n"


def av_gradient(kernel, av_kernel="same"):
    """(own_av, gc_av): the kernel gradient of the AV and AC terms, as the CPU backend
    chooses it: the kernel's own G, or with av_kernel = base (and an O4/O6 kernel) the
    G of the positive base kernel CkO2 (same n and sigma)."""
    from ..kernels import get_kernel

    if av_kernel not in ("same", "base"):
        raise ValueError(f"av_kernel={av_kernel!r}; allowed: same, base")
    own = av_kernel == "base" and not kernel.name.endswith("O2")
    gc = get_kernel(kernel.name[:3] + "2", kernel.dim).packed()[3] if own else kernel.packed()[3]
    return own, gc


def auto_maxrreg(value, adaptive, dtype) -> int:
    """The rhs register cap of config gpu_maxrreg: an integer as given (0: the
    compiler's choice), or ``auto``: 128 for adaptive H in float64 (its rhs needs ~108
    (KD) / ~126 (DF) registers: at 80 it spilled 156 / 520 bytes; 16M sphere on an H100:
    KD rhs 54.7 -> 42.9 ms, DF 77.1 -> 50.4 ms), else 80 (fixed H: 24 warps per SM
    instead of 16 at the compiler's 117, rhs 18 % faster; fixed KD at 128: 40.9 ->
    48.4 ms; mixed needs no more than 80; float32 not measured). tools/NOTES.md."""
    if value in (None, "auto"):
        return 128 if adaptive and dtype == "float64" else 80
    return int(value)


def build_sources(dim, kernel_name, scheme, av, ac, dtype="float64", nsub=2,
                  compact=False, av_kernel="same", df_norm="S", adaptive=False,
                  av_switch=False) -> dict:
    """The specialised CUDA sources ``{"grid", "density", "rhs", "step"}`` (strings) of one
    configuration. Needs neither CuPy nor a device. ``compact``: the neighbour walk
    with per-lane lists (see common.cuh); ``av_kernel``, ``df_norm``: the config keys;
    ``adaptive``: h_mode = adaptive; ``av_switch``: the per-particle AV switch (div v
    and curl v in the density pass, Pi_ab times (s_a + s_b) / 2 in the rhs)."""
    from ..kernels import get_kernel

    if scheme not in ("KD", "DF"):
        raise ValueError(f"scheme={scheme!r}; allowed: KD, DF")
    kernel = get_kernel(kernel_name, dim)
    grid = _prefix(dim, nsub) + _read(SOURCE_FILES["grid"])
    density = (_prefix(dim, nsub, dtype, kernel, compact=compact, adaptive=adaptive,
                       av_switch=av_switch)
               + _inline_common(_read(SOURCE_FILES["density"])))
    rhs = (_prefix(dim, nsub, dtype, kernel, bool(av), bool(ac), compact=compact,
                   av_kernel=av_kernel, df_norm=df_norm, adaptive=adaptive,
                   av_switch=av_switch)
           + _inline_common(_read(SOURCE_FILES[scheme])))
    step = _prefix(dim, nsub) + _read(SOURCE_FILES["step"])
    return {"grid": grid, "density": density, "rhs": rhs, "step": step}


def nvrtc_options(fmad=True) -> tuple:
    """NVRTC options of every module (the architecture is added by CuPy on a device,
    or by :func:`compile_sources`)."""
    return ("--std=c++17", f"--fmad={'true' if fmad else 'false'}")


def nvrtc_version() -> tuple:
    """NVRTC's (major, minor); raises if CuPy or the NVRTC library is missing."""
    from cupy.cuda import nvrtc

    return tuple(nvrtc.getVersion())


def _nvrtc_compile(src: str, name: str, options: tuple) -> str:
    """Compile with NVRTC (no device needed); return the log; raise with it on error."""
    from cupy.cuda import nvrtc

    prog = nvrtc.createProgram(src, name, (), ())
    try:
        try:
            nvrtc.compileProgram(prog, options)
        except nvrtc.NVRTCError as exc:
            log = nvrtc.getProgramLog(prog)
            numbered = "\n".join(f"{i + 1:4d} {line}" for i, line in enumerate(src.splitlines()))
            raise NVRTCCompileError(f"NVRTC failed on {name} ({exc}):\n{log}\n--- source ---\n"
                                    f"{numbered}") from None
        return nvrtc.getProgramLog(prog)
    finally:
        nvrtc.destroyProgram(prog)


@lru_cache(maxsize=None)
def _compile_cached(src, name, options):
    return _nvrtc_compile(src, name, options)


def compile_sources(dim, kernel_name, scheme, av, ac, dtype, arch="sm_90", nsub=2,
                    fmad=True, compact=False, av_kernel="same", df_norm="S",
                    adaptive=False, av_switch=False) -> dict:
    """Build the specialised sources of one configuration and compile each with NVRTC
    for ``arch``, WITHOUT a device (CI proves the sources compile this way). Returns the
    sources as :func:`build_sources` does; raises :class:`NVRTCCompileError` with the
    NVRTC log on error. Identical sources are compiled once per process."""
    srcs = build_sources(dim, kernel_name, scheme, av, ac, dtype, nsub, compact, av_kernel,
                         df_norm, adaptive, av_switch)
    opts = nvrtc_options(fmad) + (f"--gpu-architecture={arch}",)
    for name, src in srcs.items():
        _compile_cached(src, f"{name}.cu", opts)
    return srcs


_MODULES: dict = {}


def _module(src, options):
    """A CuPy RawModule, one per (source, options) in this process (CuPy also keeps the
    compiled binary in its disk cache)."""
    key = (src, options)
    if key not in _MODULES:
        import cupy

        _MODULES[key] = cupy.RawModule(code=src, options=options)
    return _MODULES[key]


# -- the grid --------------------------------------------------------------------------
class GPUGrid:
    """Result of the neighbour stage, on the device: the sort order (``order[t]`` is the
    ParticleSet index of sorted particle t), each sorted particle's occupied-cell number
    ``scell``, the per-cell key ranges ``ranges`` (ncell, NROWS, 2) int32, and the box
    corner ``xmin`` (float32 positions are stored relative to it)."""

    def __init__(self, backend, order, scell, ranges, xmin, n, n_owned, ncell=None,
                 ncell_dev=None, outside=None):
        self.backend = backend
        self.order, self.scell, self.ranges = order, scell, ranges
        self.xmin = xmin
        self.n, self.n_owned = n, n_owned
        self.lists, self.lcount, self.K = None, None, 0  # set by an adaptive density
        # deferred checks (GPUBackend.tail_values): the occupied cells' count as a
        # device scalar where the tables have a capacity instead (ncell None), and the
        # count of particles outside a predicted box (None: the box was read)
        self.ncell, self.ncell_dev, self.outside = ncell, ncell_dev, outside

    @property
    def n_cells(self) -> int:
        """Number of occupied cells (the used rows of the cell tables)."""
        if self.ncell is None:
            self.ncell = int(self.ncell_dev)
        return self.ncell

    def sorted(self, field):
        """``field`` (numpy or cupy) in sorted order, as a cupy array."""
        import cupy

        return cupy.asarray(field)[self.order]

    def counts(self, ps):
        """Per owned particle (cupy int32 arrays, ParticleSet order): neighbours (r < H,
        self excluded) and candidates examined (entries of its key ranges)."""
        return self.backend._counts(ps)

    def mean_neighbours(self, ps, H=None):
        """Mean number of neighbours (r < H, self excluded) of owned particles."""
        nb, _ = self.counts(ps)
        return float(nb.sum(dtype=np.int64)) / max(ps.n_owned, 1)


# -- the backend -----------------------------------------------------------------------
class GPUBackend:
    """CuPy backend. Stage methods read and write a ParticleSet in place, whether its
    arrays are numpy or cupy (see the module doc). Same methods and semantics as
    :class:`psph.backends.cpu.CPUBackend`.

    Options (measured on an H100, tools/NOTES.md "GPU backend"; the defaults are the
    fastest there):
    ``dtype``  "float64" (default; ``cfg.gpu_dtype`` if the config declares it),
               "float32" or "mixed" (see the module doc).
    ``nsub``   cells per H: 2 (default; about 290 candidates per particle instead of 520
               in 3D) or 1 (the numba backend's grid: the same sums in the same order).
    ``compact`` neighbour walk with per-lane lists (see common.cuh); False (default) is
               the direct loop. Both form the same sums.
    ``fmad``   let the compiler fuse a * b + c (default True); False makes every
               operation the numba loop's, so with nsub = 1 results are bit-identical.
    ``maxrreg`` register cap of the rhs kernels (default ``cfg.gpu_maxrreg``, auto: see
               :func:`auto_maxrreg`; 0: the compiler's choice).
    ``lists``  adaptive mode: per-particle neighbour lists written by the closure's
               first pass and walked by its later passes and the rhs (default
               ``cfg.gpu_lists``, True; off with ``compact``). Their capacity
               follows the longest list of the last evaluation (+15 %), within
               ``list_mem`` (default 0.3) of the device memory; a longer list is not
               used (that particle walks the grid's candidates): same sums either way.
    ``split``  adaptive mode: the closure as two launches, its first pass over every
               particle, then its later passes over those still pending, compacted
               (default ``cfg.gpu_split``, True); False: one launch, whose warps wait
               for their slowest lane. The same results either way.
    """

    name = "gpu"

    def __init__(self, kernel, cfg, dtype=None, nsub=None, fmad=True, compact=False,
                 maxrreg=None, lists=None, list_mem=0.3, list_cap=None, split=None):
        import cupy

        self.cp = cupy
        self.xp = cupy  # the driver keeps the particles on the device as cupy arrays
        self.kernel = kernel
        self.cfg = cfg
        self.H = cfg.H
        self.gamma = cfg.gamma
        self.scheme_name = cfg.scheme
        self.dtype = dtype or getattr(cfg, "gpu_dtype", "float64")
        self.nsub = int(nsub or getattr(cfg, "gpu_nsub", 2))
        if self.dtype not in DTYPES:
            raise ValueError(f"gpu_dtype={self.dtype!r}; allowed: {', '.join(DTYPES)}")
        self.real = np.float32 if self.dtype == "float32" else np.float64
        self.dim = kernel.dim
        self.n, self.sigma, self.qc, self.gc = kernel.packed()
        d = kernel.dim
        self.normw = self.sigma / self.H ** d
        self.normf = self.sigma / self.H ** (d + 2)
        self.w0 = kernel.w0(self.H)
        self.nrows = (2 * self.nsub + 1) ** (d - 1)
        self.compact = compact
        self.adaptive = cfg.get("h_mode", "fixed") == "adaptive"
        if self.adaptive:
            from ..config import eta_d, NGB_VOLUME
            self.eta_d = eta_d(cfg, d)
            self.n_ngb = NGB_VOLUME[d] * self.eta_d
        if lists is None:
            lists = cfg.get("gpu_lists", True)
        self.lists = bool(lists) and self.adaptive and not compact
        self.list_mem = float(list_mem)
        self.list_cap = list_cap  # a fixed capacity (tests); None: adaptive
        self.list_k = None        # capacity of the next evaluation's lists
        self.list_max = 0         # longest list of the last evaluation
        self.grow = 0.0
        # the driver's device path sets it: host reads of the longest list and of the
        # grid's checks wait for its one read per evaluation (tail_values, tail_read)
        self.defer_reads = False
        self._list_max_dev = None
        self._warp_sms = self._dummies = None  # (tail_fused: the device's, made once)
        self._ncell_last = None  # (occupied cells, cell size, particles) of the last grid
        # AV switch (av_switch = balsara): div v, |curl v| of the density pass (the
        # backend's arrays), the factor ps.av_s from them in av_switch_factor()
        self.av_switch = cfg.get("av_switch", "none") != "none" and bool(cfg.av)
        self.div = self.curl = None
        # the density guard (config rho_guard; as the CPU backend): its flags of the
        # last density pass (owned particles, device) go to the rhs
        self.rho_guard = (float(cfg.get("rho_guard", 0.0))
                          if self.adaptive and not kernel.name.endswith("O2") else 0.0)
        self.guard = None
        self.timers = None  # the driver's Timers: sub-stages of the closure (closure_*)
        # the closure split into a first pass over all particles and the later passes
        # over the few still pending (gpu_split)
        self.split = bool(cfg.get("gpu_split", True)) if split is None else bool(split)
        srcs = build_sources(d, kernel.name, cfg.scheme, cfg.av, cfg.ac, self.dtype, self.nsub,
                             compact, cfg.get("av_kernel", "same"), cfg.get("df_norm", "S"),
                             self.adaptive, self.av_switch)
        opts = nvrtc_options(fmad)
        if maxrreg is None:
            maxrreg = auto_maxrreg(cfg.get("gpu_maxrreg", "auto"), self.adaptive, self.dtype)
        rhs_opts = opts + ((f"--maxrregcount={int(maxrreg)}",) if maxrreg else ())
        self._mod = {k: _module(src, rhs_opts if k == "rhs" else opts) for k, src in srcs.items()}
        self._fn = {}
        self.grid = None

    # -- helpers -------------------------------------------------------------------
    def _timed(self, name):
        """The driver's timer of sub-stage ``name`` (device time), or nothing."""
        return self.timers(name) if self.timers is not None else contextlib.nullcontext()

    def _f(self, module, name):
        key = (module, name)
        if key not in self._fn:
            self._fn[key] = self._mod[module].get_function(name)
        return self._fn[key]

    def _launch(self, module, name, n, *args):
        if n > 0:
            self._f(module, name)(((n + BLOCK - 1) // BLOCK,), (BLOCK,), args)

    def _dev(self, a, dtype=None):
        """Device view of a ParticleSet array: the array itself if it is cupy and
        contiguous (so kernels write into it), else a device copy."""
        cp = self.cp
        return cp.ascontiguousarray(cp.asarray(a, dtype=dtype))

    def _write_back(self, ps, name, dev, n):
        """Owned part of a device result into the ParticleSet's array (unless the
        kernel wrote into that array itself)."""
        arr = getattr(ps, name)
        if dev is arr:
            return
        arr[:n] = dev[:n].get() if self._on_host(ps) else dev[:n]

    @staticmethod
    def _on_host(ps) -> bool:
        return array_module(ps.x) is np

    def _xmin3(self):
        xm = self.grid.xmin
        return tuple(np.float64(xm[a]) if a < len(xm) else np.float64(0.0) for a in range(3))

    def _r(self, v):
        return self.real(v)

    # -- stages --------------------------------------------------------------------
    def _bbox_partial(self, x):
        """(nb, 2, dim) device array: per block the min and max of x's rows."""
        n, dim = x.shape
        nb = min(1024, (n + 255) // 256)
        part = self.cp.empty((nb, 2, dim))
        self._f("grid", "bbox_partial")((nb,), (256,), (np.int64(n), x, part))
        return part

    def tail_fused(self, ps, diag, *, s_min_rel, courant=None, c_e=False, h_max=False,
                   kick=None, old=None, final=False, box=False, st=None):
        """The driver's device tail in two kernels (step.cu): over the owned particles
        the counts of bad states and rhs, the DF fallback and density guard counts, the
        time step's reductions (``courant``: "adaptive" t_c, t_f; "fixed" the largest vsig and
        |a|^2), t_e (``c_e``), the largest H_a, and with ``kick`` (dt/2, ``old`` = dv, de
        before the evaluation) or ``final`` the kept v, e, their check and (``box``)
        the box terms of x, the kept v and dv; with ``st`` (the adaptive closure's status
        and iters) the counts of status 1 and 2 and the iterations' sum. Returns
        (values, kept): a dict of device
        scalars (views of one array; "box" (3, 2, dim)) named as Simulation._device_tail
        names them, and the kept (v, e) (new arrays with ``kick``, the state's with
        ``final``, else None). The same values as the CuPy forms
        (tests/test_gpu_driver.py::test_fused_tail_equals_array_operations)."""
        cp, n, d = self.cp, ps.n_owned, self.dim
        S, fb = diag.get("S"), diag.get("fallback")
        flags = ((1 if S is not None else 0) | (2 if S is not None and fb is not None else 0)
                 | (4 if courant == "adaptive" else 0) | (8 if courant == "fixed" else 0)
                 | (16 if c_e else 0) | (32 if h_max else 0) | (64 if kick is not None else 0)
                 | (128 if final else 0) | (256 if box and (kick is not None or final) else 0)
                 | (512 if st is not None else 0)
                 | (1024 if diag.get("guard") is not None else 0))
        nslot = len(TAIL_SLOTS) + 6 * d
        dummy_f, dummy_u, dummy_s, dummy_i = self._tail_dummies()
        kept = None
        kv = ke = dummy_f
        if kick is not None:
            kv, ke = cp.empty((n, d)), cp.empty(n)
            kept = (kv, ke)
        elif final:
            kept = (ps.v[:n], ps.e[:n])
        warp, sms = self._tail_device()
        blocks = max(1, min((n + 255) // 256, 8 * sms))
        part = cp.empty(blocks * 256 // warp * nslot)  # a row per warp
        out = cp.empty(nslot)
        f64 = np.float64
        args = (np.int64(n), np.int32(flags), f64(kick if kick is not None else 0.0),
                f64(s_min_rel), ps.rho, ps.p, ps.e, ps.x, ps.v, ps.dv, ps.de, ps.H, ps.kind,
                diag["vsig"] if courant is not None else dummy_f,
                S if S is not None else dummy_f, fb if fb is not None else dummy_u,
                diag["guard"] if diag.get("guard") is not None else dummy_u,
                old[0] if kick is not None else dummy_f,
                old[1] if kick is not None else dummy_f,
                st["status"] if st is not None else dummy_s,
                st["iters"] if st is not None else dummy_i, kv, ke, part)
        self._f("step", "tail_partial")((blocks,), (256,), args)
        self._f("step", "tail_combine")((nslot,), (32,), (np.int64(blocks * 256), part, out))
        vals = {k: out[i] for i, k in enumerate(TAIL_SLOTS)}
        vals["box"] = out[len(TAIL_SLOTS):].reshape(3, 2, d)
        return vals, kept

    def drift(self, ps, dt) -> None:
        """The leapfrog's drift of the owned particles in one kernel (step.cu): x +=
        dt v, and on fluid rows x += dt^2/2 dv, v += dt dv, e += dt de; the same values
        as the driver's array operations."""
        n = ps.n_owned
        if n:
            self._f("step", "drift")(((n + BLOCK - 1) // BLOCK,), (BLOCK,),
                                     (np.int64(n), np.float64(dt), np.float64(0.5 * dt * dt),
                                      ps.kind, ps.x, ps.v, ps.e, ps.dv, ps.de))

    def _tail_device(self):
        """(warp size, multiprocessors) of the device (tail_partial's grid)."""
        if self._warp_sms is None:
            at = self.cp.cuda.Device().attributes
            self._warp_sms = (int(at["WarpSize"]), int(at["MultiProcessorCount"]))
        return self._warp_sms

    def _tail_dummies(self):
        if self._dummies is None:
            cp = self.cp
            self._dummies = (cp.zeros(1), cp.zeros(1, cp.uint8), cp.zeros(1, cp.int8),
                             cp.zeros(1, cp.int32))
        return self._dummies

    def box_terms(self, *arrays):
        """Device array (len(arrays), 2, dim): per axis the min and max of each (n, dim)
        array (+inf / -inf where n = 0), formed without a host read (the driver reads
        them with an evaluation's checks and predicts the next grid's box from them)."""
        cp = self.cp
        out = []
        for a in arrays:
            a = self._dev(a, cp.float64)
            if a.shape[0] == 0:
                out.append(cp.stack([cp.full(a.shape[1], np.inf), cp.full(a.shape[1], -np.inf)]))
                continue
            part = self._bbox_partial(a)
            out.append(cp.stack([part[:, 0].min(axis=0), part[:, 1].max(axis=0)]))
        return cp.stack(out)

    def neighbours(self, ps, h_search=None, grow=0.0, box=None, ncell_cap=None) -> None:
        """Stage 'neighbours': sort all particles by cell (cells of size H / NSUB, or
        h_search / NSUB in adaptive mode, h_search >= every H_a) and build the
        occupied-cell tables and their key ranges (see the module doc). ``grow`` > 0:
        the next closure lets each H_a grow to at most min(grow H_a, h_search) (0: to
        h_search), which bounds its neighbour list.

        Without host reads (the driver's device path): ``box`` = (lo, hi), host arrays
        that contain every position (predicted from the last step), instead of the
        bounding box read back; ``ncell_cap``, a capacity of the cell tables instead of
        the occupied cells' count read back. Whether the box held every particle and
        the capacity every cell is left on the device (tail_values) for the driver's
        one read; where not, it builds the grid again (tail_read). ``ncell_cap="auto"``:
        from the last grid's count (read where there is none)."""
        cp = self.cp
        self.grid = None  # free the old tables first
        self.h_search = self.H if h_search is None else float(h_search)
        self.grow = float(grow or 0.0)
        x = self._dev(ps.x, cp.float64)
        n, dim = x.shape
        n_owned = ps.n_owned
        if n == 0:
            z = cp.zeros(0, cp.int64)
            self.grid = GPUGrid(self, z, cp.zeros(0, cp.int32),
                                cp.zeros((0, self.nrows, 2), cp.int32), np.zeros(dim), 0, 0, 0)
            return
        if n >= 2 ** 31 - 1:
            raise RuntimeError(f"{n} particles on one device: sorted indices are int32, "
                               "at most 2^31 - 2 particles per rank")
        cell = self.h_search / self.nsub
        outside = None
        if box is not None:
            xmin, xmax = (np.asarray(b, np.float64) for b in box)
            if not np.all(np.floor((xmax - xmin) / cell) < MAX_CELLS_PER_AXIS):
                box = None  # (the read box decides whether the particles span too many)
        if box is not None:
            outside = (~((x >= cp.asarray(xmin)) & (x <= cp.asarray(xmax)))).sum(dtype=np.int64)
        else:
            part = self._bbox_partial(x).get()
            xmin, xmax = part[:, 0].min(axis=0), part[:, 1].max(axis=0)
        nc = np.floor((xmax - xmin) / cell).astype(np.int64) + 1
        if np.any(nc > MAX_CELLS_PER_AXIS):
            raise RuntimeError(f"particles span {int(nc.max())} cells of size H/{self.nsub} "
                               f"along an axis (more than {MAX_CELLS_PER_AXIS}); is a "
                               "particle far astray?")
        nc3 = [np.int64(nc[a]) if a < dim else np.int64(1) for a in range(3)]
        xm3 = [np.float64(xmin[a]) if a < dim else np.float64(0.0) for a in range(3)]
        k32 = math.prod(int(c) for c in nc) < 2 ** 31 - 1
        kdt, sfx = (cp.int32, "i32") if k32 else (cp.int64, "i64")
        key = cp.empty(n, kdt)
        self._launch("grid", f"cell_keys_{sfx}", n, np.int64(n), x, *xm3,
                     np.float64(1.0 / cell), *nc3, key)
        order = cp.argsort(key)  # stable: the numba backend's order
        skey = key[order]
        del key
        flag = cp.empty(n, cp.int32)
        self._launch("grid", f"mark_cells_{sfx}", n, np.int64(n), skey, flag)
        scan = cp.cumsum(flag, dtype=cp.int32)
        del flag
        scell = cp.empty(n, cp.int32)
        if ncell_cap == "auto":
            ncell_cap = self._ncell_capacity(cell, n)
        if ncell_cap is None:
            ncell = ncell_dev = ntab = int(scan[-1])
            self._ncell_last = (ncell, cell, n)
            ukey = cp.empty(ntab, kdt)
            cstart = cp.empty(ntab + 1, cp.int32)
            spare = 0
        else:  # unused rows: empty cells; + a spare row (grid.cu, cell_table)
            ncell, ncell_dev = None, scan[-1].copy()  # (a view would keep scan alive)
            ntab = max(1, min(int(ncell_cap), n))
            ukey = cp.full(ntab, np.iinfo(kdt).max, kdt)
            cstart = cp.full(ntab + 1, n, cp.int32)
            spare = 1
        self._launch("grid", f"cell_table_{sfx}", n, np.int64(n), np.int64(ntab), skey, scan,
                     scell, ukey, cstart)
        del skey, scan
        ranges = cp.empty((ntab + spare, self.nrows, 2), cp.int32)
        if spare:
            ranges[ntab] = 0
        self._launch("grid", f"cell_ranges_{sfx}", ntab * self.nrows, np.int64(ntab), ukey,
                     cstart, *nc3, ranges)
        self.grid = GPUGrid(self, order, scell, ranges, xmin, n, n_owned, ncell, ncell_dev,
                            outside)
        self.grid.cell = cell

    def _ncell_capacity(self, cell, n):
        """Cell tables' capacity from the last grid's count (None: none yet, read it):
        scaled to this cell size and particle count, + 10 % + 256, at most n."""
        if self._ncell_last is None:
            return None
        c0, cell0, n0 = self._ncell_last
        grow = max(1.0, (cell0 / cell) ** self.dim) * max(1.0, n / max(n0, 1))
        return min(n, int(math.ceil(1.1 * c0 * grow)) + 256)

    def tail_values(self) -> dict:
        """Device scalars an evaluation's one host read takes along where the backend
        defers its own (``defer_reads``): the occupied cells' count beside a capacity,
        particles outside a predicted box, the longest neighbour list."""
        g, out = self.grid, {}
        if g is None:
            return out
        if g.ncell is None:
            out["ncell"] = g.ncell_dev
        if g.outside is not None:
            out["outside"] = g.outside
        if self._list_max_dev is not None:
            out["list_max"] = self._list_max_dev
        return out

    def tail_read(self, vals) -> tuple:
        """The host values of tail_values. Returns (cells, box): True where the cell
        tables were too small / a particle lay outside the predicted box, so that the
        grid and all that used it are wrong and the evaluation must be redone (with
        the count read, and the box read where it failed)."""
        g = self.grid
        if "list_max" in vals:
            self.list_max = int(vals["list_max"])
            self._list_max_dev = None
        cells = box = False
        if "ncell" in vals:
            ncell = int(vals["ncell"])
            cells = ncell > g.ranges.shape[0] - 1  # (less the spare row)
            self._ncell_last = (ncell, g.cell, g.n)
            if not cells:
                g.ncell = ncell
        if "outside" in vals:
            box = int(vals["outside"]) > 0
        return cells, box

    def _list_capacity(self, n) -> int:
        """Entries per particle of the next neighbour lists (0: none): the longest
        list of the last evaluation + 15 % (first: 2 n_ngb grow^d), a multiple of 32,
        within list_mem of the device memory."""
        if not self.lists or n == 0:
            return 0
        if self.list_cap is not None:
            return int(self.list_cap)
        if self.list_k is None:
            g = max(self.grow, 1.0)
            want = 2.0 * self.n_ngb * g ** self.dim
        else:
            want = 1.15 * self.list_max
        total = self.cp.cuda.runtime.memGetInfo()[1]
        k_mem = int(self.list_mem * total / (4 * n))
        k = 32 * int(math.ceil(max(want, 32.0) / 32.0))
        return min(k, k_mem // 32 * 32)

    def _gather_pos(self, ps):
        g, cp = self.grid, self.cp
        P = cp.empty((g.n, 4), self.real)
        self._launch("density", "gather_pos", g.n, np.int64(g.n), g.order,
                     self._dev(ps.x, cp.float64), self._dev(ps.m, cp.float64),
                     *self._xmin3(), P)
        return P

    def density(self, ps):
        """Stage 'density': rho of owned fluid particles (frozen ones keep theirs); in
        adaptive mode also H_a, zeta_a and the per-particle closure ``status`` and
        ``iters`` (as :meth:`psph.backends.cpu.CPUBackend.density`)."""
        g, cp = self.grid, self.cp
        P = self._gather_pos(ps)
        kind = self._dev(ps.kind, cp.uint8)
        rho = self._dev(ps.rho, cp.float64)
        if self.av_switch:  # velocities for div v and curl v (av_switch_factor)
            V = cp.empty((g.n, 4), self.real)
            self._launch("density", "gather_vel", g.n, np.int64(g.n), g.order,
                         self._dev(ps.v, cp.float64), V)
            self.div, self.curl = cp.empty(g.n_owned), cp.empty(g.n_owned)
            grad = (V, self.div, self.curl)
        else:
            none = cp.zeros((1, 4), self.real)
            grad = (none, cp.zeros(1), cp.zeros(1))
        if not self.adaptive:
            self._launch("density", "density", g.n, np.int64(g.n), np.int64(g.n_owned), g.order,
                         kind, P, g.scell, g.ranges, self._r(self.H), self._r(self.normw), rho,
                         grad[0], self._r(self.normf), *grad[1:])
            self._write_back(ps, "rho", rho, g.n_owned)
            return None
        n, cfg = g.n_owned, self.cfg
        H = self._dev(ps.H, cp.float64)
        zeta = self._dev(ps.zeta, cp.float64)
        status = cp.zeros(n, cp.int8)
        iters = cp.zeros(n, cp.int32)
        K = self._list_capacity(g.n)
        Hs = H[g.order].astype(self.real)  # the sorted H before the closure (list radii)
        lists = cp.empty(K * g.n if K else 1, cp.int32)
        lcount = cp.empty(g.n if K else 1, cp.int32)
        # (the kernel writes every owned flag where the guard is on)
        guard = cp.empty(n, cp.uint8) if self.rho_guard > 0.0 else self._tail_dummies()[1]
        args = (np.int64(g.n), np.int64(n), g.order, kind, P, g.scell, g.ranges,
                self._r(self.sigma), self._r(self.eta_d), self._r(cfg.h_tol),
                np.int32(cfg.h_iter_max), self._r(self.h_search), self._r(self.grow), Hs,
                lists, lcount, np.int32(K), H, rho, zeta, status, iters,
                self._r(self.rho_guard), guard, *grad)
        if self.split and cfg.h_iter_max > 1 and g.n:
            # first pass over all; its pending closures compacted (an inclusive scan, no
            # host read: their count stays on the device); the later passes over those
            st = [cp.empty(g.n, self.real) for _ in range(3)]
            pend = cp.empty(g.n, cp.int32)
            dummy_i = self._tail_dummies()[3]
            with self._timed("closure_first"):
                self._launch("density", "density_adaptive", g.n, *args, np.int32(1), *st,
                             pend, dummy_i, dummy_i)
            with self._timed("closure_rest"):
                scan = cp.cumsum(pend, dtype=cp.int32)
                idx = cp.empty(g.n, cp.int32)
                self._launch("density", "closure_pending", g.n, np.int64(g.n), pend, scan,
                             idx)
                del pend
                self._launch("density", "density_adaptive", g.n, *args, np.int32(2), *st,
                             dummy_i, idx, scan[g.n - 1:])
            del st, scan, idx
        else:
            dummy_r = cp.zeros(1, self.real)
            dummy_i = self._tail_dummies()[3]
            with self._timed("closure_first"):  # (all of it, in one launch)
                self._launch("density", "density_adaptive", g.n, *args, np.int32(0),
                             dummy_r, dummy_r, dummy_r, dummy_i, dummy_i, dummy_i)
        self.guard = guard if self.rho_guard > 0.0 else None
        del Hs
        g.lists, g.lcount, g.K = lists, lcount, K
        if K:
            if self.defer_reads:  # read with the evaluation's checks (tail_values)
                self._list_max_dev = lcount.max() if g.n else cp.zeros((), cp.int32)
            else:
                self.list_max = int(lcount.max()) if g.n else 0
            self.list_k = K
        for name, dev in (("rho", rho), ("H", H), ("zeta", zeta)):
            self._write_back(ps, name, dev, n)
        if self._on_host(ps):
            return {"status": status.get(), "iters": iters.get()}
        return {"status": status, "iters": iters}

    def eos(self, ps) -> None:
        """Stage 'eos': ideal gas p = (gamma - 1) rho e, c = sqrt(gamma p / rho), owned
        fluid particles (float64)."""
        cp = self.cp
        n = ps.n_owned
        kind = self._dev(ps.kind, cp.uint8)
        rho, e = self._dev(ps.rho, cp.float64), self._dev(ps.e, cp.float64)
        p, c = self._dev(ps.p, cp.float64), self._dev(ps.c, cp.float64)
        self._launch("density", "eos", n, np.int64(n), kind, rho, e, np.float64(self.gamma),
                     p, c)
        self._write_back(ps, "p", p, n)
        self._write_back(ps, "c", c, n)

    def av_switch_factor(self, ps) -> None:
        """Stage 'av_switch' (after the EOS): ps.av_s of the owned particles from the
        last density pass's div v and |curl v| (as the CPU backend's, the same
        elementwise operations in CuPy); a no-op without the switch."""
        if not self.av_switch:
            return
        from ..schemes.common import balsara_switch
        from .cpu import balsara_av_s
        balsara_av_s(self.cp, self, ps, balsara_switch)

    def _gather_rhs(self, ps):
        g, cp = self.grid, self.cp
        P = cp.empty((g.n, 4), self.real)
        V = cp.empty((g.n, 4), self.real)
        T = cp.empty((g.n, 4), self.real)
        HZ = cp.empty((g.n if self.adaptive else 1, 4), self.real)  # H, zeta, 1/H, nf
        AS = cp.empty(g.n if self.av_switch else 1, self.real)
        f64 = cp.float64
        none = cp.zeros(1)  # H, zeta, av_s are read only where used (ADAPTIVE, AV_SWITCH)
        Hs = self._dev(ps.H, f64) if self.adaptive else none
        zs = self._dev(ps.zeta, f64) if self.adaptive else none
        ss = self._dev(ps.av_s, f64) if self.av_switch else none
        self._launch("rhs", "gather_rhs", g.n, np.int64(g.n), g.order,
                     self._dev(ps.x, f64), self._dev(ps.v, f64), self._dev(ps.m, f64),
                     self._dev(ps.e, f64), self._dev(ps.rho, f64), self._dev(ps.p, f64),
                     self._dev(ps.c, f64), Hs, zs, ss, *self._xmin3(), self._r(self.sigma),
                     P, V, T, HZ, AS)
        return P, V, T, HZ, AS

    def rhs(self, ps) -> dict:
        """Stage 'rhs': fill the owned rows of ps.dv, ps.de; return per-particle
        diagnostics (vsig, and S for DF) as arrays over the owned particles (numpy or
        cupy, as ps's arrays)."""
        g, cfg, cp, r = self.grid, self.cfg, self.cp, self._r
        n, dim = ps.n_owned, ps.dim
        host = self._on_host(ps)
        if ps.dv.shape[0] < n or ps.de.shape[0] < n:
            raise ValueError(f"ps.dv / ps.de hold {ps.dv.shape[0]} / {ps.de.shape[0]} rows, "
                             f"the owned particles are {n}")
        P, V, T, HZ, AS = self._gather_rhs(ps)
        # the kernels write rows [0, n_owned) only: straight into a contiguous cupy
        # ps.dv / ps.de, else into device buffers copied back below
        if not host and ps.dv.flags.c_contiguous and ps.dv.dtype == cp.float64:
            dv = ps.dv
        else:
            dv = cp.empty((n, dim))
        if not host and ps.de.flags.c_contiguous and ps.de.dtype == cp.float64:
            de = ps.de
        else:
            de = cp.empty(n)
        vsig = cp.empty(n)
        kind = self._dev(ps.kind, cp.uint8)
        head = (np.int64(g.n), np.int64(n), g.order, kind, P, V, T, g.scell, g.ranges)
        av = (r(cfg.alpha), r(cfg.beta), r(cfg.eps), r(cfg.alpha_tc))
        # the walk's radius: H, or the search radius (>= every H_a) in adaptive mode
        Hw = r(self.h_search if self.adaptive else self.H)
        if g.K:
            lists = (g.lists, g.lcount, np.int32(g.K))
        else:  # no lists: the kernels walk the grid and never read these
            none = cp.zeros(1, cp.int32)
            lists = (none, none, np.int32(0))
        # the guard's flags where they are this evaluation's (n owned particles)
        guard = self.guard if self.guard is not None and self.guard.shape[0] == n else None
        if self.scheme_name == "KD":
            self._launch("rhs", "rhs_kd", g.n, *head, Hw, r(self.normf), *av, HZ,
                         r(self.sigma), *lists, AS, dv, de, vsig)
            out = {"vsig": vsig}
        else:
            S = cp.empty(n)
            fallback = cp.zeros(n, cp.uint8)
            self._launch("rhs", "rhs_df", g.n, *head, Hw, r(self.normw), r(self.normf),
                         r(self.w0), *av, r(cfg.eps_df), r(cfg.s_floor), HZ, r(self.sigma),
                         r(cfg.get("df_kd_jump", 0.0)), r(cfg.get("df_kd_s", 0.0)), *lists,
                         AS, guard if guard is not None else self._tail_dummies()[1],
                         np.int32(guard is not None), fallback, dv, de, vsig, S)
            out = {"vsig": vsig, "S": S, "fallback": fallback}
        if guard is not None:
            out["guard"] = guard
        if host:
            ps.dv[:n] = dv[:n].get()
            ps.de[:n] = de[:n].get()
            return {k: v.get() for k, v in out.items()}
        if dv is not ps.dv:
            ps.dv[:n] = dv[:n]
        if de is not ps.de:
            ps.de[:n] = de[:n]
        return out

    def _counts(self, ps):
        g, cp = self.grid, self.cp
        P = self._gather_pos(ps)
        nb = cp.zeros(g.n_owned, cp.int32)
        cand = cp.zeros(g.n_owned, cp.int32)
        self._launch("density", "count_neighbours", g.n, np.int64(g.n), np.int64(g.n_owned),
                     g.order, P, g.scell, g.ranges, self._r(self.H),
                     self._dev(ps.H, cp.float64) if self.adaptive else cp.zeros(1), nb, cand)
        return nb, cand

    def neighbour_counts(self, ps):
        """Particles within H_a of each owned particle, self included (as the CPU
        backend's), as an array like ps's."""
        nb, _ = self._counts(ps)
        out = nb.astype(self.cp.int64) + 1
        return out.get() if self._on_host(ps) else out
