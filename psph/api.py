"""The Python API of psph (see docs/API.md): run a scene, load a snapshot, and the checks
the command line makes before a run.

    import psph
    summary = psph.simulate("sod", outdir="out/sod", t_end=0.1, kernel="C6O4")
    snap = psph.load("out/sod/snap_0001.h5")          # dict of numpy arrays + "attrs"
    df = psph.load("out/sod/snap_0001.h5", frame=True)  # a pandas DataFrame

Everything that is bad input raises :class:`psph.config.ConfigError` (a ValueError) with
a one-line message naming the value and what is allowed, before anything is written.
"""
from __future__ import annotations

import importlib.util
import math
import os
import shutil
import sys
from pathlib import Path

from .config import ConfigError, load_toml, resolve

#: refuse a run of more fixed-dt steps than this
MAX_STEPS = 1e8
#: refuse a run that would write more snapshots than this
MAX_SNAPSHOTS = 100_000
#: the log file every CLI run writes in its output directory (rank 0)
LOG_NAME = "psph.log"
#: what ``--overwrite`` removes from an output directory: the files psph writes
PSPH_FILES = ("snap_*.h5", "snap_*.xmf", ".snap_*.tmp", ".snap_*.xmf.tmp", "summary.json",
              LOG_NAME, ".summary.json.tmp")
#: ... and the folders of per-rank parts of virtual-dataset snapshots
PSPH_DIRS = ("snap_*.h5.parts",)


# -- scenes ------------------------------------------------------------------------------
def load_scene_file(path, name: str | None = None):
    """Import the Python file ``path`` and return the Scene subclass it defines (the one
    it registers with ``@psph.scenes.register``, or else the one Scene subclass defined
    in it); ``name`` picks one when it defines several. ConfigError on any problem."""
    from .scenes import SCENES, Scene
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"scene file {str(path)!r} does not exist")
    before = dict(SCENES)
    mod_name = f"psph_user_scene_{path.stem}_{abs(hash(str(path.resolve()))) % 10**8}"
    spec = importlib.util.spec_from_file_location(mod_name, path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"scene file {str(path)!r} is not a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as exc:  # the user's code: report where, in one line
        import traceback
        tb = traceback.extract_tb(exc.__traceback__)
        where = next((f"{fr.filename}:{fr.lineno}" for fr in reversed(tb)
                      if Path(fr.filename).resolve() == path.resolve()), str(path))
        msg = " ".join(str(exc).split())
        raise ConfigError(f"scene file {str(path)!r} failed to import at {where}: "
                          f"{type(exc).__name__}: {msg}") from None
    new = [cls for k, cls in SCENES.items() if before.get(k) is not cls]
    if not new:  # defined but not registered
        new = [v for v in vars(module).values() if isinstance(v, type)
               and issubclass(v, Scene) and v is not Scene and v.__module__ == mod_name]
    if name is not None:
        picked = [c for c in new if c.name == name]
        if not picked:
            raise ConfigError(f"scene file {str(path)!r} defines no scene {name!r}; it "
                              f"defines: {', '.join(c.name for c in new) or 'none'}")
        new = picked
    if not new:
        raise ConfigError(f"scene file {str(path)!r} defines no Scene subclass; write "
                          "`@psph.scenes.register class MyScene(psph.scenes.Scene): name = ...`")
    if len(new) > 1:
        raise ConfigError(f"scene file {str(path)!r} defines several scenes "
                          f"({', '.join(c.name for c in new)}); name one: "
                          f"python -m psph.run NAME --scene-file {path}")
    cls = new[0]
    if not cls.name:
        raise ConfigError(f"scene class {cls.__name__} in {str(path)!r} has no name; "
                          "set the class attribute name = '...'")
    SCENES.setdefault(cls.name, cls)
    return cls


def scene_class(scene):
    """A Scene subclass from a name, a path to a .py file, or the class itself."""
    from .scenes import Scene, get_scene
    if isinstance(scene, type) and issubclass(scene, Scene):
        return scene
    if isinstance(scene, os.PathLike) or str(scene).endswith(".py"):
        return load_scene_file(scene)
    return get_scene(str(scene))


def make_config(scene, config_file=None, **overrides):
    """The resolved config: the scene's defaults < the TOML file < ``overrides`` (Python
    values or strings, as after ``--set``)."""
    cls = scene_class(scene)
    toml_values = load_toml_checked(config_file) if config_file else {}
    return resolve(cls, toml_values, overrides)


def load_toml_checked(path) -> dict:
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"config file {str(p)!r} is a directory; give a TOML file of flat "
                          "`key = value` lines")
    try:
        return load_toml(p)
    except OSError as exc:
        raise ConfigError(f"config file {str(p)!r} cannot be read ({exc.strerror or exc})") from None


