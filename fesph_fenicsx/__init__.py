"""fesph_fenicsx: coupled FE–SPH explicit dynamics for high-velocity impact on FEniCSx.

After Wang, Wang & Bian (2007) and G. R. Johnson: every body starts as a DOLFINx triangle
mesh; cells that distort on a sliding surface become SPH particles.

Subpackages by capability: :mod:`~fesph_fenicsx.fe` (the FE solid on DOLFINx),
:mod:`~fesph_fenicsx.sph` (particles, kernel, neighbour list, rates with eq. 1),
:mod:`~fesph_fenicsx.contact` (eq. 3, rigid walls, slide lines between bodies),
:mod:`~fesph_fenicsx.coupling` (conversion, ghost particles, particle slide lines) and
:mod:`~fesph_fenicsx.solver` (settings, the step as a list of stages, balances).
"""

from .jit import drop_stale_cache as _drop_stale_cache

_drop_stale_cache()  # before any module compiles or loads a kernel

from .materials import PRESETS, STEEL, TAYLOR_STEEL, TUNGSTEN_ALLOY, Material  # noqa: E402
from .scene import Body, RigidWall, Scene  # noqa: E402
from .solver import InstabilityError, Settings, Simulation  # noqa: E402

__all__ = ["PRESETS", "STEEL", "TAYLOR_STEEL", "TUNGSTEN_ALLOY", "Body", "InstabilityError",
           "Material", "RigidWall", "Scene", "Settings", "Simulation"]
__version__ = "0.1.0"
