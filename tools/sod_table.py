"""Accuracy table of a 1D scene for every kernel x scheme (default: sod at t = 0.2).

    python tools/sod_table.py [--scene sod] [--set KEY=VALUE ...] [--csv FILE] [--md FILE]

Each run uses the scene's defaults plus the --set values; a run that fails is reported
with the step and the reason. Prints a markdown table (and writes CSV / markdown files
when asked). The table is rendered by ``tools/tables.py`` (which also rewrites the
published tables from the stored CSVs)."""
from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from psph.config import parse_set, resolve
from psph.driver import Simulation, SimulationFailure
from psph.kernels import KERNELS
from psph.scenes import get_scene
from tables import fmt, sod_table, table_file  # noqa: E402  (the one table renderer)


from psph.config import METHOD_SETUP as METHOD  # noqa: E402


def run_one(scene_name, kernel, scheme, sets):
    cls = get_scene(scene_name)
    # the method's setup (one H, AV with the run's kernel, fixed dt, no retries) unless a
    # --set says otherwise: the stored table is that setup's
    cfg = resolve(cls, {}, {**METHOD, **sets, "kernel": kernel, "scheme": scheme,
                            "progress": "false"})
    t0 = time.perf_counter()
    try:
        sim = Simulation(cls(cfg), cfg)  # the initial state can already be invalid
        s = sim.run()
    except SimulationFailure as exc:
        return {"kernel": kernel, "scheme": scheme, "status": f"failed: {exc}",
                "wall_s": time.perf_counter() - t0}
    m = s["metrics"]
    return {"kernel": kernel, "scheme": scheme, "status": "ok", "wall_s": s["wall_s"],
            "L1_rho": m.get("L1_rho"), "L1_v": m.get("L1_v"), "L1_p": m.get("L1_p"),
            "L1_e": m.get("L1_e"), "contact_p_overshoot": m.get("contact_p_overshoot"),
            "post_shock_dv_max_rel": m.get("post_shock_dv_max_rel"),
            "energy_rel_drift": m["conservation"]["energy_rel_drift"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", default="sod")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--kernels", default=",".join(KERNELS))
    ap.add_argument("--schemes", default="KD,DF")
    ap.add_argument("--csv")
    ap.add_argument("--md")
    args = ap.parse_args(argv)
    sets = parse_set(args.set)
    rows = []
    for scheme in args.schemes.split(","):
        for kernel in args.kernels.split(","):
            r = run_one(args.scene, kernel, scheme, sets)
            rows.append(r)
            print(f"{scheme} {kernel}: {r['status'][:120]} L1_rho={fmt(r.get('L1_rho'))} "
                  f"({r['wall_s']:.1f} s)", file=sys.stderr, flush=True)
    table = sod_table(rows)
    print(table)
    if args.md:
        cmd = " ".join([f"python tools/sod_table.py --scene {args.scene}"]
                       + [f"--set {s}" for s in args.set]
                       + ([f"--csv {args.csv}"] if args.csv else []))
        Path(args.md).write_text(table_file(cmd, table))
    if args.csv:
        keys = sorted({k for r in rows for k in r})
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)


if __name__ == "__main__":
    main()
