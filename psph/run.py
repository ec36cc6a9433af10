"""Command line: ``python -m psph.run SCENE [-c FILE.toml] [--set KEY=VALUE ...]
[--backend auto|cpu|gpu] [-o OUTDIR] [--overwrite] [--list]``.

Bad input (unknown scene, kernel, scheme or key, a value out of range, an output
directory that exists or cannot be written) ends with one line on stderr naming the
value and what is allowed, exit code 2, and nothing written. A run that fails (NaN,
non-positive density, pressure or S_a) writes ``snap_failed.h5`` and exits 3.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .config import ConfigError, RUN_PARAMS, declared, load_toml, parse_set, resolve
from .kernels import KERNELS
from .scenes import SCENES, get_scene

EXIT_BAD_INPUT = 2
EXIT_FAILED = 3


def build_parser():
    p = argparse.ArgumentParser(prog="python -m psph.run",
                                description="Run a psph scene (SPH gas dynamics).")
    p.add_argument("scene", nargs="?", help="scene name (see --list)")
    p.add_argument("--restart", metavar="SNAPSHOT",
                   help="continue the run stored in SNAPSHOT (its scene and config; --set "
                        "may change keys such as t_end); output goes beside it unless -o")
    p.add_argument("-c", "--config", help="TOML file of flat `key = value` lines")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                   help="override one config key (repeatable)")
    p.add_argument("--backend", default="auto", choices=("auto", "cpu", "gpu"),
                   help="compute backend (auto: GPU if CuPy sees one, else CPU)")
    p.add_argument("-o", "--outdir", help="output directory (default: out/SCENE)")
    p.add_argument("--overwrite", action="store_true",
                   help="allow writing into an existing, non-empty output directory")
    p.add_argument("--list", action="store_true",
                   help="list scenes, kernels, schemes and every config key")
    return p


def list_everything(scene_name=None) -> str:
    lines = ["scenes:"]
    for name, cls in sorted(SCENES.items()):
        lines.append(f"  {name:14s} {cls.dim}D  {cls.summary}")
    lines.append("kernels: " + " ".join(KERNELS) + "   (CkOp: Wendland Ck, order p)")
    lines.append("schemes: KD (kernel derivative), DF (derivative free)")
    scenes = [get_scene(scene_name)] if scene_name else [SCENES[k] for k in sorted(SCENES)]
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


def prepare_outdir(outdir: Path, overwrite: bool) -> None:
    """Refuse an existing non-empty directory unless overwrite; check it is writable.
    Raises ConfigError before anything is written."""
    if outdir.exists() and not outdir.is_dir():
        raise ConfigError(f"output path {str(outdir)!r} exists and is not a directory")
    if outdir.is_dir() and any(outdir.iterdir()) and not overwrite:
        raise ConfigError(f"output directory {str(outdir)!r} exists and is not empty; "
                          "pass --overwrite or choose another -o")
    parent = outdir if outdir.exists() else next(
        (p for p in outdir.parents if p.exists()), Path("."))
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"output directory {str(outdir)!r} cannot be written "
                          f"({str(parent)!r} is not writable)")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from .parallel.comm import get_comm, install_excepthook
    comm = get_comm()
    install_excepthook(comm)

    def err(msg):
        if comm.rank == 0:
            print(f"psph: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT

    try:
        if args.list:
            if comm.rank == 0:
                print(list_everything(args.scene))
            return 0
        if args.restart:
            from .io.snapshot import SnapshotError, decode_attrs, open_snapshot
            if args.scene or args.config:
                return err("--restart takes its scene and config from the snapshot; "
                           "give only --set overrides")
            try:
                f, _, _ = open_snapshot(args.restart, deep=True)
                with f:
                    attrs = decode_attrs(f)
            except SnapshotError as exc:
                return err(f"cannot restart: {exc}")
            scene_cls = get_scene(str(attrs.get("scene")))
            cfg = resolve(scene_cls, attrs["config"], parse_set(args.set))
            outdir = Path(args.outdir) if args.outdir else Path(args.restart).parent
            if args.outdir and comm.rank == 0:
                prepare_outdir(outdir, args.overwrite)
        else:
            if not args.scene:
                return err("no scene given; allowed: " + ", ".join(sorted(SCENES)))
            scene_cls = get_scene(args.scene)
            toml_values = load_toml(args.config) if args.config else {}
            cfg = resolve(scene_cls, toml_values, parse_set(args.set))
            outdir = Path(args.outdir or Path("out") / args.scene)
            if comm.rank == 0:
                prepare_outdir(outdir, args.overwrite)
        comm.barrier()
    except ConfigError as exc:
        return err(str(exc))

    from .driver import Simulation, SimulationFailure, install_stop_signals, progress_bar
    from .io.snapshot import SnapshotError
    scene = scene_cls(cfg)

    def log(msg):
        if comm.rank == 0:
            print(f"psph: {msg}", file=sys.stderr)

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
    if comm.rank == 0:
        outdir.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    sim.outdir = outdir
    install_stop_signals(sim)
    log(f"{scene.name} ({scene.dim}D), {cfg.scheme} {cfg.kernel}, {sim.n_total} particles "
        f"({sim.n_fluid} fluid), backend {sim.backend.name}, {comm.size} rank(s), "
        f"t = {sim.t:g} -> {cfg.t_end:g}" + (f" (restart of {args.restart})" if args.restart else "")
        + f" -> {outdir}")
    update, close = progress_bar(cfg, comm)
    try:
        summary = sim.run(progress=update)
    except SimulationFailure as exc:
        close()
        if comm.rank == 0:
            print(f"psph: run failed at {exc}; last state in {outdir / 'snap_failed.h5'}",
                  file=sys.stderr)
        return EXIT_FAILED
    close()
    if comm.rank == 0:
        if summary["interrupted"]:
            print(f"psph: stopped by signal at t = {summary['t']:.6g}; continue with "
                  f"python -m psph.run --restart {outdir / 'snap_restart.h5'}", file=sys.stderr)
        else:
            print(format_summary(summary), file=sys.stderr)
    return 0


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
