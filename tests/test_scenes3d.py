"""The 3D scenes ``sphere`` (gas ball into vacuum, exact solution) and ``sod_spherical``
(spherical blast, finite-volume reference): lattices and radial helpers, initial
conditions, CI-sized runs with their errors pinned, the neighbour grid's O(N) memory as
the ball expands, and the radial plot.

Tolerances of the pinned runs are about 1.5-2x the values measured when they were set
(CPU backend, numba, one thread; the measured value is in the comment beside each
bound), so a real regression fails while rounding and thread count do not matter
(the particle loops are deterministic per particle). Signed errors are pinned by their
magnitude. Each run takes 3-12 s on one loaded core.
"""
import json
import tracemalloc

import numpy as np
import pytest

from psph.config import ConfigError, resolve
from psph.diagnostics_radial import (bin_index, binned_terms, direction_bins, fcc_lattice,
                                     finish_binned, radial)
from psph.driver import Simulation
from psph.particles import FLUID, FROZEN, ParticleSet
from psph.scenes import get_scene
from psph.scenes.sphere import Sphere


def make(name, **sets):
    cls = get_scene(name)
    cfg = resolve(cls, {}, {k: str(v) for k, v in {"progress": False, **sets}.items()})
    return cls(cfg)


def run(name, outdir=None, **sets):
    scene = make(name, **sets)
    sim = Simulation(scene, scene.cfg, outdir=outdir)
    return sim, sim.run()


# -- lattices and radial helpers -----------------------------------------------------

def test_fcc_lattice_density_spacing_symmetry():
    dx = 0.1
    x = fcc_lattice(dx, 0.0, 1.0)
    # number density 1/dx^3 (up to the surface of the cut)
    assert len(x) == pytest.approx(4.0 / 3.0 * np.pi / dx ** 3, rel=0.01)
    from scipy.spatial import cKDTree
    d, _ = cKDTree(x).query(x, k=2)
    assert d[:, 1].min() == pytest.approx(4 ** (1 / 3) / np.sqrt(2) * dx, rel=1e-12)
    np.testing.assert_allclose(x.sum(axis=0), 0.0, atol=1e-11)  # inversion symmetric
    shell = fcc_lattice(dx, 0.5, 0.8)
    r = np.sqrt((shell ** 2).sum(axis=1))
    assert r.min() >= 0.5 and r.max() < 0.8
    # the lattice of spacing 2 dx is a sublattice of the one of spacing dx (sod_spherical
    # relies on it: no pair across the interface closer than the nearest-neighbour distance)
    fine = {tuple(p) for p in np.round(fcc_lattice(dx, 0.0, 0.6) / dx, 6)}
    coarse = np.round(fcc_lattice(2 * dx, 0.0, 0.6) / dx, 6)
    assert all(tuple(p) in fine for p in coarse)


def test_radial_velocity():
    x = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 0], [3.0, 4.0, 0]])
    v = np.array([[2.0, 1, 0], [0, -1.0, 5], [1, 1, 1], [3.0, 4.0, 0]])
    r, vr = radial(x, v)
    np.testing.assert_allclose(r, [1, 2, 0, 5])
    np.testing.assert_allclose(vr, [2, -1, 0, 5])


def test_direction_bins_have_equal_solid_angle():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(64_000, 3))
    k = direction_bins(u, 4, 8)
    counts = np.bincount(k, minlength=32)
    assert counts.sum() == 64_000 and k.min() >= 0 and k.max() == 31
    # 2000 expected per cell, Poisson sigma 45: 5 sigma
    assert np.abs(counts - 2000).max() < 5 * np.sqrt(2000)


