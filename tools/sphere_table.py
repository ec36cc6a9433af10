"""One table from the summary.json files of sphere runs (any directories given):
N, scheme, kernel, steps, wall, R_sph/R - 1, interior density error, DF fallback
fraction, mood fraction (CPU backend; "off" where the run had none), retries, H capped,
failure.

    python tools/sphere_table.py RUN_DIR [RUN_DIR ...]
"""
import json
import sys
from pathlib import Path


def main(argv) -> int:
    print("| run | N | scheme | kernel | steps | wall s | t | R_sph/R-1 | L1 rho xi<0.8 "
          "| DF fallback | mood | retries | H capped | failed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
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
        print(f"| {Path(d).name} | {s['n_fluid']} | {s['scheme']} | {s['kernel']} | {s['steps']} "
              f"| {s['wall_s']:.1f} | {s['t']:.4g} | {g('R_sph_rel_err')} | {g('L1_rho_rel_xi08')} "
              f"| {fb if fb is None else f'{fb:.3g}'} | {'off' if mood is None else f'{mood:.3g}'} "
              f"| {len(s.get('retries') or [])} "
              f"| {s.get('h_capped')} | {(s.get('failed') or '')[:70]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
