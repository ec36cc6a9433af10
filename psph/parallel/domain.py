"""Slab decomposition along x, halo exchange, periodic images and migration.

Rank r owns the particles with ``cuts[r] <= x < cuts[r + 1]``; ``cuts`` has size + 1
entries (the outer ones are the box ends for a periodic x axis, -inf / +inf otherwise).

Contracts (ps is a :class:`psph.particles.ParticleSet`):

``migrate(ps)``
    before: owned particles anywhere (after a drift, or after new cuts); halos ignored.
    after:  positions wrapped into the box on periodic axes; every particle is owned by
            the rank of its slab; ids, fields, dv, de travel with it; no halos.
``exchange_halos(ps, width=H)``
    before: no halos; owned particles inside this rank's slab.
    after:  ``[n_owned, n)`` holds a copy (the fields HALO_FIELDS that the pair loops
            read; dv and de are 0 there) of every particle (own or
            other ranks', periodic images included) within ``width`` of this rank's
            slab (H, or the adaptive search radius: at least every H_a near the cut),
            positions shifted by the box length where it came across a periodic face.
            The send/receive plan is kept for ``update_halos``. A slab thinner than H
            simply sends to several ranks.
``update_halos(ps, fields)``
    before: ``exchange_halos`` ran and the owned values of ``fields`` changed since.
    after:  halo copies of ``fields`` equal their source particles' values.

Periodic y and z are handled without communication (the slabs span them): each rank
images its owned and x-halo particles across those faces itself.

Messages: every exchange (migration, halos, halo update) packs the fields it sends into
one float64 buffer per destination rank (ids and kinds are exact in float64), so one
alltoallv carries them all, instead of one per field.
"""
from __future__ import annotations

import numpy as np

from ..particles import FIELDS, array_module, to_host

#: the fields a halo copy carries: what the pair loops read of a neighbour
HALO_FIELDS = ("x", "v", "m", "e", "rho", "p", "c", "id", "kind", "H", "zeta")


def _width(arr) -> int:
    return arr.shape[1] if arr.ndim == 2 else 1


def pack(arrays, names, idx):
    """Rows ``idx`` of the named arrays side by side in one float64 (k, columns)
    array (a vector field takes dim columns)."""
    xp = array_module(arrays[names[0]])
    k = len(idx)
    cols = [arrays[n][idx].reshape(k, _width(arrays[n])).astype(np.float64, copy=False)
            for n in names]
    return xp.concatenate(cols, axis=1)