def test_binned_terms_reduce_like_the_whole_set():
    """Partial sums of two 'ranks', added, equal those of the whole set: the metrics do
    not depend on the decomposition."""
    rng = np.random.default_rng(2)
    xi = rng.uniform(0, 1.3, 1000)
    w = rng.uniform(0.5, 1.5, 1000)
    f = np.sin(3 * xi)
    edges = np.linspace(0, 1.2, 13)
    whole = binned_terms("p_", bin_index(xi, edges), 12, w, {"f": f})
    a, b = (binned_terms("p_", bin_index(xi[s], edges), 12, w[s], {"f": f[s]})
            for s in (slice(0, 400), slice(400, None)))
    for key, (op, val) in whole.items():
        assert op == "sum"
        np.testing.assert_allclose(a[key][1] + b[key][1], val, rtol=1e-12, atol=1e-12)
    got = finish_binned("p_", {k: v for k, (_, v) in whole.items()}, ("f",))
    inside = (xi < 1.2)
    k0 = inside & (xi < 0.1)
    assert got["f"][0] == pytest.approx(np.average(f[k0], weights=w[k0]))
    assert got["count"].sum() == inside.sum()


# -- sphere ----------------------------------------------------------------------------

def test_sphere_initial_conditions_and_derived_H():
    scene = make("sphere", n_particles=8000, kernel="C4O2", scheme="KD")
    cfg = scene.cfg
    dx = (4 / 3 * np.pi / 8000) ** (1 / 3)
    assert cfg.H == pytest.approx(4.5 * dx)
    assert Sphere.derive(dict(cfg)) == dict(cfg)                  # idempotent
    assert make("sphere", n_particles=8000, H=0.3).cfg.H == 0.3   # an explicit H is kept
    ps = scene.initial_particles()
    r = np.sqrt((ps.x ** 2).sum(axis=1))
    assert abs(ps.n - 8000) < 0.01 * 8000 and r.max() < 1.0
    assert np.all(ps.kind == FLUID) and np.all(ps.v == 0)
    np.testing.assert_allclose(ps.m, dx ** 3)
    np.testing.assert_allclose(ps.e, (1 - r ** 2) / 0.4)
    np.testing.assert_allclose(ps.x.mean(axis=0), 0.0, atol=1e-12)
    assert abs(scene._R_sph0 - 1.0) < 1e-3   # the cut lattice's radius: measured 2.7e-4
    lo, hi, periodic = scene.box()
    assert not any(periodic) and np.all(np.isinf(lo)) and np.all(np.isinf(hi))
    with pytest.raises(ConfigError, match="gamma"):
        make("sphere", gamma=1.0)


# measured at n_particles = 8000, t = 0.3, h_over_dx = 4.5 (H = 0.363, 303 neighbours at
# t = 0); KD C4O2 / DF C4O4 at gamma = 1.4 (R = 1.0872), KD C4O2 at gamma = 5/3
# (R = sqrt(1 + 2 t^2) = 1.0863):
#   R_sph_rel_err    -1.02e-3, +3.46e-3, -0.97e-3    L1_vr_rel       0.0120, 0.0148, 0.0151
#   L1_rho_rel_xi08   5.29e-3,  1.28e-2,  5.10e-3    e_err_rel_mean  7.9e-3, 9.7e-3, 8.1e-3
#   anisotropy        9.7e-3,   1.14e-2,  9.8e-3     energy drift   -3.2e-5, +1.15e-2, -6.8e-5
# (DF is not conservative: DESIGN.md section 1; the anisotropy of v_r / r over 32 cells of
# about 180 particles is mostly their sampling noise at this size)
SPHERE_CASES = {
    ("KD", "C4O2", 1.4): dict(R=2e-3, vr=0.02, rho=0.009, e=0.013, aniso=0.02, energy=1e-4),
    ("DF", "C4O4", 1.4): dict(R=6e-3, vr=0.025, rho=0.022, e=0.016, aniso=0.02, energy=0.02),
    ("KD", "C4O2", 5 / 3): dict(R=2e-3, vr=0.025, rho=0.009, e=0.014, aniso=0.02, energy=1.4e-4),
}


