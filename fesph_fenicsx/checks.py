"""Checks of a scene before its first step: the gmsh model, the mesh, and plausibility.

Every check here is collective and fails (or warns) alike on every rank: an error found on
one rank is gathered and raised everywhere with the same message, so an ``mpirun`` never
hangs on a bad input. Warnings (:class:`PlausibilityWarning`) come from rank 0 only.

- :func:`gmsh_model_problem`: what :mod:`dolfinx.io.gmshio` cannot read (no physical surface
  groups, a 3D or curved mesh, cells other than 3-node triangles, nodes off the plane).
- :func:`check_folded_cells`: cells folded over a neighbour (a tangled mesh), found by edge:
  the two cells of an interior edge must lie on opposite sides of it. (This does not depend
  on how the cells are oriented, so a mesh whose surfaces gmsh meshed clockwise and
  anticlockwise passes.)
- :func:`check_overlapping_bodies`: a body's boundary node strictly inside another body's
  cell at t = 0.
- :func:`body_pieces`: the number of unconnected pieces of each body (a warning names a body
  in several: duplicated nodes along a line split it, and its pieces then pass through each
  other, since one body has no contact with itself).
- :func:`warn_implausible`: fields and sizes outside what an impact problem in SI units
  uses (a density in t/m³, a modulus in GPa, a mesh in mm, a speed in km/s).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from . import _dolfinx


class PlausibilityWarning(UserWarning):
    """A value that is valid but far from what impact problems in SI units use."""


def raise_collective(comm, problem: str | None, prefix: str = "Scene: ") -> None:
    """Collective. Raise ValueError on every rank if any rank found a problem (the first
    rank's message)."""
    problems = [p for p in comm.allgather(problem) if p]
    if problems:
        raise ValueError(prefix + problems[0])


def warn_rank0(comm, message: str) -> None:
    if comm.rank == 0:
        warnings.warn(message, PlausibilityWarning, stacklevel=3)


# -- the gmsh model ---------------------------------------------------------------------------
def mesh_file_problem(path) -> str | None:
    """What makes a file unfit to give to gmsh (None if nothing): a .msh without the
    $MeshFormat header, a file with NUL bytes that is not a .msh. (gmsh parses what it
    cannot read as a .geo script, and random bytes leave its parser broken for the files
    read after them in the process.)"""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if path.suffix == ".msh":
        if not head.startswith(b"$MeshFormat"):
            return "not a gmsh mesh (a .msh file starts with $MeshFormat)"
    elif b"\0" in head:
        return "not a text file (a gmsh script is text)"
    return None


def gmsh_model_problem(model) -> str | None:
    """What makes a meshed gmsh model unreadable as a scene (None if nothing). Node tags
    that are not 1..N are renumbered here (gmshio needs them contiguous)."""
    groups = model.getPhysicalGroups()
    if any(dim == 3 for dim, _ in groups) or len(model.mesh.getElements(3)[0]):
        return ("the mesh is 3D (it has volume elements); scenes are 2D triangle meshes "
                "(axisymmetric r-z or plane strain)")
    surfaces = [tag for dim, tag in groups if dim == 2]
    if not surfaces:
        return ("no physical surface groups: name each body with a 'Physical Surface' "
                "(cells outside physical groups are not read)")
    for dim, tag in groups:
        if dim not in (1, 2):
            continue
        for entity in model.getEntitiesForPhysicalGroup(dim, tag):
            types, _, _ = model.mesh.getElements(dim, entity)
            name = model.getPhysicalName(dim, tag) or str(tag)
            want = 2 if dim == 2 else 1  # 3-node triangle, 2-node line
            bad = [model.mesh.getElementProperties(t)[0] for t in types if t != want]
            if bad:
                kind = "3-node triangles" if dim == 2 else "2-node lines"
                return (f"physical group {name!r} has {', '.join(bad)} elements; scenes need "
                        f"{kind} (first-order, no quadrangles: Mesh.RecombineAll = 0, "
                        "Mesh.ElementOrder = 1)")
    tags, coords, _ = model.mesh.getNodes()
    if not len(tags):
        return "the model has no mesh nodes"
    xyz = np.asarray(coords, dtype=float).reshape(-1, 3)
    extent = float(np.abs(xyz[:, :2]).max())
    if not np.isfinite(xyz).all():
        return "a mesh node has a non-finite coordinate"
    z = float(np.abs(xyz[:, 2]).max())
    if z > 1e-9 * max(extent, 1e-300):
        return (f"mesh nodes lie off the plane z = 0 (|z| up to {z:.6g}); scenes are 2D: "
                "the coordinates are (r, z) or (x, y) in the gmsh x-y plane")
    if np.any(np.sort(np.asarray(tags)) != np.arange(1, len(tags) + 1)):
        model.mesh.renumberNodes()
        model.mesh.renumberElements()
    return None


# -- the mesh ---------------------------------------------------------------------------------
def _orient(x, a, b, c):
    """Twice the signed area of the triangles (a, b, c) (node indices into x)."""
    return ((x[b, 0] - x[a, 0]) * (x[c, 1] - x[a, 1])
            - (x[c, 0] - x[a, 0]) * (x[b, 1] - x[a, 1]))


def check_folded_cells(msh, x) -> None:
    """Collective. ValueError naming the first cell folded over a neighbour: the two cells of
    an interior edge lie on the same side of it (a node moved across an edge: an inverted,
    tangled cell). Local and ghost cells are looked at, so edges across ranks count too.

    Args:
        x: the local node coordinates, (nodes, 2), m.
    """
    geo = np.asarray(_dolfinx.geometry_dofs(msh), dtype=np.int64)
    n_owned = msh.topology.index_map(msh.topology.dim).size_local
    ends = np.array([[0, 1, 2], [1, 2, 0], [2, 0, 1]])  # edge (a, b), opposite vertex c
    a, b, c = (geo[:, k].ravel() for k in ends)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    cell = np.repeat(np.arange(geo.shape[0]), 3).reshape(geo.shape[0], 3).T.ravel()
    order = np.lexsort((hi, lo))
    lo, hi, c, cell = lo[order], hi[order], c[order], cell[order]
    same = np.flatnonzero((lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1]))
    length2 = ((x[hi[same]] - x[lo[same]]) ** 2).sum(axis=1)
    s1 = _orient(x, lo[same], hi[same], c[same]) / length2
    s2 = _orient(x, lo[same], hi[same], c[same + 1]) / length2
    folded = same[s1 * s2 > 1e-24]
    cells = np.unique(np.concatenate([cell[folded], cell[folded + 1]]))
    owned = cells[cells < n_owned]
    count = msh.comm.allreduce(int(owned.size))
    problem = None
    if owned.size:
        k = int(owned[0])
        index = int(_dolfinx.input_cell_index(msh, n_owned)[k])
        problem = (f"{count} cell(s) are folded over a neighbour (inverted, a tangled mesh): "
                   f"cell {index} of the input mesh, at {x[geo[k]].mean(axis=0)} m, lies on "
                   "the same side of a shared edge as the cell next to it")
    raise_collective(msh.comm, problem)


