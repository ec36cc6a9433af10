"""Run configuration: declared keys, layered values, validation.

Layers, later wins: the run defaults below < the scene's defaults and own keys < a TOML
file (``-c FILE``, flat ``key = value`` lines) < ``--set key=value`` on the command line.
Every key is declared once, with its type, default, allowed values and meaning, and
``python -m psph.run --list`` prints them all. The resolved config is a frozen mapping,
written into every snapshot and into ``summary.json``.
"""
from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass
from collections.abc import Mapping
from typing import Any, Callable

from .kernels import KERNELS


#: the smallest h_tol the GPU's float32 pair arithmetic lets the H_a closure reach: the
#: Newton step is the rounding of the sums (float32 terms: about 3e-9 of H with float64
#: sums in mixed, 3e-8 in float32) far below these
MIN_H_TOL = {"float32": 1e-6, "mixed": 1e-7}


class ConfigError(ValueError):
    """A bad input value; its message is one line naming the value and what is allowed."""


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    help: str
    type: type = float
    choices: tuple | None = None
    check: Callable[[Any], str | None] | None = None  # returns "what is allowed" if bad
    minimum: float | None = None
    strict_min: bool = False

    def parse(self, raw):
        """Convert a TOML value or a --set string to this key's type, then validate."""
        v = raw
        try:
            if self.type is bool:
                if isinstance(raw, str):
                    low = raw.strip().lower()
                    if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                        raise ValueError
                    v = low in ("true", "1", "yes", "on")
                elif not isinstance(raw, bool):
                    raise ValueError
            elif self.type is int:
                if isinstance(raw, bool) or (isinstance(raw, float) and not raw.is_integer()):
                    raise ValueError
                if isinstance(raw, str):
                    try:
                        v = int(raw)
                    except ValueError:  # "1e6", "2.5e5": a whole number in float notation
                        f = float(raw)
                        if not (f.is_integer() and abs(f) < 2 ** 53):
                            raise
                        v = int(f)
                else:
                    v = int(raw)
            elif self.type is float:
                if isinstance(raw, bool):
                    raise ValueError
                v = float(raw)
            else:
                v = str(raw)
        except (TypeError, ValueError):
            raise ConfigError(f"{self.name}={raw!r} is not a valid {self.type.__name__}") from None
        if self.type is float and not math.isfinite(v):
            raise ConfigError(f"{self.name}={raw!r} must be a finite number")
        if self.choices is not None and v not in self.choices:
            close = difflib.get_close_matches(str(v), [str(c) for c in self.choices], 1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"{self.name}={v!r} is not allowed{hint}; allowed: "
                              + ", ".join(map(str, self.choices)))
        if self.minimum is not None:
            bad = v <= self.minimum if self.strict_min else v < self.minimum
            if bad:
                op = ">" if self.strict_min else ">="
                raise ConfigError(f"{self.name}={v!r} is out of range; allowed: {self.name} {op} {self.minimum:g}")
        if self.check is not None:
            msg = self.check(v)
            if msg:
                raise ConfigError(f"{self.name}={v!r} is not allowed; {msg}")
        return v


def positive(name, default, help, type=float):
    return Param(name, default, help, type, minimum=0, strict_min=True)


def nonneg(name, default, help, type=float):
    return Param(name, default, help, type, minimum=0)


