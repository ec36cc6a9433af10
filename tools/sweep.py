"""Speed against error: every scene x kernel x scheme x resolution, one CSV, plots.

    python tools/sweep.py [--scenes sod,shu_osher,sphere,sod_spherical] [--kernels all]
        [--schemes KD,DF] [--levels 0,1] [--h-modes ratio,fixed,adaptive] [--backend cpu]
        [--csv docs/sweep.csv] [--plots docs/figs] [--set KEY=VALUE ...]

Resolution: level k multiplies the particle number per unit length by 2^k (1D) or the
particle count by 2^k (3D: spacing / 2^(1/3)). Two ways to scale the support radius H:
``ratio`` keeps H / dx fixed (H shrinks with the spacing: the consistent limit),
``fixed`` keeps the method's H of level 0 (more neighbours at finer levels); both run the
method's setup (h_mode = fixed). ``adaptive`` runs psph's defaults (per-particle H_a,
n_ngb kept, the scene's robustness options), changing only the resolution key. The time
step follows H in ``ratio`` mode. Each run records the scene's errors, wall time,
particle updates per second and survival (step and reason of failure).

Resumable: a run whose key (scene, kernel, scheme, level, h_mode, backend) is in the
CSV already is skipped. ``--plot-only`` redraws the plots from the CSV: per scene,
L1(rho) against wall time with the Pareto front marked, and L1(rho) against
resolution with fitted orders.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np

from psph.config import METHOD_SETUP, parse_set, resolve
from psph.kernels import KERNELS
from psph.scenes import get_scene

FIELDS = ["scene", "kernel", "scheme", "level", "h_mode", "backend", "n_fluid", "H",
          "steps", "wall_s", "updates_per_s", "L1_rho", "L1_v", "L1_p", "L1_e",
          "status", "sets"]


#: the method's setup, for the sweep modes ratio and fixed (one H for all particles)
METHOD = METHOD_SETUP


def resolution(scene, level, h_mode):
    """--set overrides of one resolution level (see module doc): ``ratio`` and ``fixed``
    run the method's setup (h_mode = fixed in the config); ``adaptive`` runs psph's
    defaults (h_mode = adaptive, its n_ngb, the scene's numerics): only the resolution
    key changes, and dt with it."""
    f = 2.0 ** level
    if h_mode == "adaptive":
        out = {"h_mode": "adaptive"}
        if scene == "sod":
            return {**out, "n_sph": int(1000 * f), "dt": 2e-4 / f}
        if scene == "shu_osher":
            return {**out, "n_sph": int(125 * f), "dt": 4e-4 / f}
        if scene == "sphere":
            return {**out, "n_particles": int(20_000 * f)}
        if scene == "sod_spherical":
            return {**out, "n_sph": int(round(24 * f ** (1 / 3)))}
        raise SystemExit(f"sweep: no resolution rule for scene {scene!r}")
    return {**METHOD, **_method_resolution(scene, level, h_mode)}


def _method_resolution(scene, level, h_mode):
    f = 2.0 ** level
    if scene == "sod":
        n, H, dt = 1000 * f, 0.04, 2e-4
        if h_mode == "ratio":
            H, dt = H / f, dt / f
        return {"n_sph": int(n), "H": H, "dt": dt}
    if scene == "shu_osher":
        n, H, dt = 125 * f, 0.08, 4e-4
        if h_mode == "ratio":
            H, dt = H / f, dt / f
        return {"n_sph": int(n), "H": H, "dt": dt}
    if scene == "sphere":
        n = int(20_000 * f)
        out = {"n_particles": n}
        if h_mode == "fixed":
            out["H"] = _derived_H("sphere", {"n_particles": 20_000})
        return out
    if scene == "sod_spherical":
        n = 24 * f ** (1 / 3)
        out = {"n_sph": int(round(n))}
        if h_mode == "fixed":
            out["H"] = _derived_H("sod_spherical", {"n_sph": 24})
        return out
    raise SystemExit(f"sweep: no resolution rule for scene {scene!r}")


def _derived_H(scene, sets):
    return resolve(get_scene(scene), {}, {**{k: str(v) for k, v in METHOD.items()},
                                          **{k: str(v) for k, v in sets.items()}}).H


def run_one(scene, kernel, scheme, level, h_mode, backend, extra):
    from psph.driver import Simulation, SimulationFailure
    sets = {**resolution(scene, level, h_mode), **extra, "kernel": kernel, "scheme": scheme,
            "progress": "false"}
    cls = get_scene(scene)
    cfg = resolve(cls, {}, {k: str(v) for k, v in sets.items()})
    row = {"scene": scene, "kernel": kernel, "scheme": scheme, "level": level,
           "h_mode": h_mode, "backend": backend, "H": cfg.H,
           "sets": " ".join(f"{k}={v}" for k, v in sets.items() if k != "progress")}
    t0 = time.perf_counter()
    try:
        sim = Simulation(cls(cfg), cfg, backend=backend)
        s = sim.run()
    except SimulationFailure as exc:
        row.update(status="failed: " + str(exc)[:200], wall_s=time.perf_counter() - t0)
        return row
    m = s["metrics"] or {}
    # the gas sphere reports relative errors of the homologous solution instead
    alias = {"L1_rho": "L1_rho_rel_xi08", "L1_v": "L1_vr_rel", "L1_p": "L1_p_rel_xi08"}
    row.update(n_fluid=s["n_fluid"], steps=s["steps"], wall_s=s["wall_s"] + s["setup_s"],
               updates_per_s=s["particle_updates_per_s"], status="ok",
               **{k: m.get(k, m.get(alias.get(k, ""), None)) for k in ("L1_rho", "L1_v", "L1_p", "L1_e")})
    return row


def key(row):
    return tuple(str(row[k]) for k in ("scene", "kernel", "scheme", "level", "h_mode", "backend"))


def read_csv(path):
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def pareto(points):
    """Indices of the points (time, error) not dominated by another (less time and
    less error)."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def plots(rows, outdir: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    outdir.mkdir(parents=True, exist_ok=True)
    summary = []
    for scene in sorted({r["scene"] for r in rows}):
        ok = [r for r in rows if r["scene"] == scene and r["status"] == "ok"
              and r["L1_rho"] not in ("", "None", None)]
        if not ok:
            continue
        fig, ax = plt.subplots(1, 2, figsize=(13, 5.5))
        pts = [(float(r["wall_s"]), float(r["L1_rho"])) for r in ok]
        front = pareto(pts)
        for scheme, marker in (("KD", "o"), ("DF", "s")):
            for k, kern in enumerate(KERNELS):
                sel = [i for i, r in enumerate(ok) if r["scheme"] == scheme and r["kernel"] == kern]
                if sel:
                    ax[0].scatter([pts[i][0] for i in sel], [pts[i][1] for i in sel], marker=marker,
                                  color=plt.cm.tab10(k % 10), s=28,
                                  label=f"{scheme} {kern}", alpha=0.8)
        fp = sorted(pts[i] for i in front)
        ax[0].plot([p[0] for p in fp], [p[1] for p in fp], "k--", lw=1, label="Pareto front")
        ax[0].set(xscale="log", yscale="log", xlabel="wall time [s] (setup + run)",
                  ylabel="L1(rho)", title=f"{scene}: error against time")
        ax[0].legend(fontsize=6, ncol=2)
        # convergence: L1 against particle count per kernel/scheme/h_mode, fitted order
        dim = get_scene(scene).dim
        for (scheme, kern, hm), grp in _groups(ok):
            if len(grp) < 2:
                continue
            n = np.array([float(r["n_fluid"]) for r in grp])
            e = np.array([float(r["L1_rho"]) for r in grp])
            o = np.argsort(n)
            dx = n[o] ** (-1.0 / dim)
            order = np.polyfit(np.log(dx), np.log(e[o]), 1)[0]
            ax[1].plot(n[o], e[o], "-o" if scheme == "KD" else "-s", ms=3,
                       label=f"{scheme} {kern} {hm}: order {order:.2f}")
            summary.append((scene, scheme, kern, hm, order))
        ax[1].set(xscale="log", yscale="log", xlabel="fluid particles", ylabel="L1(rho)",
                  title=f"{scene}: convergence (order in dx)")
        ax[1].legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(outdir / f"sweep_{scene}.png", dpi=110)
        plt.close(fig)
        best = [ok[i] for i in front]
        print(f"{scene}: Pareto front: " + "; ".join(
            f"{r['scheme']} {r['kernel']} L{r['level']} {r['h_mode']} "
            f"({float(r['wall_s']):.1f} s, {float(r['L1_rho']):.2e})" for r in best))
    return summary


def _groups(rows):
    out = {}
    for r in rows:
        out.setdefault((r["scheme"], r["kernel"], r["h_mode"]), []).append(r)
    return sorted(out.items())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="sod,shu_osher,sphere,sod_spherical")
    ap.add_argument("--kernels", default="all")
    ap.add_argument("--schemes", default="KD,DF")
    ap.add_argument("--levels", default="0,1")
    ap.add_argument("--h-modes", default="ratio,fixed,adaptive")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--csv", default="docs/sweep.csv")
    ap.add_argument("--plots", default="docs/figs")
    ap.add_argument("--plot-only", action="store_true")
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args(argv)
    path = Path(args.csv)
    rows = read_csv(path)
    if not args.plot_only:
        done = {key(r) for r in rows}
        kernels = KERNELS if args.kernels == "all" else args.kernels.split(",")
        plan = [(s, k, sch, int(lv), hm) for s in args.scenes.split(",")
                for lv in args.levels.split(",") for hm in args.h_modes.split(",")
                for sch in args.schemes.split(",") for k in kernels]
        todo = [p for p in plan if key(dict(zip(("scene", "kernel", "scheme", "level", "h_mode"), p),
                                             backend=args.backend)) not in done]
        print(f"sweep: {len(plan)} runs planned, {len(plan) - len(todo)} already in {path}",
              file=sys.stderr)
        path.parent.mkdir(parents=True, exist_ok=True)
        new_file = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS)
            if new_file:
                w.writeheader()
            for i, (s, k, sch, lv, hm) in enumerate(todo):
                row = run_one(s, k, sch, lv, hm, args.backend, parse_set(args.set))
                w.writerow({k2: row.get(k2, "") for k2 in FIELDS})
                f.flush()
                rows.append({k2: str(row.get(k2, "")) for k2 in FIELDS})
                print(f"[{i + 1}/{len(todo)}] {s} {sch} {k} L{lv} {hm}: {row['status'][:70]} "
                      f"L1_rho={row.get('L1_rho')} ({row['wall_s']:.1f} s)", file=sys.stderr, flush=True)
    plots(rows, Path(args.plots))


if __name__ == "__main__":
    main()
