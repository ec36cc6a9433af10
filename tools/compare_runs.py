"""Compare two snapshots particle by particle (matched by id): the largest and the mean
relative difference of each field, and the L1 difference of rho (volume-weighted, as in
the error metrics). For backend and rank-count agreement checks.

    python tools/compare_runs.py A.h5 B.h5
"""
import sys

import numpy as np

from psph.io.snapshot import read_snapshot


def main(a_path, b_path):
    a, b = read_snapshot(a_path), read_snapshot(b_path)
    oa, ob = np.argsort(a["id"]), np.argsort(b["id"])
    assert np.array_equal(a["id"][oa], b["id"][ob]), "different particle sets"
    print(f"{a_path} vs {b_path}: {len(oa)} particles, t = {a['attrs']['time']:.6g} / "
          f"{b['attrs']['time']:.6g}")
    for k in ("x", "v", "rho", "e", "p"):
        fa, fb = a[k][oa], b[k][ob]
        scale = np.abs(fa).max()
        d = np.abs(fa - fb)
        print(f"  {k:4s} max |diff| / max |f| = {d.max() / scale:.3e}   mean = {d.mean() / scale:.3e}")
    vol = a["m"][oa] / a["rho"][oa]
    print(f"  L1(rho) difference = {float((vol * np.abs(a['rho'][oa] - b['rho'][ob])).sum()):.3e}")


if __name__ == "__main__":
    main(*sys.argv[1:3])
