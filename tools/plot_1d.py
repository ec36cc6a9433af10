"""Profiles of a 1D snapshot (rho, v, p, e against x) with the exact or reference
solution of its scene; several snapshots overlay (e.g. KD vs DF).

    python tools/plot_1d.py OUT1/snap_0001.h5 [OUT2/snap_0001.h5 ...] -o fig.png
        [--xlim LO HI] [--label NAME ...]
"""
from __future__ import annotations

import argparse

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from psph.config import Config  # noqa: E402
from psph.io.snapshot import read_snapshot  # noqa: E402
from psph.particles import FLUID  # noqa: E402
from psph.scenes import get_scene  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("snapshots", nargs="+")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--xlim", nargs=2, type=float)
    ap.add_argument("--label", action="append")
    args = ap.parse_args(argv)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True)
    names = ("rho", "v", "p", "e")
    ref_done = False
    for k, path in enumerate(args.snapshots):
        s = read_snapshot(path)
        a = s["attrs"]
        cfg = Config(a["config"])
        scene = get_scene(a["scene"])(cfg)
        fluid = s["kind"] == FLUID
        x = s["x"][fluid, 0]
        o = np.argsort(x)
        x = x[o]
        vals = {"rho": s["rho"][fluid][o], "v": s["v"][fluid, 0][o], "p": s["p"][fluid][o],
                "e": s["e"][fluid][o]}
        label = (args.label[k] if args.label and k < len(args.label)
                 else f"{a['scheme']} {a['kernel']}")
        if not ref_done:
            xr = np.linspace(x.min(), x.max(), 4000)
            ref = scene.reference(xr, float(a["time"]))
            if ref is not None:
                for ax, n in zip(axes.flat, names):
                    ax.plot(xr, ref[n], "k-", lw=1.0, label="reference")
            ref_done = True
        for ax, n in zip(axes.flat, names):
            ax.plot(x, vals[n], ".", ms=2.0, label=label)
    for ax, n in zip(axes.flat, names):
        ax.set_ylabel(n)
        if args.xlim:
            ax.set_xlim(*args.xlim)
    for ax in axes[1]:
        ax.set_xlabel("x")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{a['scene']}, t = {float(a['time']):.3g}")
    fig.tight_layout()
    fig.savefig(args.output, dpi=120)
    print(args.output)


if __name__ == "__main__":
    main()