#: keys every run has; scenes override defaults and add their own keys
RUN_PARAMS = (
    Param("kernel", "C4O4", "Wendland kernel CkOp", str, choices=KERNELS),
    Param("scheme", "DF", "Euler discretisation: KD (kernel derivative) or DF (derivative free)",
          str, choices=("KD", "DF")),
    positive("H", 0.02, "kernel support radius (W = 0 beyond H); h_mode = fixed"),
    Param("h_mode", "fixed", "support radius: fixed (one H for all, the method's) or adaptive "
          "(H_a = eta (m_a/rho_a)^(1/d) per particle, n_ngb = c_d eta^d neighbours, c_d = 2, "
          "pi, 4 pi/3; closure with the base kernel CkO2, grad-h terms in KD)",
          str, choices=("fixed", "adaptive")),
    nonneg("n_ngb", 0.0, "h_mode = adaptive: target number of particles within H_a, self "
           "included (0: the dimension's default, 1D 10, 2D 40, 3D 100)"),
    positive("h_tol", 1e-5, "h_mode = adaptive: relative tolerance of the H_a iteration"),
    Param("h_iter_max", 30, "h_mode = adaptive: iteration cap of the H_a closure "
          "(Newton with bisection)", int, minimum=1),
    nonneg("h_cap", 8.0, "h_mode = adaptive: H_a at most h_cap x the mean H_a (a particle "
           "alone in vacuum stops there with fewer neighbours; counted in summary.json "
           "h_capped; 0: no cap, such a particle stops the run)"),
    Param("h_grow", 1.1, "h_mode = adaptive: each H_a may grow to h_grow x its last value "
          "in one evaluation, within the search radius (grid cells, halo width) h_grow x "
          "the largest H_a; a closure that needs more doubles both and repeats",
          float, minimum=1.0, strict_min=True),
    Param("h_predict", True, "h_mode = adaptive: start each closure from H_a (1 + dt "
          "hdot), hdot = d ln H_a/dt between the last two evaluations (its first pass then "
          "accepts where the flow is smooth; false: from the last H_a)", bool),
    nonneg("t_end", 0.2, "end time"),
    positive("dt", 1e-4, "time step (dt_mode = fixed) or its upper bound (courant)"),
    Param("dt_mode", "fixed", "fixed dt, or Courant-limited dt = cfl (H/2) / max vsig",
          str, choices=("fixed", "courant")),
    positive("cfl", 0.3, "Courant number for dt_mode = courant"),
    nonneg("c_e", 0.25, "energy step limit, both dt_modes: dt <= c_e e_a / |de_a/dt| for "
           "particles that cool (0: off, the method's fixed dt)"),
    nonneg("max_retries", 3, "a step that leaves an invalid state (e, rho, p <= 0, NaN) is "
           "redone from the state before it with dt / 4, at most this often (0: stop at once)",
           int),
    Param("integrator", "leapfrog", "kick-drift-kick leapfrog (1 force evaluation per step) "
          "or rk2 (Heun, 2 evaluations)", str, choices=("leapfrog", "rk2")),
    Param("av", True, "artificial viscosity on/off", bool),
    nonneg("alpha", 0.5, "AV linear coefficient"),
    nonneg("beta", 1.0, "AV quadratic coefficient"),
    positive("eps", 0.01, "AV softening: mu = H v.r / (r^2 + eps H^2)"),
    Param("av_kernel", "base", "kernel gradient of the AV and AC terms: base (the positive CkO2 "
          "of the same base: dissipative everywhere) or same (the run's kernel, the method's; "
          "anti-dissipative beyond the O4/O6 kernels' minimum)",
          str, choices=("same", "base")),
    Param("av_switch", "none", "per-particle AV switch: none (constant alpha, the "
          "method's) or balsara (Pi_ab times s_ab = (s_a + s_b)/2, s_a = max(f_a, "
          "alpha_min/alpha), Balsara's f_a = |div v_a| / (|div v_a| + |curl v_a| + "
          "av_switch_eps c_a / H_a): alpha_ab between alpha_min and alpha; div v and curl "
          "v from the density pass with the base kernel CkO2's gradient)",
          str, choices=("none", "balsara")),
    Param("alpha_min", -1.0, "av_switch: floor of the switched alpha_ab (and beta_ab = "
          "beta alpha_ab / alpha), at most alpha; -1: the scheme's floor, KD 0, DF 0.2 (DF's "
          "pairing mode needs the AV where the flow is uniform: Sod fails below 0.2)",
          float, check=lambda v: None if v == -1.0 or v >= 0.0
          else "allowed: -1 (the scheme's floor) or alpha_min >= 0"),
    positive("av_switch_eps", 1e-2, "av_switch = balsara: eps of the noise term eps c_a / "
             "H_a in the Balsara factor's denominator (H_a: the support radius; 1e-2: the "
             "smallest measured value that keeps the sound wave's order-4 errors, "
             "tools/NOTES.md session 4; Balsara's own 1e-4 leaves order 2)"),
    Param("ac", True, "artificial conductivity on/off", bool),
    nonneg("alpha_tc", 0.01, "artificial conductivity coefficient"),
    nonneg("eps_df", 0.0, "DF regularisation: r^2 + eps_df H^2 in the DF denominators (0: off)"),
    Param("df_norm", "S", "DF normalisation: S (S_a = rho_a - m_a W_aa, the method's) or moment "
          "(rho_a sum m_b/rho_b W r^2/(r^2 + eps_df H^2): exact for linear fields with eps_df)",
          str, choices=("S", "moment")),
    nonneg("df_kd_jump", 20.0, "DF fallback: a particle whose neighbours' pressures differ by "
           "more than this factor (a strong shock) takes the KD form for the step (0: off)"),
    nonneg("df_kd_s", 0.1, "DF fallback: a particle with S_a < df_kd_s rho_a (a deficient "
           "neighbourhood, vacuum edge) takes the KD form for the step (0: off)"),
    nonneg("rho_guard", 0.5, "h_mode = adaptive, kernels of order 4 and 6: a particle whose "
           "density with the run's kernel is below rho_guard times its density with the "
           "base kernel CkO2 (both at its H_a, from the closure's sums; the sign-changing "
           "kernel's negative lobe outweighs its centre: a sparse neighbourhood ahead of a "
           "vacuum edge) takes the base kernel's density and grad-h factor for the "
           "evaluation, and with scheme DF the KD form with the base kernel's gradient; "
           "counted (summary.json rho_guard_fraction; 0: off). Ordinary flow has ratios "
           "of 0.92-1.3", float),
    Param("mood", True, "a posteriori per-particle fallback (after MOOD): a step's particles "
          "whose new state is invalid or leaves the relaxed local bounds are recomputed for "
          "that step with the base kernel CkO2 and the KD form (CPU backend; summary.json "
          "mood_fraction)", bool),
    nonneg("mood_tol", 0.2, "mood: relaxation of the local bounds, new rho and e within "
           "[min (1 - mood_tol), max (1 + mood_tol)] of the neighbourhood's values at the "
           "start of the step (0: no bounds, only invalid states)"),
    nonneg("mood_s", 0.3, "mood: also recompute a particle whose S_a = rho_a - m_a W_aa "
           "(the run's kernel, both schemes) is below mood_s rho_a (0: off)"),
    nonneg("mood_grow", 1, "mood: also recompute the particles within the support of a marked "
           "one, this many layers (0: the marked ones only)", int),
    nonneg("mood_shock", 1.0, "mood, scheme DF: a priori marks for the next step: a particle with a "
           "neighbour within its support approaching faster than mood_shock times the smaller "
           "sound speed of the two (-v_ab . r_ab / r > mood_shock min(c_a, c_b): a strong "
           "shock; grown by mood_grow) takes the base pass's force, without a redo (0: off)"),
    nonneg("mood_pair", 0.5, "mood, scheme DF: a priori marks for the next step: a particle "
           "whose nearest neighbour is closer than this fraction of its spacing (m_a / "
           "rho_a)^(1/d) (pairing or crossing particles, which DF's pressure force, a "
           "difference of p, does not push apart) takes the base pass's KD force (0: off)"),
    nonneg("mood_pair_grow", 1, "mood, scheme DF: the mood_pair marks are grown by this many "
           "supports, as mood_grow grows the others: the particles around a close pair (the "
           "ones whose DF pressure-difference force drives it together, as the hot particles "
           "at a wall) take the KD form with it, so that its KD repulsion acts between "
           "particles of one form and the KD/DF boundary lies outside the disordered patch "
           "(0: the pair only)", int),
    Param("mood_pair_rho", "max", "mood, scheme DF: the density of the spacing in the "
          "mood_pair test: own = the particle's (m_a / rho_a)^(1/d); max = the largest "
          "density within its support (the spacing of the densest gas there, so that the "
          "dense side of a contact or density jump, whose smoothed rho_a lies between the "
          "two sides, is not taken for pairs)", str, choices=("own", "max")),
    Param("mood_apriori_rho", "base", "mood, scheme DF: the density of a particle marked a "
          "priori (mood_shock, mood_pair): base = the base pass's (CkO2), as for one marked by "
          "the check, so that its force and its density come from one kernel; run = the "
          "run's kernel's", str, choices=("base", "run")),
    Param("mood_passes", 2, "mood: at most this many recomputations of a step (marks "
          "accumulate)", int, minimum=1),
    nonneg("s_floor", 0.0, "DF regularisation: S_a floored at s_floor * rho_a (0: off)"),
    nonneg("snap_dt", 0.0, "simulation time between snapshots (0: initial and final only)"),
    nonneg("snap_steps", 0, "steps between snapshots (0: off)", int),
    nonneg("snap_wall", 0.0, "wall-clock minutes between restart checkpoints "
           "(snap_restart.h5; 0: off)"),
    nonneg("rebalance_every", 0, "steps between load-balance checks under MPI (0: never)", int),
    Param("rebalance_threshold", 1.05, "rebalance when max/mean particle load exceeds this "
          "(1: at every check)", float, minimum=1.0),
    Param("gpu_dtype", "float64", "GPU arithmetic: float64, float32, or mixed (pair "
          "arithmetic float32 relative to particle a, sums and particle data float64; "
          "positions stay float64)", str, choices=("float64", "float32", "mixed")),
    Param("gpu_nsub", 2, "GPU grid cells per H (2: fewer candidates; 1: the CPU grid, same "
          "sums; 3: fewer candidates still, (2 nsub + 1)^(d-1) rows of cells each)",
          int, choices=(1, 2, 3)),
    Param("gpu_lists", True, "GPU, h_mode = adaptive: per-particle neighbour lists from the "
          "closure's first pass, walked by its later passes and the rhs (same sums as the "
          "grid walk, fewer candidates; on an H100, 16M sphere KD C4O4: 1.36e8 updates/s "
          "against 1.08e8 without; false: the grid walk)", bool),
    Param("gpu_split", True, "GPU, h_mode = adaptive: the H_a closure in two launches, "
          "its first pass over every particle, then its later passes over the few still "
          "pending, compacted (false: one launch, whose warps wait for their slowest "
          "lane; the same results)", bool),
    Param("gpu_maxrreg", "auto", "GPU: register cap of the rhs kernels (auto: 128 for "
          "adaptive H in float64, whose rhs spilled at 80, else 80; 0: the compiler's "
          "choice; a higher cap trades occupancy for fewer spills)", str,
          choices=("auto", "0", "64", "72", "80", "96", "112", "128", "168", "255")),
    Param("gpu_fused", True, "GPU: an evaluation's checks, time-step reductions and kept "
          "state in two fused kernels (psph/backends/step.cu; false: CuPy array "
          "operations, the same values)", bool),
    Param("cpu_trim", True, "CPU, h_mode = adaptive: rows of cells sorted by x and each "
          "particle's candidates cut to its own reach (the same pairs; sums in x order "
          "within a cell, so equal to the uncut walk to rounding)", bool),
    Param("progress", True, "show a progress bar on a terminal", bool),
)