@pytest.mark.parametrize("scheme,kernel,gamma", list(SPHERE_CASES))
def test_sphere_expansion_against_exact(scheme, kernel, gamma, tmp_path):
    tol = SPHERE_CASES[(scheme, kernel, gamma)]
    sim, s = run("sphere", outdir=tmp_path, n_particles=8000, t_end=0.3, kernel=kernel,
                 scheme=scheme, gamma=repr(gamma))
    m = s["metrics"]
    assert s["failed"] is None and s["t"] == pytest.approx(0.3)
    R_exact = 1.0872 if gamma == 1.4 else np.sqrt(1 + 2 * 0.3 ** 2)
    assert m["R_exact"] == pytest.approx(R_exact, abs=1e-4)
    assert abs(m["R_sph_rel_err"]) < tol["R"]
    assert m["L1_vr_rel"] < tol["vr"]
    assert m["L1_rho_rel_xi08"] < tol["rho"]
    assert m["e_err_rel_mean"] < tol["e"]
    assert m["anisotropy_vr_over_r"] < tol["aniso"]
    assert abs(m["conservation"]["energy_rel_drift"]) < tol["energy"]
    assert abs(m["conservation"]["mass_rel_drift"]) < 1e-14
    np.testing.assert_allclose(m["conservation"]["momentum_change"], 0.0, atol=1e-12)
    # the radial profiles reach summary.json, one entry per xi bin
    with open(tmp_path / "summary.json") as f:
        prof = json.load(f)["metrics"]["profiles"]
    assert len(prof["xi_edges"]) == 25 and len(prof["rho"]) == 24
    assert sum(prof["count"]) == sim.n_fluid      # every particle lies within xi < 1.2
    inner = [a for a, c in zip(prof["rho"], prof["count"]) if c][:10]
    assert np.allclose(inner, prof["exact"]["rho"][0], rtol=0.03)


def test_neighbour_grid_memory_is_O_N_with_a_particle_far_away():
    """One particle 1e5 R0 away along every axis: a dense cell array would have
    (1e5 / H)^3 ~ 1e16 cells; the sorted-key grid needs memory for the particles only."""

    class FarSphere(Sphere):
        def initial_particles(self):
            ps = super().initial_particles()
            n = ps.n + 1
            far = np.full((1, 3), 1e5)
            return ParticleSet(3, x=np.concatenate([ps.x, far]), m=np.append(ps.m, ps.m[0]),
                               e=np.append(ps.e, 1e-3), rho=np.append(ps.rho, 1.0),
                               id=np.arange(n))

    cfg = resolve(Sphere, {}, {"n_particles": "2000", "t_end": "0.05", "kernel": "C4O2",
                               "scheme": "KD", "progress": "false"})
    scene = FarSphere(cfg)
    tracemalloc.start()
    sim = Simulation(scene, scene.cfg)
    s = sim.run()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert s["failed"] is None and s["steps"] >= 2
    g = sim.backend.grid
    assert g.lo.shape == (sim.ps.n_owned, 9) and len(g.order) == sim.ps.n
    # measured: 1 MB, 17 MB when numba compiles in the same process; a dense grid: ~1e16 cells
    assert peak < 100e6, f"peak traced memory {peak / 1e6:.0f} MB"
    far = sim.ps.id[: sim.ps.n_owned] == sim.n_total - 1
    np.testing.assert_allclose(sim.ps.x[: sim.ps.n_owned][far], 1e5)  # alone: no force


# -- sod_spherical ---------------------------------------------------------------------

