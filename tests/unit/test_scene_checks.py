"""Scenes refused or warned about before the first step (fesph_fenicsx.checks): overlapping
bodies, folded (tangled) cells, bodies in pieces, gmsh files DOLFINx cannot read, values far
from SI impact problems, and more memory than the machine has.

Every check is collective: under ``mpirun -n 2`` each rank raises the same error (or rank 0
warns), and no rank waits for another (a hang would time the suite out). The catalogue of
every bad input and its test is docs/BAD_INPUTS.md.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest

from fesph_fenicsx import _dolfinx
from fesph_fenicsx.cases import taylor_scene
from fesph_fenicsx.checks import PlausibilityWarning
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.scene import Body, Scene
from fesph_fenicsx.solver import Settings, Simulation

H = 0.5e-3  # m, the quad size of the small meshes


def grid(nx: int, ny: int, x0: float, y0: float, h: float = H):
    """Nodes and triangles of nx × ny quads of side h from (x0, y0), each split in two."""
    xs = np.array([(x0 + i * h, y0 + j * h) for j in range(ny + 1) for i in range(nx + 1)])
    cells = []
    for j in range(ny):
        for i in range(nx):
            a = j * (nx + 1) + i
            b, c, d = a + 1, a + nx + 2, a + nx + 1
            cells += [(a, b, c), (a, c, d)]
    return xs, np.array(cells, dtype=np.int64)


def mesh_of(comm, parts, tags_of_parts=None):
    """Collective. A mesh of the grids ``parts`` (their nodes not merged: each part has its
    own), and cell tags: the part's entry of ``tags_of_parts`` (default 1, 2, ...), by the
    cell's index in the input (the same on any number of ranks)."""
    x = np.concatenate([p[0] for p in parts])
    offsets = np.cumsum([0] + [p[0].shape[0] for p in parts])
    cells = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
    part_of_cell = np.repeat(np.arange(len(parts)), [p[1].shape[0] for p in parts])
    if comm.rank != 0:
        x, cells = x[:0], cells[:0]
    msh = _dolfinx.create_p1_mesh(comm, cells, x)
    n_local = msh.topology.index_map(2).size_local
    tags = np.asarray(tags_of_parts or range(1, len(parts) + 1))
    values = tags[part_of_cell[_dolfinx.input_cell_index(msh, n_local)]]
    ct = _dolfinx.meshtags(msh, 2, np.arange(n_local), values)
    return msh, ct


def scene_of(comm, parts, bodies, tags_of_parts=None, msh_ct=None):
    msh, ct = msh_ct or mesh_of(comm, parts, tags_of_parts)
    return Scene.from_dolfinx(msh, ct, None, bodies, mode="plane_strain",
                              names={"rod": 1, "plate": 2})


def steel(v=(0.0, 0.0)):
    return Body(TAYLOR_STEEL, v)


# -- bodies that overlap, cells that fold, a body in pieces -------------------------------------
def test_a_rod_started_inside_the_plate_is_refused(comm):
    """A rod whose lower 1 mm lies inside the plate (it would pass through it) is a
    ValueError naming both bodies and a node of the overlap."""
    parts = [grid(4, 8, 0.13e-3, -1.07e-3), grid(12, 4, -2e-3, -2e-3)]  # (off the grid)
    with pytest.raises(ValueError, match=r"bodies 'rod' and 'plate' overlap at t = 0: a node "
                                         r"of 'rod' at \[.*\] m lies inside a cell"):
        scene_of(comm, parts, {"rod": steel((0.0, -100.0)), "plate": steel()})


@pytest.mark.parametrize("gap", [0.0, 1e-5], ids=["touching", "apart"])
def test_bodies_that_touch_or_stand_apart_are_accepted(comm, gap):
    """A rod standing on the plate (nodes on its surface) or 10 µm above it is a valid
    scene; so are two bodies that share their interface nodes (one mesh, two groups)."""
    parts = [grid(4, 8, 0.0, gap), grid(12, 4, -2e-3, -2e-3)]
    scene_of(comm, parts, {"rod": steel((0.0, -100.0)), "plate": steel()})
    one_mesh = [grid(4, 8, 0.0, -2e-3)]
    msh, _ = mesh_of(comm, one_mesh)
    n_local = msh.topology.index_map(2).size_local
    centroids = msh.geometry.x[_dolfinx.geometry_dofs(msh)[:n_local]].mean(axis=1)
    ct = _dolfinx.meshtags(msh, 2, np.arange(n_local), np.where(centroids[:, 1] > 0, 1, 2))
    scene_of(comm, None, {"rod": steel(), "plate": steel()}, msh_ct=(msh, ct))


