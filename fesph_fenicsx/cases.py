"""The paper's cases as scenes (ALGORITHM.md §7), built from the gmsh scripts in meshes/."""

from __future__ import annotations

from pathlib import Path

from .materials import TAYLOR_STEEL, Material
from .scene import Body, RigidWall, Scene

TAYLOR_R0 = 3.8e-3  # m, bar radius (D0 = 7.6 mm)
TAYLOR_L0 = 25.4e-3  # m, bar length
TAYLOR_V0 = 221.0  # m/s, impact speed
TAYLOR_PAPER_RESOLUTION = (7, 47)  # quads across the radius and along the bar

DIAGONALS = {"alternate": 0, "right": 1}


def mesh_path(name: str) -> Path:
    """Path of a gmsh script shipped in meshes/ (installed as ``fesph_fenicsx.meshes``)."""
    try:
        from importlib.resources import files

        p = Path(str(files("fesph_fenicsx.meshes") / name))
        if p.is_file():
            return p
    except ModuleNotFoundError:
        pass
    p = Path(__file__).resolve().parents[1] / "meshes" / name
    if not p.is_file():
        raise FileNotFoundError(f"mesh script {name!r} not found (looked in {p.parent})")
    return p


def taylor_scene(comm, resolution: int = 1, diagonal: str = "alternate",
                 material: Material = TAYLOR_STEEL, v0: float = TAYLOR_V0) -> Scene:
    """Collective. The Taylor bar of §4.1 on the rigid wall z = 0, axisymmetric.

    Args:
        resolution: refinement factor of the paper's 7 × 47 quads (each split into two
            triangles): 1 → 658 triangles of 0.54 mm, 2 → 2 632, 3 → 5 922.
        diagonal: "alternate" or "right" (how quads are split).
    """
    if resolution < 1 or int(resolution) != resolution:
        raise ValueError(f"taylor_scene: resolution must be a positive integer, got "
                         f"{resolution!r}")
    if diagonal not in DIAGONALS:
        raise ValueError(f"taylor_scene: diagonal must be one of {sorted(DIAGONALS)}, got "
                         f"{diagonal!r}")
    nr, nz = (resolution * n for n in TAYLOR_PAPER_RESOLUTION)
    return Scene.from_file(
        mesh_path("taylor_bar.geo"), comm,
        bodies={"bar": Body(material, (0.0, -v0))},
        boundaries={"axis": "axis"},
        mode="axisymmetric",
        walls=(RigidWall((0.0, 0.0), (0.0, 1.0)),),
        parameters={"R": TAYLOR_R0, "L": TAYLOR_L0, "nr": nr, "nz": nz,
                    "diagonal": DIAGONALS[diagonal]},
    )
