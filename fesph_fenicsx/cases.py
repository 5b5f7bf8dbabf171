"""The paper's cases as scenes (ALGORITHM.md §7), built from the gmsh scripts in meshes/."""

from __future__ import annotations

import math
from pathlib import Path

from .checks import check_memory
from .materials import STEEL, TAYLOR_STEEL, TUNGSTEN_ALLOY, Material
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
    check_memory(comm, 2 * nr * nz, f"taylor_scene: resolution {resolution}")
    return Scene.from_file(
        mesh_path("taylor_bar.geo"), comm,
        bodies={"bar": Body(material, (0.0, -v0))},
        boundaries={"axis": "axis"},
        mode="axisymmetric",
        walls=(RigidWall((0.0, 0.0), (0.0, 1.0)),),
        parameters={"R": TAYLOR_R0, "L": TAYLOR_L0, "nr": nr, "nz": nz,
                    "diagonal": DIAGONALS[diagonal]},
    )


# -- a rod onto a target (§4.2 rod on a plate, §4.3 hypervelocity) -------------------------------
ROD_RADIUS = 5e-3  # m (D = 10 mm)
ROD_LENGTH = 20e-3  # m
ROD_ON_PLATE_V0 = 1.5e3  # m/s (§4.2)
HYPERVELOCITY_V0 = 4.0e3  # m/s (§4.3)
PLATE_THICKNESS = 10e-3  # m (§4.2)
PLATE_RADIUS = 30e-3  # m: not given in the paper; 6 rod radii
HALF_SPACE_RADIUS = 40e-3  # m: the "semi-infinite" target of §4.3, 8 rod radii ...
HALF_SPACE_DEPTH = 50e-3  # m: ... and 2.5 rod lengths deep
CONTACT_GAP = 1e-5  # m between rod and target at t = 0 (closed after ~7 ns at 1.5 km/s)


def _graded_count(length: float, first: float, growth: float) -> int:
    """Cells of a progression with first size ``first`` and ratio ``growth`` over ``length``."""
    if growth == 1.0:
        return max(1, round(length / first))
    return max(1, round(math.log(1.0 + length * (growth - 1.0) / first) / math.log(growth)))


def rod_target_scene(comm, case: str = "plate", cell_size: float = 1e-3,
                     v0: float | None = None, growth: float = 1.05,
                     rod: Material = TUNGSTEN_ALLOY, target: Material = STEEL) -> Scene:
    """Collective. A tungsten-alloy rod (L 20, D 10 mm) hitting a steel target, axisymmetric.

    Args:
        case: "plate" — §4.2, a 10 mm plate of radius 30 mm at 1.5 km/s, uniform cells;
            "half_space" — §4.3, a 50 mm deep, 40 mm wide block at 4 km/s, cells of
            ``cell_size`` at the impact point growing by ``growth`` outwards and downwards.
        cell_size: quad size (each quad is two triangles), m. Plate: 1 mm gives the paper's
            800 triangles of the coupled run, 0.625 mm its 2 048 triangles of the FE run.
        v0: impact speed, m/s (default: the case's).

    Bodies: "rod" (index 0) and "target" (index 1); the target's far boundaries are free.
    """
    if case not in ("plate", "half_space"):
        raise ValueError(f"rod_target_scene: case must be 'plate' or 'half_space', got {case!r}")
    if not (cell_size > 0 and math.isfinite(cell_size)):
        raise ValueError(f"rod_target_scene: cell_size must be > 0 m, got {cell_size!r}")
    if not growth >= 1.0:
        raise ValueError(f"rod_target_scene: growth must be >= 1, got {growth!r}")
    plate = case == "plate"
    Rt, H = (PLATE_RADIUS, PLATE_THICKNESS) if plate else (HALF_SPACE_RADIUS, HALF_SPACE_DEPTH)
    g = 1.0 if plate else float(growth)
    if v0 is None:
        v0 = ROD_ON_PLATE_V0 if plate else HYPERVELOCITY_V0
    nr = max(1, round(ROD_RADIUS / cell_size))
    params = {"Rr": ROD_RADIUS, "Lr": ROD_LENGTH, "Rt": Rt, "H": H, "gap": CONTACT_GAP,
              "nr": nr, "nz": max(1, round(ROD_LENGTH / cell_size)), "nti": nr,
              "nto": _graded_count(Rt - ROD_RADIUS, cell_size, g),
              "ntz": _graded_count(H, cell_size, g), "pto": g, "ptz": g}
    check_memory(comm, 2 * (params["nr"] * params["nz"] + (params["nti"] + params["nto"])
                            * params["ntz"]), f"rod_target_scene: cell_size {cell_size!r} m")
    return Scene.from_file(
        mesh_path("rod_plate.geo"), comm,
        bodies={"rod": Body(rod, (0.0, -float(v0))), "target": Body(target)},
        boundaries={"axis": "axis"}, mode="axisymmetric", parameters=params)


def rod_target_lattice(case: str, spacing: float) -> dict:
    """Method sph: particle counts (n_r, n_z) of the regular lattice over each body (rod,
    target) at ``spacing`` — the plate at 0.625 mm gives the paper's 1 024 particles."""
    Rt, H = ((PLATE_RADIUS, PLATE_THICKNESS) if case == "plate"
             else (HALF_SPACE_RADIUS, HALF_SPACE_DEPTH))
    return {0: (max(2, round(ROD_RADIUS / spacing)), max(2, round(ROD_LENGTH / spacing))),
            1: (max(2, round(Rt / spacing)), max(2, round(H / spacing)))}
