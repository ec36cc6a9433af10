"""psph: smoothed particle hydrodynamics for compressible gas dynamics, with Wendland
kernels of classical and high order and two discretisations (KD, DF).

Python API (docs/API.md): ``psph.simulate(scene, outdir, **config)`` runs a scene (a name, a
.py file or a :class:`psph.Scene` subclass) and returns its summary; ``psph.load(path)``
reads a snapshot into numpy arrays (``frame=True``: a pandas DataFrame);
``psph.Simulation`` is the run object itself (psph.driver); ``psph.Scene`` and
``psph.register`` make scenes of your own. Names are imported on first use, so
``import psph`` stays light."""
__version__ = "0.1.0"

_LAZY = {
    "simulate": ("psph.api", "simulate"),
    "load": ("psph.api", "load"),
    "make_config": ("psph.api", "make_config"),
    "load_scene_file": ("psph.api", "load_scene_file"),
    "Simulation": ("psph.driver", "Simulation"),
    "SimulationFailure": ("psph.driver", "SimulationFailure"),
    "Scene": ("psph.scenes", "Scene"),
    "register": ("psph.scenes", "register"),
    "ConfigError": ("psph.config", "ConfigError"),
    "SnapshotError": ("psph.io.snapshot", "SnapshotError"),
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib
        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'psph' has no attribute {name!r}")
