"""The FE–SPH coupling (ALGORITHM.md §4–5): conversion of cells into particles with its
sliding-surface test, ghost particles, and the slide lines between particles and FE
surfaces."""

from .conversion import H_FACTOR, SlidingSurface, cell_particle_data, lattice_particle_data
from .ghosts import GhostCoupling, GhostSearch, fe_ghosts, ghost_reaction

__all__ = ["H_FACTOR", "GhostCoupling", "GhostSearch", "SlidingSurface", "cell_particle_data",
           "fe_ghosts", "ghost_reaction", "lattice_particle_data"]
