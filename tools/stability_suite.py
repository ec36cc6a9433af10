"""Stability suite: the hard cases x the nine kernels x KD / DF (and DF regularisations).

    python tools/stability_suite.py [--cases strong_shock,noh,...] [--kernels C2O2,...]
        [--schemes KD,DF] [--variants default,df_reg,s_floor,av_base,df_reg_av_base]
        [--set CASE:KEY=VALUE ...] [--csv docs/stability.csv] [--md docs/stability.md]

Every run is in this process, one after the other (set NUMBA_NUM_THREADS to taste). For
each run: did it survive to t_end (ok), or the step, time and reason it stopped; and the
case's error metric against its exact solution. Variants (``VARIANTS``; each runs for the
schemes it applies to): ``default`` the method as it is; for DF ``df_reg`` =
``df_norm=moment eps_df=0.01`` (softened DF weights, moment normalisation) and
``s_floor`` = ``s_floor=0.5`` (S_a floored at rho_a / 2); for both ``av_base`` =
``av_kernel=base`` (AV and AC with the positive CkO2 kernel of the same base, so that
they dissipate for every pair); and ``df_reg_av_base`` (DF) the two together.
The cases (scenes in psph/scenes/hard.py, and ``sphere``):

    strong_shock        Toro test 3, p ratio 1e5              L1(rho)
    double_rarefaction  Toro test 2, the 123 problem          L1(rho)
    noh                 planar Noh, wall heating              L1(rho), wall density dip
    sedov               3D point blast                        shock radius error, peak rho
    lattice             2D perturbed lattice, 20 H/c0         min pair distance / dx (pass >= 0.3)
    vacuum_edge         sphere, 4000 particles, H = 2.7 dx    R_sph / R - 1

Resumable: rows already in the CSV (same case, kernel, scheme, variant) are not run again
(delete the CSV, or its rows, to rerun). The markdown file is rewritten from the CSV at the
end; it starts with ``<!-- made by: COMMAND -->`` (read by tools/make_results.py).
A run is stopped (and reported as failed) when it takes more than ``--max-steps`` steps
or ``--max-wall`` seconds: a collapsing Courant step is a failure too.
"""
from __future__ import annotations

import argparse
import csv
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from psph.config import ConfigError, parse_set, resolve
from psph.driver import Simulation, SimulationFailure
from psph.kernels import KERNELS
from psph.scenes import get_scene


@dataclass(frozen=True)
class Case:
    scene: str
    what: str
    metrics: tuple          # (key in summary["metrics"], label, format) shown in the table
    sets: dict = field(default_factory=dict)
    judge: object = None    # metrics -> reason string if the survived run still fails
    #: accuracy bounds on the shown metrics, (key, "max" | "min" | "abs", bound, label): a
    #: survivor outside them is reported "inaccurate" (evaluated when the table is made)
    bounds: tuple = ()


def _paired(m):
    return f"paired: min pair {m['min_pair_dx']:.2f} dx" if m.get("paired") else None


# Accuracy bounds: about 2x the error of the KD runs with the classical kernels, or a
# plain sign that the solution is not there (no shocked shell, a vacuum gap, a lattice
# that has lost its order); see docs/stability.md.
CASES = {
    "strong_shock": Case("strong_shock", "Toro test 3, p_L/p_R = 1e5, t = 0.012",
                         (("L1_rho", "L1(rho)", ".2e"), ("shell_rho_max_rel", "max rho/rho*", ".2f")),
                         bounds=(("L1_rho", "max", 0.15, "L1(rho) > 0.15"),
                                 ("shell_rho_max_rel", "min", 0.6, "no shell: max rho < 0.6 rho*"))),
    "double_rarefaction": Case("double_rarefaction", "Toro test 2 (123), near vacuum, t = 0.15",
                               (("L1_rho", "L1(rho)", ".2e"), ("gap_rel", "max gap / exact spacing", ".2f")),
                               bounds=(("L1_rho", "max", 0.015, "L1(rho) > 0.015"),
                                       ("gap_rel", "max", 4.0, "vacuum gap > 4 spacings"))),
    "noh": Case("noh", "planar Noh, gamma 5/3, t = 0.6",
                (("L1_rho", "L1(rho)", ".2e"), ("wall_rho_dip", "wall rho dip", "+.2f")),
                bounds=(("L1_rho", "max", 0.25, "L1(rho) > 0.25"),)),
    "sedov": Case("sedov", "3D Sedov-Taylor, 6912 particles, t = 0.044 (R = 0.330)",
                  (("R_peak_rel_err", "R_peak/R-1", "+.3f"), ("R_front_rel_err", "R_front/R-1", "+.3f"),
                   ("rho_peak_ratio", "peak rho/4", ".2f")),
                  bounds=(("R_peak_rel_err", "abs", 0.1, "|R_peak/R - 1| > 0.1"),)),
    "lattice": Case("lattice", "2D perturbed lattice (5 % dx), 32^2, H = 4 dx, 20 H/c0",
                    (("min_pair_dx", "min pair/dx", ".2f"), ("disp_rms_dx", "rms disp/dx", ".3f")),
                    judge=_paired,
                    bounds=(("disp_rms_dx", "max", 0.15, "disordered: rms disp > 0.15 dx"),)),
    "vacuum_edge": Case("sphere", "sphere into vacuum, 4000 particles, H = 2.7 dx, t = 1",
                        (("R_sph_rel_err", "R_sph/R-1", "+.3f"), ("xi_max", "edge r/R", ".3f")),
                        sets={"n_particles": "4000", "h_over_dx": "2.7"},
                        bounds=(("R_sph_rel_err", "abs", 0.05, "|R_sph/R - 1| > 0.05"),)),
}

