"""SPH particles, kernel and eq. (2), the neighbour list, and the rates with the corrected
derivative of eq. (1) (ALGORITHM.md §3.2)."""

from .kernel import (
    GEOMETRY_MODES,
    NU,
    kernel_dWdr,
    kernel_gradW,
    kernel_W,
    smoothing_length,
)
from .neighbours import NeighbourSearch
from .particles import FIELDS, GhostSet, ParticleSet, no_ghosts, planar_volume
from .rates import Rates, SPHOptions, compute_rates

__all__ = ["FIELDS", "GEOMETRY_MODES", "NU", "GhostSet", "NeighbourSearch", "ParticleSet",
           "Rates", "SPHOptions", "compute_rates", "kernel_W", "kernel_dWdr", "kernel_gradW",
           "no_ghosts", "planar_volume", "smoothing_length"]
