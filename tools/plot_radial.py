"""Radial profiles of a 3D spherical run against its exact or reference solution.

    python tools/plot_radial.py out/sphere/snap_0001.h5 [-o sphere.png] [--bins 60]

Four panels, rho, v_r, p, e against r (as Fig. 3 of Davydov et al. 2025): every fluid
particle as a small dot, the mass-weighted mean in radial bins, and the scene's solution
as a line: the exact gas-ball solution for ``sphere``, the 1D finite-volume reference for
``sod_spherical`` (stored at t = 0.2 only; other times get no line). The solution comes
from the scene class itself (``Scene.reference``) with the config saved in the snapshot,
so the plot and the metrics use the same curve. For ``sphere`` a dashed line marks the
exact radius R(t), and an inset shows the outer shell, where the vacuum edge
oscillates. Writes a PNG (default: next to the snapshot, ``<name>_radial.png``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def radial_profile(r, f, w, edges):
    """Weighted mean of f in the radial bins ``edges`` (NaN where empty)."""
    k = np.searchsorted(edges, r, side="right") - 1
    ok = (k >= 0) & (k < len(edges) - 1)
    sw = np.bincount(k[ok], w[ok], minlength=len(edges) - 1)
    swf = np.bincount(k[ok], w[ok] * f[ok], minlength=len(edges) - 1)
    swr = np.bincount(k[ok], w[ok] * r[ok], minlength=len(edges) - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return swr / sw, swf / sw


def _edge_inset(ax, d, rg, ref, R, r_max, edges):
    """Zoom on the density of the outer shell r > 0.75 R, where the vacuum edge
    oscillates; the main panel gets head room above the data for it."""
    lo = 0.75 * R
    _, fb = radial_profile(d["r"], d["rho"], d["m"], edges)
    top = np.nanmax(fb)
    if ref is not None:
        top = max(top, float(np.max(ref["rho"])))
    ax.set_ylim(0.0, 2.1 * top)
    ins = ax.inset_axes([0.06, 0.56, 0.5, 0.4])
    s2 = (d["r"] > lo) & (d["r"] < r_max)
    ins.plot(d["r"][s2], d["rho"][s2], ",", color="0.4", rasterized=True)
    rb, fb = radial_profile(d["r"], d["rho"], d["m"], np.linspace(lo, r_max, 40))
    ins.plot(rb, fb, "-", lw=1, color="C0")
    if ref is not None:
        keep = rg > lo
        ins.plot(rg[keep], ref["rho"][keep], "-", lw=1, color="C3")
    ins.axvline(R, ls="--", lw=0.8, color="k")
    ins.set_xlim(lo, r_max)
    ins.tick_params(labelsize=7)
    ins.set_title(r"$\rho$ near the vacuum edge", fontsize=8)


def load(path):
    from psph.config import Config
    from psph.diagnostics_radial import radial
    from psph.io.snapshot import read_snapshot
    from psph.particles import FLUID
    from psph.scenes import get_scene
    snap = read_snapshot(path)
    attrs = snap["attrs"]
    cls = get_scene(attrs["scene"])
    scene = cls(Config(attrs["config"]))
    fluid = snap["kind"] == FLUID
    r, vr = radial(snap["x"][fluid], snap["v"][fluid])
    data = {"r": r, "rho": snap["rho"][fluid], "v_r": vr, "p": snap["p"][fluid],
            "e": snap["e"][fluid], "m": snap["m"][fluid]}
    return scene, attrs, data


def plot(path, out=None, bins=60, r_max=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scene, attrs, d = load(path)
    t = float(attrs["time"])
    cfg = scene.cfg
    is_sphere = attrs["scene"] == "sphere"
    R = float(scene.exact.R(t)) if is_sphere else None
    if r_max is None:
        r_max = 1.15 * max(R, d["r"].max()) if is_sphere else cfg.r_window
    edges = np.linspace(0.0, r_max, bins + 1)
    rg = np.linspace(0.0, r_max, 1200)
    ref = scene.reference(np.stack([rg, 0 * rg, 0 * rg], axis=1), t)
    if ref is not None and "v_r" not in ref:
        ref = {**ref, "v_r": ref["v"]}
    labels = {"rho": r"$\rho$", "v_r": r"$v_r$", "p": r"$p$", "e": r"$e$"}
    fig, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True)
    sel = d["r"] < r_max
    dots = {"marker": "," if sel.sum() > 30_000 else ".", "ms": 1.5, "ls": ""}  # pixels for many
    for ax, f in zip(axes.ravel(), ("rho", "v_r", "p", "e")):
        ax.plot(d["r"][sel], d[f][sel], **dots, color="0.55", alpha=0.5, rasterized=True)
        rb, fb = radial_profile(d["r"], d[f], d["m"], edges)
        ax.plot(rb, fb, "o-", ms=3, lw=1, color="C0")
        if ref is not None:
            ax.plot(rg, ref[f], "-", lw=1.3, color="C3")
        if R is not None:
            ax.axvline(R, ls="--", lw=0.8, color="k")
        ax.set_ylabel(labels[f])
        ax.grid(alpha=0.3)
    if is_sphere:
        _edge_inset(axes[0, 0], d, rg, ref, R, r_max, edges)
    handles = [plt.Line2D([], [], ls="", marker=".", color="0.55", label=f"particles ({sel.sum()})"),
               plt.Line2D([], [], marker="o", ms=3, lw=1, color="C0", label="bin mean (mass-weighted)")]
    if ref is not None:
        handles.append(plt.Line2D([], [], lw=1.3, color="C3",
                                  label="exact" if is_sphere else "FV reference"))
    if R is not None:
        handles.append(plt.Line2D([], [], ls="--", lw=0.8, color="k", label="R(t)"))
    axes[0, 1].legend(handles=handles, fontsize=8, loc="upper left")
    for ax in axes[1]:
        ax.set_xlabel("r")
    title = (f"{attrs['scene']}  {attrs['scheme']} {attrs['kernel']}  N = {len(d['r'])}  "
             f"H = {cfg.H:.4g}  t = {t:.4g}")
    if R is not None:
        R_sph = np.sqrt(5.0 / 3.0 * np.average(d["r"] ** 2, weights=d["m"]))
        title += f"  R(t) = {R:.4f}, R_sph/R - 1 = {R_sph / R - 1:+.2e}"
    elif ref is None:
        title += "  (no reference at this time)"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out) if out else Path(path).with_name(Path(path).stem + "_radial.png")
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("snapshot")
    ap.add_argument("-o", "--output", help="PNG path (default: <snapshot>_radial.png)")
    ap.add_argument("--bins", type=int, default=60, help="radial bins of the mean (default 60)")
    ap.add_argument("--r-max", type=float, default=None, help="largest radius shown")
    args = ap.parse_args(argv)
    out = plot(args.snapshot, args.output, args.bins, args.r_max)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
