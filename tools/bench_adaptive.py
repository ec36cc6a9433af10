"""Throughput of the whole driver on the GPU: the gas sphere at N particles and about
n_ngb neighbours, a few steps, for several variants (adaptive H with and without the
GPU neighbour lists, KD and DF, and fixed H at the same neighbour number), one table.

    python tools/bench_adaptive.py --n 16e6 --ngb 80 --t-end 0.04 [--variants ...]

Each variant is one ``python -m psph.run sphere --backend gpu`` (its own process, the
same command line but the --set options of the variant); the table reads each run's
summary.json: steps, loop wall time (snapshots and set-up excluded), particle updates
per second, and per step the device time of each stage (CUDA events; tools/NOTES.md).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

#: name -> --set options (on top of the common ones)
VARIANTS = {
    "fixed-KD": {"h_mode": "fixed", "scheme": "KD"},
    "adaptive-KD": {"scheme": "KD", "gpu_lists": "false"},
    "adaptive-KD-lists": {"scheme": "KD", "gpu_lists": "true"},
    # the evaluation's checks and the drift as CuPy array operations (gpu_fused = false)
    "adaptive-KD-lists-unfused": {"scheme": "KD", "gpu_lists": "true", "gpu_fused": "false"},
    "adaptive-DF": {"scheme": "DF", "gpu_lists": "false"},
    "adaptive-DF-lists": {"scheme": "DF", "gpu_lists": "true"},
    # gpu_dtype = mixed: pair arithmetic float32 relative to particle a, sums float64
    "fixed-KD-mixed": {"h_mode": "fixed", "scheme": "KD", "gpu_dtype": "mixed"},
    "adaptive-KD-mixed": {"scheme": "KD", "gpu_lists": "false", "gpu_dtype": "mixed"},
    "adaptive-KD-lists-mixed": {"scheme": "KD", "gpu_lists": "true", "gpu_dtype": "mixed"},
    "adaptive-DF-mixed": {"scheme": "DF", "gpu_lists": "false", "gpu_dtype": "mixed"},
}
#: (closure_first, closure_rest: the adaptive GPU closure's first pass over all particles
#: and its later passes over the pending ones, both within density)
STAGES = ("neighbours", "density", "closure_first", "closure_rest", "rhs", "halos",
          "halos_rho", "eos", "dt")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=float, default=16e6, help="particles (default 16e6)")
    ap.add_argument("--ngb", type=float, default=80.0, help="n_ngb (default 80)")
    ap.add_argument("--h-over-dx", type=float, default=2.7,
                    help="fixed-H variants: H / dx (2.7: about 80 neighbours in the fcc lattice)")
    ap.add_argument("--t-end", type=float, default=0.04)
    ap.add_argument("--kernel", default="C4O4")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS),
                    help="names of VARIANTS, each optionally with its own --set options "
                         "after colons, e.g. adaptive-KD-lists:h_grow=1.03:gpu_nsub=3")
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                    help="a config option for every variant (repeatable)")
    ap.add_argument("--out", default="/tmp/bench_adaptive")
    ap.add_argument("--backend", default="gpu", help="gpu (default) or cpu (to try the tool)")
    ap.add_argument("--json", help="write the rows here too")
    ap.add_argument("--ceiling", action="store_true",
                    help="also time the bare pair-loop ceiling (tools/bench_ceiling.py) at the "
                         "same N and kernel (float64, and mixed if a variant is mixed) and "
                         "print each variant's fraction of it")
    a = ap.parse_args(argv)
    specs = []
    for v in a.variants:
        name, *sets = v.split(":")
        if name not in VARIANTS:
            ap.error(f"variant {name!r}; allowed: {', '.join(VARIANTS)}")
        bad = [kv for kv in sets + a.extra if "=" not in kv]
        if bad:
            ap.error(f"option {bad[0]!r}: expected KEY=VALUE")
        specs.append((v, {**VARIANTS[name], **dict(kv.split("=", 1) for kv in a.extra + sets)}))
    rows = []
    ceiling = {}
    if a.ceiling:
        mixed = any(o.get("gpu_dtype") == "mixed" for _, o in specs)
        dtypes = ["float64"] + (["mixed"] if mixed else [])
        for dt in dtypes:
            cmd = [sys.executable, str(Path(__file__).with_name("bench_ceiling.py")), "--n",
                   str(int(a.n)), "--kernel", a.kernel, "--h-over-dx", str(a.h_over_dx),
                   "--dtype", dt]
            print("+", " ".join(cmd), flush=True)
            r = subprocess.run(cmd, capture_output=True, text=True)
            line = next((ln for ln in r.stdout.splitlines() if ln.startswith("{")), None)
            if r.returncode != 0 or line is None:
                print(r.stdout[-2000:], r.stderr[-2000:])
                continue
            ceiling[dt] = json.loads(line)
            print(line, flush=True)
    for name, over in specs:
        opts = {"n_particles": str(int(a.n)), "kernel": a.kernel, "t_end": str(a.t_end),
                "n_ngb": str(a.ngb), "h_over_dx": str(a.h_over_dx), "progress": "false",
                **over}
        out = Path(a.out) / name.replace(":", "_").replace("=", "")
        cmd = [sys.executable, "-m", "psph.run", "sphere", "--backend", a.backend, "-o", str(out),
               "--overwrite"]
        for k, v in opts.items():
            cmd += ["--set", f"{k}={v}"]
        print("+", " ".join(cmd), flush=True)
        r = subprocess.run(cmd, capture_output=True, text=True)
        summ = out / "summary.json"
        if r.returncode != 0 or not summ.exists():
            print(r.stdout[-2000:], r.stderr[-2000:])
            rows.append({"variant": name, "failed": f"exit {r.returncode}"})
            continue
        s = json.loads(summ.read_text())
        for f in out.glob("snap_*.h5"):
            f.unlink()  # 16M-particle snapshots: GBs each
        steps = max(int(s["steps"]), 1)
        t = s.get("loop_timers_s") or {}
        log = s.get("neighbour_log") or []
        row = {"variant": name, "dtype": opts.get("gpu_dtype", "float64"), "n": s["n_fluid"], "steps": s["steps"], "wall_s": s["wall_s"],
               "updates_per_s": s["particle_updates_per_s"], "failed": s.get("failed"),
               "ngb_mean": (sum(e["ngb_mean"] for e in log) / len(log)) if log else None,
               "h_iters_mean": (sum(e.get("h_iters_mean") or 0 for e in log) / len(log))
               if log and log[0].get("h_iters_mean") is not None else None,
               "ms_per_step": {k: 1e3 * t[k] / steps for k in STAGES if k in t},
               "step_ms": 1e3 * s["wall_s"] / steps}
        rows.append(row)
        print(json.dumps(row), flush=True)
    for dt, c in ceiling.items():
        print(f"\nceiling ({dt}, {c['kernel']}, {c['ngb']} neighbours, {c['n']} interior "
              f"particles): density {c['density_ms']:.2f} ms + force {c['force_ms']:.2f} ms "
              f"= {c['updates_per_s']:.3g} updates/s")
    print(f"\n| variant | N | steps | ngb | H iters | updates/s | of ceiling | step ms | "
          + " | ".join(STAGES) + " |")
    print("|---|---|---|---|---|---|---|---|" + "---|" * len(STAGES))
    for r in rows:
        if "n" not in r:
            print(f"| {r['variant']} | FAILED {r['failed']} |")
            continue
        ms = r["ms_per_step"]
        ngb = f"{r['ngb_mean']:.1f}" if r["ngb_mean"] else "-"
        its = f"{r['h_iters_mean']:.2f}" if r.get("h_iters_mean") else "-"
        c = ceiling.get(r["dtype"])
        frac = f"{r['updates_per_s'] / c['updates_per_s']:.2f}" if c else "-"
        r["of_ceiling"] = None if c is None else r["updates_per_s"] / c["updates_per_s"]
        print(f"| {r['variant']} | {r['n']} | {r['steps']} | {ngb} | {its} | {r['updates_per_s']:.3g} "
              f"| {frac} | {r['step_ms']:.1f} | " + " | ".join(f"{ms.get(k, 0):.1f}" for k in STAGES)
              + " |" + (f" failed: {r['failed'][:60]}" if r.get("failed") else ""))
    if a.json:
        Path(a.json).write_text(json.dumps({"variants": rows, "ceiling": ceiling}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