#: n_ngb = 0 means these (particles within H_a, self included)
DEFAULT_NGB = {1: 10.0, 2: 40.0, 3: 100.0}
#: c_d of n_ngb = c_d eta^d: the number of particles inside a support radius of eta
#: spacings (m / rho)^(1/d), self included, on a uniform set
NGB_VOLUME = {1: 2.0, 2: math.pi, 3: 4.0 * math.pi / 3.0}

#: the method's setup (one H, AV with the run's kernel, its fixed dt rules, no retries,
#: pure DF): what its figures and the method's tables and columns run with
METHOD_SETUP = {"h_mode": "fixed", "av_kernel": "same", "c_e": "0", "max_retries": "0",
                "df_kd_jump": "0", "df_kd_s": "0", "mood": "false", "av_switch": "none",
                "rho_guard": "0"}


#: av_switch: the floor of alpha_ab where alpha_min = -1, per scheme. DF needs the AV
#: where the flow is uniform (its pairing mode grows from the shock's noise: Sod with
#: balsara fails at t ~ 0.1 with a floor below 0.2; tools/NOTES.md, session 4)
ALPHA_MIN_SCHEME = {"KD": 0.0, "DF": 0.2}


def av_floor(cfg) -> float:
    """alpha_min of the AV switch, resolved: cfg.alpha_min, or with -1 the scheme's
    (ALPHA_MIN_SCHEME), at most alpha."""
    a = cfg.get("alpha_min", 0.0)
    if a < 0:
        a = ALPHA_MIN_SCHEME[cfg.scheme]
    return min(a, cfg.alpha)


