"""Radial diagnostics of spherically symmetric 3D scenes (``sphere``, ``sod_spherical``).

Everything here works on one rank's owned particles and returns *partial sums* in the
scene-metric format ``{name: (op, value)}`` (op 'sum', 'min' or 'max'; value a number or a
numpy array), which the driver reduces over ranks before the scene's ``finish_metrics``
turns them into numbers. Nothing here gathers particles or knows about MPI, and every
sum is over a fixed set of bins, so the reduced result does not depend on how the
particles are split between ranks (beyond rounding).

Pieces:
    fcc_lattice(dx, r_lo, r_hi)   face-centred cubic points with r_lo <= r < r_hi
    fcc_planes / fcc_slab         the same points plane by plane in x: counts per plane
                                  (for slab cuts) and the points of one slab only
    radial(x, v)                  r = |x|, v_r = v . x / r (0 at r = 0)
    direction_bins(x, ...)        equal-area direction cells (bands in cos theta x phi)
    binned_terms / finish_binned  weighted mean and spread of fields per bin
"""
from __future__ import annotations

import numpy as np

#: the four points of the fcc cubic cell, in units of the cell side
_FCC_BASIS = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5], [0.0, 0.5, 0.5]])


def fcc_lattice(dx: float, r_lo: float, r_hi: float) -> np.ndarray:
    """Points of a face-centred cubic lattice with a site at the origin and mean spacing
    ``dx`` (volume per point dx^3, cubic cell side 4^(1/3) dx, nearest neighbours at
    4^(1/3)/sqrt(2) dx = 1.1225 dx), kept where r_lo <= |x| < r_hi. The set has the cubic
    point symmetry (and inversion) about the origin. Returns (n, 3), sorted by radius."""
    a = 4.0 ** (1.0 / 3.0) * dx
    n = int(np.ceil(r_hi / a)) + 1
    i = np.arange(-n, n + 1, dtype=float)
    cells = np.stack(np.meshgrid(i, i, i, indexing="ij"), axis=-1).reshape(-1, 3)
    x = ((cells[:, None, :] + _FCC_BASIS[None]) * a).reshape(-1, 3)
    r = np.sqrt((x * x).sum(axis=1))
    keep = (r >= r_lo) & (r < r_hi)
    x, r = x[keep], r[keep]
    return np.ascontiguousarray(x[np.argsort(r, kind="stable")])


def _fcc_plane(a: float, n: int, k: int):
    """Points of lattice plane k (x = k a / 2) of the fcc lattice of cell side a, cells
    -n..n in y and z, in a fixed order (y cell, z cell, basis point)."""
    i = np.arange(-n, n + 1, dtype=float)
    jy, jz = (g.ravel() for g in np.meshgrid(i, i, indexing="ij"))
    # the two basis points in this plane: (0,0), (.5,.5) for even k, (.5,0), (0,.5) odd
    off = ((0.0, 0.0), (0.5, 0.5)) if k % 2 == 0 else ((0.5, 0.0), (0.0, 0.5))
    y = np.stack([(jy + oy) * a for oy, _ in off], axis=1).ravel()
    z = np.stack([(jz + oz) * a for _, oz in off], axis=1).ravel()
    x = np.full(len(y), k * (0.5 * a))
    return x, y, z


def _fcc_size(dx, r_hi):
    a = 4.0 ** (1.0 / 3.0) * dx
    return a, int(np.ceil(r_hi / a)) + 1


def fcc_planes(dx: float, r_lo: float, r_hi: float):
    """The points of :func:`fcc_slab` plane by plane: (x of each lattice plane, number
    of points with r_lo <= r < r_hi in it, their sum of r^2). O(N^(2/3)) memory: what a
    rank needs to place slab cuts before any rank builds its particles."""
    a, n = _fcc_size(dx, r_hi)
    ks = np.arange(-2 * n, 2 * n + 2)
    xs, counts, r2s = [], [], []
    for k in ks:
        x, y, z = _fcc_plane(a, n, int(k))
        r2 = x * x + y * y + z * z
        keep = (r2 >= r_lo * r_lo) & (r2 < r_hi * r_hi)
        xs.append(x[0])
        counts.append(int(keep.sum()))
        r2s.append(float(r2[keep].sum()))
    return np.array(xs), np.array(counts, dtype=np.int64), np.array(r2s)


def fcc_slab(dx: float, r_lo: float, r_hi: float, x_lo=-np.inf, x_hi=np.inf):
    """The points of :func:`fcc_lattice` (same set) whose x lies in [x_lo, x_hi), in
    plane-major order (planes by ascending x, a fixed order inside each), and the
    index of the first one in that order over the whole set: the points of adjacent
    slabs concatenate to the points of their union, so a point's index is the same
    however the set is cut. Memory O(points in the slab)."""
    a, n = _fcc_size(dx, r_hi)
    out, first = [], 0
    for k in range(-2 * n, 2 * n + 2):
        x, y, z = _fcc_plane(a, n, k)
        r2 = x * x + y * y + z * z
        keep = (r2 >= r_lo * r_lo) & (r2 < r_hi * r_hi)
        if x[0] < x_lo:
            first += int(keep.sum())
            continue
        if x[0] >= x_hi:
            break
        out.append(np.stack([x[keep], y[keep], z[keep]], axis=1))
    pts = np.concatenate(out) if out else np.zeros((0, 3))
    return np.ascontiguousarray(pts), first


