"""fesph_fenicsx: coupled FE–SPH explicit dynamics for high-velocity impact on FEniCSx.

After Wang, Wang & Bian (2007) and G. R. Johnson: every body starts as a DOLFINx triangle
mesh; cells that distort on a sliding surface become SPH particles.
"""

from .materials import PRESETS, STEEL, TAYLOR_STEEL, TUNGSTEN_ALLOY, Material
from .scene import Body, RigidWall, Scene
from .solver import InstabilityError, Settings, Simulation

__all__ = ["PRESETS", "STEEL", "TAYLOR_STEEL", "TUNGSTEN_ALLOY", "Body", "InstabilityError",
           "Material", "RigidWall", "Scene", "Settings", "Simulation"]
__version__ = "0.1.0"