from psph.config import METHOD_SETUP as METHOD  # noqa: E402
VARIANTS = {
    "default": ({}, ("KD", "DF")),
    "psph": ({}, ("KD", "DF")),  # psph's defaults: the scene's h_mode, av_kernel=base, c_e, retries
    "df_reg": ({"df_norm": "moment", "eps_df": "0.01"}, ("DF",)),
    "s_floor": ({"s_floor": "0.5"}, ("DF",)),
    "av_base": ({"av_kernel": "base"}, ("KD", "DF")),
    "df_reg_av_base": ({"df_norm": "moment", "eps_df": "0.01", "av_kernel": "base"}, ("DF",)),
}
DEFAULT_VARIANTS = ("default", "df_reg", "s_floor", "av_base", "df_reg_av_base", "psph")

COLUMNS = ("case", "kernel", "scheme", "variant", "passed", "status", "fail_step", "fail_t",
           "reason", "metric", "value", "metric2", "value2", "metric3", "value3", "steps", "wall_s",
           "energy_drift", "message")


METRIC_COLS = (("metric", "value"), ("metric2", "value2"), ("metric3", "value3"))


class Stopped(SimulationFailure):
    pass


def short_reason(msg: str) -> str:
    """A few words from a SimulationFailure message ('step N (t = T): particle id I at
    x = (...) has VALUES; K particle(s) bad')."""
    m = re.search(r" has (.*?); (\d+) particle", msg)
    if not m:
        return msg.split(": ", 1)[-1][:60]
    vals, n_bad = m.group(1), int(m.group(2))
    more = f" ({n_bad} particles)" if n_bad > 1 else ""
    s = re.search(r"S_a = (\S+)", vals)
    if s:
        S = float(s.group(1))
        if S == 0.0:  # rho_a = m_a W(0) exactly: the self term only
            return f"S_a = 0, no neighbours{more}"
        return f"S_a = {S:.2g} <= 0{more}"
    if re.search(r"dv = \[[^\]]*(nan|inf)", vals) or re.search(r"de = (nan|inf)", vals):
        return f"non-finite dv/de{more}"
    num = dict(re.findall(r"\b(rho|p|e) = (\S+?),?(?=\s|$)", vals))
    for name in ("rho", "e", "p"):
        if name in num:
            try:
                v = float(num[name])
            except ValueError:
                continue
            if not math.isfinite(v):
                return f"{name} non-finite{more}"
            if v <= 0:
                return f"{name} = {v:.2g} <= 0{more}"
    return vals[:60]


def parse_failure(msg: str):
    m = re.match(r"step (\d+) \(t = ([^)]*)\)", msg)
    return (int(m.group(1)), float(m.group(2))) if m else (None, None)