# -- checks before a run -----------------------------------------------------------------
def available_memory() -> int | None:
    """Bytes of memory available to a new process (MemAvailable, else free pages)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def estimate_particles(scene_cls, cfg):
    """(particle count, the coarsest initial spacing, the key that sets the count) of
    the built-in scenes from their config, without building them; None when unknown (a
    user's scene). Rough (a few per cent) but enough for the memory and H checks."""
    name = scene_cls.name
    g = cfg.get
    try:
        if name in ("sod", "strong_shock", "double_rarefaction") or (
                scene_cls.dim == 1 and "rho_l" in cfg and "n_sph" in cfg and "x0" in cfg
                and "buffer" in cfg):
            b = cfg.buffer * cfg.H
            n = cfg.n_sph * (cfg.rho_l * (cfg.x0 + b) + cfg.rho_r * (1.0 - cfg.x0 + b))
            return n, 1.0 / (cfg.n_sph * min(cfg.rho_l, cfg.rho_r)), "n_sph"
        if name == "shu_osher":
            from .scenes.shu_osher import RHO_L, X_LEFT, X_RIGHT, X_SHOCK
            n = cfg.n_sph * (RHO_L * (X_SHOCK - X_LEFT) + (X_RIGHT + cfg.buffer * cfg.H - X_SHOCK))
            return n, 1.0 / (0.8 * cfg.n_sph), "n_sph"
        if name == "noh":
            n = 2 * cfg.n_sph * (0.5 + cfg.u0 * cfg.t_end + (cfg.buffer + 1) * cfg.H)
            return n, 1.0 / cfg.n_sph, "n_sph"
        if name == "sphere":
            dx = (4.0 / 3.0 * math.pi * cfg.R0 ** 3 / cfg.n_particles) ** (1.0 / 3.0)
            return float(cfg.n_particles), dx, "n_particles"
        if name == "sod_spherical":
            dx = 1.0 / cfg.n_sph
            r_out = cfg.r_fluid + cfg.buffer * cfg.H
            n = 4.0 / 3.0 * math.pi * cfg.n_sph ** 3 * (
                cfg.r0 ** 3 + (r_out ** 3 - cfg.r0 ** 3) * cfg.rho_out / cfg.rho_in)
            return n, dx * (cfg.rho_in / cfg.rho_out) ** (1.0 / 3.0), "n_sph"
        if name == "sedov":
            return 4.0 * cfg.n_cells ** 3, 1.0 / (4.0 ** (1.0 / 3.0) * cfg.n_cells), "n_cells"
        if name == "lattice":
            return float(cfg.n_side ** scene_cls.dim), cfg.L / cfg.n_side, "n_side"
        if g("n_sph") is not None and scene_cls.dim == 1 and g("L") is not None:
            return cfg.n_sph * cfg.L, 1.0 / cfg.n_sph, "n_sph"
    except (AttributeError, KeyError, TypeError, ZeroDivisionError, ValueError):
        return None
    return None


def bytes_per_particle(dim: int) -> int:
    """Memory of one particle in a run: the ParticleSet's fields (x, v, dv, the
    half-step and rk2 copies: 6 vectors; m, rho, e, p, c, de, S, id, ...: 16 scalars),
    the neighbour grid's row ranges (2 x 3^(d-1) int64), times 2 for halos and
    temporaries."""
    return 2 * (8 * (6 * dim + 16) + 16 * 3 ** (dim - 1))


def snapshot_bytes(n: float, dim: int) -> float:
    return n * (8 * (2 * dim + 4) + 8 + 1) + 20_000


def check_run(scene_cls, cfg, *, t_start: float = 0.0, built_cfg=None, n_ranks: int = 1,
              ranks_per_node: int | None = None, outdir=None) -> list[str]:
    """Refuse (ConfigError, one line naming the key) a run that cannot be what was
    meant; return warnings (one line each) for legal but surely unintended settings.

    * ``t_end`` past ``scene_cls.valid_until(built_cfg or cfg)``;
    * more than MAX_STEPS fixed-dt steps (t_end - t_start) / dt;
    * an estimated memory above the memory available (per node: the ranks on one node
      share it), more than MAX_SNAPSHOTS snapshots or their estimated size above the
      free disk space of ``outdir``;
    * ``H`` below the coarsest particle spacing (no neighbours: refused; below 2
      spacings: a warning); ``snap_dt`` below ``dt`` (a warning)."""
    warnings = []
    limit = scene_cls.valid_until(built_cfg if built_cfg is not None else cfg)
    if cfg.t_end > limit * (1 + 1e-12):
        why = scene_cls.valid_until_reason(built_cfg if built_cfg is not None else cfg)
        raise ConfigError(f"t_end={cfg.t_end:g} is past the time the {scene_cls.name} setup is "
                          f"valid for; allowed: t_end <= {limit:.6g} ({why})")
    span = max(cfg.t_end - t_start, 0.0)
    if cfg.get("dt_mode", "fixed") == "fixed" and span > 0:
        steps = span / cfg.dt
        if steps > MAX_STEPS:
            raise ConfigError(f"t_end={cfg.t_end:g} with dt={cfg.dt:g} is {steps:.3g} steps; "
                              f"allowed: at most {MAX_STEPS:.0e} (raise dt or lower t_end)")
    est = estimate_particles(scene_cls, cfg)
    if est is not None:
        n, spacing, key = est
        need = n * bytes_per_particle(scene_cls.dim)
        per_node = need / max(n_ranks, 1) * (ranks_per_node or n_ranks)
        avail = available_memory()
        if avail is not None and per_node > avail:
            raise ConfigError(f"{key}={cfg[key]} gives about {n:.3g} particles, an estimated "
                              f"{per_node / 1e9:.3g} GB of memory on this node, more than the "
                              f"{avail / 1e9:.3g} GB available; lower {key} (or use more nodes)")
        if cfg.get("h_mode", "fixed") != "adaptive" and spacing > 0:
            if cfg.H < spacing:
                raise ConfigError(f"H={cfg.H:g} is smaller than the particle spacing "
                                  f"{spacing:.3g}: particles would have no neighbours; allowed: "
                                  f"H >= {spacing:.3g} (about 4 spacings or more is usual)")
            if cfg.H < 2 * spacing:
                warnings.append(f"warning: H={cfg.H:g} is only {cfg.H / spacing:.2g} particle "
                                f"spacings ({spacing:.3g}): very few neighbours")
        snap_dt = cfg.get("snap_dt", 0) or 0
        if snap_dt > 0 and span > 0:
            n_snap = span / snap_dt
            if n_snap > MAX_SNAPSHOTS:
                raise ConfigError(f"snap_dt={snap_dt:g} gives {n_snap:.3g} snapshots up to "
                                  f"t_end={cfg.t_end:g}; allowed: at most {MAX_SNAPSHOTS}")
            if outdir is not None:
                total = n_snap * snapshot_bytes(n, scene_cls.dim)
                probe = next((p for p in [Path(outdir), *Path(outdir).parents] if p.exists()),
                             Path("."))
                free = shutil.disk_usage(probe).free
                if total > free:
                    raise ConfigError(f"snap_dt={snap_dt:g} gives {n_snap:.3g} snapshots of about "
                                      f"{snapshot_bytes(n, scene_cls.dim) / 1e6:.3g} MB, "
                                      f"{total / 1e9:.3g} GB in all, more than the "
                                      f"{free / 1e9:.3g} GB free; raise snap_dt")
    snap_dt = cfg.get("snap_dt", 0) or 0
    if 0 < snap_dt < cfg.dt and cfg.get("dt_mode", "fixed") == "fixed":
        warnings.append(f"warning: snap_dt={snap_dt:g} is smaller than dt={cfg.dt:g}: a "
                        "snapshot after every step")
    return warnings


# -- output directories ------------------------------------------------------------------
def psph_files(outdir) -> list[Path]:
    """The files and part folders of a previous psph run in ``outdir`` (what
    ``--overwrite`` removes); nothing else."""
    d = Path(outdir)
    if not d.is_dir():
        return []
    found = set()
    for pat in PSPH_FILES:
        found.update(p for p in d.glob(pat) if p.is_file() or p.is_symlink())
    for pat in PSPH_DIRS:
        found.update(p for p in d.glob(pat) if p.is_dir() and not p.is_symlink())
    return sorted(found)


def clean_outdir(outdir) -> list[Path]:
    """Remove the previous run's psph files (see :func:`psph_files`); return them. A part
    folder loses only its ``rank_*.h5`` files (and itself when then empty)."""
    removed = psph_files(outdir)
    for p in removed:
        if p.is_dir():
            for q in p.glob("rank_*.h5"):
                q.unlink()
            for q in p.glob(".rank_*.tmp"):
                q.unlink()
            try:
                p.rmdir()
            except OSError:
                pass  # something else in it: left alone
        else:
            p.unlink()
    return removed


def prepare_outdir(outdir, overwrite: bool, protect=()) -> None:
    """Refuse an existing non-empty directory unless ``overwrite``; check it can be
    written; with ``overwrite``, refuse a directory holding any path in ``protect`` (the
    snapshot a restart continues). Raises ConfigError; writes nothing."""
    outdir = Path(outdir)
    if str(outdir).strip() == "":
        raise ConfigError("output directory '' is empty; give a directory with -o DIR")
    if outdir.exists() and not outdir.is_dir():
        raise ConfigError(f"output path {str(outdir)!r} exists and is not a directory")
    if outdir.is_dir() and any(outdir.iterdir()):
        if not overwrite:
            raise ConfigError(f"output directory {str(outdir)!r} exists and is not empty; "
                              "pass --overwrite or choose another -o")
        for p in protect:
            p = Path(p).resolve()
            if outdir.resolve() in (p.parent, *p.parents):
                raise ConfigError(f"output directory {str(outdir)!r} holds {str(p)!r}, the run "
                                  "this restart continues; it is never overwritten: choose "
                                  "another -o (or none: a new restart_N folder beside it)")
    parent = outdir if outdir.exists() else next(
        (p for p in outdir.parents if p.exists()), Path("."))
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"output directory {str(outdir)!r} cannot be written "
                          f"({str(parent)!r} is not writable)")


