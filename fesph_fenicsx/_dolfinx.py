"""Every DOLFINx-version-specific call of the project (0.5.2 on Debian 12, 0.9 on Debian 13).

Nothing else in the package imports a DOLFINx name whose spelling changed between versions.

Meshes are split over the ranks by DOLFINx's default graph partitioner, PT-Scotch in
Debian's builds. PT-Scotch 7 partitions with several threads unless told otherwise, and the
threads' scheduling changes the split from one run to the next (and between meshes of one
process), so two mpirun runs of one scene summed in different orders. With one thread
(``SCOTCH_PTHREAD_NUMBER=1``, set here unless the environment sets it) the split is the
same every time for a given number of ranks; the graph is still partitioned in parallel.
"""

from __future__ import annotations

import os

import dolfinx
import dolfinx.fem
import dolfinx.fem.assemble
import dolfinx.io
import dolfinx.io.gmshio
import dolfinx.la
import dolfinx.mesh
import numpy as np
import numpy.typing as npt

os.environ.setdefault("SCOTCH_PTHREAD_NUMBER", "1")  # (read by PT-Scotch when it partitions)

VERSION = tuple(int(p) for p in dolfinx.__version__.split(".")[:2])
NEW_API = VERSION >= (0, 7)


def vector_p1_space(msh):
    """Continuous piecewise-linear vector space (gdim components)."""
    gdim = msh.geometry.dim
    if NEW_API:
        return dolfinx.fem.functionspace(msh, ("Lagrange", 1, (gdim,)))
    return dolfinx.fem.VectorFunctionSpace(msh, ("CG", 1))


def dg0_space(msh):
    """Piecewise-constant scalar space (one value per cell)."""
    if NEW_API:
        return dolfinx.fem.functionspace(msh, ("DG", 0))
    return dolfinx.fem.FunctionSpace(msh, ("DG", 0))


def dg0_vector_space(msh, n: int):
    """Piecewise-constant space with n components per cell."""
    if NEW_API:
        return dolfinx.fem.functionspace(msh, ("DG", 0, (n,)))
    return dolfinx.fem.VectorFunctionSpace(msh, ("DG", 0), dim=n)


def _adjacency_rows(adj, width: int) -> npt.NDArray[np.int32]:
    if isinstance(adj, np.ndarray):
        return adj.reshape(-1, width)
    return adj.array.reshape(-1, width)


def _rows(adj, default_width: int) -> npt.NDArray[np.int32]:
    """An adjacency list of fixed width (0.5: AdjacencyList; 0.9: already an array)."""
    if isinstance(adj, np.ndarray):
        return adj
    width = adj.links(0).shape[0] if adj.num_nodes else default_width
    return adj.array.reshape(-1, width)


def cell_dofs(V) -> npt.NDArray[np.int32]:
    """The (block) dofs of every local cell, shape (num_cells, dofs per cell)."""
    return _rows(V.dofmap.list, 1)


def geometry_dofs(msh) -> npt.NDArray[np.int32]:
    """Geometry node indices of every local cell, shape (num_cells, nodes per cell)."""
    return _rows(msh.geometry.dofmap, 3)


def input_node_index(msh) -> npt.NDArray[np.int64]:
    """The index each local geometry node had in the mesh given to DOLFINx (e.g. gmsh's
    node order): the same on any number of ranks."""
    return np.asarray(msh.geometry.input_global_indices, dtype=np.int64)


def input_cell_index(msh, n_cells: int) -> npt.NDArray[np.int64]:
    """The index each of the first ``n_cells`` local cells had in the mesh given to DOLFINx
    (e.g. gmsh's element order): the same on any number of ranks. (DOLFINx ≥ 0.8 keeps one
    array per cell type.)"""
    idx = msh.topology.original_cell_index
    if isinstance(idx, (list, tuple)):
        idx = idx[0]
    return np.asarray(idx, dtype=np.int64)[:n_cells].copy()


def cell_vertices(msh) -> npt.NDArray[np.int32]:
    tdim = msh.topology.dim
    msh.topology.create_connectivity(tdim, 0)
    return _adjacency_rows(msh.topology.connectivity(tdim, 0), tdim + 1)


def scatter_reverse_add(vec) -> None:
    """Collective. Add ghost contributions of a la.Vector into their owners."""
    if NEW_API:
        vec.scatter_reverse(dolfinx.la.InsertMode.add)
    else:
        vec.scatter_reverse(dolfinx.la.ScatterMode.add)


def scatter_forward(vec) -> None:
    """Collective. Copy owned values to the ghosts of a la.Vector."""
    vec.scatter_forward()


