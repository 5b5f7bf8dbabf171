"""Input validation of fesph_fenicsx.materials, .scene and solver.Settings: every bad input is a
clear error that names the offending field or item (STYLE.md, "validation in __post_init__")."""

from __future__ import annotations

import math

import dolfinx.mesh
import numpy as np
import pytest

from fesph_fenicsx import _dolfinx
from fesph_fenicsx.materials import PRESETS, TAYLOR_STEEL, Material
from fesph_fenicsx.scene import Body, Scene
from fesph_fenicsx.solver import Settings


# -- Material --------------------------------------------------------------------------------
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan], ids=["zero", "negative", "nan"])
@pytest.mark.parametrize("field", ["rho0", "c0", "s", "G", "Y0"])
def test_material_rejects_non_positive(field, value):
    with pytest.raises(ValueError, match=rf"'{field}'.*positive"):
        TAYLOR_STEEL.replace(**{field: value})


def test_material_rejects_negative_gruneisen():
    with pytest.raises(ValueError, match="'gamma0'"):
        TAYLOR_STEEL.replace(gamma0=-0.1)


def test_material_message_names_the_material():
    with pytest.raises(ValueError, match="'my_steel'"):
        Material("my_steel", rho0=-7800.0, c0=4500.0, s=1.5, gamma0=2.0, G=8e10, Y0=1e9)


@pytest.mark.parametrize("name", list(PRESETS))
def test_presets_are_valid_si(name):
    """Presets pass their own validation (replace() validates again) and are in SI units."""
    m = PRESETS[name].replace()
    assert 1e3 < m.rho0 < 3e4  # kg/m^3
    assert 1e3 < m.c0 < 1e4  # m/s
    assert 1e10 < m.G < 1e12 and 1e8 < m.Y0 < 1e10  # Pa
    assert m.eta_max == pytest.approx(1.0 / m.s)


# -- Scene ------------------------------------------------------------------------------------
def body():
    return Body(TAYLOR_STEEL)


def test_unknown_geometry_mode(make_mesh, make_tags):
    msh = make_mesh()
    ct, ft = make_tags(msh)
    with pytest.raises(ValueError, match="unknown geometry mode '3d'"):
        Scene.from_dolfinx(msh, ct, ft, {1: body()}, mode="3d")


def test_mesh_must_be_triangles(make_mesh, make_tags, mode):
    msh = make_mesh(cell_type="quadrilateral")
    ct, ft = make_tags(msh)
    with pytest.raises(ValueError, match=r"triangles.*quadrilateral"):
        Scene.from_dolfinx(msh, ct, ft, {1: body()}, mode=mode)


def degenerate_mesh(comm):
    """Collective. The unit square in three triangles plus a zero-area sliver (0, 1, 4) on
    the side y = 0 (node 4 is the midpoint of nodes 0 and 1). Built on rank 0."""
    x = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.0]])
    cells = np.array([[0, 4, 3], [4, 1, 2], [4, 2, 3], [0, 1, 4]], dtype=np.int64)
    if comm.rank != 0:
        x, cells = np.zeros((0, 2)), np.zeros((0, 3), dtype=np.int64)
    return _dolfinx.create_p1_mesh(comm, cells, x)


def test_zero_area_cell(comm, mode, make_tags):
    msh = degenerate_mesh(comm)
    ct, ft = make_tags(msh)
    # Every rank raises the same message (gathered), naming the sliver's centroid (0.5, 0).
    with pytest.raises(ValueError, match=r"zero-area.*\[0\.5 +0\.? *\]"):
        Scene.from_dolfinx(msh, ct, ft, {1: body()}, mode=mode)


def test_body_group_without_cells(make_mesh, make_tags):
    msh = make_mesh()
    ct, ft = make_tags(msh)
    with pytest.raises(ValueError, match=r"'projectile' \(tag 2\) names no cells"):
        Scene.from_dolfinx(msh, ct, ft, {"bar": body(), "projectile": body()},
                           names={"bar": 1, "projectile": 2})


def test_body_name_not_a_physical_group(make_mesh, make_tags):
    msh = make_mesh()
    ct, ft = make_tags(msh)
    with pytest.raises(ValueError, match="body 'rod' is not a physical group"):
        Scene.from_dolfinx(msh, ct, ft, {"rod": body()}, names={"bar": 1})


def test_body_without_material():
    with pytest.raises(ValueError, match="'material'"):
        Body(material=None)


def test_cell_group_without_body(make_mesh, make_tags):
    msh = make_mesh()
    # Two groups split at y = 3 mm; only group 1 gets a body.
    ct, ft = make_tags(msh, lambda c: np.where(c[:, 1] < 3e-3, 1, 2))
    with pytest.raises(ValueError, match=r"cell group\(s\) \[2\] have no body/material"):
        Scene.from_dolfinx(msh, ct, ft, {1: body()})


def test_body_entry_that_is_not_a_body(make_mesh, make_tags):
    msh = make_mesh()
    ct, ft = make_tags(msh)
    with pytest.raises(ValueError, match="body 'bar' has no material"):
        Scene.from_dolfinx(msh, ct, ft, {"bar": TAYLOR_STEEL}, names={"bar": 1})


def test_unknown_boundary_kind(make_mesh, make_tags):
    msh = make_mesh()
    ct, ft = make_tags(msh)
    with pytest.raises(ValueError, match="boundary 1 has unknown kind 'glued'"):
        Scene.from_dolfinx(msh, ct, ft, {1: body()}, {1: "glued"})


def test_axisymmetric_needs_nonnegative_radius(comm, make_tags):
    msh = dolfinx.mesh.create_rectangle(comm, [np.array([-1e-3, 0.0]), np.array([1e-3, 1e-3])],
                                        [2, 2], ghost_mode=dolfinx.mesh.GhostMode.none)
    ct, ft = make_tags(msh)
    with pytest.raises(ValueError, match="r >= 0"):
        Scene.from_dolfinx(msh, ct, ft, {1: body()}, mode="axisymmetric")
    Scene.from_dolfinx(msh, ct, ft, {1: body()}, mode="plane_strain")  # fine in plane strain


def test_valid_rectangle_scene(make_scene, mode, comm):
    scene = make_scene(mode)
    assert scene.mode == mode
    n = comm.allreduce(int((scene.cell_body_tags() == 1).sum()))
    assert n == 2 * 4 * 6


def test_missing_geo_file(comm, tmp_path):
    path = tmp_path / "no_such_bar.geo"
    with pytest.raises(FileNotFoundError, match=r"no_such_bar\.geo"):
        Scene.from_file(path, comm, bodies={"bar": body()})


# -- Settings ---------------------------------------------------------------------------------
@pytest.mark.parametrize("cfl", [0.0, -0.5, 1.0 + 1e-12, 2.0, math.nan])
def test_settings_cfl_range(cfl):
    with pytest.raises(ValueError, match="'cfl'"):
        Settings(cfl=cfl)


def test_settings_cfl_one_is_allowed():
    assert Settings(cfl=1.0).cfl == 1.0


@pytest.mark.parametrize("end_time", [0.0, -1e-6, math.inf, math.nan])
def test_settings_end_time(end_time):
    with pytest.raises(ValueError, match="'end_time'"):
        Settings(end_time=end_time)


def test_settings_unknown_method():
    with pytest.raises(ValueError, match=r"'method'.*'euler'"):
        Settings(method="euler")
