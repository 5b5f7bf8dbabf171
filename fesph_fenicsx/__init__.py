"""fesph_fenicsx: coupled FE–SPH explicit dynamics for high-velocity impact on FEniCSx.

After Wang, Wang & Bian (2007) and G. R. Johnson: every body starts as a DOLFINx triangle
mesh; cells that distort on a sliding surface become SPH particles.
"""

from ._numba_cache import drop_stale as _drop_stale_kernels

_drop_stale_kernels()  # before any module compiles or loads a kernel

from .materials import PRESETS, STEEL, TAYLOR_STEEL, TUNGSTEN_ALLOY, Material  # noqa: E402
from .scene import Body, RigidWall, Scene  # noqa: E402
from .solver import InstabilityError, Settings, Simulation  # noqa: E402

__all__ = ["PRESETS", "STEEL", "TAYLOR_STEEL", "TUNGSTEN_ALLOY", "Body", "InstabilityError",
           "Material", "RigidWall", "Scene", "Settings", "Simulation"]
__version__ = "0.1.0"
