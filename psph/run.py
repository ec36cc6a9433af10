"""Command line: ``python -m psph.run SCENE [-c FILE.toml] [--set KEY=VALUE ...]
[--backend auto|cpu|gpu] [-o OUTDIR] [--overwrite] [--list [SCENE]] [--version]``;
SCENE is a scene name or a path to a Python file defining a Scene subclass
(``--scene-file FILE`` is the same); ``--restart SNAPSHOT`` continues a run.

Bad input (unknown scene, kernel, scheme or key, a value out of range, a t_end past the
scene's validity, a run too long or too large for this machine, an output directory that
exists or cannot be written) ends with one line on stderr naming the value and what is
allowed, exit code 2, and nothing written. A run that fails (NaN, non-positive density,
pressure or S_a) writes ``snap_failed.h5`` and exits 3. SIGTERM / SIGUSR1 write
``snap_restart.h5`` at the end of the step and exit 0; SIGINT (Ctrl-C) does the same
and exits 130. Everything a run prints also goes to OUTDIR/psph.log.
"""
from __future__ import annotations

import argparse
import os
import shlex
import signal
import sys
from pathlib import Path

from . import __version__
from .api import (LOG_NAME, check_run, clean_outdir, load_scene_file, load_toml_checked,
                  prepare_outdir, restart_outdir)
from .config import ConfigError, RUN_PARAMS, declared, parse_set, resolve
from .kernels import KERNELS
from .scenes import SCENES, get_scene

EXIT_BAD_INPUT = 2
EXIT_FAILED = 3
EXIT_SIGINT = 130

__all__ = ["main", "prepare_outdir"]


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors as one-line ConfigErrors (exit 2 through main)."""

    def error(self, message):
        raise ConfigError(f"{message} (see python -m psph.run --help)")


def build_parser():
    p = _Parser(prog="python -m psph.run",
                description="Run a psph scene (SPH gas dynamics).")
    p.add_argument("scene", nargs="?",
                   help="scene name (see --list), or a path ending in .py to a file that "
                        "defines a Scene subclass")
    p.add_argument("--scene-file", metavar="FILE.py",
                   help="import FILE.py and run the Scene subclass it defines (SCENE, if "
                        "also given, picks one by name)")
    p.add_argument("--restart", metavar="SNAPSHOT",
                   help="continue the run stored in SNAPSHOT (its scene and config; --set "
                        "may change keys such as t_end); output goes to a new folder "
                        "restart_N beside the run's folder unless -o; the run it continues "
                        "is never written to")
    p.add_argument("-c", "--config", help="TOML file of flat `key = value` lines")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                   help="override one config key (repeatable)")
    p.add_argument("--backend", default="auto", choices=("auto", "cpu", "gpu"),
                   help="compute backend (auto: GPU if CuPy sees one, else CPU)")
    p.add_argument("-o", "--outdir", help="output directory (default: out/SCENE)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into an existing, non-empty output directory after removing "
                        "the previous run's psph files (snap_*, summary.json, psph.log) and "
                        "nothing else")
    p.add_argument("--list", action="store_true",
                   help="list scenes, kernels, schemes and every config key (with SCENE: "
                        "that scene's keys only)")
    p.add_argument("--version", action="version", version=f"psph {__version__}")
    return p


def list_everything(scene=None) -> str:
    """The text of --list: every scene, kernel, scheme and key; with ``scene`` (a name or
    a Scene class) only that scene's keys."""
    lines = ["scenes:"]
    for name, cls in sorted(SCENES.items()):
        lines.append(f"  {name:14s} {cls.dim}D  {cls.summary}")
    lines.append("kernels: " + " ".join(KERNELS) + "   (CkOp: Wendland Ck, order p)")
    lines.append("schemes: KD (kernel derivative), DF (derivative free)")
    if isinstance(scene, str):
        scene = get_scene(scene)
    scenes = [scene] if scene is not None else [SCENES[k] for k in sorted(SCENES)]
    run_keys = {p.name for p in RUN_PARAMS}
    lines.append("run keys (general defaults; the scenes' own defaults are listed under each):")
    for prm in RUN_PARAMS:
        lines.append(_describe(prm))
    for cls in scenes:
        lines.append(f"keys of scene {cls.name}:")
        params = declared(cls)
        for name, prm in params.items():
            if name not in run_keys or cls.defaults.get(name) is not None:
                lines.append(_describe(prm))
    return "\n".join(lines)


def _describe(prm):
    allowed = f" [{'|'.join(map(str, prm.choices))}]" if prm.choices else ""
    return f"  {prm.name:12s} = {prm.default!r:10}{allowed}  {prm.help}"


