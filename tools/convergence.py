"""Space convergence on the smooth sound wave: every kernel x scheme x h_mode at a
sequence of resolutions with H/dx fixed.

    python tools/convergence.py [--levels 128,256,512,1024] [--h-over-dx 40]
        [--amplitude 1e-6] [--kernels C2O2,...] [--schemes KD,DF] [--h-modes fixed,adaptive]
        [--csv docs/convergence.csv] [--md docs/convergence.md] [--set KEY=VALUE ...]

Scene ``sound_wave`` (psph/scenes/wave.py), one period, fixed dt = dt_courant dx / c0.
The error is err_rel_v: L1(v - v_exact) relative to the L1 norm of the wave's velocity.
The measured order between levels n1 < n2 is log(err1 / err2) / log(n2 / n1).

What limits the measured order (all measured, see docs/results_text/60_convergence.md):
  * the smoothing error, O((kH)^p) for a kernel of order p: what the study is after;
  * the lattice (E0) error of the sums, which at fixed H/dx is a constant relative
    error (it falls with H/dx, not with n): at H/dx = 5 no kernel converges at all, at
    H/dx = 20 the order-4 kernels reach it at n = 256; hence H/dx = 40 by default;
  * the nonlinearity of the wave, O(A) relative: 4e-5 at A = 1e-5, hence A = 1e-6;
  * the time error, O((k dx dt_courant)^2): below 1e-6 at dt_courant = 0.25.
A level whose error no longer falls marks the floor; the table shows every order.

``h_mode`` (fixed | adaptive) and ``n_ngb`` are passed only when the config of the scene
declares them (``psph.config.declared``); otherwise only ``fixed`` is run and the table
says so. Adaptive runs take n_ngb = 2 h_over_dx (1D: the neighbours within H of a
particle at the fixed-H spacing).

The markdown table is rendered from the CSV by ``tools/tables.py`` (the one tool that
writes every published table); the CSV is resumable (rows present are not rerun). ``--set`` adds config values to every
run (e.g. ``--set av=true --set av_switch=balsara``); they are not part of the resume key,
so give such a study its own ``--csv`` (and ``--md``).
"""
from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from psph.config import declared, resolve  # noqa: E402
from psph.driver import Simulation, SimulationFailure  # noqa: E402
from psph.kernels import KERNELS  # noqa: E402
from psph.scenes import get_scene  # noqa: E402

COLUMNS = ("scene", "scheme", "kernel", "h_mode", "n", "h_over_dx", "H", "amplitude",
           "dt", "steps", "wall_s", "err_rel_v", "err_rel_e", "err_rel_p", "L1_v", "status")


def has_key(scene: str, key: str) -> bool:
    return key in declared(get_scene(scene))


def h_modes_available(scene: str) -> list:
    if not has_key(scene, "h_mode"):
        return ["fixed"]
    return list(declared(get_scene(scene))["h_mode"].choices or ("fixed",))


def run_one(scene, scheme, kernel, h_mode, n, h_over_dx, amplitude, dt_courant, extra=None):
    """One run of the wave; returns a CSV row (dict)."""
    cls = get_scene(scene)
    res_key = "n" if cls.dim == 1 else "n_side"
    sets = {"scheme": scheme, "kernel": kernel, res_key: str(n), "h_over_dx": str(h_over_dx),
            "amplitude": str(amplitude), "dt_courant": str(dt_courant), "progress": "false",
            **(extra or {})}
    if has_key(scene, "h_mode"):
        sets["h_mode"] = h_mode
        if h_mode == "adaptive" and has_key(scene, "n_ngb"):
            sets["n_ngb"] = str(2 * h_over_dx if cls.dim == 1
                                else 4.0 / 3.0 * np.pi * h_over_dx ** cls.dim)
    elif h_mode != "fixed":
        raise ValueError(f"h_mode={h_mode!r}: the config does not declare h_mode")
    cfg = resolve(cls, {}, sets)
    row = {"scene": scene, "scheme": scheme, "kernel": kernel, "h_mode": h_mode, "n": n,
           "h_over_dx": h_over_dx, "H": cfg.H, "amplitude": amplitude, "dt": cfg.dt}
    t0 = time.perf_counter()
    try:
        s = Simulation(cls(cfg), cfg).run()
    except SimulationFailure as exc:
        row.update(status=f"failed: {str(exc)[:120]}", wall_s=time.perf_counter() - t0)
        return row
    m = s["metrics"]
    row.update(steps=s["steps"], wall_s=s["wall_s"], err_rel_v=m["err_rel_v"],
               err_rel_e=m["err_rel_e"], err_rel_p=m["err_rel_p"], L1_v=m["L1_v"], status="ok")
    return row


def orders(ns, errs):
    """Measured orders between consecutive levels (None where a run failed)."""
    out = []
    for (n1, e1), (n2, e2) in zip(zip(ns, errs), zip(ns[1:], errs[1:])):
        ok = e1 is not None and e2 is not None and e1 > 0 and e2 > 0
        out.append(float(np.log(e1 / e2) / np.log(n2 / n1)) if ok else None)
    return out


def read_csv(path):
    if not Path(path).exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def key(r):
    return (r["scene"], r["scheme"], r["kernel"], r["h_mode"], int(r["n"]),
            float(r["h_over_dx"]), float(r["amplitude"]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="sound_wave")
    ap.add_argument("--levels", default="128,256,512,1024")
    ap.add_argument("--h-over-dx", type=float, default=40.0)
    ap.add_argument("--amplitude", type=float, default=1e-6)
    ap.add_argument("--dt-courant", type=float, default=0.25)
    ap.add_argument("--kernels", default=",".join(KERNELS))
    ap.add_argument("--schemes", default="KD,DF")
    ap.add_argument("--h-modes", default=None, help="default: every h_mode the config declares")
    ap.add_argument("--csv", default=str(ROOT / "docs" / "convergence.csv"))
    ap.add_argument("--md", default=str(ROOT / "docs" / "convergence.md"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config value for every run (repeatable)")
    args = ap.parse_args(argv)
    from psph.config import parse_set
    extra = parse_set(args.set)
    levels = [int(x) for x in args.levels.split(",")]
    modes = args.h_modes.split(",") if args.h_modes else h_modes_available(args.scene)
    done = {key(r) for r in read_csv(args.csv)}
    new = not Path(args.csv).exists()
    with open(args.csv, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        if new:
            w.writeheader()
        for scheme in args.schemes.split(","):
            for kernel in args.kernels.split(","):
                for mode in modes:
                    for n in levels:
                        k = (args.scene, scheme, kernel, mode, n, args.h_over_dx, args.amplitude)
                        if k in done:
                            continue
                        r = run_one(args.scene, scheme, kernel, mode, n, args.h_over_dx,
                                    args.amplitude, args.dt_courant, extra)
                        w.writerow(r)
                        f.flush()
                        print(f"{scheme} {kernel} {mode} n={n}: {r['status'][:60]} "
                              f"err_rel_v={r.get('err_rel_v')} ({r['wall_s']:.1f} s)",
                              file=sys.stderr, flush=True)
    import tables
    tables.write_convergence(args.csv, args.md, modes_declared=h_modes_available(args.scene))


if __name__ == "__main__":
    main()
