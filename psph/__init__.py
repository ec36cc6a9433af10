"""psph: smoothed particle hydrodynamics for compressible gas dynamics, with Wendland
kernels of classical and high order and two discretisations (KD, DF)."""
__version__ = "0.1.0"
