"""Scenes, registered by name. Importing this package registers every scene module."""
from .base import SCENES, Scene, get_scene, register  # noqa: F401
from . import sod, shu_osher, sphere, sod_spherical  # noqa: F401  (registration side effect)
from . import hard  # noqa: F401
from . import wave  # noqa: F401