def test_a_folded_cell_is_refused(comm):
    """A node moved across the edge opposite to it (two cells fold over their neighbours:
    an inverted, tangled mesh, +mass where cells overlap) is a ValueError naming a cell of
    the input mesh."""
    x, cells = grid(4, 4, 0.0, 0.0)
    k = 6  # the interior node (1, 1)
    x = x.copy()
    x[k] = (2.4 * H, 1.6 * H)  # beyond the diagonal of the quad to its upper right
    with pytest.raises(ValueError, match=r"cell\(s\) are folded over a neighbour .*cell \d+ "
                                         r"of the input mesh"):
        scene_of(comm, [(x, cells)], {"rod": steel()})


def test_cells_of_either_orientation_are_accepted(comm):
    """Cells listed clockwise in half of the body (as gmsh gives two surfaces of opposite
    orientation) are not folded: the check does not depend on the vertex order."""
    x, cells = grid(4, 4, 0.0, 0.0)
    cells = cells.copy()
    cells[::2] = cells[::2, ::-1]
    scene_of(comm, [(x, cells)], {"rod": steel()})


def test_a_body_in_two_pieces_is_warned_about(comm):
    """A body whose two halves have their own nodes along the line they meet on (one body,
    two pieces: they would pass through each other) gets a warning naming it, on rank 0;
    the same halves as two bodies get none."""
    parts = [grid(4, 4, 0.0, 0.0), grid(4, 4, 0.0, 2e-3)]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene_of(comm, parts, {"rod": steel()}, tags_of_parts=[1, 1])
    messages = [str(w.message) for w in caught if issubclass(w.category, PlausibilityWarning)]
    if comm.rank == 0:
        assert any("body 'rod' is in 2 unconnected pieces" in m for m in messages), messages
    else:
        assert not messages
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlausibilityWarning)
        scene_of(comm, parts, {"rod": steel(), "plate": steel()})


# -- gmsh files -----------------------------------------------------------------------------------
RECTANGLE = """
Point(1) = {0, 0, 0, 1e-3}; Point(2) = {4e-3, 0, 0, 1e-3};
Point(3) = {4e-3, 6e-3, %(z)s, 1e-3}; Point(4) = {0, 6e-3, %(z)s, 1e-3};
Line(1) = {1, 2}; Line(2) = {2, 3}; Line(3) = {3, 4}; Line(4) = {4, 1};
Curve Loop(1) = {1, 2, 3, 4}; Plane Surface(1) = {1};
"""
GEO = {
    "syntax_error": ("Point(1) = {0, 0, 0;\n", r"gmsh cannot read it: .*syntax error"),
    "no_physical_groups": (RECTANGLE % {"z": 0}, r"no physical surface groups"),
    "three_d": ('SetFactory("OpenCASCADE");\nBox(1) = {0, 0, 0, 1e-3, 1e-3, 1e-3};\n'
                'Physical Volume("bar") = {1};\n', r"the mesh is 3D"),
    "quadrangles": (RECTANGLE % {"z": 0} + 'Recombine Surface{1};\n'
                    'Physical Surface("bar") = {1};\n', r"physical group 'bar' has Quadrilateral"),
    "second_order": (RECTANGLE % {"z": 0} + 'Mesh.ElementOrder = 2;\n'
                     'Physical Surface("bar") = {1};\n', r"physical group 'bar' has Triangle 6"),
    "off_the_plane": (RECTANGLE % {"z": "2e-3"} + 'Physical Surface("bar") = {1};\n',
                      r"mesh nodes lie off the plane z = 0"),
}


@pytest.mark.parametrize("case", sorted(GEO))
def test_gmsh_scripts_dolfinx_cannot_read(comm, tmp_path, case):
    """A .geo with a syntax error, without physical groups, in 3D, of quadrangles or
    second-order triangles, or off the x-y plane is a ValueError naming the file and what
    is wrong, on every rank (it was gmshio's AssertionError on rank 0, and a hang)."""
    text, message = GEO[case]
    path = tmp_path / f"{case}.geo"
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"mesh file '.*{case}\.geo': {message}"):
        Scene.from_file(path, comm, bodies={"bar": steel()}, mode="plane_strain")


def test_a_msh_of_random_bytes_or_cut_short_is_refused(comm, tmp_path):
    """Random bytes and a .msh cut after its header are ValueErrors naming the file (gmsh
    reads neither as a mesh with physical groups)."""
    garbage = tmp_path / "garbage.msh"
    garbage.write_bytes(np.random.default_rng(1).bytes(4000))
    cut = tmp_path / "cut.msh"
    cut.write_text("$MeshFormat\n4.1 0 8\n$EndMeshFormat\n$Entities\n0 0 1 0\n")
    for path in (garbage, cut):
        with pytest.raises(ValueError, match=rf"mesh file '.*{path.name}': "):
            Scene.from_file(path, comm, bodies={"bar": steel()}, mode="plane_strain")


