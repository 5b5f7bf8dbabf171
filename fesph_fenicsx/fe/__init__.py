"""The FE solid on DOLFINx (ALGORITHM.md §3.1): :class:`FESolid` and its compiled kernels."""

from .solid import FESolid

__all__ = ["FESolid"]