def restart_outdir(snapshot) -> Path:
    """The default output directory of a restart of ``snapshot``: the first of
    restart_1, restart_2, ... that does not exist beside the run's directory (beside it,
    not inside, when the snapshot is itself in a restart_N folder)."""
    run_dir = Path(snapshot).parent
    base = run_dir.parent if run_dir.name.startswith("restart_") and \
        run_dir.name[8:].isdigit() else run_dir
    k = 1
    while (base / f"restart_{k}").exists():
        k += 1
    return base / f"restart_{k}"


# -- snapshots ---------------------------------------------------------------------------
def load(path, frame: bool = False):
    """Read the snapshot ``path`` (any write mode; checksums verified). Returns a dict of
    numpy arrays (``x`` (N, d), ``v`` (N, d), ``m``, ``rho``, ``e``, ``p``, ``id``,
    ``kind`` and whatever else the file holds, e.g. ``H``) plus ``attrs`` (a dict:
    time, step, scene, kernel, scheme, config, ...). With ``frame=True``, a pandas
    DataFrame with one row per particle (vectors as x, y, z / vx, vy, vz columns) and
    the attributes in ``df.attrs``. Raises psph.io.snapshot.SnapshotError (one line)
    for a missing, corrupt or foreign file."""
    from .io.snapshot import read_snapshot
    snap = read_snapshot(path)
    if not frame:
        return snap
    try:
        import pandas as pd
    except ImportError:
        raise ImportError("psph.load(..., frame=True) needs pandas: "
                          ".venv/bin/python -m pip install pandas") from None
    cols = {}
    for k, a in snap.items():
        if k == "attrs":
            continue
        if a.ndim == 2:
            names = ("x", "y", "z") if k == "x" else tuple(f"{k}{c}" for c in "xyz")
            for j in range(a.shape[1]):
                cols[names[j]] = a[:, j]
        else:
            cols[k] = a
    df = pd.DataFrame(cols)
    df.attrs.update(snap["attrs"])
    return df


