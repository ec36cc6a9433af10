"""The two discretisations of the Euler equations, one module each.

``kd``: classic kernel-derivative SPH; ``df``: the derivative-free scheme. Each module
holds the pair equations as the numba (CPU) loop; the CUDA version of the same loop
lives beside it (``*.cu``) with the same names and order of operations. ``common`` has
what both share: kernel evaluation, density, artificial viscosity and conductivity.

A scheme declares the halo fields its right-hand side reads (``HALO_FIELDS``), which the
domain exchanges after the density stage.
"""
from . import df, kd

SCHEMES = {"KD": kd, "DF": df}