def eta_d(cfg, dim) -> float:
    """eta^d of the closure H_a = eta (m_a / rho_a)^(1/d), from the target neighbour
    number: eta^d = n_ngb / c_d."""
    return cfg.n_ngb / NGB_VOLUME[dim]


def check_n_ngb(n_ngb, kernel, dim) -> None:
    """The closure rho~(H) H^d = m eta^d has a root only if eta^d exceeds the self term
    sigma w(0) of the base kernel: n_ngb > c_d sigma w(0)."""
    from .kernels import get_kernel
    least = NGB_VOLUME[dim] * get_kernel(kernel[:3] + "2", dim).w0(1.0)
    if not n_ngb > least:
        raise ConfigError(f"n_ngb={n_ngb!r} is too small for {kernel} in {dim}D; allowed: "
                          f"n_ngb > {least:.3g} (the self term alone; use 2-3x that or more)")


class Config(Mapping):
    """Resolved, read-only configuration; keys are also attributes (``cfg.H``)."""

    def __init__(self, values):
        object.__setattr__(self, "_values", dict(values))

    def __getitem__(self, key):
        return self._values[key]

    def __iter__(self):
        return iter(self._values)

    def __len__(self):
        return len(self._values)

    def __getattr__(self, name):
        if name == "_values":  # not yet set (copy, pickle): no recursion
            raise AttributeError(name)
        try:
            return self._values[name]
        except KeyError:
            raise AttributeError(name) from None

    def __setattr__(self, name, value):
        raise AttributeError("Config is read-only")

    def replace(self, **changes) -> "Config":
        """A copy with some values changed (not validated: for internal use)."""
        return Config({**self._values, **changes})