def model_to_mesh(model, comm, rank: int, gdim: int):
    """Collective. (mesh, cell tags, facet tags) from a gmsh model that lives on ``rank``,
    partitioned by DOLFINx's default graph partitioner (see the module docstring)."""
    out = dolfinx.io.gmshio.model_to_mesh(model, comm, rank, gdim=gdim)
    if hasattr(out, "mesh"):  # DOLFINx >= 0.10 returns a MeshData tuple
        return out.mesh, out.cell_tags, out.facet_tags
    return out[0], out[1], out[2]


def create_p1_mesh(comm, cells, x, cell: str = "triangle", ghosted: bool = False):
    """Collective. An affine mesh from (global) node coordinates x and cells, without ghost
    cells (``ghosted``: with the cells across shared facets, as DOLFINx 0.5's gmshio makes).

    Every rank passes its own share of cells/x (often all on rank 0, empty elsewhere).
    """
    import ufl

    x = np.asarray(x, dtype=np.float64)
    cells = np.asarray(cells, dtype=np.int64)
    gdim = x.shape[1]
    if NEW_API:
        import basix.ufl

        domain = ufl.Mesh(basix.ufl.element("Lagrange", cell, 1, shape=(gdim,)))
        if ghosted and comm.size > 1:
            partitioner = dolfinx.mesh.create_cell_partitioner(
                dolfinx.mesh.GhostMode.shared_facet)
            return dolfinx.mesh.create_mesh(comm, cells, x, domain, partitioner=partitioner)
        return dolfinx.mesh.create_mesh(comm, cells, x, domain)
    domain = ufl.Mesh(ufl.VectorElement("Lagrange", getattr(ufl, cell), 1, dim=gdim))
    mode = dolfinx.mesh.GhostMode.shared_facet if ghosted else dolfinx.mesh.GhostMode.none
    return dolfinx.mesh.create_mesh(comm, cells, x, domain, ghost_mode=mode)


def form(expr):
    return dolfinx.fem.form(expr)


class CellValuesForm:
    """A linear form L with one cell-wise coefficient ``fn`` (DG0, block size bs) that is
    assembled many times from values the caller writes per cell into :attr:`cell_values`
    (n_cells, bs): DOLFINx packs that coefficient into such an array anyway, so the array is
    packed once here and handed to every assembly (without packing it again each time).
    ``cell_dofs`` is each local cell's block dof in ``fn``. The layout DOLFINx packs is
    checked with distinct values at construction; a DOLFINx that packs otherwise is an
    error here, not a wrong force later."""

    def __init__(self, L, fn, cell_dofs):
        cpp_form = getattr(L, "_cpp_object", L)  # >= 0.7 packs the C++ form
        coeffs = dolfinx.fem.assemble.pack_coefficients(cpp_form)
        (key, arr), = coeffs.items()
        n = fn.x.array.size
        saved = fn.x.array.copy()
        fn.x.array[:] = np.arange(1.0, n + 1.0)  # distinct values: the probe shows the layout
        probe = dolfinx.fem.assemble.pack_coefficients(cpp_form)[key]
        fn.x.array[:] = saved
        expected = np.arange(1.0, n + 1.0).reshape(-1, arr.shape[1])[cell_dofs]
        if probe.shape != expected.shape or not np.array_equal(probe, expected):
            raise RuntimeError("this DOLFINx packs a DG0 coefficient in another layout than "
                               "one row per cell: adapt _dolfinx.CellValuesForm")
        self.L = L
        self.cell_values = np.ascontiguousarray(arr)
        self._coeffs = {key: self.cell_values}
        self._constants = dolfinx.fem.assemble.pack_constants(cpp_form)

    def assemble(self, b: npt.NDArray[np.float64]) -> None:
        """Add the local contributions of L with the current :attr:`cell_values` into b."""
        dolfinx.fem.assemble_vector(b, self.L, self._constants, self._coeffs)


def assemble_vector_into(b: npt.NDArray[np.float64], L) -> None:
    """Add the local contributions of the compiled form L into the array b (owned + ghosts)."""
    dolfinx.fem.assemble_vector(b, L)


def meshtags(msh, dim: int, indices, values):
    indices = np.asarray(indices, dtype=np.int32)
    order = np.argsort(indices)
    return dolfinx.mesh.meshtags(msh, dim, indices[order],
                                 np.asarray(values, dtype=np.int32)[order])


def exterior_facet_indices(msh) -> npt.NDArray[np.int32]:
    tdim = msh.topology.dim
    msh.topology.create_connectivity(tdim - 1, tdim)
    return dolfinx.mesh.exterior_facet_indices(msh.topology)


def facet_vertices(msh) -> npt.NDArray[np.int32]:
    tdim = msh.topology.dim
    msh.topology.create_connectivity(tdim - 1, 0)
    return _adjacency_rows(msh.topology.connectivity(tdim - 1, 0), tdim)


def is_triangle_mesh(msh) -> bool:
    return msh.topology.cell_type == dolfinx.mesh.CellType.triangle
