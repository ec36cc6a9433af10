"""The time loop: step order, time step, output, stop.

One evaluation of the right-hand side (the stage names are the timer names):

    migrate     owned particles that left their slab go to their new rank
    halos       halo copies of all fields (other ranks, periodic images) within the
                search radius: H (h_mode = fixed), or h_grow x the largest H_a of the
                last step (adaptive)
    neighbours  cell grid (cells of the search radius) sorted by key, neighbour
                ranges of each owned particle
    density     rho = sum_b m_b W_ab (owned fluid particles); adaptive: H_a from the
                closure, iterated per particle (a root beyond the search radius
                widens it and repeats halos, neighbours, density)
    eos         p, c from rho, e; with av_switch the AV switch factor av_s from the
                density pass's div v and curl v and c (psph.schemes.common.balsara_switch)
    halos_rho   halo copies of the scheme's HALO_FIELDS (rho, p, c; adaptive: + H, zeta;
                av_switch: + av_s)
    rhs         dv/dt, de/dt of the scheme (KD or DF) with AV and AC
    dt          global minimum of cfg.dt (fixed) or the Courant and force limits
                (courant), and of the energy limit c_e e / |de/dt|; a step below
                DT_COLLAPSE dt stops the run with a hint

After the corrector the kept e is checked; a step whose state is invalid is redone
from the state before it with dt / 4, at most max_retries times (guarded_step).

Leapfrog step (kick-drift-kick, one evaluation, velocities predicted for the AV):
    x += dt (v + dt/2 a);  v_pred = v + dt a;  e_pred = e + dt de
    evaluate at (x, v_pred, e_pred) -> a', de'
    v = v_pred + dt/2 (a' - a);  e = e_pred + dt/2 (de' - de)
which is v + dt/2 (a + a'), the KDK update. RK2 (Heun): predictor y1 = y0 + dt f(y0),
evaluate f(y1) (with migration), y = y0 + dt/2 (f(y0) + f(y1)) written as
y1 + dt/2 (f(y1) - f(y0)) so that only f(y0) (ps.dv, ps.de, which migrate) is needed,
evaluate f(y) for the next step.
"""
from __future__ import annotations

import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .backends import make_backend
from .io.parallel import load_for_restart, write
from .kernels import get_kernel
from .parallel.comm import SerialComm
from .parallel.balance import global_cuts, imbalance, weighted_cuts
from .parallel.domain import Domain
from .particles import FIELDS, FLUID, array_module, to_host
from .schemes import SCHEMES
from .schemes.common import H_NEEDS_WIDER, H_NO_CONVERGENCE

#: a step below this fraction of cfg.dt stops the run (a collapsing time step)
DT_COLLAPSE = 1e-4
#: how often one evaluation may double its search radius for the H_a closure
MAX_WIDEN = 5


#: DF: a fluid particle with neighbours needs S_a > S_MIN_REL rho_a (float32 rounding
#: of rho - m W(0) is about 1e-7 rho, float64 1e-16)
S_MIN_REL = 1e-6


class SimulationFailure(RuntimeError):
    """The run produced a state the equations cannot continue from."""


class TimeStepCollapse(SimulationFailure):
    """The time step fell below DT_COLLAPSE dt (not retried: a smaller step is the
    problem, not the cure)."""


class Timers:
    """Seconds per stage name: wall time on the host; with ``cuda`` (a device backend's
    ``cupy.cuda``) device time instead, from a pair of CUDA events around each stage,
    without a synchronisation: the events are read when ``total`` is (and every
    FLUSH_EVERY stages, to keep few pending), so a stage's time is the device stream's
    time from its start to its end (its kernels and any gap while the host prepares
    them), not that of the next host synchronisation."""

    FLUSH_EVERY = 512

    def __init__(self, cuda=None):
        self._total = {}
        self.cuda = cuda
        self._pending = []

    @property
    def total(self) -> dict:
        self._flush()
        return self._total

    def _flush(self):
        if not self._pending:
            return
        self._pending[-1][2].synchronize()
        for name, ev0, ev1 in self._pending:
            ms = self.cuda.get_elapsed_time(ev0, ev1)
            self._total[name] = self._total.get(name, 0.0) + 1e-3 * ms
        self._pending = []

    @contextmanager
    def __call__(self, name, wall=False):
        """Time the block as stage ``name`` (``wall``: host wall time even on a device)."""
        if self.cuda is not None and not wall:
            ev0 = self.cuda.Event()
            ev0.record()
            try:
                yield
            finally:
                ev1 = self.cuda.Event()
                ev1.record()
                self._pending.append((name, ev0, ev1))
                if len(self._pending) >= self.FLUSH_EVERY:
                    self._flush()
            return
        sync = self.cuda.Device().synchronize if self.cuda is not None else (lambda: None)
        sync()  # a wall time on a device: its work finished at both ends
        t0 = time.perf_counter()
        try:
            yield
        finally:
            sync()
            self._total[name] = self._total.get(name, 0.0) + time.perf_counter() - t0