def _boundary_nodes(cells):
    """Nodes on edges used by one cell only of ``cells`` (n, 3) (the body's boundary, and on
    a rank of a partitioned mesh also the partition's)."""
    if not cells.size:
        return np.zeros(0, dtype=np.int64)
    e = np.concatenate([cells[:, [0, 1]], cells[:, [1, 2]], cells[:, [2, 0]]])
    e.sort(axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    return np.unique(edges[count == 1])


def check_overlapping_bodies(comm, x, cells, body, names) -> None:
    """Collective. ValueError naming two bodies if a boundary node of one lies strictly
    inside a cell of the other at t = 0 (nodes on a shared edge or in contact are not).

    Args:
        x: local node coordinates (nodes, 2), m. cells: the owned cells' nodes (cells, 3).
        body: the body tag of every owned cell. names: body tag -> name.
    """
    from .grid import points_in_cells

    x = np.ascontiguousarray(x, dtype=np.float64)
    cells = np.asarray(cells, dtype=np.int64)
    tags = sorted(names)
    if len(tags) < 2:
        return
    pts = {t: np.concatenate(comm.allgather(x[_boundary_nodes(cells[body == t])]))
           for t in tags}
    for t in tags:  # (pairs in one order on every rank; the node found is the lowest)
        for other in tags:
            if other == t:
                continue
            mine = np.ascontiguousarray(cells[body == other])
            inside = pts[t][points_in_cells(pts[t], x, mine, np.zeros(0, dtype=np.bool_),
                                            1e-6)]
            found = [p for p in comm.allgather(inside) if len(p)]
            if found:
                p = min(map(tuple, np.concatenate(found).tolist()))
                raise ValueError(f"Scene: bodies {names[t]!r} and {names[other]!r} overlap "
                                 f"at t = 0: a node of {names[t]!r} at {np.array(p)} m lies "
                                 f"inside a cell of {names[other]!r} (start the bodies apart "
                                 "or in contact)")


def body_pieces(msh, cells, body, tags) -> dict[int, int]:
    """Collective. The number of unconnected pieces (through shared nodes) of each body.

    Each rank labels its own cells' pieces; pieces on different ranks join through the
    nodes the ranks share (the geometry's ghost nodes), merged on rank 0.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    comm = msh.comm
    ids = _dolfinx.input_node_index(msh)
    n_nodes = ids.size
    ghosts = ids[msh.geometry.index_map().size_local:]
    shared_ids = (np.unique(np.concatenate(comm.allgather(ghosts))) if comm.size > 1
                  else np.zeros(0, dtype=np.int64))
    pieces = {}
    for tag in tags:
        mine = cells[body == tag]
        used = np.unique(mine)
        labels = np.zeros(0, dtype=np.int64)
        n_local = 0
        if mine.size:
            rows = np.concatenate([mine[:, 0], mine[:, 0]])
            cols = np.concatenate([mine[:, 1], mine[:, 2]])
            graph = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n_nodes, n_nodes))
            _, label = connected_components(graph, directed=False)
            comps, labels = np.unique(label[used], return_inverse=True)
            n_local = comps.size
        on_border = np.isin(ids[used], shared_ids)
        parts = comm.gather((n_local, ids[used][on_border], labels[on_border]), root=0)
        count = None
        if comm.rank == 0:
            count = _merged_count(parts)
        pieces[tag] = comm.bcast(count, root=0)
    return pieces


def _merged_count(parts) -> int:
    """Pieces left after joining the ranks' pieces that share a node id."""
    offsets = np.cumsum([0] + [p[0] for p in parts])
    parent = np.arange(offsets[-1])

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    first = {}
    for (_, node_ids, labels), off in zip(parts, offsets):
        for node, label in zip(node_ids.tolist(), (labels + off).tolist()):
            other = first.setdefault(node, label)
            ra, rb = root(label), root(other)
            if ra != rb:
                parent[ra] = rb
    return len({root(i) for i in range(offsets[-1])})


# -- plausibility -----------------------------------------------------------------------------
#: (low, high, unit, hint) of what solids in impact problems have, SI.
PLAUSIBLE = {
    "rho0": (100.0, 3.0e4, "kg/m³", "a density in t/m³ or g/cm³ is 1000 times smaller"),
    "c0": (100.0, 2.0e4, "m/s", "a speed in km/s is 1000 times smaller"),
    "G": (1.0e5, 1.0e12, "Pa", "a modulus in GPa is 1e9 times smaller"),
    # (no upper bound: a huge yield stress is how an elastic solid is written)
    "Y0": (1.0e4, math.inf, "Pa", "a stress in GPa or MPa is 1e9 or 1e6 times smaller"),
}
SPEED_RANGE = (1.0, 1.0e5)  # m/s: slower looks like km/s, faster than any impact
SIZE_RANGE = (1.0e-5, 10.0)  # m: a body's extent (smaller: µm; larger: a mesh in mm)
MIN_CELLS = 8  # fewer cells in a body: a cell size meant in other units


def warn_implausible(comm, bodies, names, extents, cell_counts, speeds) -> None:
    """Collective (rank 0 warns). One PlausibilityWarning per field or body outside the
    ranges above.

    Args:
        bodies: tag -> Body. names: tag -> name. extents: tag -> the largest side of the
            body's bounding box, m. cell_counts: tag -> number of cells. speeds: tag -> the
            largest initial speed at its nodes, m/s.
    """
    seen = set()
    for tag, b in bodies.items():
        m, name = b.material, names[tag]
        if m.name not in seen:
            seen.add(m.name)
            for field, (lo, hi, unit, hint) in PLAUSIBLE.items():
                v = getattr(m, field)
                if not lo <= v <= hi:
                    span = (f"below {lo:g} {unit}" if math.isinf(hi)
                            else f"outside {lo:g}–{hi:g} {unit}")
                    warn_rank0(comm, f"Material {m.name!r}: field {field!r} = {v:g} {unit} is "
                                     f"{span}, unlike the solids of impact problems (fields "
                                     f"are SI; {hint})")
        speed = speeds[tag]
        if 0.0 < speed < SPEED_RANGE[0] or speed > SPEED_RANGE[1]:
            given = "gives speeds up to" if callable(b.velocity) else f"{b.velocity} m/s has"
            warn_rank0(comm, f"Body {name!r}: field 'velocity' {given} speed "
                             f"{speed:g} m/s, outside {SPEED_RANGE[0]:g}–{SPEED_RANGE[1]:g} m/s "
                             "(velocities are m/s; a speed in km/s is 1000 times smaller)")
        size = extents[tag]
        if not SIZE_RANGE[0] <= size <= SIZE_RANGE[1]:
            warn_rank0(comm, f"Body {name!r} is {size:g} m across, outside "
                             f"{SIZE_RANGE[0]:g}–{SIZE_RANGE[1]:g} m (coordinates are m; a "
                             "mesh in mm is 1000 times larger)")
        if cell_counts[tag] < MIN_CELLS:
            warn_rank0(comm, f"Body {name!r} has only {cell_counts[tag]} cell(s): its cell "
                             "size is close to its own size (sizes are m)")


def body_extents(comm, x, cells, body, tags) -> dict[int, float]:
    """Collective. The largest side of each body's bounding box, m."""
    out = {}
    for tag in tags:
        p = x[np.unique(cells[body == tag])]
        boxes = [b for b in comm.allgather((p.min(axis=0), p.max(axis=0)) if p.size else None)
                 if b is not None]
        lo = np.min([b[0] for b in boxes], axis=0)
        hi = np.max([b[1] for b in boxes], axis=0)
        out[tag] = float((hi - lo).max())
    return out


# -- memory -----------------------------------------------------------------------------------
#: Memory a run holds per particle or cell, bytes: measured on the pure-SPH Taylor bar
#: (benchmarks/MEASUREMENTS.md, "Memory per point"): 2.2 kB per particle with its cell.
BYTES_PER_POINT = 2.2e3


def available_memory() -> float:
    """The memory this machine has available now, bytes (/proc/meminfo's MemAvailable;
    inf where that cannot be read)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    return math.inf


def check_memory(comm, n_points: int, what: str) -> None:
    """Collective. ValueError before allocating ``n_points`` particles or cells when their
    estimated memory (:data:`BYTES_PER_POINT` each, spread over the ranks of this machine)
    exceeds what the machine has available (rank 0's figure, so every rank agrees)."""
    need = n_points * BYTES_PER_POINT
    have = comm.bcast(available_memory() if comm.rank == 0 else None, root=0)
    if need > have:
        raise ValueError(f"{what}: {n_points:,} points need about {need / 2**30:.1f} GiB "
                         f"({BYTES_PER_POINT / 1e3:.1f} kB each), more than the "
                         f"{have / 2**30:.1f} GiB this machine has available")
