"""Strong scaling of a scene over MPI rank counts on this machine, with the time spent
in halo exchange, migration and rebalancing per step, and the load-imbalance history.

    python tools/mpi_scaling.py --ranks 1,2 [--scene sphere] [--set KEY=VALUE ...]
        [--outdir /tmp/psph_scaling]

Each rank count runs ``mpiexec -n R python -m psph.run SCENE ...`` (NUMBA_NUM_THREADS=1,
so R ranks use R cores) and the table is read from the runs' summary.json files (rank
0's timers). Parallel efficiency = t(1) / (R t(R)).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ranks", default="1,2")
    ap.add_argument("--scene", default="sphere")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--outdir", default="/tmp/psph_scaling")
    ap.add_argument("--history", action="store_true", help="print the imbalance history")
    args = ap.parse_args(argv)
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", NUMBA_NUM_THREADS="1")
    rows = []
    for r in [int(x) for x in args.ranks.split(",")]:
        out = Path(args.outdir) / f"{args.scene}_n{r}"
        shutil.rmtree(out, ignore_errors=True)
        cmd = ["mpiexec", "-n", str(r), sys.executable, "-m", "psph.run", args.scene,
               "--set", "progress=false", *sum((["--set", s] for s in args.set), []), "-o", str(out)]
        print("+", " ".join(cmd), file=sys.stderr, flush=True)
        res = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if res.returncode != 0:
            print(res.stderr[-2000:], file=sys.stderr)
            raise SystemExit(f"run with {r} ranks failed")
        s = json.loads((out / "summary.json").read_text())
        rows.append((r, s))
    t1 = rows[0][1]["wall_s"] * rows[0][0]
    print(f"\n{args.scene}: {rows[0][1]['n_particles']} particles, {rows[0][1]['steps']} steps, "
          f"settings {' '.join(args.set)}")
    print("| ranks | wall s | updates/s | efficiency | halos ms/step | migrate ms/step | "
          "balance ms/step | rhs ms/step | max imbalance after rebalance |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r, s in rows:
        steps = max(s["steps"], 1)
        t = s["timers_s"]
        per = lambda k: 1e3 * (t.get(k, 0.0)) / steps  # noqa: E731
        log = s.get("balance_log", [])
        after = [b["after"] for b in log if b["rebalanced"] and "after" in b]
        worst = f"{max(after):.3f}" if after else "-"
        print(f"| {r} | {s['wall_s']:.2f} | {s['particle_updates_per_s']:.3g} | "
              f"{t1 / (r * s['wall_s']):.2f} | {per('halos') + per('halos_rho'):.1f} | "
              f"{per('migrate'):.1f} | {per('balance'):.1f} | {per('rhs'):.1f} | {worst} |")
        if args.history and log:
            print("  imbalance history (step: max/mean, * = rebalanced): " + ", ".join(
                f"{b['step']}: {b['imbalance']:.3f}" + (f" -> {b['after']:.3f}" if b["rebalanced"] else "")
                for b in log))


if __name__ == "__main__":
    main()
