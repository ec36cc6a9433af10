"""Slab decomposition along x, halo exchange, periodic images and migration.

Rank r owns the particles with ``cuts[r] <= x < cuts[r + 1]``; ``cuts`` has size + 1
entries (the outer ones are the box ends for a periodic x axis, -inf / +inf otherwise).

Contracts (ps is a :class:`psph.particles.ParticleSet`):

``migrate(ps)``
    before: owned particles anywhere (after a drift, or after new cuts); halos ignored.
    after:  positions wrapped into the box on periodic axes; every particle is owned by
            the rank of its slab; ids, fields, dv, de travel with it; no halos.
``exchange_halos(ps)``
    before: no halos; owned particles inside this rank's slab.
    after:  ``[n_owned, n)`` holds a copy, with all fields, of every particle (own or
            other ranks', periodic images included) within H of this rank's slab,
            positions shifted by the box length where it came across a periodic face.
            The send/receive plan is kept for ``update_halos``. A slab thinner than H
            simply sends to several ranks.
``update_halos(ps, fields)``
    before: ``exchange_halos`` ran and the owned values of ``fields`` changed since.
    after:  halo copies of ``fields`` equal their source particles' values.

Periodic y and z are handled without communication (the slabs span them): each rank
images its owned and x-halo particles across those faces itself.
"""
from __future__ import annotations

import numpy as np

from ..particles import FIELDS