def radial(x: np.ndarray, v: np.ndarray):
    """Radius r = |x| and radial velocity v_r = v . x / r of particles about the origin
    (v_r = 0 for a particle exactly at r = 0)."""
    r = np.sqrt((x * x).sum(axis=1))
    vdotx = (v * x).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        vr = np.where(r > 0.0, vdotx / np.where(r > 0.0, r, 1.0), 0.0)
    return r, vr


def _rotation(a, b, c):
    """R_z(c) R_y(b) R_z(a)."""
    def rz(t):
        return np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[np.cos(b), 0.0, np.sin(b)], [0.0, 1.0, 0.0], [-np.sin(b), 0.0, np.cos(b)]])
    return rz(c) @ ry @ rz(a)


#: frame of the direction cells: a generic rotation, so that no lattice plane or axis
#: lies on a cell boundary (on a boundary, a rounding-level displacement, e.g. from a
#: different order of the sums on another number of ranks, would flip the cell)
_DIR_FRAME = _rotation(0.3141, 0.6931, 0.2718)


def direction_bins(x: np.ndarray, n_bands: int = 4, n_phi: int = 8) -> np.ndarray:
    """Index of the direction cell of each particle: ``n_bands`` bands of equal width in
    cos(theta) (so equal area) times ``n_phi`` sectors in phi, n_bands * n_phi cells of
    equal solid angle, in a frame rotated generically against the coordinate axes (see
    ``_DIR_FRAME``). With the default 4 x 8 the cells are about 37 degrees across, fine
    enough to tell the lattice axes from the diagonals."""
    x = x @ _DIR_FRAME.T
    r = np.sqrt((x * x).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        mu = np.where(r > 0.0, x[:, 2] / np.where(r > 0.0, r, 1.0), 0.0)
    band = np.clip(((mu + 1.0) * 0.5 * n_bands).astype(np.int64), 0, n_bands - 1)
    phi = np.arctan2(x[:, 1], x[:, 0])  # (-pi, pi]
    sector = np.clip(((phi + np.pi) / (2.0 * np.pi) * n_phi).astype(np.int64), 0, n_phi - 1)
    return band * n_phi + sector


def bin_index(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin of each value for bins [edges[k], edges[k+1]); -1 outside [edges[0], edges[-1])."""
    k = np.searchsorted(edges, values, side="right") - 1
    return np.where((k >= 0) & (k < len(edges) - 1), k, -1)


def binned_terms(prefix: str, index: np.ndarray, n_bins: int, weight: np.ndarray,
                 fields: dict) -> dict:
    """Partial sums per bin: sum w, sum w f and sum w f^2 of each field (arrays of length
    n_bins); particles with index -1 are left out. Reduce with 'sum'."""
    ok = index >= 0
    k, w = index[ok], weight[ok]
    out = {f"{prefix}w": ("sum", np.bincount(k, w, minlength=n_bins).astype(float)),
           f"{prefix}n": ("sum", np.bincount(k, minlength=n_bins).astype(float))}
    for name, f in fields.items():
        f = np.asarray(f)[ok]
        out[f"{prefix}wf_{name}"] = ("sum", np.bincount(k, w * f, minlength=n_bins))
        out[f"{prefix}wf2_{name}"] = ("sum", np.bincount(k, w * f * f, minlength=n_bins))
    return out


def finish_binned(prefix: str, terms: dict, names) -> dict:
    """Weighted mean and standard deviation per bin from the reduced sums of
    :func:`binned_terms`; empty bins give NaN. Returns {name: mean array,
    name + '_std': std array, 'count': particles per bin}."""
    w = np.asarray(terms[f"{prefix}w"], float)
    out = {"count": np.asarray(terms[f"{prefix}n"], float)}
    with np.errstate(invalid="ignore", divide="ignore"):
        for name in names:
            mean = np.asarray(terms[f"{prefix}wf_{name}"]) / w
            var = np.asarray(terms[f"{prefix}wf2_{name}"]) / w - mean * mean
            out[name] = np.where(w > 0, mean, np.nan)
            out[name + "_std"] = np.where(w > 0, np.sqrt(np.maximum(var, 0.0)), np.nan)
    return out


def listify(d: dict) -> dict:
    """Arrays to lists and NaN to None, so a metrics dict goes into JSON as it is."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = listify(v)
        elif isinstance(v, np.ndarray):
            out[k] = [None if not np.isfinite(a) else float(a) for a in v.ravel()]
        else:
            out[k] = v
    return out