def test_sod_spherical_setup_is_in_equilibrium_away_from_the_ball():
    assert make("sod_spherical", n_sph=16).cfg.H == pytest.approx(6.0 / 16)
    scene = make("sod_spherical", n_sph=20, h_over_dx=4, kernel="C4O2", scheme="KD")
    c = scene.cfg
    assert c.H == pytest.approx(0.2)
    dx_in, dx_out = scene.spacings
    assert dx_out == pytest.approx(2 * dx_in)
    ps = scene.initial_particles()
    r = np.sqrt((ps.x ** 2).sum(axis=1))
    np.testing.assert_allclose(ps.m, dx_in ** 3)
    frozen = ps.kind == FROZEN
    assert np.array_equal(frozen, r >= c.r_fluid) and r.max() < c.r_fluid + c.buffer * c.H
    rho_lat = scene.lattice_density(dx_out)
    np.testing.assert_allclose(ps.rho[frozen], rho_lat)
    sim = Simulation(scene, c)   # evaluates the initial state: density, eos, rhs
    n = sim.ps.n_owned
    rr = np.sqrt((sim.ps.x[:n] ** 2).sum(axis=1))
    # beyond r0 + H the neighbourhood is the outer lattice: the fluid density equals the
    # frozen particles'; beyond r0 + 2 H so are the neighbours' pressures, and the forces
    # cancel to rounding, also next to the frozen shell (0.9 < r < 1 here)
    lattice = (sim.ps.kind[:n] == FLUID) & (rr > c.r0 + c.H)
    np.testing.assert_allclose(sim.ps.rho[:n][lattice], rho_lat, rtol=1e-12)
    outer = (sim.ps.kind[:n] == FLUID) & (rr > c.r0 + 2 * c.H)
    assert outer.sum() > 100 and (rr[outer] > c.r_fluid - c.H).all()
    assert np.abs(sim.ps.dv[:n][outer]).max() < 1e-12
    with pytest.raises(ConfigError, match="r_window"):
        make("sod_spherical", r_window=1.5)


# measured at t = 0.2 (the reference's time), window r < 1:
#   KD C4O2, n_sph = 20, h_over_dx = 4 (H = 0.2):  L1_rho_per_vol 0.0306, L1_p_per_vol
#       0.0294, L1_v_per_vol 0.112, L1_profile_rho 0.0398, energy drift -2.6e-4
#   DF C4O4, n_sph = 16, h_over_dx = 6 (H = 0.375): L1_rho_per_vol 0.0442, L1_p_per_vol
#       0.0429, L1_v_per_vol 0.175, L1_profile_rho 0.0599, energy drift -2.0e-3
# (coarse: H is 0.4-0.75 of the ball radius; these pin regressions, not accuracy)
SOD3_CASES = {
    ("KD", "C4O2", 20, 4.0): dict(rho=0.05, p=0.05, v=0.17, prof=0.06, energy=5e-4),
    ("DF", "C4O4", 16, 6.0): dict(rho=0.07, p=0.07, v=0.26, prof=0.09, energy=4e-3),
}


@pytest.mark.parametrize("scheme,kernel,n_sph,h_over_dx", list(SOD3_CASES))
def test_sod_spherical_against_reference(scheme, kernel, n_sph, h_over_dx):
    tol = SOD3_CASES[(scheme, kernel, n_sph, h_over_dx)]
    sim, s = run("sod_spherical", n_sph=n_sph, h_over_dx=h_over_dx, kernel=kernel,
                 scheme=scheme)
    m = s["metrics"]
    assert s["failed"] is None and s["t"] == pytest.approx(0.2)
    assert m["window_volume"] == pytest.approx(4 / 3 * np.pi, rel=0.05)
    assert m["L1_rho_per_vol"] < tol["rho"]
    assert m["L1_p_per_vol"] < tol["p"]
    assert m["L1_v_per_vol"] < tol["v"]
    assert m["L1_profile_rho"] < tol["prof"]
    assert abs(m["conservation"]["energy_rel_drift"]) < tol["energy"]
    assert "reference" in m["profiles"]


# -- plot ----------------------------------------------------------------------------