class RunLog:
    """What a run prints (rank 0): each line to stderr and, once the output directory
    exists, to OUTDIR/psph.log (lines from before it are kept and written first)."""

    def __init__(self, rank: int):
        self.rank = rank
        self.pending: list[str] = []
        self.file = None

    def __call__(self, msg: str) -> None:
        if self.rank != 0:
            return
        for line in str(msg).splitlines() or [""]:
            line = line if line.startswith("psph:") else f"psph: {line}"
            print(line, file=sys.stderr, flush=True)
            if self.file is not None:
                self.file.write(line + "\n")
                self.file.flush()
            else:
                self.pending.append(line)

    def open(self, path: Path, argv) -> None:
        if self.rank != 0:
            return
        self.file = open(path, "w")
        self.file.write("# " + shlex.join([sys.executable, "-m", "psph.run", *argv]) + "\n")
        for line in self.pending:
            self.file.write(line + "\n")
        self.file.flush()
        self.pending = []

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None


def _on_rank0(comm, fn, *args):
    """Call ``fn`` on rank 0 only; a ConfigError or SnapshotError it raises is raised on
    every rank (so no rank waits in a collective for one that has given up)."""
    from .io.snapshot import SnapshotError
    problem = None
    if comm.rank == 0:
        try:
            fn(*args)
        except (ConfigError, SnapshotError) as exc:
            problem = (type(exc).__name__, str(exc))
    problem = comm.bcast(problem)
    if problem is not None:
        raise (SnapshotError if problem[0] == "SnapshotError" else ConfigError)(problem[1])


def _scene_from_args(args):
    """The Scene class named by SCENE / --scene-file (a name, or a .py file)."""
    if args.scene_file:
        return load_scene_file(args.scene_file, name=args.scene)
    if args.scene and args.scene.endswith(".py"):
        return load_scene_file(args.scene)
    if not args.scene:
        raise ConfigError("no scene given; allowed: " + ", ".join(sorted(SCENES))
                          + ", or a path to a .py file defining a Scene")
    return get_scene(args.scene)


