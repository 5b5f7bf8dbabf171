"""Every DOLFINx-version-specific call of the project (0.5.2 on Debian 12, 0.9 on Debian 13).

Nothing else in the package imports a DOLFINx name whose spelling changed between versions.
"""

from __future__ import annotations

import dolfinx
import dolfinx.fem
import dolfinx.fem.assemble
import dolfinx.io
import dolfinx.io.gmshio
import dolfinx.la
import dolfinx.mesh
import numpy as np
import numpy.typing as npt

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


def adjacency_int32(data: np.ndarray, offsets: np.ndarray):
    """A DOLFINx AdjacencyList of int32 from CSR arrays."""
    return dolfinx.cpp.graph.AdjacencyList_int32(np.ascontiguousarray(data, dtype=np.int32),
                                                 np.ascontiguousarray(offsets, dtype=np.int32))


def cell_partitioner():
    """The cell partitioner of the project's meshes: ``partition.band_partitioner`` (the
    same split every time; DOLFINx's SCOTCH does not always split a mesh the same way),
    unghosted from DOLFINx 0.7 on; 0.5 takes the ghost mode from ``create_mesh`` (and asks
    the graph partitioner for ghosts whatever the mode)."""
    from .partition import band_partitioner

    if NEW_API:
        return dolfinx.mesh.create_cell_partitioner(band_partitioner,
                                                    dolfinx.mesh.GhostMode.none)
    return dolfinx.mesh.create_cell_partitioner(band_partitioner)


def model_to_mesh(model, comm, rank: int, gdim: int):
    """Collective. (mesh, cell tags, facet tags) from a gmsh model that lives on ``rank``,
    partitioned by :func:`cell_partitioner`."""
    if NEW_API:
        out = dolfinx.io.gmshio.model_to_mesh(model, comm, rank, gdim=gdim,
                                              partitioner=cell_partitioner())
    else:  # 0.5's model_to_mesh takes no partitioner: hand one to its create_mesh
        gmshio = dolfinx.io.gmshio
        create = gmshio.create_mesh

        def create_mesh(*args, **kwargs):
            return create(*args, **kwargs, partitioner=cell_partitioner())
        gmshio.create_mesh = create_mesh
        try:
            out = gmshio.model_to_mesh(model, comm, rank, gdim=gdim)
        finally:
            gmshio.create_mesh = create
    if hasattr(out, "mesh"):  # DOLFINx >= 0.10 returns a MeshData tuple
        return out.mesh, out.cell_tags, out.facet_tags
    return out[0], out[1], out[2]


def create_p1_mesh(comm, cells, x, cell: str = "triangle"):
    """Collective. An unghosted affine mesh from (global) node coordinates x and cells.

    Every rank passes its own share of cells/x (often all on rank 0, empty elsewhere).
    """
    import ufl

    x = np.asarray(x, dtype=np.float64)
    cells = np.asarray(cells, dtype=np.int64)
    gdim = x.shape[1]
    if NEW_API:
        import basix.ufl

        domain = ufl.Mesh(basix.ufl.element("Lagrange", cell, 1, shape=(gdim,)))
        return dolfinx.mesh.create_mesh(comm, cells, x, domain, partitioner=cell_partitioner())
    domain = ufl.Mesh(ufl.VectorElement("Lagrange", getattr(ufl, cell), 1, dim=gdim))
    return dolfinx.mesh.create_mesh(comm, cells, x, domain,
                                    ghost_mode=dolfinx.mesh.GhostMode.none,
                                    partitioner=cell_partitioner())


def form(expr):
    return dolfinx.fem.form(expr)


def assemble_vector_into(b: npt.NDArray[np.float64], L) -> None:
    """Add the local contributions of the compiled form L into the array b (owned + ghosts)."""
    dolfinx.fem.assemble_vector(b, L)


def packed_cell_coefficients(L, fn, cell_dofs) -> tuple | None:
    """Pre-packed coefficients for assembling L many times with the one cell-wise (DG0,
    block size bs) coefficient ``fn``: (constants, coefficients dict, its (n_cells, bs) array)
    so that the caller writes cell c's values into row c and skips DOLFINx's packing (a
    tenth of an assembly). ``cell_dofs`` is each local cell's block dof in ``fn``. The layout
    is checked here with distinct values, so a DOLFINx that packs differently gets None:
    then assemble as usual."""
    cpp_form = getattr(L, "_cpp_object", L)  # >= 0.7 packs the C++ form
    coeffs = dolfinx.fem.assemble.pack_coefficients(cpp_form)
    if len(coeffs) != 1:
        return None
    (key, arr), = coeffs.items()
    n = fn.x.array.size
    if arr.ndim != 2 or arr.shape[0] != len(cell_dofs) or n % arr.shape[1]:
        return None
    saved = fn.x.array.copy()
    fn.x.array[:] = np.arange(1.0, n + 1.0)  # distinct values: the probe shows the layout
    probe = dolfinx.fem.assemble.pack_coefficients(cpp_form)[key]
    fn.x.array[:] = saved
    if not np.array_equal(probe, np.arange(1.0, n + 1.0).reshape(-1, arr.shape[1])[cell_dofs]):
        return None
    arr = np.ascontiguousarray(arr)
    return dolfinx.fem.assemble.pack_constants(cpp_form), {key: arr}, arr


def assemble_vector_packed(b: npt.NDArray[np.float64], L, constants, coeffs) -> None:
    """:func:`assemble_vector_into` with constants and coefficients packed by the caller
    (see :func:`packed_cell_coefficients`)."""
    dolfinx.fem.assemble_vector(b, L, constants, coeffs)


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


def xdmf_file(comm, path: str, mode: str = "w"):
    return dolfinx.io.XDMFFile(comm, path, mode)


def write_mesh_time_series(xdmf, msh, functions, t: float, first: bool) -> None:
    if first:
        xdmf.write_mesh(msh)
    for f in functions:
        xdmf.write_function(f, t)