def unpack(buf, names, like):
    """The named arrays of a packed buffer, each with the dtype and trailing shape of
    ``like[name]``."""
    out, c = {}, 0
    for n in names:
        ref = like[n]
        w = _width(ref)
        col = buf[:, c:c + w]
        out[n] = (col if ref.ndim == 2 else col[:, 0]).astype(ref.dtype)
        c += w
    return out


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
        with np.errstate(invalid="ignore"):  # -inf/inf ends: inf - inf is nan, not < 0
            decreasing = np.any(np.diff(cuts) < 0)
        if len(cuts) != self.comm.size + 1 or decreasing:
            raise ValueError(f"cuts must be {self.comm.size + 1} non-decreasing values")
        if not self.periodic[0]:
            cuts[0], cuts[-1] = -np.inf, np.inf
        else:
            cuts[0], cuts[-1] = self.lo[0], self.hi[0]
        self.cuts = cuts

    def rank_of(self, x0):
        """Owning rank of x coordinates (numpy or cupy array)."""
        xp = array_module(x0)
        r = xp.searchsorted(xp.asarray(self.cuts), x0, side="right") - 1
        return xp.clip(r, 0, self.comm.size - 1)

    def _alltoallv(self, parts):
        """Exchange per-rank arrays; device arrays are staged through host memory (the
        MPI library is not assumed CUDA-aware)."""
        xp = array_module(parts[0])
        if self.comm.size == 1:
            return parts
        got = self.comm.alltoallv([to_host(p) for p in parts])
        return [xp.asarray(g) for g in got]

    # -- migration ---------------------------------------------------------------
    def wrap(self, ps) -> None:
        """Wrap owned positions into the box on periodic axes."""
        x = ps.x[: ps.n_owned]
        xp = array_module(x)
        for a in range(self.dim):
            if self.periodic[a]:
                x[:, a] = self.lo[a] + xp.mod(x[:, a] - self.lo[a], self.L[a])
                # mod can return L itself for tiny negative arguments
                x[:, a] = xp.where(x[:, a] >= self.hi[a], self.lo[a], x[:, a])

    def migrate(self, ps) -> int:
        """Send owned particles that left this rank's slab to their owner; returns the
        number sent (see the module contract)."""
        ps.drop_halos()
        self.wrap(ps)
        if self.comm.size == 1:
            return 0
        xp = ps.xp
        dest = self.rank_of(ps.x[:, 0])
        me = self.comm.rank
        keep = xp.flatnonzero(dest == me)
        leaving_dest = dest[dest != me]
        gone = ps.take_owned(keep)
        order = xp.argsort(leaving_dest, kind="stable") if xp is np else xp.argsort(leaving_dest)
        counts = to_host(xp.bincount(leaving_dest, minlength=self.comm.size))
        bounds = np.concatenate([[0], np.cumsum(counts)])
        names = tuple(FIELDS)
        buf = pack(gone, names, order)
        parts = [buf[bounds[r]:bounds[r + 1]] for r in range(self.comm.size)]
        ps.add_owned(unpack(xp.concatenate(self._alltoallv(parts)), names, gone))
        return int(len(leaving_dest))

    # -- halos -------------------------------------------------------------------
    def exchange_halos(self, ps, width=None) -> None:
        """Build the halo plan and fill the halos (see the module contract)."""
        assert ps.n == ps.n_owned, "exchange_halos needs a set without halos"
        H = self.H if width is None else float(width)
        for a in range(self.dim):
            if self.periodic[a] and self.L[a] <= 2 * H:
                raise ValueError(f"periodic axis {a} is {self.L[a]:g} long, it must be longer "
                                 f"than twice the halo width {H:g} (2 H)")
        self.width = H
        size, me = self.comm.size, self.comm.rank
        if size == 1 and not any(self.periodic):
            self._plan = None  # one rank, no periodic face: no halo at all
            return
        xp = ps.xp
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
            kmax = int(span.max()) if len(span) else -1
            for k in range(kmax + 1):
                sel = xp.flatnonzero(span >= k)
                dest = r_first[sel] + k
                hit = (dest != me) | (s != 0.0)
                # half-open slabs: a copy is needed only if within H of the slab
                sel, dest = sel[hit], dest[hit]
                cuts = xp.asarray(self.cuts)
                lo_d = cuts[dest] - H
                hi_d = cuts[dest + 1] + H
                inside = (xs[sel] >= lo_d) & (xs[sel] < hi_d)
                sel, dest = sel[inside], dest[inside]
                for r in to_host(xp.unique(dest)).tolist():
                    pick = sel[dest == r]
                    idx_parts[r].append(pick)
                    shift_parts[r].append(s)
        send_idx = [xp.concatenate(p) if p else xp.zeros(0, np.int64) for p in idx_parts]
        send_shift = [xp.concatenate([xp.full(len(i), s) for i, s in zip(p, sh)])
                      if p else xp.zeros(0) for p, sh in zip(idx_parts, shift_parts)]
        arrays = {name: getattr(ps, name) for name in FIELDS}
        parts = [pack(arrays, HALO_FIELDS, i) for i in send_idx]
        for buf, s in zip(parts, send_shift):
            buf[:, 0] += s  # x comes first: its column 0 is x
        got = xp.concatenate(self._alltoallv(parts))
        halo = unpack(got, HALO_FIELDS, arrays)
        for name in FIELDS:
            if name not in halo:
                a = arrays[name]
                halo[name] = xp.zeros((len(got),) + a.shape[1:], a.dtype)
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
            xp = ps.xp
            xa = ps.x[:, a]
            for s, near in ((self.L[a], xa < self.lo[a] + self.width),
                            (-self.L[a], xa >= self.hi[a] - self.width)):
                src = xp.flatnonzero(near)
                img = ps.subset(src)
                img["x"][:, a] += s
                blocks.append((src, a, s))
                n_owned = ps.n_owned
                for name in FIELDS:
                    setattr(ps, name, xp.concatenate([getattr(ps, name), img[name]]))
                ps.n_owned = n_owned
        return blocks

    def update_halos(self, ps, fields) -> None:
        """Refresh halo copies of ``fields`` from their sources (see the contract)."""
        if self._plan is None:
            return
        send_idx, n_recv, images = self._plan
        n0 = ps.n_owned
        names = tuple(fields)
        if not names:
            return
        arrays = {name: getattr(ps, name) for name in names}
        got = ps.xp.concatenate(self._alltoallv([pack(arrays, names, i) for i in send_idx]))
        recv = unpack(got, names, arrays)
        for name in names:
            arr = arrays[name]
            arr[n0: n0 + n_recv] = recv[name]
            pos = n0 + n_recv
            for src, _, _ in images:
                arr[pos: pos + len(src)] = arr[src]
                pos += len(src)