def run_one(case_name, kernel, scheme, variant, extra=None, max_steps=20000, max_wall=120.0):
    """One run; returns a row (dict with the COLUMNS keys)."""
    case = CASES[case_name]
    cls = get_scene(case.scene)
    values, schemes = VARIANTS[variant]
    if scheme not in schemes:
        raise ValueError(f"variant {variant!r} is for {'/'.join(schemes)} only")
    # the method's setup (fixed H, AV with the run's kernel, fixed dt rules, no retries)
    # for every variant but "psph", which runs the scene's own defaults
    base = {} if variant == "psph" else METHOD
    sets = {**base, **case.sets, **values, **(extra or {}),
            "kernel": kernel, "scheme": scheme, "progress": "false"}
    row = {"case": case_name, "kernel": kernel, "scheme": scheme, "variant": variant}
    for i, (k, _, _) in enumerate(case.metrics):
        row[METRIC_COLS[i][0]] = k
    t0 = time.perf_counter()

    def guard(t, step):
        if step >= max_steps or time.perf_counter() - t0 > max_wall:
            raise Stopped(f"step {step} (t = {t:.6g}): stopped by the suite after {step} steps "
                          f"and {time.perf_counter() - t0:.0f} s (dt = {sim.dt_next:.3g})")

    sim = None
    try:
        cfg = resolve(cls, {}, sets)
        sim = Simulation(cls(cfg), cfg)  # the initial state may already be invalid
        s = sim.run(progress=guard)
    except SimulationFailure as exc:
        msg = str(exc)
        step, t = parse_failure(msg)
        # the message names the steps completed; report the step it failed in (1 = the
        # first), 0 = the initial state (the constructor's evaluation)
        step = 0 if sim is None else (step or 0) + 1
        reason = ("too slow: " + msg.split("stopped by the suite ", 1)[1]) if "stopped by the suite" in msg \
            else short_reason(msg)
        row.update(passed=False, status="failed", fail_step=step, fail_t=t, reason=reason,
                   message=msg, wall_s=time.perf_counter() - t0)
        return row
    except (ConfigError, ValueError, RuntimeError, FloatingPointError, MemoryError) as exc:
        row.update(passed=False, status="error", reason=f"{type(exc).__name__}: {str(exc)[:60]}",
                   message=str(exc), wall_s=time.perf_counter() - t0)
        return row
    m = s["metrics"]
    vals = [m.get(k) for k, _, _ in case.metrics]
    bad = case.judge(m) if case.judge else None
    if bad is None and vals[0] is not None and not math.isfinite(vals[0]):
        bad = "metric not finite"
    row.update({METRIC_COLS[i][1]: v for i, v in enumerate(vals)})
    row.update(passed=bad is None, status="ok", reason=bad or "", steps=s["steps"], wall_s=s["wall_s"],
               energy_drift=m["conservation"]["energy_rel_drift"], message="")
    return row


# -- CSV and markdown -------------------------------------------------------------------
def key(r):
    return (r["case"], r["kernel"], r["scheme"], r["variant"])


def read_csv(path):
    if not path or not Path(path).exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def append_csv(path, row):
    new = not Path(path).exists() or Path(path).stat().st_size == 0
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in COLUMNS})


def _num(v):
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def _truthy(v):
    return v is True or str(v).lower() == "true"


def inaccuracy(r, case):
    """The labels of the accuracy bounds a survived run (a row) is outside of."""
    if r["status"] != "ok" or not _truthy(r["passed"]):
        return []
    vals = {r.get(mk): _num(r.get(vk)) for mk, vk in METRIC_COLS}
    out = []
    for k, op, bound, label in case.bounds:
        v = vals.get(k)
        if v is None:
            continue
        if (op == "max" and v > bound) or (op == "min" and v < bound) or (op == "abs" and abs(v) > bound):
            out.append(label)
    return out


def cell(r, case):
    """Table cell of one run: 'ok 3.1e-02 / 0.98' or 'FAIL s123 t=0.0123: reason'."""
    if r is None:
        return ""
    fmts = [f for _, _, f in case.metrics]
    if r["status"] == "ok":
        nums = [_num(r.get(v)) for _, v in METRIC_COLS]
        txt = " / ".join(format(v, f) for v, f in zip(nums, fmts) if v is not None)
        if _truthy(r["passed"]):
            bad = inaccuracy(r, case)
            return f"ok {txt}" if not bad else f"ok {txt}, *inaccurate: {'; '.join(bad)}*"
        return f"**FAIL** ({r['reason']}) {txt}"
    if r["status"] == "error":
        return f"**ERROR** {r['reason']}"
    step, t = r.get("fail_step"), _num(r.get("fail_t"))
    if str(step) == "0":
        when = "initial state"
    else:
        when = f"step {step}, t = {t:.3g}" if t is not None else ""
    return f"**FAIL** {when}: {r['reason']}"


def columns_of(schemes, variants):
    return [(s, v) for s in schemes for v in variants if s in VARIANTS[v][1]]


def variants_of(cols):
    return list(dict.fromkeys(v for _, v in cols))


def col_label(s, v):
    return s if v == "default" else f"{s} {v}"


