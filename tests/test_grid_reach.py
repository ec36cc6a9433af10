"""The CPU grid's cut rows (``cpu_trim``, psph/backends/cpu.py): in adaptive mode the rows of
cells are sorted by x and each particle walks only the x range it can reach. The cut must
drop no pair (bit-identical sums against the uncut walk of the same sorted set) and the
x order may change the sums only by rounding (against the key-sorted grid)."""
import copy

import numpy as np
import pytest

from psph.backends.cpu import build_grid

from test_adaptive import adaptive_cfg, cloud, evaluate
from psph.particles import ParticleSet


def graded_set(dim, seed):
    """A jittered lattice compressed towards x = 0 (spacing and H vary 4x along x)."""
    n_side = {1: 120, 2: 20, 3: 9}[dim]
    x, m, rng = cloud(dim, n_side, seed)
    x[:, 0] = x[:, 0] ** 2  # dense at x = 0
    n = len(x)
    return ParticleSet(dim, x=x, v=rng.normal(0, 0.3, (n, dim)), m=m, e=rng.uniform(1, 2, n),
                       rho=np.ones(n), H=np.full(n, 3.0 / n_side))


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_cut_rows_keep_every_pair(dim):
    """Each cut row holds every candidate with |dx| < R_i and nothing else of the row
    beyond a few ulps of R_i."""
    rng = np.random.default_rng(dim)
    x = rng.uniform(0, 1, (400, dim))
    g = build_grid(x, 300, 0.2, sort_x=True)
    R = rng.uniform(0.01, 0.2, 300)
    lo, hi = g.reach(x[:300], R)
    assert (hi - lo).sum() < 0.7 * (g.hi - g.lo).sum()  # the cut drops candidates
    xs = x[g.order]
    for i in range(300):
        for k in range(g.lo.shape[1]):
            cand = np.arange(g.lo[i, k], g.hi[i, k])
            keep = cand[np.abs(xs[cand, 0] - x[i, 0]) < R[i]]
            got = np.arange(lo[i, k], hi[i, k])
            assert set(keep) <= set(got)
            assert np.all(np.abs(xs[got, 0] - x[i, 0]) <= R[i] * (1 + 1e-9))
            assert np.all(np.diff(xs[g.lo[i, k]:g.hi[i, k], 0]) >= 0)  # row sorted by x


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", ["KD", "DF"])
def test_cut_equals_uncut_walk(dim, scheme, monkeypatch):
    """cpu_trim on: the density, closure and rhs are those of the uncut walk of the same
    x-sorted grid, bit for bit; against the key-sorted grid (cpu_trim off) to rounding."""
    cfg = adaptive_cfg(kernel="C4O4", scheme=scheme, H=0.5, av=True, ac=True,
                       n_ngb={1: 9.0, 2: 30.0, 3: 80.0}[dim])
    ps0 = graded_set(dim, 10 + dim)
    ref_cut = copy.deepcopy(ps0)
    out_cut, _ = evaluate(ref_cut, cfg)
    # the uncut walk of the same order: reach() returns the rows as they are
    from psph.backends import cpu
    monkeypatch.setattr(cpu.Grid, "reach", lambda self, x, R: (self.lo, self.hi))
    monkeypatch.setattr(cpu.Grid, "rhs_reach", lambda self, x, Ha, Hs: (self.lo, self.hi))
    uncut = copy.deepcopy(ps0)
    out_uncut, _ = evaluate(uncut, cfg)
    n = ps0.n_owned
    for f in ("rho", "H", "zeta", "dv", "de"):
        assert np.array_equal(getattr(ref_cut, f)[:n], getattr(uncut, f)[:n]), f
    for k in out_cut:
        assert np.array_equal(out_cut[k], out_uncut[k]), k
    monkeypatch.undo()
    keyed = copy.deepcopy(ps0)
    evaluate(keyed, adaptive_cfg(kernel="C4O4", scheme=scheme, H=0.5, av=True, ac=True,
                                 n_ngb={1: 9.0, 2: 30.0, 3: 80.0}[dim], cpu_trim=False))
    for f in ("rho", "H", "zeta", "dv", "de"):
        a, b = getattr(ref_cut, f)[:n], getattr(keyed, f)[:n]
        scale = np.abs(b).max()
        assert np.abs(a - b).max() <= 1e-12 * scale, f
