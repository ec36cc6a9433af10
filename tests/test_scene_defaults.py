"""Every registered scene runs on its own defaults to its end time (at the reduced sizes
of tools/scene_defaults.py, the resolution key only): a scene added to the registry is
tested the day it is added, and a change that makes a scene's defaults fail is caught."""
import sys
from pathlib import Path

import pytest

from psph.scenes import SCENES

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from scene_defaults import QUICK, run_scene  # noqa: E402


@pytest.mark.parametrize("name", sorted(SCENES))
def test_scene_defaults_run_to_the_end(name):
    assert name in QUICK, f"scene {name!r} has no reduced size in tools/scene_defaults.py"
    r = run_scene(name, QUICK[name])
    assert r["status"] == "ok", r["status"]