def markdown(rows, cases, kernels, cols, command):
    by = {key(r): r for r in rows}
    out = [f"<!-- made by: {command} -->",
           "Stability suite (`tools/stability_suite.py`): each run survived to t_end (ok, "
           "with the case's metrics) or failed at the step, time and reason given. "
           "Columns other than `psph` run the method's setup (`"
           + " ".join(f"{k}={x}" for k, x in METHOD.items()) + "`) plus their variant; `psph` "
           "runs psph's defaults (each scene's h_mode and numerics, av_kernel=base, the energy "
           "step limit c_e, step retries, DF's per-particle KD fallback, the density guard "
           "rho_guard). "
           "Variants: " + "; ".join(f"`{v}` = `{' '.join(f'{k}={x}' for k, x in VARIANTS[v][0].items())}`"
                                    f" ({'/'.join(VARIANTS[v][1])})" for v in variants_of(cols)
                                    if v not in ("default", "psph"))
           + ". Step N = the step it failed in (1 = the first); the reason names the first bad "
           "particle's bad value and how many were bad. Scenes and metrics: "
           "`psph/scenes/hard.py` (vacuum_edge: `psph/scenes/sphere.py`).", ""]
    # summary: passes per case and column
    out += ["### Passed runs of the kernels run (in brackets: of them within the accuracy bounds)", "",
            "Accuracy bounds: " + "; ".join(f"{cn}: " + ", ".join(b[3] for b in CASES[cn].bounds)
                                            for cn in cases if CASES[cn].bounds) + " is *inaccurate*.", "",
            "| case | " + " | ".join(col_label(*c) for c in cols) + " |",
            "|---|" + "---|" * len(cols)]
    for cn in cases:
        cells = []
        for s, v in cols:
            rs = [by.get((cn, k, s, v)) for k in kernels]
            rs = [r for r in rs if r is not None]
            ok = [r for r in rs if _truthy(r["passed"])]
            good = [r for r in ok if not inaccuracy(r, CASES[cn])]
            cells.append(f"{len(ok)}/{len(rs)} ({len(good)})" if rs else "")
        out.append(f"| {cn} | " + " | ".join(cells) + " |")
    out.append("")
    for cn in cases:
        case = CASES[cn]
        labels = " / ".join(lab for _, lab, _ in case.metrics)
        out += [f"### {cn}: {case.what}", "", f"Cell: ok {labels}, or the failure.", "",
                "| kernel | " + " | ".join(col_label(*c) for c in cols) + " |",
                "|---|" + "---|" * len(cols)]
        for k in kernels:
            out.append(f"| {k} | " + " | ".join(cell(by.get((cn, k, s, v)), case) for s, v in cols) + " |")
        out.append("")
    return "\n".join(out)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--kernels", default=",".join(KERNELS))
    ap.add_argument("--schemes", default="KD,DF")
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                    help="of: " + ", ".join(VARIANTS))
    ap.add_argument("--set", action="append", default=[],
                    help="CASE:KEY=VALUE, an override for one case (or KEY=VALUE for all)")
    ap.add_argument("--csv", default="docs/stability.csv")
    ap.add_argument("--md")
    ap.add_argument("--max-steps", type=int, default=20000)
    ap.add_argument("--max-wall", type=float, default=120.0, help="seconds per run")
    args = ap.parse_args(argv)
    cases = args.cases.split(",")
    kernels = args.kernels.split(",")
    schemes = args.schemes.split(",")
    variants = args.variants.split(",")
    for name, allowed, what in ((cases, CASES, "case"), (kernels, KERNELS, "kernel"),
                                (schemes, ("KD", "DF"), "scheme"), (variants, VARIANTS, "variant")):
        bad = [x for x in name if x not in allowed]
        if bad:
            ap.error(f"unknown {what} {bad[0]!r}; allowed: {', '.join(allowed)}")
    extra = {c: {} for c in cases}
    for item in args.set:
        scope, sep, kv = item.partition(":")
        targets = [scope] if sep else cases
        for c in targets:
            if c in extra:
                extra[c].update(parse_set([kv if sep else item]))
    cols = columns_of(schemes, variants)
    done = {key(r): r for r in read_csv(args.csv)}
    todo = [(c, k, s, v) for c in cases for s, v in cols for k in kernels if (c, k, s, v) not in done]
    print(f"stability suite: {len(todo)} runs to do, {len(done)} in {args.csv}", file=sys.stderr)
    t_all = time.perf_counter()
    for i, (c, k, s, v) in enumerate(todo, 1):
        r = run_one(c, k, s, v, extra[c], args.max_steps, args.max_wall)
        append_csv(args.csv, r)
        done[key(r)] = r
        print(f"[{i}/{len(todo)}] {c} {col_label(s, v)} {k}: {cell(r, CASES[c])} "
              f"({float(r['wall_s']):.1f} s)", file=sys.stderr, flush=True)
    print(f"stability suite: {len(todo)} runs in {time.perf_counter() - t_all:.0f} s", file=sys.stderr)
    rows = read_csv(args.csv)
    command = "python tools/stability_suite.py " + " ".join(argv)
    md = markdown(rows, cases, kernels, cols, command.strip())
    print(md)
    if args.md:
        Path(args.md).write_text(md + "\n")


if __name__ == "__main__":
    main()