def declared(scene_cls) -> dict[str, Param]:
    """All keys of a run of ``scene_cls``: run keys with the scene's defaults, plus the
    scene's own keys."""
    params = {p.name: p for p in RUN_PARAMS}
    for name, value in scene_cls.defaults.items():
        if name not in params:
            raise KeyError(f"scene default for undeclared key {name!r}")
        params[name] = Param(**{**params[name].__dict__, "default": value})
    for p in scene_cls.params:
        params[p.name] = p
    return params


def _unknown(key, params):
    close = difflib.get_close_matches(key, params, 1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigError(f"unknown config key {key!r}{hint}; see `python -m psph.run --list`")


def load_toml(path) -> dict:
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {str(path)!r} is not valid TOML: {exc}") from None
    for k, v in data.items():
        if isinstance(v, dict):
            raise ConfigError(f"config file {str(path)!r}: tables ([{k}]) are not used; "
                              "write flat `key = value` lines")
    return data


def parse_set(items) -> dict:
    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r} is not of the form KEY=VALUE")
        out[key.strip()] = value.strip()
    return out


def resolve(scene_cls, toml_values=None, set_values=None) -> Config:
    """Layer defaults < TOML < --set and validate every value."""
    params = declared(scene_cls)
    values = {name: p.default for name, p in params.items()}
    for layer in (toml_values or {}, set_values or {}):
        for key, raw in layer.items():
            if key not in params:
                raise _unknown(key, params)
            values[key] = params[key].parse(raw)
    # derived defaults (e.g. H from the particle spacing when the scene's H default is
    # 0 and no layer set it)
    values = scene_cls.derive(values)
    if values.get("n_ngb", 1) == 0:
        values["n_ngb"] = DEFAULT_NGB[scene_cls.dim]
    cfg = Config(values)
    if not cfg.H > 0:
        raise ConfigError(f"H={cfg.H!r} is out of range; allowed: H > 0")
    if cfg.get("av_switch", "none") != "none" and cfg.alpha_min >= 0 and cfg.alpha_min > cfg.alpha:
        raise ConfigError(f"alpha_min={cfg.alpha_min!r} is out of range; allowed: "
                          f"0 <= alpha_min <= alpha (alpha = {cfg.alpha!r})")
    if cfg.h_mode == "adaptive":
        check_n_ngb(cfg.n_ngb, cfg.kernel, scene_cls.dim)
        floor = MIN_H_TOL.get(cfg.get("gpu_dtype", "float64"))
        if floor and cfg.h_tol < floor:
            raise ConfigError(f"h_tol={cfg.h_tol!r} is below what gpu_dtype={cfg.gpu_dtype} "
                              f"resolves (its float32 pair sums); allowed: h_tol >= {floor:g}, "
                              "or gpu_dtype=float64")
    scene_cls.validate(cfg)
    return cfg