MSH_GAPPED_TAGS = """$MeshFormat
2.2 0 8
$EndMeshFormat
$PhysicalNames
1
2 1 "bar"
$EndPhysicalNames
$Nodes
5
1 0 0 0
2 1e-3 0 0
3 1e-3 1e-3 0
5 0 1e-3 0
9 0.5e-3 0.5e-3 0
$EndNodes
$Elements
4
1 2 2 1 1 1 2 9
2 2 2 1 1 2 3 9
3 2 2 1 1 3 5 9
4 2 2 1 1 5 1 9
$EndElements
"""


def test_a_msh_with_gaps_in_its_node_tags_is_read(comm, tmp_path):
    """Node tags 1, 2, 3, 5, 9 (gmshio needs 1..N: it was an AssertionError) are renumbered:
    the four triangles of the square are read, with their area."""
    path = tmp_path / "gapped.msh"
    path.write_text(MSH_GAPPED_TAGS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PlausibilityWarning)  # (a body of 4 cells)
        scene = Scene.from_file(path, comm, bodies={"bar": steel()}, mode="plane_strain")
    n = comm.allreduce(int((scene.cell_body_tags() == 1).sum()))
    assert n == 4


# -- plausibility ---------------------------------------------------------------------------------
PLAUSIBILITY = {
    "density_in_t_per_m3": (dict(material=TAYLOR_STEEL.replace(rho0=7.89)), r"'rho0' = 7.89"),
    "speed_in_km_per_s": (dict(material=TAYLOR_STEEL.replace(c0=3.6)), r"'c0' = 3.6"),
    "modulus_in_GPa": (dict(material=TAYLOR_STEEL.replace(G=80.0)), r"'G' = 80 Pa"),
    "yield_in_GPa": (dict(material=TAYLOR_STEEL.replace(Y0=0.5)), r"'Y0' = 0.5 Pa"),
    "velocity_in_km_per_s": (dict(velocity=(0.0, -0.221)), r"'velocity' .* speed 0.221"),
    "mesh_in_mm": (dict(h=5.0), r"is 40 m across"),
    "one_big_cell": (dict(nx=1, ny=1), r"only 2 cell"),
}


@pytest.mark.parametrize("case", sorted(PLAUSIBILITY))
def test_implausible_values_are_warned_about(comm, case):
    """A density in t/m³, a sound speed in km/s, a modulus or yield stress in GPa, a speed
    in km/s, a mesh in mm and a body of one quad are valid but warned about (a
    PlausibilityWarning naming the field, from rank 0)."""
    kw, message = PLAUSIBILITY[case]
    nx, ny, h = kw.get("nx", 4), kw.get("ny", 8), kw.get("h", H)
    body = Body(kw.get("material", TAYLOR_STEEL), kw.get("velocity", (0.0, -200.0)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene_of(comm, [grid(nx, ny, 0.0, 0.0, h)], {"rod": body})
    messages = [str(w.message) for w in caught if issubclass(w.category, PlausibilityWarning)]
    if comm.rank == 0:
        assert len(messages) == 1 and re.search(message, messages[0]), messages
    else:
        assert not messages


def test_the_paper_scenes_raise_no_warning(comm):
    """The Taylor bar is plausible in every field: no warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlausibilityWarning)
        taylor_scene(comm, 1)


def test_a_lattice_far_from_the_body_aspect_is_warned_about(comm):
    """A 200 × 2 lattice over the 7.6 × 25.4 mm bar (spacings 0.019 × 12.7 mm) is warned
    about, naming Settings.lattice."""
    scene = taylor_scene(comm, 1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            Simulation(scene, Settings(method="sph", end_time=1e-6, lattice={0: (200, 2)}))
        except ValueError:
            pass  # (such a lattice may also not fit the body: that error is tested elsewhere)
    messages = [str(w.message) for w in caught if issubclass(w.category, PlausibilityWarning)]
    assert (any("Settings.lattice (200, 2)" in m for m in messages)
            if comm.rank == 0 else not messages), messages


def test_more_particles_than_memory_is_an_error_before_allocating(comm):
    """A lattice of 10⁶ × 10⁶ points (some 2 PB) is a ValueError naming Settings.lattice and
    the memory it needs, before any point is made (it was the out-of-memory killer)."""
    scene = taylor_scene(comm, 1)
    with pytest.raises(ValueError, match=r"Settings.lattice .*GiB .* more than"):
        Simulation(scene, Settings(method="sph", end_time=1e-6,
                                   lattice={0: (1_000_000, 1_000_000)}))


def test_a_mesh_too_fine_for_memory_is_an_error_before_meshing(comm):
    """A Taylor bar of resolution 10⁴ (10¹¹ triangles) is refused before gmsh meshes it."""
    with pytest.raises(ValueError, match=r"taylor_scene: resolution 10000: .* GiB"):
        taylor_scene(comm, 10_000)