# -- a run -------------------------------------------------------------------------------
def simulate(scene, outdir=None, *, overwrite: bool = False, config_file=None, restart=None,
        backend: str = "cpu", comm=None, log=None, progress=None, **overrides) -> dict:
    """Run ``scene`` (a name, a .py file or a Scene subclass) with the config layers
    scene defaults < ``config_file`` < ``overrides`` (``t_end=0.1``, ``kernel="C6O4"``,
    ...), writing into ``outdir`` (default out/NAME; created; an existing non-empty one
    needs ``overwrite``, which first removes the previous run's psph files only). With
    ``restart`` (a snapshot path) the run continues it (``scene`` may be None; output in
    a new restart_N folder unless ``outdir``). ``log``: a function of one string (default:
    print to stderr). Returns the summary dict (also in OUTDIR/summary.json). Raises
    ConfigError for bad input, psph.driver.SimulationFailure for a failed run."""
    from .driver import Simulation
    from .io.snapshot import decode_attrs, open_snapshot
    from .parallel.comm import SerialComm
    comm = comm or SerialComm()
    log = log or (lambda msg: print(f"psph: {msg}", file=sys.stderr))
    built = None
    t_start = 0.0
    if restart is not None:
        f, _, _ = open_snapshot(restart, deep=True)
        with f:
            attrs = decode_attrs(f)
        cls = scene_class(scene) if scene is not None else scene_class(str(attrs.get("scene")))
        built = resolve(cls, attrs["config"])
        cfg = resolve(cls, attrs["config"], overrides)
        t_start = float(attrs.get("time", 0.0))
        outdir = Path(outdir) if outdir is not None else restart_outdir(restart)
        protect = [restart]
    else:
        cls = scene_class(scene)
        cfg = make_config(cls, config_file, **overrides)
        outdir = Path(outdir) if outdir is not None else Path("out") / cls.name
        protect = []
    for w in check_run(cls, cfg, t_start=t_start, built_cfg=built, n_ranks=comm.size,
                       outdir=outdir):
        log(w)
    if comm.rank == 0:
        prepare_outdir(outdir, overwrite, protect)
    sim = Simulation(cls(cfg), cfg, comm=comm, backend=backend, log=log,
                     restart=str(restart) if restart is not None else None)
    if comm.rank == 0:
        if overwrite:
            clean_outdir(outdir)
        outdir.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    sim.outdir = outdir
    return sim.run(progress=progress)
