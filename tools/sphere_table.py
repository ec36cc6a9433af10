"""One table from the summary.json files of sphere runs (any directories given):
N, scheme, kernel, steps, wall, particle updates per second, R_sph/R - 1, interior
density error, the mean neighbour number's range over the run's neighbour log
(adaptive H: particles within H_a), DF fallback fraction, mood fraction (CPU backend;
"off" where the run had none), retries, H capped, failure.

    python tools/sphere_table.py RUN_DIR [RUN_DIR ...]
"""
import json
import sys
from pathlib import Path


def main(argv) -> int:
    print("| run | backend | N | scheme | kernel | steps | wall s | updates/s | t | R_sph/R-1 "
          "| L1 rho xi<0.8 | ngb mean min..max | DF fallback | mood | retries | H capped "
          "| failed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for d in argv:
        f = Path(d) / "summary.json"
        if not f.exists():
            print(f"| {d} | no summary.json |")
            continue
        s = json.loads(f.read_text())
        m = s.get("metrics") or {}
        g = lambda k: f"{m[k]:.3e}" if isinstance(m.get(k), (int, float)) else "-"
        fb = s.get("df_fallback_fraction")
        mood = s.get("mood_fraction")
        log = s.get("neighbour_log") or []
        ngb = (f"{min(e['ngb_mean'] for e in log):.1f}..{max(e['ngb_mean'] for e in log):.1f}"
               if log else "-")
        ups = s.get("particle_updates_per_s")
        print(f"| {Path(d).name} | {s.get('backend', '-')} | {s['n_fluid']} | {s['scheme']} "
              f"| {s['kernel']} | {s['steps']} | {s['wall_s']:.1f} "
              f"| {'-' if not ups else f'{ups:.3g}'} | {s['t']:.4g} "
              f"| {g('R_sph_rel_err')} | {g('L1_rho_rel_xi08')} | {ngb} "
              f"| {fb if fb is None else f'{fb:.3g}'} | {'off' if mood is None else f'{mood:.3g}'} "
              f"| {len(s.get('retries') or [])} "
              f"| {s.get('h_capped')} | {(s.get('failed') or '')[:70]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