def test_plot_radial_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "tools" / "plot_radial.py"
    spec = importlib.util.spec_from_file_location("plot_radial", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    run("sphere", outdir=tmp_path, n_particles=1000, t_end=0.05, kernel="C4O2", scheme="KD")
    out = mod.plot(tmp_path / "snap_0001.h5", tmp_path / "r.png")
    assert out.stat().st_size > 10_000


# -- MPI: the reduced metrics do not depend on the decomposition ------------------------

@pytest.mark.mpi(min_size=2)
@pytest.mark.parametrize("name,sets", [
    ("sphere", dict(n_particles=2000, t_end=0.1, kernel="C4O2", scheme="KD")),
    ("sod_spherical", dict(n_sph=12, h_over_dx=4, t_end=0.2, kernel="C4O2", scheme="KD")),
])
def test_metrics_on_two_ranks_match_one(name, sets):
    """Run: ``mpiexec -n 2 python -m pytest --with-mpi -m mpi tests/test_scenes3d.py``."""
    from psph.parallel.comm import MPIComm, SerialComm
    comm = MPIComm()
    out = []
    for c in (comm, SerialComm()):
        scene = make(name, **sets)
        out.append(Simulation(scene, scene.cfg, comm=c).run()["metrics"])
    par, ser = out
    for key, val in ser.items():
        if isinstance(val, float):
            assert par[key] == pytest.approx(val, rel=1e-9, abs=1e-13), key
    for key in ("rho", "count"):
        np.testing.assert_allclose(np.array(par["profiles"][key], float),
                                   np.array(ser["profiles"][key], float), rtol=1e-9)


def test_fcc_slabs_concatenate_to_the_ball_with_global_ids():
    """Slab by slab (cuts between lattice planes, as the driver places them), the
    points and their indices are those of the whole set; the plane table counts them."""
    from psph.diagnostics_radial import fcc_planes, fcc_slab
    from psph.parallel.balance import weighted_cuts

    dx = 0.11
    full, first = fcc_slab(dx, 0.0, 1.0)
    assert first == 0
    ref = {tuple(p) for p in np.round(fcc_lattice(dx, 0.0, 1.0) / dx, 6)}
    assert {tuple(p) for p in np.round(full / dx, 6)} == ref and len(full) == len(ref)
    xs, counts, r2s = fcc_planes(dx, 0.0, 1.0)
    assert counts.sum() == len(full)
    assert np.isclose(r2s.sum(), (full ** 2).sum(), rtol=1e-12)
    cuts = weighted_cuts(xs, counts.astype(float), 3)
    parts = [fcc_slab(dx, 0.0, 1.0, cuts[r], cuts[r + 1]) for r in range(3)]
    for r, (pts, f0) in enumerate(parts):
        assert len(pts) > 0.2 * len(full)  # balanced
        assert np.all((pts[:, 0] >= cuts[r]) & (pts[:, 0] < cuts[r + 1]))
        assert np.array_equal(pts, full[f0:f0 + len(pts)])  # same points, same ids
    assert sum(len(p) for p, _ in parts) == len(full)


@pytest.mark.parametrize("name, sets", [("sphere", {"n_particles": 3000}),
                                         ("sod_spherical", {"n_sph": 10})])
def test_scene_builds_one_slab_with_global_ids(name, sets):
    """initial_particles(x_range): only that slab's particles, with the ids and every
    field they have in the whole set (the sphere's <r^2>, R_sph0, of the whole ball);
    the x weights count every particle."""
    scene = make(name, **sets)
    whole = scene.initial_particles()
    r0 = getattr(scene, "_R_sph0", None)
    xs, w = scene.initial_x_weights()
    assert w.sum() == whole.n
    part = scene.initial_particles(x_range=(0.1, 0.5))
    assert getattr(scene, "_R_sph0", None) == r0
    sel = (whole.x[:, 0] >= 0.1) & (whole.x[:, 0] < 0.5)
    assert 0 < part.n < whole.n
    for f in ("id", "x", "m", "e", "rho", "kind"):
        assert np.array_equal(getattr(part, f), getattr(whole, f)[sel]), f
