"""ParticleSet: the particles of one rank as a struct of arrays.

Layout contract (every stage relies on it):
    [0, n_owned)      owned particles: this rank integrates them and writes them out
    [n_owned, n)      halo copies (other ranks' particles and periodic images), rebuilt
                      every step by :mod:`psph.parallel.domain`; read-only for physics

Fields (names as in the equations and in the HDF5 snapshots):
    x (n, d) position   v (n, d) velocity   m mass   e specific internal energy
    rho density         p pressure          c sound speed
    id  int64 global particle id, kept through migration
    kind uint8: FLUID (integrated) or FROZEN (buffer particles keep their initial rho,
         p, c, e, v; they act as a boundary, drifting with their constant v)
    dv (n, d), de: the right-hand side of the last evaluation (meaningful for owned
         particles; part of the integrator's state, so it migrates and is stored in
         snapshots for bit-identical restarts)
    H    support radius of the particle: cfg.H everywhere (h_mode = fixed), or its own
         H_a from the density closure (h_mode = adaptive; the next step's starting guess,
         so it is stored in snapshots)
    zeta grad-h factor of the adaptive KD force, grad_a W_ab(H_a) + zeta_a grad_a
         W~_ab(H_a) (W~ the base kernel; see psph.schemes.common.density_adaptive);
         0 in fixed mode; recomputed every evaluation, not stored
    hdot d ln H_a / dt between the last two evaluations (h_mode = adaptive, h_predict;
         0 in fixed mode, at the start and for FROZEN particles): the driver starts the
         next closure from H_a (1 + dt hdot), so it is stored in snapshots
         (psph.driver.Simulation._h_rate; during an evaluation it holds the H_a before
         the prediction)
    av_s AV switch factor s_a of av_switch = balsara (alpha_ab = alpha (s_a + s_b) / 2,
         psph.schemes.common.balsara_switch); 1 (constant alpha) otherwise and for
         FROZEN particles; recomputed every evaluation, not stored

Arrays are numpy here; a GPU backend holds the same names as device arrays.
"""
from __future__ import annotations

import numpy as np

FLUID = 0
FROZEN = 1

#: per-particle fields and their dtype; vector fields have shape (n, d)
FIELDS = {
    "x": "vec", "v": "vec", "m": "f8", "e": "f8", "rho": "f8", "p": "f8", "c": "f8",
    "id": "i8", "kind": "u1", "dv": "vec", "de": "f8", "H": "f8", "zeta": "f8",
    "av_s": "f8", "hdot": "f8",
}
#: fields written to snapshots, in this order
SNAPSHOT_FIELDS = ("x", "v", "m", "rho", "e", "p", "id", "kind", "dv", "de", "H", "hdot")
#: snapshot fields an older snapshot may lack (read as 0: a restart from it predicts
#: no H_a change for its first closure)
OPTIONAL_FIELDS = ("hdot",)


def array_module(a):
    """numpy, or cupy for a cupy array (cupy is imported only if such an array exists)."""
    if type(a).__module__.startswith("cupy"):
        import cupy
        return cupy
    return np


def to_host(a):
    """A numpy copy (or the array itself) of a numpy or cupy array."""
    return a.get() if array_module(a) is not np else np.asarray(a)


class ParticleSet:
    """Struct of arrays with owned particles first and halos after (see module doc)."""

    def __init__(self, dim: int, **arrays):
        self.dim = dim
        n = len(arrays["x"])
        for name, kind in FIELDS.items():
            if name in arrays:
                a = np.ascontiguousarray(arrays[name])
            elif name == "id":
                a = np.arange(n, dtype=np.int64)
            elif name == "kind":
                a = np.zeros(n, dtype=np.uint8)
            elif name == "av_s":
                a = np.ones(n)
            else:
                a = np.zeros((n, dim) if kind == "vec" else n)
            if kind == "vec":
                a = a.reshape(n, dim).astype(np.float64, copy=False)
            else:
                a = a.astype(kind, copy=False)
            if len(a) != n:
                raise ValueError(f"field {name!r} has {len(a)} entries, x has {n}")
            setattr(self, name, a)
        self.n_owned = n

    @property
    def xp(self):
        return array_module(self.x)

    def to(self, xp) -> None:
        """Move every array to numpy or cupy (``xp``) in place."""
        conv = to_host if xp is np else xp.asarray
        for name in FIELDS:
            setattr(self, name, conv(getattr(self, name)))

    def host_copy(self) -> "ParticleSet":
        """A numpy ParticleSet of the owned particles (for diagnostics and output)."""
        n = self.n_owned
        return ParticleSet(self.dim, **{k: to_host(getattr(self, k)[:n]) for k in FIELDS})

    @property
    def n(self) -> int:
        return len(self.x)

    @property
    def n_halo(self) -> int:
        return self.n - self.n_owned

    def owned(self, name):
        """View of the owned part of field ``name``."""
        return getattr(self, name)[: self.n_owned]

    def drop_halos(self) -> None:
        """Truncate every field to the owned particles: views of the leading rows (still
        C-contiguous; the halo rows are freed when append_halos makes new arrays), no
        copy, and nothing at all without halos (on a GPU the copies were a pass over
        every field each step)."""
        if self.n == self.n_owned:
            return
        for name in FIELDS:
            setattr(self, name, getattr(self, name)[: self.n_owned])

    def append_halos(self, halo: dict) -> None:
        """Append halo copies (a dict of field arrays, all fields present) after the
        owned particles. Previous halos must have been dropped."""
        assert self.n == self.n_owned, "append_halos after drop_halos only"
        xp = self.xp
        for name in FIELDS:
            setattr(self, name, xp.concatenate([getattr(self, name), halo[name]]))

    def take_owned(self, keep: np.ndarray) -> dict:
        """Keep the owned particles selected by index array ``keep`` (in that order);
        return the others (as a dict of arrays) for migration. Halos are dropped."""
        self.drop_halos()
        gone = self.xp.ones(self.n_owned, bool)
        gone[keep] = False
        out = {name: getattr(self, name)[gone] for name in FIELDS}
        for name in FIELDS:
            setattr(self, name, getattr(self, name)[keep])
        self.n_owned = len(self.x)
        return out

    def add_owned(self, arrays: dict) -> None:
        """Append migrated particles to the owned part. Halos must have been dropped."""
        assert self.n == self.n_owned
        xp = self.xp
        for name in FIELDS:
            a = arrays[name]
            if FIELDS[name] == "vec":
                a = a.reshape(-1, self.dim)
            setattr(self, name, xp.concatenate([getattr(self, name), a]))
        self.n_owned = len(self.x)

    def subset(self, idx) -> dict:
        """All fields of particles ``idx`` as a dict of arrays (copies)."""
        return {name: getattr(self, name)[idx] for name in FIELDS}