def main(argv=None) -> int:
    """The command line; returns the exit code (0 done or stopped by SIGTERM/SIGUSR1,
    2 bad input, 3 failed run, 130 stopped by SIGINT)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return _main(argv)
    except BrokenPipeError:  # e.g. `--list | head -1`: the reader has gone
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 0
    except KeyboardInterrupt:  # Ctrl-C before the run's own handler is in place
        print("psph: interrupted before the run started (no snapshot written)", file=sys.stderr)
        return EXIT_SIGINT


def _main(argv) -> int:
    from .parallel.comm import MPILaunchError, get_comm, install_excepthook
    try:
        comm = get_comm()
    except MPILaunchError as exc:
        print(f"psph: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    install_excepthook(comm)

    def err(msg):
        if comm.rank == 0:
            print(f"psph: error: {' '.join(str(msg).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0)
    except ConfigError as exc:
        return err(str(exc))

    log = RunLog(comm.rank)
    built = None  # the config the particles were built from (restart: the snapshot's)
    t_start = 0.0
    try:
        if args.list:
            text = list_everything(_scene_from_args(args) if (args.scene or args.scene_file) else None)
            if comm.rank == 0:
                sys.stdout.write(text + "\n")
                sys.stdout.flush()
            return 0
        if args.outdir is not None and not args.outdir.strip():
            raise ConfigError("-o '' is an empty output directory; give a directory, "
                              "e.g. -o out/run1")
        if args.restart:
            from .io.snapshot import SnapshotError, decode_attrs, open_snapshot, verify_snapshot
            if args.config:
                return err("--restart takes its config from the snapshot; give only --set "
                           "overrides (not -c)")
            if args.scene and not args.scene.endswith(".py") and not args.scene_file:
                return err("--restart takes its scene from the snapshot; give only --set "
                           "overrides (a scene of your own: --scene-file FILE.py)")
            try:
                f, _, _ = open_snapshot(args.restart, deep=True)
                with f:
                    attrs = decode_attrs(f)
                _on_rank0(comm, verify_snapshot, args.restart)  # checksums of every chunk
            except SnapshotError as exc:
                return err(f"cannot restart: {exc}")
            if args.scene_file or args.scene:
                scene_cls = _scene_from_args(args)
                if scene_cls.name != str(attrs.get("scene")):
                    return err(f"the snapshot is of scene {attrs.get('scene')!r}, the scene "
                               f"file defines {scene_cls.name!r}")
            else:
                scene_cls = get_scene(str(attrs.get("scene")))
            built = resolve(scene_cls, attrs["config"])
            cfg = resolve(scene_cls, attrs["config"], parse_set(args.set))
            t_start = float(attrs.get("time", 0.0))
            outdir = Path(args.outdir) if args.outdir is not None else restart_outdir(args.restart)
            protect = [Path(args.restart)]
        else:
            scene_cls = _scene_from_args(args)
            toml_values = load_toml_checked(args.config) if args.config else {}
            cfg = resolve(scene_cls, toml_values, parse_set(args.set))
            outdir = Path(args.outdir) if args.outdir is not None else Path("out") / scene_cls.name
            protect = []
        local = os.environ.get("OMPI_COMM_WORLD_LOCAL_SIZE") or os.environ.get("MPI_LOCALNRANKS")
        warnings = check_run(scene_cls, cfg, t_start=t_start, built_cfg=built,
                             n_ranks=comm.size, outdir=outdir,
                             ranks_per_node=int(local) if local and local.isdigit() else None)
        _on_rank0(comm, prepare_outdir, outdir, args.overwrite, protect)
    except ConfigError as exc:
        return err(str(exc))
    for w in warnings:
        log(w)

    from .driver import Simulation, SimulationFailure, install_stop_signals, progress_bar
    from .io.snapshot import SnapshotError
    scene = scene_cls(cfg)
    try:
        sim = Simulation(scene, cfg, comm=comm, backend=args.backend, log=log,
                         restart=args.restart)
    except SnapshotError as exc:
        return err(f"cannot restart: {exc}")
    except SimulationFailure as exc:
        if comm.rank == 0:
            print(f"psph: the initial state is not valid: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except (ValueError, RuntimeError) as exc:  # e.g. no GPU, box shorter than 2 H
        return err(str(exc))
    except MemoryError:
        return err(f"not enough memory for {scene_cls.name} with this config; lower its "
                   "resolution key (see --list)")
    except Exception as exc:  # noqa: BLE001 - a scene of the user's own: say where, in one line
        user_file = getattr(sys.modules.get(scene_cls.__module__), "__file__", None)
        if not scene_cls.__module__.startswith("psph_user_scene_") or user_file is None:
            raise
        import traceback
        frames = [fr for fr in traceback.extract_tb(exc.__traceback__)
                  if Path(fr.filename).resolve() == Path(user_file).resolve()]
        where = f"{frames[-1].filename}:{frames[-1].lineno}" if frames else user_file
        if isinstance(exc, AttributeError) and str(exc).isidentifier() and str(exc) not in cfg:
            return err(f"the run needs config key {str(exc)!r}, which scene {scene_cls.name!r} "
                       f"({user_file}) does not declare: add it to the scene's params, e.g. "
                       "positive(\"gamma\", 1.4, \"adiabatic index\")")
        return err(f"scene {scene_cls.name!r} failed while setting up, at {where}: "
                   f"{type(exc).__name__}: {exc}")
    if comm.rank == 0:
        if args.overwrite:
            removed = clean_outdir(outdir)
            if removed:
                log(f"--overwrite: removed {len(removed)} file(s) of the previous run in {outdir}")
        outdir.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    log.open(outdir / LOG_NAME, argv)
    sim.outdir = outdir
    stop_signals = (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT)
    previous = {sig: signal.getsignal(sig) for sig in stop_signals}
    install_stop_signals(sim)
    try:
        return _run(sim, scene, cfg, comm, args, outdir, log)
    finally:  # main() called in-process (tests, notebooks) leaves the handlers as it found them
        for sig, handler in previous.items():
            if handler is not None:
                signal.signal(sig, handler)


def _run(sim, scene, cfg, comm, args, outdir, log) -> int:
    from .driver import SimulationFailure, progress_bar
    log(f"{scene.name} ({scene.dim}D), {cfg.scheme} {cfg.kernel}, {sim.n_total} particles "
        f"({sim.n_fluid} fluid), backend {sim.backend.name}, {comm.size} rank(s), "
        f"t = {sim.t:g} -> {cfg.t_end:g}" + (f" (restart of {args.restart})" if args.restart else "")
        + f" -> {outdir}")
    update, close = progress_bar(cfg, comm)
    try:
        summary = sim.run(progress=update)
    except SimulationFailure as exc:
        close()
        log(f"run failed at {exc}; last state in {outdir / 'snap_failed.h5'}")
        log.close()
        return EXIT_FAILED
    close()
    code = 0
    if summary["interrupted"]:
        sig = sim.stop_signal
        try:
            name = signal.Signals(sig).name
        except (ValueError, TypeError):
            name = "signal"
        code = EXIT_SIGINT if sig == signal.SIGINT else 0
        log(f"stopped by signal {name} at t = {summary['t']:.6g} (step {sim.step_no}); continue with "
            f"python -m psph.run --restart {outdir / 'snap_restart.h5'}")
    else:
        log(format_summary(summary))
    log.close()
    return code


def format_summary(s) -> str:
    lines = [f"psph: done, {s['steps']} steps, {s['wall_s']:.2f} s wall "
             f"(setup {s['setup_s']:.2f} s), {s['particle_updates_per_s']:.3g} particle updates/s"]
    met = s.get("metrics") or {}
    shown = {k: v for k, v in met.items() if isinstance(v, float)}
    if shown:
        lines.append("psph: " + ", ".join(f"{k} = {v:.4g}" for k, v in shown.items()))
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