class Domain:
    def __init__(self, comm, dim, box_lo, box_hi, periodic, H, cuts=None):
        self.comm = comm
        self.dim = dim
        self.lo = np.asarray(box_lo, float)
        self.hi = np.asarray(box_hi, float)
        self.periodic = tuple(bool(p) for p in periodic)
        self.L = self.hi - self.lo
        self.H = H
        for a in range(dim):
            if self.periodic[a] and self.L[a] <= 2 * H:
                raise ValueError(f"periodic axis {a} is {self.L[a]:g} long, it must be longer "
                                 f"than 2 H = {2 * H:g}")
        if cuts is None:
            cuts = self.uniform_cuts()
        self.set_cuts(cuts)
        self._plan = None

    # -- cuts --------------------------------------------------------------------
    def uniform_cuts(self):
        """Equal-width slabs of a finite x extent; on an open axis all interior cuts sit
        at 0 until the driver sets cuts from the particles."""
        size = self.comm.size
        if not (np.isfinite(self.lo[0]) and np.isfinite(self.hi[0])):
            return np.concatenate([[-np.inf], np.zeros(size - 1), [np.inf]])
        return np.linspace(self.lo[0], self.hi[0], size + 1)

    def set_cuts(self, cuts):
        cuts = np.array(cuts, float)
        if len(cuts) != self.comm.size + 1 or np.any(np.diff(cuts) < 0):
            raise ValueError(f"cuts must be {self.comm.size + 1} non-decreasing values")
        if not self.periodic[0]:
            cuts[0], cuts[-1] = -np.inf, np.inf
        else:
            cuts[0], cuts[-1] = self.lo[0], self.hi[0]
        self.cuts = cuts

    def rank_of(self, x0):
        """Owning rank of x coordinates (array)."""
        r = np.searchsorted(self.cuts, x0, side="right") - 1
        return np.clip(r, 0, self.comm.size - 1)

    # -- migration ---------------------------------------------------------------
    def wrap(self, ps) -> None:
        """Wrap owned positions into the box on periodic axes."""
        x = ps.x[: ps.n_owned]
        for a in range(self.dim):
            if self.periodic[a]:
                x[:, a] = self.lo[a] + np.mod(x[:, a] - self.lo[a], self.L[a])
                # mod can return L itself for tiny negative arguments
                x[:, a] = np.where(x[:, a] >= self.hi[a], self.lo[a], x[:, a])

    def migrate(self, ps) -> int:
        """Send owned particles that left this rank's slab to their owner; returns the
        number sent (see the module contract)."""
        ps.drop_halos()
        self.wrap(ps)
        if self.comm.size == 1:
            return 0
        dest = self.rank_of(ps.x[:, 0])
        me = self.comm.rank
        keep = np.flatnonzero(dest == me)
        leaving_dest = dest[dest != me]
        gone = ps.take_owned(keep)
        order = np.argsort(leaving_dest, kind="stable")
        counts = np.bincount(leaving_dest, minlength=self.comm.size)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        received = {}
        for name, arr in gone.items():
            arr = arr[order]
            parts = [arr[bounds[r]:bounds[r + 1]] for r in range(self.comm.size)]
            received[name] = np.concatenate(self.comm.alltoallv(parts))
        ps.add_owned(received)
        return int(len(leaving_dest))

    # -- halos -------------------------------------------------------------------
    def exchange_halos(self, ps) -> None:
        """Build the halo plan and fill the halos (see the module contract)."""
        assert ps.n == ps.n_owned, "exchange_halos needs a set without halos"
        H, size, me = self.H, self.comm.size, self.comm.rank
        x0 = ps.x[:, 0]
        shifts = [0.0]
        if self.periodic[0]:
            shifts += [self.L[0], -self.L[0]]
        idx_parts = [[] for _ in range(size)]
        shift_parts = [[] for _ in range(size)]
        for s in shifts:
            xs = x0 + s
            r_first = self.rank_of(xs - H)
            r_last = self.rank_of(xs + H)
            # A particle within H of a face goes to every rank from r_first to r_last.
            span = r_last - r_first
            for k in range(int(span.max(initial=-1)) + 1):
                sel = np.flatnonzero(span >= k)
                dest = r_first[sel] + k
                hit = (dest != me) | (s != 0.0)
                # half-open slabs: a copy is needed only if within H of the slab
                sel, dest = sel[hit], dest[hit]
                lo_d = self.cuts[dest] - H
                hi_d = self.cuts[dest + 1] + H
                inside = (xs[sel] >= lo_d) & (xs[sel] < hi_d)
                sel, dest = sel[inside], dest[inside]
                for r in np.unique(dest):
                    pick = sel[dest == r]
                    idx_parts[r].append(pick)
                    shift_parts[r].append(np.full(len(pick), s))
        send_idx = [np.concatenate(p) if p else np.zeros(0, np.int64) for p in idx_parts]
        send_shift = [np.concatenate(p) if p else np.zeros(0) for p in shift_parts]
        halo = {}
        for name in FIELDS:
            arr = getattr(ps, name)
            parts = [arr[i] for i in send_idx]
            if name == "x":
                parts = [a.copy() for a in parts]
                for a, s in zip(parts, send_shift):
                    a[:, 0] += s
            halo[name] = np.concatenate(self.comm.alltoallv(parts)) if size > 1 else parts[0]
        ps.append_halos(halo)
        n_recv = ps.n - ps.n_owned
        images = self._periodic_images(ps)
        self._plan = (send_idx, n_recv, images)

    def _periodic_images(self, ps):
        """Image particles across periodic y and z faces, made locally; returns a list of
        (source indices, axis, shift) blocks in the order they were appended."""
        blocks = []
        for a in range(1, self.dim):
            if not self.periodic[a]:
                continue
            xa = ps.x[:, a]
            for s, near in ((self.L[a], xa < self.lo[a] + self.H),
                            (-self.L[a], xa >= self.hi[a] - self.H)):
                src = np.flatnonzero(near)
                img = ps.subset(src)
                img["x"][:, a] += s
                blocks.append((src, a, s))
                n_owned = ps.n_owned
                for name in FIELDS:
                    setattr(ps, name, np.concatenate([getattr(ps, name), img[name]]))
                ps.n_owned = n_owned
        return blocks

    def update_halos(self, ps, fields) -> None:
        """Refresh halo copies of ``fields`` from their sources (see the contract)."""
        send_idx, n_recv, images = self._plan
        n0 = ps.n_owned
        for name in fields:
            arr = getattr(ps, name)
            parts = [arr[i] for i in send_idx]
            recv = np.concatenate(self.comm.alltoallv(parts)) if self.comm.size > 1 else parts[0]
            arr[n0: n0 + n_recv] = recv
            pos = n0 + n_recv
            for src, _, _ in images:
                arr[pos: pos + len(src)] = arr[src]
                pos += len(src)