class Simulation:
    """A run of one scene with one resolved config on one communicator."""

    def __init__(self, scene, cfg, comm=None, backend="cpu", outdir=None, log=None,
                 restart=None):
        """Set up the run: initial particles of the scene (evaluated once), or, with
        ``restart`` (a snapshot path), the stored state of an earlier run, continued
        exactly: positions, velocities, energies and the last right-hand side."""
        self.scene = scene
        self.cfg = cfg
        self.comm = comm or SerialComm()
        self.outdir = Path(outdir) if outdir else None
        self.log = log or (lambda msg: None)
        self.timers = Timers()
        self.kernel = get_kernel(cfg.kernel, scene.dim)
        self.scheme = SCHEMES[cfg.scheme]
        self.adaptive = cfg.get("h_mode", "fixed") == "adaptive"
        self.halo_fields = (self.scheme.HALO_FIELDS_ADAPTIVE if self.adaptive
                            else self.scheme.HALO_FIELDS)
        if cfg.get("av_switch", "none") != "none" and cfg.av:
            self.halo_fields = self.halo_fields + ("av_s",)
        self.h_log = []
        self.retries = []
        self.fallback_count = 0   # DF particle-evaluations in the KD fallback form
        self.guard_count = 0      # particle-evaluations with the density guard's base rho
        self.fluid_evals = 0
        self.h_capped = 0   # particle-evaluations whose H_a sat at the cap h_cap x mean H_a
        self.h_widenings = 0  # evaluations redone with a doubled search radius (adaptive)
        self.h_limit = np.inf
        if backend in ("gpu", "auto"):
            self._pick_device()
        self.backend = make_backend(backend, self.kernel, cfg)
        self._mood_init()
        if getattr(self.backend, "xp", np) is not np:
            self.timers.cuda = self.backend.xp.cuda  # device time per stage (events)
            self.backend.timers = self.timers  # (and its sub-stages, e.g. the closure's)
        # a device backend without mood: the state and rhs checks and the time step
        # limits of an evaluation are read back in one transfer (_device_tail), and the
        # next search radius's H_a statistics with them (self._h_local)
        # (agreed by all ranks: the two paths order their collectives differently)
        self.device_checks = bool(self.comm.allreduce(
            int(getattr(self.backend, "xp", np) is not np and not self.mood_on), "min"))
        self._h_local = None
        # the device path's other deferred reads: the grid's own (bounding box, cell
        # count: the box predicted from the last step, _predict_box) and the kept
        # state's check (_kept_bad), both taken along in _device_tail's one read
        self._box_terms = None  # host (3, 2, dim): min, max of x, v, dv after the last step
        self._box = None        # the predicted box of the evaluation under way
        self._exact_cells = False  # the redo of a grid whose cell tables were too small
        self._kept_bad = None
        self._kept = None  # the kept v, e the device tail formed for the corrector
        self.grid_redos = 0  # device path: evaluations redone as their grid was wrong
        if self.device_checks:
            self.backend.defer_reads = True
        # the device tail's values from the backend's fused kernels (gpu_fused)
        self.fused_tail = (self.device_checks and cfg.get("gpu_fused", True)
                           and hasattr(self.backend, "tail_fused"))
        lo, hi, periodic = scene.box()
        self.domain = Domain(self.comm, scene.dim, lo, hi, periodic, cfg.H)
        self.t = 0.0
        self.step_no = 0
        self.snap_no = 0
        self.dt_next = cfg.dt
        self.next_snap_t = cfg.snap_dt if cfg.snap_dt > 0 else np.inf
        self.balance_log = []
        self.output_log = []
        self.stop_signal = None
        if restart is None:
            ps = self._initial_particles()
            self._initial_H(ps)
        else:
            ps = self._load(restart)
        if getattr(self.backend, "xp", np) is not np:
            ps.to(self.backend.xp)  # particles live on the device from here on
        self.ps = ps
        self.n_fluid = int(self.comm.allreduce(int((ps.kind[: ps.n_owned] == FLUID).sum())))
        self.n_total = int(self.comm.allreduce(ps.n_owned))
        self.all_fluid = self.n_fluid == self.n_total  # no frozen particle on any rank
        if restart is None:
            with self.timers("setup", wall=True):
                self.evaluate(migrate=True)
                if self.mood_on:  # a priori marks of the initial state (a shock): base pass from step 1 on
                    self._mood_carry_f = self._mood_global(self._mood_apriori())
                    if self.comm.allreduce(int(len(self._mood_carry_f))):
                        self._mood_restart(self._mood_carry, self._mood_carry_f)
            self.totals0 = self.totals()

    def _initial_particles(self):
        """This rank's initial particles. A scene with initial_x_weights (lattice
        planes and their counts) gives the cuts first and then builds this rank's slab
        alone (start-up memory O(N / ranks)); otherwise every rank builds the whole set
        (same cuts everywhere) and keeps its slab."""
        scene, size, rank = self.scene, self.comm.size, self.comm.rank
        xw = scene.initial_x_weights() if size > 1 else None
        if xw is not None:
            self._set_cuts(weighted_cuts(np.asarray(xw[0]), np.asarray(xw[1]), size))
            cuts = self.domain.cuts
            ps = scene.initial_particles(x_range=(float(cuts[rank]), float(cuts[rank + 1])))
            self.domain.wrap(ps)
        else:
            ps = scene.initial_particles()
            self.domain.wrap(ps)
            if size > 1:  # every rank holds the same initial set: same cuts
                self._set_cuts(weighted_cuts(ps.x[:, 0], np.ones(ps.n), size))
        keep = np.flatnonzero(self.domain.rank_of(ps.x[:, 0]) == rank)
        if len(keep) != ps.n:
            ps.take_owned(keep)
        return ps

    def _pick_device(self):
        """GPU ranks use device (node-local rank mod device count). Halo buffers go
        through host memory (psph.parallel.domain); whether the MPI library could take
        device buffers is logged."""
        from .backends import gpu_available
        if not gpu_available():
            return
        import cupy
        from .parallel.comm import cuda_aware_mpi, node_local_rank
        dev = node_local_rank() % cupy.cuda.runtime.getDeviceCount()
        cupy.cuda.Device(dev).use()
        if self.comm.rank == 0:
            aware = "is" if cuda_aware_mpi() else "is not"
            self.log(f"GPU: rank 0 on device {dev} of {cupy.cuda.runtime.getDeviceCount()}; "
                     f"halos staged through host memory (the MPI library {aware} CUDA-aware)")

    def _initial_H(self, ps) -> None:
        """Support radii of the initial particles: cfg.H (fixed), or the closure's value
        H_a = eta (m_a / rho_a)^(1/d) for the scene's table density (adaptive; the
        starting guess of the first iteration, and final for FROZEN particles);
        cfg.H where a scene gives no density."""
        ps.H[:] = self.cfg.H
        if self.adaptive:
            from .config import eta_d
            ok = ps.rho > 0
            ps.H[ok] = (eta_d(self.cfg, ps.dim) * ps.m[ok] / ps.rho[ok]) ** (1.0 / ps.dim)

    def _search_radius(self) -> float:
        """Halo width and grid cell size: cfg.H, or h_grow x the largest H_a (global),
        at most the cap h_cap x the mean H_a (``self.h_limit``, set here)."""
        if not self.adaptive:
            return self.cfg.H
        n = self.ps.n_owned
        if self._h_local is not None:  # this rank's (max, sum, count) from _device_tail
            hmax_l, hsum_l, n_l = self._h_local
            self._h_local = None
        else:
            H = self.ps.H[:n]
            hmax_l, hsum_l, n_l = (float(H.max()) if n else 0.0), (float(H.sum()) if n else 0.0), n
        hmax = self.comm.allreduce(hmax_l, "max")
        hmean = self.comm.allreduce(hsum_l) / max(self.comm.allreduce(int(n_l)), 1)
        if not hmax > 0:
            hmax = hmean = self.cfg.H
        self.h_limit = self.cfg.h_cap * hmean if self.cfg.h_cap > 0 else np.inf
        return min(self.cfg.h_grow * hmax, self.h_limit)

    def _set_cuts(self, cuts):
        if self.domain.periodic[0]:
            cuts[0], cuts[-1] = self.domain.lo[0], self.domain.hi[0]
        self.domain.set_cuts(cuts)

    def _load(self, path):
        """Particles and counters of a restart snapshot. On the rank count that wrote it
        every rank takes back its own rows and cuts (bit-identical continuation);
        otherwise new cuts from the particles and a migration."""
        ps, attrs = load_for_restart(path, self.comm)
        self.t = float(attrs["time"])
        self.step_no = int(attrs["step"])
        self.snap_no = int(attrs.get("snap_no", 0))
        self.dt_next = float(attrs.get("dt_next", self.cfg.dt))
        if self.cfg.snap_dt > 0:
            self.next_snap_t = float(attrs.get("next_snap_t", self.t + self.cfg.snap_dt))
        t0 = json.loads(attrs["totals0"]) if isinstance(attrs.get("totals0"), str) else attrs.get("totals0")
        self.totals0 = {"mass": t0["mass"], "momentum": np.array(t0["momentum"]),
                        "energy": t0["energy"]}
        if isinstance(attrs.get("mood_carry"), str):  # the marks the next step starts with
            self._mood_carry = np.asarray(json.loads(attrs["mood_carry"]), np.int64)
        if isinstance(attrs.get("mood_carry_f"), str):  # and the a priori marks
            self._mood_carry_f = np.asarray(json.loads(attrs["mood_carry_f"]), np.int64)
        cuts = attrs.get("cuts")
        if cuts is not None and int(attrs.get("n_ranks", 0)) == self.comm.size:
            self.domain.set_cuts(np.asarray(cuts, float))
        elif self.comm.size > 1:
            self._set_cuts(global_cuts(self.comm, ps.x[:, 0], np.ones(ps.n), self.comm.size))
        self.domain.migrate(ps)
        frozen = ps.kind != FLUID  # c is not stored; fluid c is recomputed by the EOS
        ps.c[frozen] = np.sqrt(self.cfg.gamma * ps.p[frozen] / ps.rho[frozen])
        return ps

    # -- one right-hand-side evaluation ----------------------------------------------
    def evaluate(self, migrate: bool, kick=None, final=False, tau=0.0):
        """Run the stages of one evaluation (see module doc). Returns the previous dv,
        de of the owned particles (as they stand after migration). ``kick``: the
        leapfrog's corrector factor dt/2 that follows; ``final``: the state evaluated
        is the step's kept one (rk2's second evaluation). With either, the device path
        checks the kept e and forms the next grid's box terms with the evaluation's
        read. ``tau``: the time since the evaluation whose hdot the particles carry
        (adaptive mode: the closure starts from the H_a predicted for now)."""
        ps, d, T = self.ps, self.domain, self.timers
        if migrate:
            with T("migrate"):
                d.migrate(ps)
            if self.balance_log and "after" not in self.balance_log[-1]:
                # first migration after new cuts: how balanced they made the ranks
                self.balance_log[-1]["after"] = imbalance(self.comm, ps.n_owned)
        else:
            ps.drop_halos()
        width = self._search_radius()  # (from the H_a before the prediction, on every backend)
        predict = bool(tau) and self.adaptive and self.cfg.get("h_predict", True)
        if predict:
            self._predict_h(tau)
        try:
            old = self._stages(width, kick, final)
        except BaseException:
            if predict:  # (ps.hdot held the H_a before the prediction: no rate known)
                ps.hdot[:ps.n_owned] = 0.0
            raise
        if predict:
            self._h_rate(tau)
        self._exact_cells = False
        self._check_dt()
        return old

    def _stages(self, width, kick, final):
        """The closure (widened as it needs), EOS, halos and rhs of one evaluation, and
        its checks and time step; returns dv, de as they were before it."""
        ps, b, d, T = self.ps, self.backend, self.domain, self.timers
        widen = 0
        old = None
        while True:
            # (device path: a grid redone after its read starts from the same H_a)
            h_before = (ps.H[:ps.n_owned].copy() if self.device_checks and self.adaptive
                        else None)
            st = self._closure(width, widen)
            last = widen == MAX_WIDEN
            if (not self.device_checks and st is not None
                    and self._closure_wider(st, width, last)):
                widen, width = widen + 1, min(2.0 * width, self.h_limit)
                self.h_widenings += 1
                ps.drop_halos()
                continue
            with T("eos"):
                b.eos(ps)
                b.av_switch_factor(ps)
            if not self.device_checks:
                self._check_state()
            with T("halos_rho"):
                d.update_halos(ps, self.halo_fields)
            n = ps.n_owned
            if old is None:  # dv, de before this evaluation (a redo keeps the first copy)
                old = (ps.dv[:n].copy(), ps.de[:n].copy())
            with T("rhs"):
                diag = b.rhs(ps)
            if not self.device_checks:
                self._check_rhs(diag)
                with T("dt"):
                    self.dt_next = self._dt(diag)
                break
            # device: the closure's counts come with the evaluation's one read; a closure
            # that needs a wider search (rare after the first steps) redoes it from there
            with T("dt"):
                again = self._device_tail(diag, st, width, last, old, kick, final)
            if again is None:
                break
            ps.drop_halos()
            if again == "grid":  # the same closure on a grid built from read values
                if h_before is not None:
                    ps.H[:ps.n_owned] = h_before
                continue
            widen, width = widen + 1, min(2.0 * width, self.h_limit)
            self.h_widenings += 1
        return old

    def _predict_h(self, tau) -> None:
        """The closure's starting H_a: H_a exp(tau hdot) to first order, H_a (1 + tau
        hdot) with the factor kept within [1 / h_grow, h_grow]; hdot = d ln H_a / dt
        between the last two evaluations that predicted (:meth:`_h_rate`; 0 at the
        start and for FROZEN particles, whose H stays). Only the start changes: the
        closure still converges to h_tol from it, but where the flow changes H_a
        smoothly the prediction is within h_tol and the closure's first pass accepts
        (measured: tools/NOTES.md, session 12). Until :meth:`_h_rate`, ps.hdot holds
        the H_a before the prediction (no other copy: 8 bytes a particle less)."""
        ps, n, g = self.ps, self.ps.n_owned, self.cfg.h_grow
        xp = ps.xp
        f = xp.clip(1.0 + tau * ps.hdot[:n], 1.0 / g, g)
        ps.hdot[:n] = ps.H[:n]
        ps.H[:n] *= f

    def _h_rate(self, tau) -> None:
        """hdot = ln(H_a / H_a before) / tau after a closure that started from a
        prediction: the secant of ln H_a over the time tau between this evaluation and
        the last one (rk2's second evaluation, at the same time as its first, neither
        predicts nor updates hdot). Free of pair sums; a closure's own rate from its
        sums (d F / dt = 0 along the flow) would read every neighbour's velocity in
        every pass, which cost more on the GPU than the passes it saved (NOTES.md)."""
        ps, n = self.ps, self.ps.n_owned
        xp = ps.xp
        before = ps.hdot[:n]
        ratio = xp.where(before > 0.0, ps.H[:n] / xp.where(before > 0.0, before, 1.0), 1.0)
        ps.hdot[:n] = xp.log(ratio) / tau

    def _closure(self, width, widen):
        """Halos of width ``width``, the grid and the density (the H_a closure in
        adaptive mode, each H_a growing to at most min(h_grow 2^widen H_a, width));
        returns the closure's status (None with fixed H)."""
        ps, b, d, T = self.ps, self.backend, self.domain, self.timers
        with T("halos"):
            try:
                d.exchange_halos(ps, width)
            except ValueError as exc:  # a periodic box shorter than two halo widths
                raise SimulationFailure(f"step {self.step_no} (t = {self.t:.6g}): {exc}") from None
        with T("neighbours"):
            # device path: the predicted box where there are no halos (their positions
            # are not in it) and a cell-table capacity, both checked in _device_tail
            kw = ({"box": self._box if ps.n == ps.n_owned else None,
                   "ncell_cap": None if self._exact_cells else "auto"}
                  if self.device_checks else {})
            try:
                if self.adaptive:  # each H_a may grow to min(grow H_a, width)
                    b.neighbours(ps, width, self.cfg.h_grow * 2.0 ** widen, **kw)
                else:
                    b.neighbours(ps, **kw)
                astray = None
            except RuntimeError as exc:  # a grid too large: a particle flung astray
                if not self._mood_mpi:
                    raise
                astray = str(exc)
            if self._mood_mpi:  # a mood step decides on it on every rank alike
                msgs = [m for m in self.comm.allgather(astray) if m]
                if msgs:
                    raise RuntimeError(msgs[0])
        with T("density"):
            return b.density(ps)

    def _check_dt(self) -> None:
        """Collective (dt_next is a global minimum): stop with TimeStepCollapse when the
        step fell below DT_COLLAPSE dt, naming the option most likely to help."""
        if self.dt_next >= DT_COLLAPSE * self.cfg.dt or self._mood_collect is not None:
            return  # (a mood step checks the step it keeps, after the step)
        what = ("the energy limit c_e e/|de/dt|" if self.cfg.c_e > 0 else "the Courant limit")
        cfg = self.cfg
        if cfg.get("av_kernel") != "base" and not cfg.kernel.endswith("O2"):
            hint = "; try av_kernel=base"  # the O4/O6 gradient beyond its minimum cools
        elif cfg.scheme == "DF" and not 0 < cfg.get("df_kd_jump", 0) <= 2:
            hint = "; try df_kd_jump=2 (the KD form near strong jumps) or scheme=KD"
        elif cfg.kernel[3] == "6":
            hint = "; try an order-4 kernel (kernel=" + cfg.kernel[:3] + "4)"
        else:
            hint = "; try a smaller cfl or dt"
        raise TimeStepCollapse(
            f"step {self.step_no} (t = {self.t:.6g}): the time step fell to "
            f"{self.dt_next:.3g} = {self.dt_next / self.cfg.dt:.2g} dt ({what}){hint}")

    def _fail(self, bad_local, what):
        """Collective: if any rank has a bad particle, raise with the first one's
        description (the lowest rank that has one)."""
        self._fail_n(int(len(bad_local)), lambda: bad_local, what)

    def _fail_n(self, n_local, find, what):
        """As _fail, from this rank's count of bad particles; ``find()`` gives their
        indices (called only where the count is not 0: a device index search is a host
        synchronisation)."""
        n_bad = self.comm.allreduce(int(n_local))
        if n_bad == 0:
            return
        bad_local = find() if n_local else np.zeros(0, np.int64)
        ps = self.ps
        msg = None
        if len(bad_local):
            i = int(bad_local[0])
            pos = ", ".join(f"{v:.6g}" for v in to_host(ps.x[i]))
            vals = what(i)
            msg = (f"step {self.step_no} (t = {self.t:.6g}): particle id {int(ps.id[i])} at "
                   f"x = ({pos}) has {vals}; {n_bad} particle(s) bad")
        if self._mood_collect is not None:  # a mood step: mark them, decide after the step
            self._mood_collect.append((to_host(ps.id[bad_local]).copy(), msg))
            return
        msgs = [m for m in self.comm.allgather(msg) if m]
        raise SimulationFailure(msgs[0])

    @staticmethod
    def _closure_counts(st):
        """Particles whose closure needs a wider search, that did not converge, and the
        iterations: three scalars of the array module (device scalars on a GPU)."""
        status = st["status"]
        return [(status == H_NEEDS_WIDER).sum(dtype=np.int64),
                (status == H_NO_CONVERGENCE).sum(dtype=np.int64),
                st["iters"].sum(dtype=np.int64)]

    def _closure_wider(self, st, width, last, counts=None) -> bool:
        """Collective: True if some particle's H_a closure has its root beyond its
        bracket top min(grow H_a, width) (the caller doubles grow and the search radius
        ``width``, up to the cap, and repeats); raises for a closure that did not
        converge, or still needs more at the last widening. A particle whose top is the
        cap (H_a = width = h_limit) is capped, not widened. ``counts``: the host values
        of _closure_counts where the caller read them already."""
        xp = self.ps.xp
        status = st["status"]
        is_wider, is_stuck = status == H_NEEDS_WIDER, status == H_NO_CONVERGENCE
        if counts is None:  # the three counts in one host read
            counts = to_host(xp.stack(self._closure_counts(st))).tolist()
        n_w, n_s, iters = (int(c) for c in counts)
        self.h_iters = (iters, self.ps.n_owned)
        ps = self.ps
        self._fail_n(n_s, lambda: xp.flatnonzero(is_stuck),
                     lambda i: f"no converged support radius after h_iter_max = "
                               f"{self.cfg.h_iter_max} iterations (H = {float(ps.H[i]):.6g}); "
                               "raise h_iter_max or h_tol")
        n_wider = self.comm.allreduce(n_w)
        wider = xp.flatnonzero(is_wider) if n_w else xp.zeros(0, np.int64)
        # a root beyond the top: H_a = top; below width it can still grow
        n_grow = self.comm.allreduce(int((ps.H[wider] < width).sum())) if n_wider else 0
        if n_wider and width >= self.h_limit and not n_grow:
            # at the cap: those particles keep H_a = the cap (fewer than n_ngb
            # neighbours, H_a independent of rho: zeta = 0); counted, not an error
            self.h_capped += n_wider
            return False
        if n_wider and last:
            self._fail(wider, lambda i: f"fewer than n_ngb = {self.cfg.n_ngb:g} neighbours "
                                        f"within H = {width:.6g} ({2 ** MAX_WIDEN}x the "
                                        f"search radius; a particle astray in vacuum?)")
        return n_wider > 0

    def _check_state(self):
        if self._mood_mask is not None:
            self._mood_density()
        bad = self.ps.xp.flatnonzero(self._bad_state())
        self._fail(bad, self._what_state)

    def _bad_state(self):
        """Owned particles whose rho, p or e is not finite and positive (rho, p)."""
        ps, n, xp = self.ps, self.ps.n_owned, self.ps.xp
        rho, p = ps.rho[:n], ps.p[:n]
        return ~(rho > 0) | ~(p > 0) | ~xp.isfinite(rho) | ~xp.isfinite(p) | ~xp.isfinite(ps.e[:n])

    def _what_state(self, i):
        ps = self.ps
        return f"rho = {float(ps.rho[i]):.6g}, p = {float(ps.p[i]):.6g}, e = {float(ps.e[i]):.6g}"

    def _check_kept(self):
        """The state kept after the corrector (the evaluation checked the predicted
        one): e of owned fluid particles finite and positive. On the device path the
        count came with the evaluation's read (_device_tail: the same e, formed as the
        corrector forms it); the index search runs only where it is not 0."""
        ps, n, xp = self.ps, self.ps.n_owned, self.ps.xp
        e = ps.e[:n]
        n_bad, self._kept_bad = self._kept_bad, None
        if n_bad is None:
            n_bad = int(((ps.kind[:n] == FLUID) & ~(e > 0)).sum())
        self._fail_n(n_bad, lambda: xp.flatnonzero((ps.kind[:n] == FLUID) & ~(e > 0)),
                     lambda i: f"e = {float(e[i]):.6g} after the step's corrector "
                               f"(rho = {float(ps.rho[i]):.6g})")

    def _check_rhs(self, diag):
        if self._mood_mask is not None or self._mood_mpi:
            diag = self._mood_rhs(diag)
        ok, fluid = self._rhs_ok(diag)
        S, fb, guard = diag.get("S"), diag.get("fallback"), diag.get("guard")
        if S is not None and fb is not None:
            self.fallback_count += int(fb[fluid].sum())
        if guard is not None:
            g = guard.astype(bool) & fluid
            if diag.get("mood") is not None:  # recomputed by the base pass as a whole
                g &= ~diag["mood"]
            self.guard_count += int(g.sum())
        if (S is not None and fb is not None) or guard is not None:
            self.fluid_evals += int(fluid.sum())
        self._fail(self.ps.xp.flatnonzero(~ok), self._what_rhs(S))

    def _rhs_ok(self, diag):
        """(ok, fluid) over the owned particles: ok where dv, de are finite and, for DF,
        S_a can be divided by; fluid the FLUID mask."""
        ps, n, xp = self.ps, self.ps.n_owned, self.ps.xp
        fluid = ps.kind[:n] == FLUID
        ok = xp.isfinite(ps.dv[:n]).all(axis=1) & xp.isfinite(ps.de[:n])
        S = diag.get("S")
        if S is not None:
            # S_a = 0 exactly: a DF particle without neighbours (no force); a positive
            # S_a at rounding level of rho_a would divide the DF sums by noise
            fb = diag.get("fallback")
            keep = (S == 0) | (S > S_MIN_REL * ps.rho[:n])
            if diag.get("mood") is not None:  # recomputed by the KD base pass
                keep |= diag["mood"]
            if fb is not None:  # the KD fallback does not divide by S_a
                keep |= fb.astype(bool)
            ok &= ~fluid | keep
        return ok, fluid

    def _what_rhs(self, S):
        ps = self.ps

        def what(i):
            s = ""
            if S is not None:
                s = (f"S_a = {float(S[i]):.6g} (rho = {float(ps.rho[i]):.6g}, m W(0) = "
                     f"{float(ps.m[i]) * self.kernel.w0(float(ps.H[i])):.6g}; DF needs "
                     f"S_a > {S_MIN_REL:g} rho: try s_floor=0.1 or scheme=KD) ")
            return s + f"dv = {to_host(ps.dv[i])}, de = {float(ps.de[i]):.6g}"
        return what

    def _device_tail(self, diag, st=None, width=None, last=False, old=None, kick=None,
                     final=False):
        """The end of an evaluation on a device backend (mood off): the state checks
        (_check_state), the rhs checks and fallback counters (_check_rhs), the time
        step's reductions (_dt) and the next search radius's H_a statistics, formed on
        the device and read back in ONE transfer; a failure's index search runs only
        where a count is not 0. The same checks, messages and time step as the host
        path (which checks the state before the rhs; here the rhs of a bad state is
        formed, then the state's failure is raised first: a snap_failed.h5 of a state
        failure holds that rhs in dv, de, where the host path's holds the previous
        evaluation's). Taken along: the closure's counts (with ``st``), the backend's
        deferred grid checks and longest list (tail_values), and with the leapfrog's
        ``kick`` (dt/2, ``old`` = the dv, de before the evaluation) the kept e's check
        (_check_kept) and the next grid's box terms (_predict_box, one rank); with
        ``final`` (rk2: the state evaluated is the kept one) the same from the state.
        Returns None, or "grid" (the grid was wrong: redo this closure; checked before
        anything that used it) or "wider" (a closure needs a wider search or did not
        converge: _closure_wider decided as on the host path)."""
        ps, n, xp, b = self.ps, self.ps.n_owned, self.ps.xp, self.backend
        S = diag.get("S")
        tail = self._tail_parts_fused if self.fused_tail else self._tail_parts
        parts, kept = tail(diag, kick, old, final, st)
        terms = [k[3:] for k in parts if k.startswith("dt:")]
        grid = b.tail_values()
        parts.update({"grid:" + k: v for k, v in grid.items()})
        flat = [xp.asarray(v, dtype=np.float64).reshape(-1) for v in parts.values()]
        vals = to_host(xp.concatenate(flat))
        got, at = {}, 0
        for k, f in zip(parts, flat):
            got[k] = float(vals[at]) if f.size == 1 and k != "box" else vals[at:at + f.size]
            at += f.size
        cells = box_bad = False
        if grid:  # (a rank's own: none without particles or before its first count)
            cells, box_bad = b.tail_read({k: got["grid:" + k] for k in grid})
        redo = cells or box_bad
        if self.comm.size > 1:  # a redo exchanges halos again: every rank alike
            redo = bool(self.comm.allreduce(int(redo), "max"))
        if redo:
            self.grid_redos += 1
            self._exact_cells = True
            if box_bad:
                self._box = None
            return "grid"
        if st is not None:
            counts = (int(got["n_wider"]), int(got["n_stuck"]), int(got["iters"]))
            if self.comm.allreduce(int(counts[0] > 0 or counts[1] > 0), "max"):
                if self._closure_wider(st, width, last, counts):
                    return "wider"
            else:
                self.h_iters = (counts[2], n)
        self._fail_n(int(got["bad_state"]), lambda: xp.flatnonzero(self._bad_state()),
                     self._what_state)
        if "n_fb" in got:
            self.fallback_count += int(got["n_fb"])
        if "n_guard" in got:
            self.guard_count += int(got["n_guard"])
        if "n_fluid" in got:
            self.fluid_evals += int(got["n_fluid"])
        self._fail_n(int(got["bad_rhs"]), lambda: xp.flatnonzero(~self._rhs_ok(diag)[0]),
                     self._what_rhs(S))
        if self.adaptive and self.comm.size == 1:
            # (one rank only: under MPI the next migration reorders the sum's terms, and
            # the host path sums after it; the max would be exact, the float sum is not)
            self._h_local = (got["h_max"], got["h_sum"], n) if n else (0.0, 0.0, 0)
        if kick is not None or final:
            self._kept_bad = int(got.get("kept_bad", 0))
            self._kept = kept if kick is not None else None
            if "box" in got:
                self._box_terms = got["box"].reshape(3, 2, ps.dim)
        self.dt_next = self._dt_from({k: got["dt:" + k] for k in terms})
        return None

    def _tail_parts(self, diag, kick, old, final, st):
        """_device_tail's device values as CuPy array operations: (parts, kept)."""
        ps, n, b = self.ps, self.ps.n_owned, self.backend
        ok, fluid = self._rhs_ok(diag)
        S, fb, guard = diag.get("S"), diag.get("fallback"), diag.get("guard")
        parts = {"bad_state": self._bad_state().sum(dtype=np.int64),
                 "bad_rhs": (~ok).sum(dtype=np.int64)}
        if S is not None and fb is not None:
            parts["n_fb"] = ps.xp.where(fluid, fb, 0).sum(dtype=np.int64)
        if guard is not None:
            parts["n_guard"] = ps.xp.where(fluid, guard, 0).sum(dtype=np.int64)
        if (S is not None and fb is not None) or guard is not None:
            parts["n_fluid"] = fluid.sum(dtype=np.int64)
        parts.update({"dt:" + k: v for k, v in self._dt_terms(diag).items()})
        if self.adaptive and n and self.comm.size == 1:
            parts["h_max"], parts["h_sum"] = ps.H[:n].max(), ps.H[:n].sum()
        if st is not None:
            parts.update(zip(("n_wider", "n_stuck", "iters"), self._closure_counts(st)))
        kept = None
        if kick is not None and n:
            # the corrector's v and e, formed here once (_leapfrog takes them over)
            kept = (self._kicked(ps.v[:n], fluid, kick * (ps.dv[:n] - old[0])),
                    self._kicked(ps.e[:n], fluid, kick * (ps.de[:n] - old[1])))
        elif final and n:
            kept = (ps.v[:n], ps.e[:n])
        if (kick is not None or final) and n:
            parts["kept_bad"] = (fluid & ~(kept[1] > 0)).sum(dtype=np.int64)
            if self.comm.size == 1:
                parts["box"] = b.box_terms(ps.x[:n], kept[0], ps.dv[:n])
        return parts, kept

    def _tail_parts_fused(self, diag, kick, old, final, st):
        """The same values as _tail_parts from the backend's fused kernels
        (GPUBackend.tail_fused: one pass over the particles); the H_a sum stays a CuPy
        sum (the host path's, whose order the next search radius must not depend on)."""
        cfg, ps, n = self.cfg, self.ps, self.ps.n_owned
        one = self.comm.size == 1
        courant = (("adaptive" if self.adaptive else "fixed") if cfg.dt_mode == "courant"
                   else None)
        kept_on = (kick is not None or final) and n > 0
        vals, kept = self.backend.tail_fused(
            ps, diag, s_min_rel=S_MIN_REL, courant=courant, c_e=cfg.c_e > 0,
            h_max=self.adaptive and one, kick=kick if kept_on else None, old=old,
            final=final and kept_on, box=one, st=st)
        parts = {"bad_state": vals["bad_state"], "bad_rhs": vals["bad_rhs"]}
        has_fb = diag.get("S") is not None and diag.get("fallback") is not None
        if has_fb:
            parts["n_fb"] = vals["n_fb"]
        if diag.get("guard") is not None:
            parts["n_guard"] = vals["n_guard"]
        if has_fb or diag.get("guard") is not None:
            parts["n_fluid"] = vals["n_fluid"]
        if n:  # (_dt_terms: none without owned particles)
            parts.update({"dt:" + k: vals[k] for k in self._dt_term_names()})
            if self.adaptive and one:
                parts["h_max"], parts["h_sum"] = vals["h_max"], ps.H[:n].sum()
        if st is not None:
            parts.update({k: vals[k] for k in ("n_wider", "n_stuck", "iters")})
        if kept_on:
            parts["kept_bad"] = vals["kept_bad"]
            if one:
                parts["box"] = vals["box"]
        return parts, kept

    @staticmethod
    def _predict_box(terms, dt):
        """(lo, hi) that contain every position after a drift of dt, from the min and
        max per axis of x, v and dv before it (``terms``, (3, 2, dim)): x + dt v +
        dt^2/2 a lies within x_min + dt min(v_min, 0) + dt^2/2 min(a_min, 0) and the
        like above, padded by 1e-9 of the box for the drift's rounding. None where a
        term is not finite (no particle, or a state the checks will stop)."""
        (xlo, xhi), (vlo, vhi), (alo, ahi) = terms
        h = 0.5 * dt * dt
        lo = xlo + dt * np.minimum(vlo, 0.0) + h * np.minimum(alo, 0.0)
        hi = xhi + dt * np.maximum(vhi, 0.0) + h * np.maximum(ahi, 0.0)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            return None
        pad = 1e-9 * ((hi - lo) + np.maximum(np.abs(lo), np.abs(hi)))
        return lo - pad, hi + pad

    def _dt(self, diag):
        """The next step: cfg.dt (fixed) or the Courant and force limits (courant),
        then in both modes at most c_e e_a / |de_a/dt| over particles that cool (the
        step cannot take e below (1 - c_e) e); global minimum."""
        return self._dt_from({k: float(v) for k, v in self._dt_terms(diag).items()})

    def _dt_term_names(self) -> tuple:
        """The keys of _dt_terms where there are owned particles."""
        cfg = self.cfg
        names = ()
        if cfg.dt_mode == "courant":
            names = ("t_c", "t_f") if self.adaptive else ("vsig", "amax2")
        return names + (("t_e",) if cfg.c_e > 0 else ())

    def _dt_terms(self, diag) -> dict:
        """The reductions over owned particles the time step needs (scalars of the
        particles' array module: on a device, _device_tail reads them with the checks):
        adaptive courant t_c = min (H_a/2) / vsig_a, t_f = min sqrt((H_a/2) / |a_a|);
        fixed-H courant the largest vsig and |a|^2; c_e > 0: t_e = min e / |de/dt| over
        the fluid particles that cool. None where there are no owned particles."""
        cfg, ps = self.cfg, self.ps
        n = ps.n_owned
        out = {}
        if not n:
            return out
        xp = ps.xp
        if cfg.dt_mode == "courant":
            if self.adaptive:  # per particle: cfl (H_a/2) / vsig_a, cfl sqrt((H_a/2) / |a_a|)
                H = ps.H[:n]
                fl = ps.kind[:n] == FLUID
                with np.errstate(divide="ignore"):
                    vs = diag["vsig"]
                    out["t_c"] = xp.where(fl & (vs > 0), 0.5 * H / xp.where(vs > 0, vs, 1.0),
                                          np.inf).min()
                    acc = xp.sqrt((ps.dv[:n] ** 2).sum(axis=1))
                    out["t_f"] = xp.where(fl & (acc > 0),
                                          xp.sqrt(0.5 * H / xp.where(acc > 0, acc, 1.0)),
                                          np.inf).min()
            else:
                out["vsig"] = diag["vsig"].max()
                out["amax2"] = ((ps.dv[:n] ** 2).sum(axis=1)).max()
        if cfg.c_e > 0:
            e, de = ps.e[:n], ps.de[:n]
            cool = (ps.kind[:n] == FLUID) & (de < 0)
            out["t_e"] = xp.where(cool, e / xp.where(cool, -de, 1.0), np.inf).min()
        return out

    def _dt_from(self, terms) -> float:
        """The time step from the host values of _dt_terms (collective)."""
        cfg = self.cfg
        dt = cfg.dt
        if cfg.dt_mode == "courant":
            if self.adaptive:
                if "t_c" in terms:
                    dt = min(dt, cfg.cfl * terms["t_c"], cfg.cfl * terms["t_f"])
            else:
                vsig = terms.get("vsig", 0.0)
                amax = terms.get("amax2", 0.0) ** 0.5
                if vsig > 0:
                    dt = min(dt, cfg.cfl * 0.5 * cfg.H / vsig)
                if amax > 0:
                    dt = min(dt, cfg.cfl * np.sqrt(0.5 * cfg.H / amax))
        if "t_e" in terms:
            dt = min(dt, cfg.c_e * terms["t_e"])
        if cfg.dt_mode == "fixed" and cfg.c_e == 0:
            return dt
        return self.comm.allreduce(dt, "min")

    # -- integrators --------------------------------------------------------------------
    def step(self, dt):
        with self.timers("step"):
            if self.cfg.integrator == "leapfrog":
                self._leapfrog(dt)
            else:
                self._rk2(dt)
        self.t += dt
        self.step_no += 1
        self._check_kept()
        every = self.cfg.rebalance_every
        if self.comm.size > 1 and every and self.step_no % every == 0:
            with self.timers("balance"):
                self.rebalance()

    def guarded_step(self, dt) -> None:
        """One step; if it produces an invalid state (SimulationFailure), the state
        before it is restored and the step retried with dt / 4, at most
        cfg.max_retries times (each logged in ``self.retries``); then the failure
        propagates. Collective: a failure is raised on every rank alike."""
        if self.cfg.max_retries == 0:
            self._mood_step(dt) if self.mood_on else self.step(dt)
            return
        saved = self._save_state()
        for attempt in range(self.cfg.max_retries + 1):
            try:
                # (each attempt starts from ``saved``: the mood step redoes from it too)
                self._mood_step(dt, saved) if self.mood_on else self.step(dt)
                return
            except SimulationFailure as exc:
                if attempt == self.cfg.max_retries or isinstance(exc, TimeStepCollapse):
                    raise
                self._restore_state(saved)
                self.retries.append({"step": self.step_no + 1, "t": self.t, "dt": dt,
                                     "reason": str(exc)[:300]})
                self.log(f"step {self.step_no + 1} (t = {self.t:.6g}) retried with dt = "
                         f"{dt / 4:.3g}: {str(exc)[:160]}")
                dt *= 0.25

    # -- a posteriori per-particle fallback (mood, DESIGN.md 1c) ------------------------
    def _mood_init(self) -> None:
        """The fallback's counters and its second backend: the base kernel CkO2 with the
        KD scheme, on the same config (CPU backend only: the local bounds use its grid)."""
        cfg = self.cfg
        self._mood_mask = None      # ids of the particles the current step recomputes
        self._mood_mpi = False
        self._mood_collect = None   # a mood step: failed checks are collected here
        self._mood_cur = None
        self._mood_bounds_at = (None, None)
        # the next step's bounds, from the walk of the a priori marks at the end of this
        # one (the same state and grid); kept apart, so that a retried step keeps its own
        self._mood_bounds_next = (None, None)
        self._mood_carry = np.zeros(0, np.int64)  # ids marked by the last step's check
        self._mood_carry_f = np.zeros(0, np.int64)  # ids marked a priori for the next step
        self._mood_dens = None      # ids whose density comes from the base pass too
        self._mood_rho_ho = None  # the run's kernel's density where the step mixed in the base
        self.mood_count = 0         # fluid particle-steps recomputed with the base pass
        self.mood_evals = 0         # fluid particle-steps
        self.mood_redone = 0        # steps redone (a check marked new particles)
        self.mood_marked_steps = 0  # steps with at least one particle marked
        self.mood_why = {"invalid": 0, "bounds": 0, "S": 0, "shock": 0, "pair": 0}
        self._mood_thin_said = False  # the "most particles thin" line logged
        want = bool(cfg.get("mood", False))
        # CPU backend only (the local bounds and marks use its grid)
        self.mood_on = want and getattr(self.backend, "name", "") == "cpu"
        # under MPI every decision of a mood step is collective (marks of halo particles
        # come from their owners; a redo, a failure and the base pass's halo updates
        # are agreed by all ranks)
        self._mood_mpi = self.mood_on and self.comm.size > 1
        if want and not self.mood_on:
            self.log(f"mood: off with the {self.backend.name} backend (CPU backend only)")
        if self.mood_on:
            base = cfg.kernel[:3] + "2"
            self.base_backend = make_backend("cpu", get_kernel(base, self.scene.dim),
                                             cfg.replace(kernel=base, scheme="KD"))
            kd = SCHEMES["KD"]
            self.base_halo_fields = kd.HALO_FIELDS_ADAPTIVE if self.adaptive else kd.HALO_FIELDS

    def _mood_carry_json(self, carry) -> str:
        """Collective: the ids every rank's last step kept marked (``carry``, for a
        restart)."""
        ids = self.comm.allgather(to_host(carry).tolist())
        return json.dumps(sorted({int(i) for part in ids for i in part}))

    def _mood_bounds(self):
        """(ids, vmin, vmax) of rho and e over each owned particle's neighbourhood at the
        start of the step (the last evaluation's grid), or None where that grid is gone
        (after a restore or a restart) or mood_tol = 0. Kept per step number, so that a
        retried step uses the bounds of its start."""
        for at, bounds in (self._mood_bounds_at, self._mood_bounds_next):
            if at == self.step_no and bounds is not None:
                self._mood_bounds_at = (at, bounds)
                return bounds
        bounds = None
        ps, g = self.ps, getattr(self.backend, "grid", None)
        if self.cfg.mood_tol > 0 and g is not None and len(g.order) == ps.n:
            from .robust import neighbourhood_scan
            vmin, vmax = neighbourhood_scan(ps, g)[:2]
            bounds = (ps.id[: ps.n_owned].copy(), vmin, vmax)
        self._mood_bounds_at = (self.step_no, bounds)
        return bounds

    def _mood_bounds_here(self, bounds):
        """``bounds`` (ids, vmin, vmax of the particles owned at the start of the step)
        with the rows of the particles that migrated to this rank during the step, from
        the ranks that owned them then (collective under MPI; serial: as they are)."""
        if not self._mood_mpi:
            return bounds
        b_ids, vmin, vmax = bounds
        n = self.ps.n_owned
        want = np.setdiff1d(self.ps.id[:n], b_ids)
        wanted = np.unique(np.concatenate(self.comm.allgather(want)))
        have = np.isin(b_ids, wanted)
        parts = self.comm.allgather((b_ids[have], vmin[have], vmax[have]))
        return (np.concatenate([b_ids] + [p[0] for p in parts]),
                np.concatenate([vmin] + [p[1] for p in parts]),
                np.concatenate([vmax] + [p[2] for p in parts]))

    def _mood_step(self, dt, saved=None) -> None:
        """One step with the a posteriori fallback: take it with the run's kernel and
        scheme; mark the fluid particles whose new state is invalid (a failed state, S_a
        or rhs check), whose neighbourhood is deficient for the run's kernel (S_a = rho_a -
        m_a W_aa below mood_s rho_a, both schemes), outside the relaxed local bounds [min (1 - mood_tol), max (1 +
        mood_tol)] of rho and e over their neighbourhood at the start of the step, and
        (mood_grow) the particles within the support of a marked one; redo the step from its start with the marked particles' density
        and right-hand side from the base pass (kernel CkO2, scheme KD), at the start
        state (re-evaluated) and in the step, at most mood_passes times (marks
        accumulate). A particle still invalid after that fails
        the step (SimulationFailure: retried with dt / 4 where max_retries allows)."""
        cfg, comm = self.cfg, self.comm
        bounds = self._mood_bounds()
        if saved is None:  # (else the caller's copy of this same state)
            saved = self._save_state()
        # the particles the last step kept marked start marked (no redo where the same
        # particles stay troubled, as at a thin neighbourhood); each step's final check
        # decides anew which stay
        marked = self._mood_carry
        for npass in range(cfg.mood_passes + 1):
            force = np.union1d(marked, self._mood_carry_f)  # a priori marks: the force only
            self._mood_mask = force if len(force) else None
            self._mood_dens = marked
            self._mood_collect = []
            self._mood_rho_ho = None
            broken = False
            try:
                self.step(dt)
            except RuntimeError as exc:
                # an invalid state carried on (collected, not raised) until the grid
                # failed (a particle flung astray): this pass marks only what was collected
                broken = f"step {self.step_no} (t = {self.t:.6g}): {exc}"
            finally:
                collected, self._mood_collect = self._mood_collect, None
                self._mood_mask = self._mood_cur = self._mood_dens = None
            if broken:  # (on every rank alike: evaluate agrees on a grid failure)
                trouble = (np.unique(np.concatenate([c[0] for c in collected])) if collected
                           else np.zeros(0, np.int64))
                if (npass == cfg.mood_passes
                        or not comm.allreduce(int(len(np.setdiff1d(trouble, marked))))):
                    msgs = [m for m in comm.allgather(collected[0][1] if collected else None) if m]
                    raise SimulationFailure(msgs[0] if msgs else broken)
            else:
                trouble = self._mood_troubled(collected, bounds)
            self._mood_carry = self._mood_global(trouble)
            new = np.setdiff1d(trouble, marked)
            if comm.allreduce(int(len(new))) == 0 or npass == cfg.mood_passes:
                break
            marked = np.union1d(marked, self._mood_global(new))
            self._restore_state(saved)
            self._mood_restart(marked, np.union1d(marked, self._mood_carry_f))
        # halo copies of v and e as the corrector left their sources (the a priori marks
        # read v, the next step's local bounds e; the evaluation copied the predicted ones)
        self.domain.update_halos(self.ps, ("v", "e"))
        self._mood_carry_f = self._mood_global(self._mood_apriori())
        n = self.ps.n_owned
        fl = self.ps.kind[:n] == FLUID
        self.mood_evals += int(fl.sum())
        self.mood_count += int(np.isin(self.ps.id[:n], force).sum())  # (owned now)
        self.mood_marked_steps += int(comm.allreduce(int(len(force))) > 0)
        self.mood_redone += int(npass > 0)
        msgs = [m for m in comm.allgather(collected[0][1] if collected else None) if m]
        if msgs:
            raise SimulationFailure(msgs[0])
        self._check_dt()

    def _mood_restart(self, marked, force) -> None:
        """After a restore: evaluate the start state again with the particles ``force``
        taking the base pass's right-hand side and ``marked`` (a subset) its density
        too, so that the redone step's first kick and drift use them (the step keeps
        its dt)."""
        dt_next = self.dt_next
        self._mood_bounds_next = (None, None)  # the state changes: no longer its bounds
        self._mood_mask, self._mood_dens, self._mood_collect = force, marked, []
        try:
            self.evaluate(migrate=True)
        finally:
            self._mood_mask = self._mood_cur = self._mood_collect = self._mood_dens = None
        self.dt_next = dt_next

    def _mood_apriori(self):
        """Ids of the owned fluid particles marked a priori for the next step, on the last
        evaluation's grid (its evaluations take the base pass's force there from its
        start, no redo), scheme DF: a shock within the support (mood_shock: a neighbour approaching
        faster than mood_shock min(c_a, c_b); grown by mood_grow supports), or a
        neighbour nearer than mood_pair (m_a / rho)^(1/d), rho the largest density within
        the support (mood_pair_rho = max; own: rho_a) (particles pairing or crossing; DF's
        pressure force, a difference of p, does not push apart two particles of equal
        pressure, the base KD pass does; grown by mood_pair_grow supports). Empty where
        both are off or the grid is gone. The same walk gives the next step's local
        bounds (``_mood_bounds_next``: the state the next step starts from)."""
        cfg, ps, n = self.cfg, self.ps, self.ps.n_owned
        g = getattr(self.backend, "grid", None)
        # scheme DF only: both guard against DF's own failures (its volume-weighted
        # pressure differences push a hot particle at a strong shock into the light gas;
        # it does not push apart a close pair of equal pressure). Marked in KD they only
        # perturb it: Sod KD C4O4 L1(rho) 2.23e-3 -> 6.1e-3 with the pair marks,
        # strong_shock KD C4O6 0.098 -> 0.258 with the shock marks (tools/NOTES.md)
        df = cfg.scheme == "DF"
        shock = cfg.get("mood_shock", 0) if df else 0
        pair = cfg.get("mood_pair", 0) if df else 0
        if g is None or len(g.order) != ps.n:
            return np.zeros(0, np.int64)
        bounds = cfg.mood_tol > 0
        if not (shock > 0 or pair > 0 or bounds):
            return np.zeros(0, np.int64)
        from .robust import neighbourhood_scan
        pair_max = pair > 0 and cfg.get("mood_pair_rho", "max") == "max"
        vmin, vmax, near_shock, dmin = neighbourhood_scan(ps, g, bounds or pair_max,
                                                          max(shock, 0.0), pair > 0)
        if bounds:
            self._mood_bounds_next = (self.step_no, (ps.id[:n].copy(), vmin, vmax))
        fl = ps.kind[:n] == FLUID
        ids = np.zeros(0, np.int64)
        if shock > 0:  # grown: the whole shock, which the AV spreads over a support or two
            s = fl & near_shock
            self.mood_why["shock"] += self._mood_any(s.any())
            ids = self._mood_grow(ps.id[:n][s], cfg.mood_grow)
        if pair > 0:  # both particles of a close pair, grown by mood_pair_grow
            rho_sp = vmax[:, 0] if pair_max else ps.rho[:n]
            spacing = (ps.m[:n] / rho_sp) ** (1.0 / ps.dim)
            s = fl & (dmin < pair * spacing)
            self.mood_why["pair"] += self._mood_any(s.any())
            ids = np.union1d(ids, self._mood_grow(ps.id[:n][s], cfg.get("mood_pair_grow", 1)))
        return ids

    def _mood_troubled(self, collected, bounds):
        """Ids of the owned fluid particles the step should recompute (see _mood_step)."""
        cfg, ps, n = self.cfg, self.ps, self.ps.n_owned
        fl = ps.kind[:n] == FLUID
        ids = [c[0] for c in collected]
        self.mood_why["invalid"] += self._mood_any(bool(ids))
        if bounds is not None:
            from .robust import outside_bounds
            b_ids, vmin, vmax = self._mood_bounds_here(bounds)
            if len(b_ids) != n or not np.array_equal(b_ids, ps.id[:n]):  # particles moved
                srt = np.argsort(b_ids)
                rows = srt[np.searchsorted(b_ids[srt], ps.id[:n])]
                vmin, vmax = vmin[rows], vmax[rows]
            out = fl & outside_bounds(np.stack([ps.rho[:n], ps.e[:n]], axis=1),
                                      vmin, vmax, cfg.mood_tol)
            self.mood_why["bounds"] += self._mood_any(out.any())
            ids.append(ps.id[:n][out])
        if cfg.mood_s > 0:  # a deficient neighbourhood of the run's kernel (both schemes)
            # with the run's kernel's density also where the base pass replaced it
            rho = ps.rho[:n] if self._mood_rho_ho is None else self._mood_rho_ho
            S = rho - ps.m[:n] * self.kernel.w0(ps.H[:n])
            thin = fl & (S < cfg.mood_s * rho) & (S != 0)  # S_a = 0: no neighbours at all
            hit = self._mood_any(thin.any())
            self.mood_why["S"] += hit
            if hit and not self._mood_thin_said:
                self._mood_thin_warning(thin, fl, S, rho)
            ids.append(ps.id[:n][thin])
        ids = np.unique(np.concatenate(ids)) if ids else np.zeros(0, np.int64)
        return self._mood_grow(ids, cfg.mood_grow)  # the marked particles' neighbours too

    def _mood_thin_warning(self, thin, fl, S, rho) -> None:
        """Once a run: where the S_a test marks most fluid particles (collective), say
        that the run is in effect its base kernel's KD run and what would help."""
        c = self.comm
        n_thin, n_fl = c.allreduce(int(thin.sum())), c.allreduce(int(fl.sum()))
        if n_thin <= 0.5 * max(n_fl, 1):
            return
        self._mood_thin_said = True
        cfg = self.cfg
        q = 1.0 - S[fl] / rho[fl]  # m_a W_aa / rho_a
        # the ranks' medians weighted by their fluid particles (a rank with none adds 0)
        q_med = c.allreduce(float(np.median(q)) * len(q) if len(q) else 0.0) / max(n_fl, 1)
        base = cfg.kernel[:3] + "2"
        if self.adaptive:
            # m W_aa / rho_a falls about as 1 / n_ngb
            from .config import DEFAULT_NGB
            ngb = cfg.n_ngb or DEFAULT_NGB[self.ps.dim]
            hint = f"raise n_ngb (from {ngb:g} to about {ngb * q_med / (1.0 - cfg.mood_s) * 1.2:.0f})"
        else:
            hint = "raise H"
        self.log(f"mood: {100.0 * n_thin / max(n_fl, 1):.0f} % of the fluid particles have "
                 f"S_a < mood_s rho_a = {cfg.mood_s:g} rho_a with kernel {cfg.kernel} "
                 f"(median m_a W_aa / rho_a = {q_med:.2f}: too few neighbours for it); they "
                 f"take the base kernel {base} and the KD form, so this run is mostly a "
                 f"{base} KD run: {hint}, or lower mood_s")

    def _mood_global(self, ids):
        """Under MPI the union of every rank's ``ids`` (marks are kept by id on every
        rank, so that a particle that migrates keeps its mark); serial: ``ids``."""
        if not self._mood_mpi:
            return ids
        return np.unique(np.concatenate([np.asarray(a, np.int64) for a in self.comm.allgather(ids)]))

    def _mood_any(self, flag) -> int:
        """1 if ``flag`` holds on some rank (collective under MPI), else 0: the steps
        per criterion in summary.json count a step once, whichever ranks marked."""
        return int(self.comm.allreduce(int(bool(flag)), "max")) if self._mood_mpi else int(bool(flag))

    def _mood_grow(self, ids, layers):
        """``ids`` and the owned fluid particles within the support of one of them,
        ``layers`` times, on the last evaluation's grid (unchanged where that grid is
        gone). Collective under MPI: the marks of halo particles come from their owners
        (a halo update), on every rank alike, also where a rank has none."""
        ps, n = self.ps, self.ps.n_owned
        g = getattr(self.backend, "grid", None)
        if not layers or g is None or len(g.order) != ps.n:
            return ids
        if not self._mood_mpi and not len(ids):
            return ids
        from .robust import grow_marks
        fl = ps.kind[:n] == FLUID
        for _ in range(layers):
            ps._mark = np.zeros(ps.n)
            ps._mark[:n] = np.isin(ps.id[:n], ids)
            try:
                self.domain.update_halos(ps, ("_mark",))
                marked = ps._mark > 0.5
            finally:
                del ps._mark
            ids = np.union1d(ids, ps.id[:n][fl & grow_marks(ps, g, marked)])
        return ids

    def _mood_density(self) -> None:
        """Called from _check_state in a step that recomputes some particles: for those
        whose density the base pass gives too, the base pass's density (and zeta), then
        the EOS. Those are the particles marked by a check (``_mood_dens``) and, with
        mood_apriori_rho = base, those marked a priori too (their force and density from
        one kernel); with run, a particle marked a priori keeps the run's density."""
        ps, n = self.ps, self.ps.n_owned
        force = np.isin(ps.id[:n], self._mood_mask)
        if not force.any():
            self._mood_cur = None
            return
        self._mood_cur = force
        bb = self.base_backend  # the run's grid (and, adaptive, its search radius and bracket)
        bb.grid, bb.h_search = self.backend.grid, getattr(self.backend, "h_search", None)
        bb.grow = getattr(self.backend, "grow", 0.0)
        if self._mood_dens is None or self.cfg.mood_apriori_rho == "base":
            dens = force
        else:
            dens = np.isin(ps.id[:n], self._mood_dens)
        if not dens.any():
            return
        keep = {k: getattr(ps, k)[:n].copy() for k in ("rho", "H", "zeta")}
        bb.density(ps)
        base = {k: getattr(ps, k)[:n].copy() for k in ("rho", "zeta")}
        self._mood_rho_ho = keep["rho"]
        ps.H[:n] = keep["H"]  # the same closure (kernel CkO2): equal to h_tol; keep the run's
        for k in ("rho", "zeta"):
            getattr(ps, k)[:n] = np.where(dens, base[k], keep[k])
        self.backend.eos(ps)

    def _mood_rhs(self, diag):
        """Called from _check_rhs: the base pass's right-hand side (KD, kernel CkO2, on
        each particle's density of this evaluation: the base pass's where _mood_density
        gave it, the run's elsewhere) for the recomputed particles."""
        if self._mood_mpi:  # collective: the halo update where any rank has marks
            if not self.comm.allreduce(int(self._mood_cur is not None)):
                return diag
            self.domain.update_halos(self.ps, self.base_halo_fields)
            if self._mood_cur is None:
                return diag
        elif self._mood_cur is None:
            return diag
        else:
            self.domain.update_halos(self.ps, self.base_halo_fields)
        mask = self._mood_cur
        ps, n = self.ps, self.ps.n_owned
        dv, de = ps.dv[:n].copy(), ps.de[:n].copy()
        db = self.base_backend.rhs(ps)
        ps.dv[:n] = np.where(mask[:, None], ps.dv[:n], dv)
        ps.de[:n] = np.where(mask, ps.de[:n], de)
        diag = dict(diag)
        diag["vsig"] = np.where(mask, db["vsig"], diag["vsig"])
        diag["mood"] = mask
        return diag

    def _mood_summary(self) -> dict:
        if not self.mood_on:
            return {"mood_fraction": None}
        c = self.comm
        return {"mood_fraction": c.allreduce(self.mood_count) / max(c.allreduce(self.mood_evals), 1),
                "mood_particle_steps": c.allreduce(self.mood_count),
                "mood_steps_redone": self.mood_redone,
                "mood_steps_marked": self.mood_marked_steps,
                "mood_marks": dict(self.mood_why)}

    def _save_state(self):
        ps, n = self.ps, self.ps.n_owned
        return ({k: getattr(ps, k)[:n].copy() for k in FIELDS}, n, self.t, self.step_no,
                self.dt_next, np.array(self.domain.cuts), len(self.balance_log))

    def _restore_state(self, saved) -> None:
        arrays, n, self.t, self.step_no, self.dt_next, cuts, n_bal = saved
        self._h_local = None  # the H_a statistics are those of the state left
        self._box_terms = self._box = self._kept_bad = self._kept = None  # (likewise)
        for k, a in arrays.items():
            setattr(self.ps, k, a.copy())
        self.ps.n_owned = n
        self.domain.set_cuts(cuts)
        del self.balance_log[n_bal:]

    def rebalance(self) -> None:
        """New slab cuts from the weighted quantiles of x over all ranks (weight: the
        particle's neighbour-range work is not yet measured, so 1 per particle) when the
        particle-count imbalance max/mean exceeds rebalance_threshold. The particles move
        at the next migration. Logged in ``self.balance_log``."""
        ps = self.ps
        before = imbalance(self.comm, ps.n_owned)
        moved = before >= self.cfg.rebalance_threshold
        if moved:
            n = ps.n_owned
            self._set_cuts(global_cuts(self.comm, to_host(ps.x[:n, 0]), np.ones(n), self.comm.size))
        entry = {"step": self.step_no, "t": self.t, "imbalance": before, "rebalanced": bool(moved)}
        if not moved:
            entry["after"] = before
        self.balance_log.append(entry)

    def _fluid_add(self, arr, fl, inc) -> None:
        """arr[fl] += inc[fl], the same values, without a boolean index (on the GPU a
        mask index is a scan and a host sync)."""
        if self.all_fluid:
            arr += inc
            return
        where = fl if arr.ndim == 1 else fl[:, None]
        if array_module(arr) is np:  # the same sums without the gathers
            np.add(arr, inc, out=arr, where=where)
        else:  # (a boolean index would be a host synchronisation per call)
            array_module(arr).copyto(arr, arr + inc, where=where)

    def _kicked(self, arr, fl, inc):
        """A new array with _fluid_add's values: arr + inc on fluid rows, arr on the
        others."""
        if self.all_fluid:
            return arr + inc
        return array_module(arr).where(fl if arr.ndim == 1 else fl[:, None], arr + inc, arr)

    def _step_box(self, dt):
        """The device path's grid box for this step's evaluations (one rank; else
        None): predicted from the min and max of x, v, dv at the step's start (read
        with the last step's checks; formed from the state after a start, a restart or
        a retry: the same values). x + dt v + dt^2/2 a lies within it, and so do the
        leapfrog's drift and both of rk2's evaluations (x + dt v, then + dt^2/2 a)."""
        box = None
        if self.device_checks and self.comm.size == 1:
            ps, n = self.ps, self.ps.n_owned
            if self._box_terms is None:
                self._box_terms = to_host(self.backend.box_terms(ps.x[:n], ps.v[:n],
                                                                 ps.dv[:n]))
            box = self._predict_box(self._box_terms, dt)
        self._box_terms = None
        return box

    def _evaluate_in(self, box, **kw):
        """evaluate(migrate=True, **kw) with the grid's predicted ``box`` (or None)."""
        self._box = box
        try:
            return self.evaluate(migrate=True, **kw)
        finally:
            self._box = None

    def _leapfrog(self, dt):
        ps = self.ps
        n = ps.n_owned
        box = self._step_box(dt)
        if self.fused_tail:  # the same operations in one kernel
            self.backend.drift(ps, dt)
        else:
            fl = ps.kind[:n] == FLUID
            x, v, e, a, de = ps.x[:n], ps.v[:n], ps.e[:n], ps.dv[:n], ps.de[:n]
            x += dt * v  # frozen particles drift with their constant velocity
            self._fluid_add(x, fl, 0.5 * dt * dt * a)
            self._fluid_add(v, fl, dt * a)
            self._fluid_add(e, fl, dt * de)
        self._kept = None
        a_old, de_old = self._evaluate_in(box, kick=0.5 * dt, tau=dt)
        n = ps.n_owned
        kept, self._kept = self._kept, None
        if kept is not None:  # the device tail formed them (the same operations)
            ps.v[:n], ps.e[:n] = kept
            return
        fl = ps.kind[:n] == FLUID
        self._fluid_add(ps.v[:n], fl, 0.5 * dt * (ps.dv[:n] - a_old))
        self._fluid_add(ps.e[:n], fl, 0.5 * dt * (ps.de[:n] - de_old))

    def _rk2(self, dt):
        ps = self.ps
        n = ps.n_owned
        fl = ps.kind[:n] == FLUID
        box = self._step_box(dt)  # (both evaluations' positions lie within it)
        ps.x[:n] += dt * ps.v[:n]  # y1 = y0 + dt f(y0)
        self._fluid_add(ps.v[:n], fl, dt * ps.dv[:n])
        self._fluid_add(ps.e[:n], fl, dt * ps.de[:n])
        # f(y1), after migration: a particle that drifted past a cut is evaluated by
        # its new rank with all its neighbours; f(y0) travels with it in dv, de
        a0, de0 = self._evaluate_in(box, tau=dt)
        n = ps.n_owned
        fl = ps.kind[:n] == FLUID
        # y = y1 + dt/2 (f(y1) - f(y0)); x: v1 - v0 = dt a0
        self._fluid_add(ps.x[:n], fl, 0.5 * dt * dt * a0)
        self._fluid_add(ps.v[:n], fl, 0.5 * dt * (ps.dv[:n] - a0))
        self._fluid_add(ps.e[:n], fl, 0.5 * dt * (ps.de[:n] - de0))
        self._evaluate_in(box, final=True)

    # -- diagnostics ----------------------------------------------------------------
    def totals(self) -> dict:
        """Global mass, momentum and total energy of all owned particles."""
        ps, n = self.ps, self.ps.n_owned
        m, v, e = ps.m[:n], ps.v[:n], ps.e[:n]
        mass = self.comm.allreduce(float(m.sum()))
        mom = self.comm.allreduce(to_host((m[:, None] * v).sum(axis=0)))
        energy = self.comm.allreduce(float((m * (e + 0.5 * (v * v).sum(axis=1))).sum()))
        return {"mass": mass, "momentum": mom, "energy": energy}

    def metrics(self) -> dict:
        terms = self.scene.metric_terms(self.ps.host_copy(), self.t)
        reduced = {k: self.comm.allreduce(v, op) for k, (op, v) in sorted(terms.items())}
        out = self.scene.finish_metrics(reduced, self.t)
        now, t0 = self.totals(), self.totals0
        expected = getattr(self.scene, "expected_momentum_change", None)
        dmom = now["momentum"] - t0["momentum"]
        out["conservation"] = {
            "mass_rel_drift": (now["mass"] - t0["mass"]) / t0["mass"],
            "momentum_change": dmom.tolist(),
            "energy_rel_drift": (now["energy"] - t0["energy"]) / abs(t0["energy"]),
        }
        if expected is not None:
            out["conservation"]["momentum_change_expected"] = expected(self.t).tolist()
        return out

    def neighbour_stats(self) -> dict | None:
        """Collective: min / mean / max over owned fluid particles of the particles
        within H_a (self included) and of H_a, on the grid of the last evaluation; None
        where the halos of that evaluation are gone."""
        ps, b = self.ps, self.backend
        g = getattr(b, "grid", None)
        stale = int(g is None or len(g.order) != ps.n)
        if self.comm.allreduce(stale, "max"):
            return None
        n = ps.n_owned
        fl = ps.kind[:n] == FLUID
        cnt = b.neighbour_counts(ps)[fl]
        H = ps.H[:n][fl]
        k = int(cnt.size)
        out = {"t": self.t, "step": self.step_no,
               "ngb_min": self.comm.allreduce(int(cnt.min()) if k else 1 << 60, "min"),
               "ngb_max": self.comm.allreduce(int(cnt.max()) if k else 0, "max"),
               "ngb_mean": self.comm.allreduce(float(cnt.sum()) if k else 0.0)
               / max(self.comm.allreduce(k), 1),
               "H_min": self.comm.allreduce(float(H.min()) if k else np.inf, "min"),
               "H_max": self.comm.allreduce(float(H.max()) if k else 0.0, "max")}
        if self.adaptive:
            out["n_ngb"] = self.cfg.n_ngb
            it = getattr(self, "h_iters", None)  # the last closure's (iterations, particles)
            if it is not None:
                tot = self.comm.allreduce(int(it[0]))
                out["h_iters_mean"] = tot / max(self.comm.allreduce(int(it[1])), 1)
        self.h_log.append(out)
        return out

    def snapshot(self, name=None, reason="cadence"):
        """Write a snapshot (collective) with everything a restart needs; returns the
        path. Numbered snapshots count up; named ones (restart, failed) do not."""
        if self.outdir is None:
            return None
        if name is None:
            name = f"snap_{self.snap_no:04d}.h5"
            self.snap_no += 1
        if reason in ("initial", "cadence", "final"):
            with self.timers("diagnostics"):
                self.neighbour_stats()
        with self.timers("output"):
            ps = self.ps if self.ps.xp is np else self.ps.host_copy()
            t0 = self.totals0
            w = write(self.outdir / name, ps, self.comm, {
                "time": self.t, "step": self.step_no, "scene": self.scene.name,
                "kernel": self.cfg.kernel, "scheme": self.cfg.scheme, "dim": self.scene.dim,
                "config": dict(self.cfg), "reason": reason, "snap_no": self.snap_no,
                "dt_next": self.dt_next, "next_snap_t": self.next_snap_t,
                "cuts": np.asarray(self.domain.cuts, float),
                "mood_carry": self._mood_carry_json(self._mood_carry),
                "mood_carry_f": self._mood_carry_json(self._mood_carry_f),
                "totals0": json.dumps({"mass": t0["mass"], "momentum": to_host(t0["momentum"]).tolist(),
                                       "energy": t0["energy"]})})
        self.log(f"snapshot {w.path.name} ({reason}): {w.n_total} particles, mode {w.mode}, "
                 f"{w.gb_per_s:.2f} GB/s")
        self.output_log.append({"file": w.path.name, "t": self.t, "step": self.step_no,
                                "mode": w.mode, "seconds": w.seconds, "bytes": w.nbytes})
        return w.path

    # -- the run --------------------------------------------------------------------
    def run(self, progress=None) -> dict:
        """Advance to t_end, writing snapshots; returns the summary (also written to
        OUTDIR/summary.json). A SimulationFailure writes ``snap_failed.h5`` and a
        summary with the failure, then propagates."""
        cfg = self.cfg
        if self.step_no == 0:
            self.snapshot(reason="initial")
        failure = None
        wall0 = last_ckpt = time.perf_counter()
        timers0 = dict(self.timers.total)  # the loop's own stage times: less the set-up's
        steps0 = self.step_no
        interrupted = False
        try:
            while self.t < cfg.t_end * (1 - 1e-12):
                # shorten only a last step that really is shorter: a step of dt_next
                # that lands within rounding of t_end keeps its dt, so a run stopped
                # at t_end / 2 takes the same steps as the full run
                dt = self.dt_next
                if cfg.t_end - self.t < dt * (1 - 1e-9):
                    dt = cfg.t_end - self.t
                self.guarded_step(dt)
                if progress is not None:
                    progress(self.t, self.step_no)
                done = self.t >= cfg.t_end * (1 - 1e-12)
                if not done and (self.t >= self.next_snap_t * (1 - 1e-12) or (
                        cfg.snap_steps and self.step_no % cfg.snap_steps == 0)):
                    self.snapshot()
                while self.next_snap_t <= self.t * (1 + 1e-12):
                    self.next_snap_t += cfg.snap_dt
                # one collective decides for all ranks: 2 = stop signal, 1 = wall-clock
                # checkpoint due (rank clocks differ; the max keeps them in step)
                due = 2 if self.stop_signal else int(
                    cfg.snap_wall > 0 and time.perf_counter() - last_ckpt > 60 * cfg.snap_wall)
                due = self.comm.allreduce(due, "max")
                if due and not done:
                    self.ps.drop_halos()
                    self.snapshot("snap_restart.h5", reason="signal" if due == 2 else "wall clock")
                    last_ckpt = time.perf_counter()
                    if due == 2:
                        interrupted = True
                        break
        except SimulationFailure as exc:
            failure = str(exc)
            self.ps.drop_halos()
            self.snapshot("snap_failed.h5", reason="failure")
        wall = time.perf_counter() - wall0
        steps = self.step_no - steps0
        if failure is None and not interrupted:
            self.snapshot(reason="final")
        summary = {
            "scene": self.scene.name, "kernel": cfg.kernel, "scheme": cfg.scheme,
            "dim": self.scene.dim, "backend": self.backend.name, "n_ranks": self.comm.size,
            "n_particles": self.n_total, "n_fluid": self.n_fluid,
            "steps": steps, "t": self.t, "wall_s": wall,
            "setup_s": self.timers.total.get("setup", 0.0),
            "particle_updates_per_s": self.n_fluid * steps / wall if wall > 0 else None,
            "failed": failure,
            "metrics": self.metrics() if failure is None and not interrupted else None,
            "timers_s": {k: v for k, v in self.timers.total.items()},
            "loop_timers_s": {k: v - timers0.get(k, 0.0) for k, v in self.timers.total.items()
                              if k != "setup"},
            "balance_log": self.balance_log,
            "neighbour_log": self.h_log,
            "h_capped": self.h_capped,
            "h_widenings": self.h_widenings,
            "grid_redos": self.grid_redos,
            "retries": self.retries,
            "df_fallback_fraction": (self.comm.allreduce(self.fallback_count)
                                     / max(self.comm.allreduce(self.fluid_evals), 1)),
            # (guarded DF particles take the KD form: df_fallback_fraction counts them too)
            "rho_guard_fraction": ((self.comm.allreduce(self.guard_count)
                                    / max(self.comm.allreduce(self.fluid_evals), 1))
                                   if getattr(self.backend, "rho_guard", 0.0) > 0.0 else None),
            **self._mood_summary(),
            "output_log": self.output_log,
            "interrupted": interrupted,
            "config": dict(cfg),
        }
        if self.outdir is not None and self.comm.rank == 0:
            with open(self.outdir / "summary.json", "w") as f:
                json.dump(summary, f, indent=2, default=_json_default)
        if failure is not None:
            raise SimulationFailure(failure)
        return summary


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))


def progress_bar(cfg, comm):
    """A tqdm bar over simulation time on rank 0 when stderr is a terminal."""
    if not cfg.progress or comm.rank != 0 or not sys.stderr.isatty():
        return None, lambda: None
    from tqdm import tqdm
    bar = tqdm(total=cfg.t_end, unit="t", bar_format="{l_bar}{bar}| t={n:.4g}/{total:.4g} [{elapsed}<{remaining}]")

    def update(t, step):
        bar.n = min(t, cfg.t_end)
        if step % 20 == 0:
            bar.refresh()

    return update, bar.close


def install_stop_signals(sim) -> None:
    """SIGTERM and SIGUSR1 (what SLURM sends before a time limit, see jobs/) and SIGINT
    (Ctrl-C) ask the run to write ``snap_restart.h5`` at the end of the current step and
    stop, with the summary; ``sim.stop_signal`` holds the signal (psph.run exits 0 for
    SIGTERM / SIGUSR1, 130 for SIGINT). A second SIGINT while stopping is the default
    KeyboardInterrupt."""
    import signal

    def handler(signum, frame):
        if signum == signal.SIGINT and sim.stop_signal == signal.SIGINT:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt
        sim.stop_signal = signum

    for sig in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT):
        signal.signal(sig, handler)
