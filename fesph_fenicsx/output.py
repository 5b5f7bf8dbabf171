"""Output: ParaView time series, deformation figures, history tables and a progress bar.

What ParaView gets from :class:`ParaViewWriter` in ``out_dir``:

- ``fe.xdmf``: the FE mesh as it moves, one ``Temporal`` collection named ``fe`` of
  ``Uniform`` grids, each with its own geometry and every field of :data:`FE_FIELDS` — node
  velocity and displacement (P1, per node), the others per cell. Threshold on ``active``
  (1 = in the FE system and not failed) to hide eroded or converted cells. Every rank's
  owned nodes and cells are gathered to rank 0 and listed in the order of the mesh given to
  DOLFINx (gmsh's), so the files are the same on any number of ranks.
- ``particles.xdmf`` (only if there are particles): the SPH particles of all ranks, gathered
  to rank 0, as a ``Temporal`` collection of ``Polyvertex`` grids with the fields of
  :data:`PARTICLE_FIELDS`. A time at which there are no particles anywhere gets no grid.
- ``frames/NNNNNN.bin``: the heavy data of both series, one file per frame of raw
  little-endian arrays, each named in the XML by its byte offset (XDMF ``Format="Binary"``
  with ``Seek``). A frame costs a few ``write`` calls (h5py costs about
  0.25 ms per HDF5 dataset, a frame has 20; benchmarks/MEASUREMENTS.md).

The XDMF files grow by appending (the cost of a frame does not grow with the frames before
it) and a frame's arrays are on disk before its grid is, so a run that stops anywhere leaves
a series that reads back: in ParaView, or in Python with :func:`read_series` (meshio's XDMF
reader ignores ``Seek``).

Figures (matplotlib, drawn on rank 0 into Agg figures without touching pyplot's backend)
follow the paper's Figs. 5–11: FE cells as filled triangles with thin edges, particles as
dots, the projectile (body 0) light and the target (body ≥ 1) dark, in millimetres.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]

#: FE fields written to ``fe.xdmf``: name -> description (unit); :data:`NODE_FIELDS` are
#: P1 (per node), the others per cell.
FE_FIELDS = {
    "velocity": "node velocity, m/s (3 components in the file, the third 0)",
    "displacement": "node displacement from the mesh as the scene was made, m (3 components)",
    "pressure": "pressure p without artificial viscosity, Pa",
    "von_mises": "von Mises stress sqrt(3/2 s:s) of the deviatoric stress s, Pa",
    "plastic_strain": "equivalent plastic strain, 1",
    "density": "density, kg/m^3",
    "body": "body index (0 = projectile, 1+ = target)",
    "active": "1 if the cell is in the FE system and not failed, else 0",
}
#: The FE fields per node.
NODE_FIELDS = ("velocity", "displacement")
#: Particle fields written to ``particles.xdmf``: the FE fields plus h and id.
PARTICLE_FIELDS = {**{k: v for k, v in FE_FIELDS.items() if k != "displacement"},
                   "velocity": "particle velocity, m/s (3 components in the file, the third 0)",
                   "active": "always 1 (a particle is active)",
                   "h": "smoothing length, m",
                   "id": "ParticleSet.id (stable over the run, unique within a rank's set)",
                   "rank": "MPI rank that holds the particle"}

#: Face colours of FE cells: (projectile = body 0, target = body >= 1).
FE_COLORS = ("#9ecae1", "#08519c")
#: Colours of SPH particles: (projectile = body 0, target = body >= 1).
PARTICLE_COLORS = ("#fdae6b", "#a63603")
#: Colour and width (points) of the FE cell edges.
EDGE_COLOR = "#404040"
EDGE_WIDTH = 0.2  # pt
#: Drawn particle diameter as a fraction of its smoothing length h (h ~ 1.2-1.5 spacings, so
#: neighbours nearly touch).
PARTICLE_DIAMETER = 0.75  # 1
#: Figures are drawn in millimetres.
LENGTH_SCALE = 1.0e3  # mm per m

_FE_NAME = "fe"
_PARTICLE_NAME = "particles"
_FRAMES = "frames"  # the folder of the frames' heavy data


# --------------------------------------------------------------------------------------------
# Fields
# --------------------------------------------------------------------------------------------


def von_mises(sdev: Array) -> Array:
    """Von Mises stress σ_vM = sqrt(3/2 s:s) of deviatoric stresses (n, 3, 3), Pa."""
    return np.sqrt(1.5 * np.einsum("nij,nij->n", sdev, sdev))


def cell_fields(fe) -> dict[str, np.ndarray]:
    """The cell fields of :data:`FE_FIELDS` of the local (owned) cells of an FESolid.

    Returns:
        name -> (n_cells,) array.
    """
    st = fe.state
    return {
        "pressure": st.p,
        "von_mises": von_mises(st.sdev),
        "plastic_strain": st.eps_p,
        "density": st.rho,
        "body": fe.body.astype(np.float64),
        "active": (fe.active & ~fe.failed).astype(np.float64),
    }


def particle_fields(particles, rank: int = 0) -> dict[str, np.ndarray]:
    """The :data:`PARTICLE_FIELDS` and the positions ("geometry") of a ParticleSet: views of
    its arrays where the dtype is the file's (valid until the set changes).

    Args:
        particles: the ParticleSet. rank: the MPI rank holding it (the "rank" field).
    """
    n = len(particles)
    return {
        "geometry": np.asarray(particles.x, dtype=np.float64).reshape(n, 2),
        "velocity": np.asarray(particles.v, dtype=np.float64).reshape(n, 2),
        "pressure": np.asarray(particles.p, dtype=np.float64),
        "von_mises": von_mises(np.asarray(particles.sdev).reshape(n, 3, 3)),
        "plastic_strain": np.asarray(particles.eps_p, dtype=np.float64),
        "density": np.asarray(particles.rho, dtype=np.float64),
        "body": np.asarray(particles.body, dtype=np.int32),
        "active": np.ones(n, dtype=np.int32),
        "h": np.asarray(particles.h, dtype=np.float64),
        "id": np.asarray(particles.id, dtype=np.int64),
        "rank": np.full(n, rank, dtype=np.int32),
    }


def _gather_concat(comm, local: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """Collective. Concatenate every rank's arrays (in rank order) on rank 0; None elsewhere."""
    if comm.size == 1:
        return local
    parts = comm.gather(local, root=0)
    if comm.rank != 0:
        return None
    return {k: np.concatenate([p[k] for p in parts]) for k in local}


# --------------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------------


def check_writable(comm, out_dir: str | os.PathLike) -> Path:
    """Collective. Create ``out_dir`` and test-write a file in it, before a run starts.

    Rank 0 does the file-system work and broadcasts the outcome, so every rank raises (or
    returns) together.

    Returns:
        The folder as a Path.

    Raises:
        OSError: (PermissionError, NotADirectoryError, ... by errno) naming the folder, on
            every rank, if it cannot be created or written.
    """
    path = Path(out_dir)
    failure = None
    if comm.rank == 0:
        try:
            path.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=path, prefix=".write_test_") as f:
                f.write(b"fesph_fenicsx write test\n")
                f.flush()
        except OSError as err:
            failure = (err.errno, err.strerror or str(err))
    failure = comm.bcast(failure, root=0)
    if failure is not None:
        errno_, reason = failure
        # OSError(errno, ...) returns the matching subclass (PermissionError for EACCES).
        raise OSError(errno_, f"output folder {str(path)!r} is not writable: {reason}",
                      str(path))
    return path


# --------------------------------------------------------------------------------------------
# ParaView time series
# --------------------------------------------------------------------------------------------


class _FrameData:
    """The heavy data of one frame: raw little-endian arrays in one file,
    ``frames/NNNNNN.bin``, each named in the XML by its byte offset (an XDMF ``Binary``
    DataItem with ``Seek``). One file per frame, because VTK's XDMF reader keeps a binary
    file's arrays across the time steps of a series: frames sharing one file with different
    offsets all show the first one's data. Rank 0 only."""

    def __init__(self, out_dir: Path, frame: int):
        self.name = f"{_FRAMES}/{frame:06d}.bin"
        self.path = os.path.join(out_dir, self.name)
        self._arrays: list[np.ndarray] = []
        self._offset = 0

    def put(self, array: np.ndarray) -> str:
        """Add an array; its DataItem (XML)."""
        a = np.ascontiguousarray(array)
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)  # (no copy on a little-endian CPU)
        self._arrays.append(a)
        kind = "Int" if a.dtype.kind in "iu" else "Float"
        item = (f'<DataItem Format="Binary" Endian="Little" Seek="{self._offset}" '
                f'NumberType="{kind}" Precision="{a.dtype.itemsize}" '
                f'Dimensions="{" ".join(str(d) for d in a.shape)}">{self.name}</DataItem>')
        self._offset += a.nbytes
        return item

    def save(self) -> None:
        """Write the file (before any grid that names it is appended to a series)."""
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            written = os.writev(fd, self._arrays)  # (one system call, no copy)
            if written < self._offset:  # (rare on a regular file; the rest in one piece)
                rest = memoryview(b"".join(a.tobytes() for a in self._arrays))[written:]
                while rest:
                    rest = rest[os.write(fd, rest):]
        finally:
            os.close(fd)


class _Series:
    """An XDMF temporal collection that grows by appending: each grid is written before the
    closing tags, so a frame costs the same whatever frames came before and the file is a
    whole XDMF after every frame. Rank 0 only."""

    _TAIL = b"</Grid>\n</Domain>\n</Xdmf>\n"

    def __init__(self, path: Path, name: str):
        head = ('<?xml version="1.0" encoding="utf-8"?>\n<Xdmf Version="3.0">\n<Domain>\n'
                f'<Grid Name="{name}" GridType="Collection" CollectionType="Temporal">\n')
        self._xdmf = open(path, "w+b")
        self._xdmf.write(head.encode() + self._TAIL)
        self._xdmf.flush()

    def append(self, grid: str) -> None:
        """Append a grid (XML) whose heavy data are saved."""
        self._xdmf.seek(-len(self._TAIL), os.SEEK_END)
        self._xdmf.write(grid.encode() + self._TAIL)
        self._xdmf.flush()

    def close(self) -> None:
        self._xdmf.close()


def _grid(name: str, t: float, topology: str, geometry: str,
          attributes: Sequence[tuple[str, str, str]]) -> str:
    """A Uniform grid (XML): attributes as (name, center, DataItem)."""
    lines = [f'<Grid Name="{name}" GridType="Uniform">', f'  <Time Value="{float(t)!r}"/>',
             f"  {topology}", f'  <Geometry GeometryType="XY">{geometry}</Geometry>']
    for field_name, center, item in attributes:
        kind = "Vector" if field_name in NODE_FIELDS else "Scalar"  # (particles: velocity)
        lines.append(f'  <Attribute Name="{field_name}" AttributeType="{kind}" '
                     f'Center="{center}">{item}</Attribute>')
    return "\n".join([*lines, "</Grid>\n"])


def _vector3(v: np.ndarray) -> np.ndarray:
    """(n, 2) -> (n, 3) with a zero third component (ParaView's vectors)."""
    out = np.zeros((len(v), 3))
    out[:, :2] = v
    return out


class ParaViewWriter:
    """XDMF time series of the FE mesh and the particles for ParaView (and Python:
    :func:`read_series`).

    Collective: construct, :meth:`write` and :meth:`close` on every rank of ``comm``. Use as a
    context manager to close the files. See the module docstring for the file layout.

    Args:
        comm: the MPI communicator of the FE mesh.
        out_dir: output folder (created; checked writable on construction).
        fe: the FESolid.
        particles: the rank's ParticleSet or None; may be (re)assigned to
            :attr:`particles` later (e.g. once cells are converted).
    """

    def __init__(self, comm, out_dir: str | os.PathLike, fe, particles=None):
        self.comm = comm
        self.out_dir = check_writable(comm, out_dir)
        self.fe = fe
        self.particles = particles
        self._x0 = np.asarray(fe.scene.x0)[fe.geo_of_node, :2]
        self.fe_path = self.out_dir / f"{_FE_NAME}.xdmf"
        self.particles_path = self.out_dir / f"{_PARTICLE_NAME}.xdmf"
        # The file lists nodes and cells in the order of the mesh given to DOLFINx, so it is
        # the same on any number of ranks.
        owned = slice(0, fe.n_owned_nodes)
        numbering = _gather_concat(comm, {"node": fe.input_node[owned],
                                          "cell": fe.input_cell,
                                          "cell_nodes": fe.input_node[fe.cells]})
        self._fe_series = self._particle_series = None
        if comm.rank == 0:
            self._node_order = np.argsort(numbering["node"], kind="stable")
            self._cell_order = np.argsort(numbering["cell"], kind="stable")
            sorted_nodes = numbering["node"][self._node_order]
            self._topology = np.searchsorted(sorted_nodes,
                                             numbering["cell_nodes"][self._cell_order])
            self.particles_path.unlink(missing_ok=True)
            for stale in (self.out_dir / _FRAMES).glob("*.bin"):  # (an earlier run's)
                stale.unlink()
            (self.out_dir / _FRAMES).mkdir(exist_ok=True)
            self._fe_series = _Series(self.fe_path, _FE_NAME)
        comm.barrier()
        self._topology_item = None
        self.times: list[float] = []
        self._closed = False

    def __enter__(self) -> ParaViewWriter:
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def write(self, t: float) -> None:
        """Collective. Append the current state at simulated time t (s, increasing)."""
        if self._closed:
            raise RuntimeError("ParaViewWriter.write: the writer is closed")
        if self.times and not t > self.times[-1]:
            raise ValueError(f"ParaViewWriter.write: time {t!r} s must be greater than the "
                             f"last time written, {self.times[-1]!r} s")
        frame = _FrameData(self.out_dir, len(self.times)) if self.comm.rank == 0 else None
        fe_grid = self._fe_grid(t, frame)
        particle_grid = self._particle_grid(t, frame)
        failure = None
        if frame is not None:
            try:
                frame.save()
                self._fe_series.append(fe_grid)
                if particle_grid is not None:
                    if self._particle_series is None:
                        self._particle_series = _Series(self.particles_path, _PARTICLE_NAME)
                    self._particle_series.append(particle_grid)
            except OSError as err:  # (a full disk, say: raised on every rank, not only 0)
                failure = (err.errno, f"ParaView frame at t = {t!r} s in "
                           f"{str(self.out_dir)!r}: {err.strerror or err}")
        if self.comm.size > 1:
            failure = self.comm.bcast(failure, root=0)
        if failure is not None:
            raise OSError(*failure)
        self.times.append(float(t))

    def _fe_grid(self, t: float, frame: _FrameData | None) -> str | None:
        """Collective. The owned nodes' and cells' values of every rank, gathered to rank 0
        and put in the mesh's input order; the topology once (frame 0), every frame naming
        it. Rank 0: the frame's grid."""
        fe = self.fe
        owned = slice(0, fe.n_owned_nodes)
        data = _gather_concat(self.comm, {"geometry": fe.x[owned],
                                          "velocity": fe.v[owned],
                                          "displacement": fe.x[owned] - self._x0[owned],
                                          **cell_fields(fe)})
        if frame is None:
            return None
        if self._topology_item is None:
            self._topology_item = frame.put(self._topology)
        nodes, cells = self._node_order, self._cell_order
        attributes = [(name, "Node", frame.put(_vector3(data[name][nodes])))
                      for name in NODE_FIELDS]
        attributes += [(name, "Cell", frame.put(data[name][cells]))
                       for name in FE_FIELDS if name not in NODE_FIELDS]
        topology = (f'<Topology TopologyType="Triangle" NumberOfElements="{len(cells)}" '
                    f'NodesPerElement="3">{self._topology_item}</Topology>')
        return _grid(_FE_NAME, t, topology, frame.put(data["geometry"][nodes]), attributes)

    def _particle_grid(self, t: float, frame: _FrameData | None) -> str | None:
        """Collective. Every rank's particles gathered to rank 0. Rank 0: the frame's grid,
        or None if there is no particle anywhere."""
        # Every rank takes part in the gather if any rank has a particle set.
        has_particles = int(self.particles is not None)
        if not (has_particles if self.comm.size == 1 else self.comm.allreduce(has_particles)):
            return None
        local = (_empty_particle_fields() if self.particles is None
                 else particle_fields(self.particles, self.comm.rank))
        data = _gather_concat(self.comm, local)
        if frame is None or not len(data["id"]):
            return None
        n = len(data["id"])
        topology = (f'<Topology TopologyType="Polyvertex" NumberOfElements="{n}" '
                    f'NodesPerElement="1">{frame.put(np.arange(n, dtype=np.int64))}'
                    "</Topology>")
        attributes = [(name, "Node", frame.put(_vector3(data[name]) if name == "velocity"
                                               else data[name]))
                      for name in PARTICLE_FIELDS]
        return _grid(_PARTICLE_NAME, t, topology, frame.put(data["geometry"]), attributes)

    def close(self) -> None:
        """Collective. Close the writer (idempotent; every frame is complete on disk as soon
        as :meth:`write` returns)."""
        for series in (self._fe_series, self._particle_series):
            if series is not None:
                series.close()
        self._fe_series = self._particle_series = None
        self._closed = True


def read_series(path: str | os.PathLike) -> list[dict]:
    """The frames of a series that :class:`ParaViewWriter` wrote (``fe.xdmf`` or
    ``particles.xdmf``), in time order: each a dict with ``time`` (s), ``points`` (n, 2)
    m, ``cells`` ((m, 3) node indices of the triangles; None for particles) and ``fields``
    (name -> array: per cell or per point, vectors with 3 components as ParaView has them).
    Any rank may call it."""
    path = Path(path)

    def read(item: ET.Element) -> np.ndarray:
        if item.get("Format") != "Binary":
            raise ValueError(f"{path}: a DataItem of format {item.get('Format')!r}; "
                             "read_series reads the Binary items ParaViewWriter writes")
        kind = "i" if item.get("NumberType") == "Int" else "f"
        endian = "<" if item.get("Endian", "Little") == "Little" else ">"
        dtype = np.dtype(f"{endian}{kind}{item.get('Precision')}")
        shape = tuple(int(d) for d in item.get("Dimensions").split())
        return np.fromfile(path.parent / item.text.strip(), dtype=dtype,
                           count=math.prod(shape),
                           offset=int(item.get("Seek", 0))).reshape(shape)

    frames = []
    for grid in ET.parse(path).getroot().find("Domain").find("Grid").findall("Grid"):
        topo = grid.find("Topology")
        frames.append({
            "time": float(grid.find("Time").get("Value")),
            "points": read(grid.find("Geometry/DataItem")),
            "cells": (None if topo.get("TopologyType") == "Polyvertex"
                      else read(topo.find("DataItem"))),
            "fields": {a.get("Name"): read(a.find("DataItem"))
                       for a in grid.findall("Attribute")}})
    return sorted(frames, key=lambda fr: fr["time"])


def _empty_particle_fields() -> dict[str, np.ndarray]:
    """Zero-length arrays with the dtypes and shapes of :func:`particle_fields`."""
    return {"geometry": np.zeros((0, 2)), "velocity": np.zeros((0, 2)),
            "pressure": np.zeros(0), "von_mises": np.zeros(0), "plastic_strain": np.zeros(0),
            "density": np.zeros(0), "body": np.zeros(0, np.int32),
            "active": np.zeros(0, np.int32), "h": np.zeros(0), "id": np.zeros(0, np.int64),
            "rank": np.zeros(0, np.int32)}


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _colors(body: np.ndarray, body_colors: Mapping[int, tuple[str, str]] | None, which: int
            ) -> list[str]:
    """Colour per item: body_colors[b][which] or the default (FE_COLORS / PARTICLE_COLORS)."""
    default = FE_COLORS if which == 0 else PARTICLE_COLORS
    out = []
    for b in body.tolist():
        if body_colors is not None and b in body_colors:
            out.append(body_colors[b][which])
        else:
            out.append(default[min(int(b), len(default) - 1)])
    return out


def _gather_plot_data(fe, particles) -> dict[str, np.ndarray] | None:
    """Collective. Active cell triangles, bodies and particles of all ranks, on rank 0."""
    act = fe.active & ~fe.failed  # a failed cell is not drawn (ALGORITHM.md §6)
    local = {"tri": fe.x[fe.cells[act]].reshape(-1, 3, 2), "tri_body": fe.body[act],
             "px": np.zeros((0, 2)), "ph": np.zeros(0), "p_body": np.zeros(0, np.int64)}
    if particles is not None and len(particles):
        local["px"] = np.asarray(particles.x, dtype=np.float64).reshape(-1, 2)
        local["ph"] = np.asarray(particles.h, dtype=np.float64)
        local["p_body"] = np.asarray(particles.body, dtype=np.int64)
    return _gather_concat(fe.comm, local)


class _FigureState:
    """What :func:`plot_deformation` reads of an FESolid or a ParticleSet, copied."""

    def __init__(self, **fields):
        self.__dict__.update(fields)

    def __len__(self) -> int:
        return int(self.x.shape[0])


def snapshot(fe, particles=None):
    """The state the figures draw, copied now to be drawn later (e.g. a side-by-side panel
    of several runs at one time). Returns ``(fe_state, particles_state or None)``, which
    :func:`plot_deformation` and :func:`save_comparison_png` take in place of the live
    objects (every rank keeps its own part, as with the live objects)."""
    # The mesh is kept alive with the copy: its communicator is freed with it.
    fs = _FigureState(comm=fe.comm, x=fe.x.copy(), cells=fe.cells, active=fe.active.copy(),
                      failed=fe.failed.copy(), body=fe.body, axisymmetric=fe.axisymmetric,
                      mesh=fe.scene.msh)
    ps = None
    if particles is not None and len(particles):
        ps = _FigureState(x=np.array(particles.x, dtype=np.float64),
                          h=np.array(particles.h, dtype=np.float64),
                          body=np.array(particles.body, dtype=np.int64))
    return fs, ps


def plot_deformation(ax, fe, particles=None, body_colors: Mapping[int, tuple[str, str]] | None
                     = None, mirror: bool = True):
    """Collective. Draw the active FE cells and the particles at the current time.

    Active cells are filled triangles (:data:`FE_COLORS`, thin :data:`EDGE_COLOR` edges),
    particles are discs of diameter :data:`PARTICLE_DIAMETER` × h (:data:`PARTICLE_COLORS`);
    body 0 (projectile) light, bodies ≥ 1 (target) dark, as in the paper's Figs. 5–11.
    Coordinates in mm (:data:`LENGTH_SCALE`).

    Args:
        ax: a matplotlib Axes on rank 0 (ignored, may be None, on other ranks).
        fe: the FESolid. particles: the rank's ParticleSet or None.
        body_colors: body index -> (FE colour, particle colour), overriding the defaults.
        mirror: in axisymmetric mode also draw the mirror image about r = 0.

    Returns:
        ax on rank 0, None on the other ranks.
    """
    from matplotlib.collections import EllipseCollection, PolyCollection

    data = _gather_plot_data(fe, particles)
    if fe.comm.rank != 0:
        return None
    s = LENGTH_SCALE
    copies = [1.0, -1.0] if (fe.axisymmetric and mirror) else [1.0]
    points = [np.zeros((0, 2))]
    for flip in copies:
        sign = np.array([flip, 1.0])
        tri = data["tri"] * sign * s
        if len(tri):
            ax.add_collection(PolyCollection(
                tri, facecolors=_colors(data["tri_body"], body_colors, 0),
                edgecolors=EDGE_COLOR, linewidths=EDGE_WIDTH))
            points.append(tri.reshape(-1, 2))
        px = data["px"] * sign * s
        if len(px):
            d = PARTICLE_DIAMETER * data["ph"] * s
            ax.add_collection(EllipseCollection(
                d, d, np.zeros_like(d), units="xy", offsets=px, offset_transform=ax.transData,
                facecolors=_colors(data["p_body"], body_colors, 1), edgecolors="none"))
            points.append(px - 0.5 * d[:, None])
            points.append(px + 0.5 * d[:, None])
    pts = np.concatenate(points)
    if len(pts):
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = 0.05 * max(float((hi - lo).max()), 1e-9)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    names = ("r", "z") if fe.axisymmetric else ("x", "y")
    ax.set_xlabel(f"{names[0]} (mm)")
    ax.set_ylabel(f"{names[1]} (mm)")
    return ax


def _new_figure(n_panels: int):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.0 * n_panels, 5.0), dpi=150, layout="constrained")
    axes = fig.subplots(1, n_panels, squeeze=False)[0]
    return fig, list(axes)


def save_deformation_png(path: str | os.PathLike, fe, particles=None, title: str = "",
                         **kwargs) -> None:
    """Collective. A PNG of :func:`plot_deformation` (written by rank 0).

    Args:
        path: the PNG file. title: the axes title. kwargs: passed to plot_deformation.
    """
    save_comparison_png(path, [(title, fe, particles)], **kwargs)


def save_comparison_png(path: str | os.PathLike,
                        panels: Sequence[tuple[str, object, object]], **kwargs) -> None:
    """Collective. Side-by-side panels (e.g. fe / sph / coupled) with common axis limits.

    Args:
        path: the PNG file (written by rank 0).
        panels: (title, FESolid, ParticleSet or None) per panel; every rank passes the same
            panels in the same order.
        kwargs: passed to :func:`plot_deformation`.
    """
    if not panels:
        raise ValueError("save_comparison_png: 'panels' must name at least one panel")
    comm = panels[0][1].comm
    fig, axes = _new_figure(len(panels)) if comm.rank == 0 else (None, [None] * len(panels))
    for ax, (title, fe, particles) in zip(axes, panels):
        plot_deformation(ax, fe, particles, **kwargs)
        if ax is not None:
            ax.set_title(title)
    if comm.rank == 0:
        xlim = (min(a.get_xlim()[0] for a in axes), max(a.get_xlim()[1] for a in axes))
        ylim = (min(a.get_ylim()[0] for a in axes), max(a.get_ylim()[1] for a in axes))
        for a in axes:
            a.set_xlim(*xlim)
            a.set_ylim(*ylim)
        fig.savefig(path)


# --------------------------------------------------------------------------------------------
# Histories and progress
# --------------------------------------------------------------------------------------------


def write_history_csv(path: str | os.PathLike, history: Sequence[Mapping], comm=None) -> None:
    """Write history rows (e.g. ``Simulation.history``) as CSV, all at once (see
    :class:`HistoryCSV` for the file and its columns).

    Args:
        comm: if given, only its rank 0 writes (the history is the same on every rank);
            without it the caller must call this on rank 0 only.
    """
    with HistoryCSV(path, comm) as csv_file:
        csv_file.update(history)


class HistoryCSV:
    """A history CSV written while the run goes: :meth:`update` appends the rows not yet
    written and flushes them, so the file holds every row up to an interrupt.

    Columns are the union of the rows' keys in order of first appearance; a row without a
    key leaves the cell empty (a row with a new key rewrites the file with the new column).
    Floats are written with full precision (``repr``). Only rank 0 of ``comm`` writes (no
    ``comm``: the caller's rank writes).
    """

    def __init__(self, path: str | os.PathLike, comm=None):
        self.path = Path(path)
        self._active = comm is None or comm.rank == 0
        self._columns: dict[str, None] = {}
        self._rows: list[Mapping] = []
        self._file = None

    def __enter__(self) -> HistoryCSV:
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def update(self, history: Sequence[Mapping]) -> None:
        """Append the rows of ``history`` past those already written."""
        if not self._active:
            return
        new = list(history[len(self._rows):])
        columns = dict(self._columns)
        for row in new:
            columns.update(dict.fromkeys(row))
        if self._file is None or list(columns) != list(self._columns):
            self._columns = columns
            self._rows += new
            self._rewrite()
            return
        self._rows += new
        self._append(new)

    def _rewrite(self) -> None:
        if self._file is not None:
            self._file.close()
        self._file = open(self.path, "w", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=list(self._columns), restval="")
        self._writer.writeheader()
        self._append(self._rows)

    def _append(self, rows) -> None:
        for row in rows:
            self._writer.writerow({k: _csv_value(v) for k, v in row.items()})
        self._file.flush()

    def close(self) -> None:
        if self._active and self._file is None:
            self._rewrite()  # (a header-less empty file for a run without rows)
        if self._file is not None:
            self._file.close()
            self._file = None
            self._active = False


def _csv_value(v):
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, np.ndarray):
        return " ".join(repr(float(x)) for x in v.ravel())
    return v


class Progress:
    """A tqdm progress bar of simulated time on rank 0 (steps/s and ETA in the postfix).

    Ranks other than 0 never print. Usable as a context manager.

    Args:
        comm: the run's communicator.
        end_time: simulated time at which the run ends, s.
        enabled: True to show the bar, False to hide it, None (default) to show it only if
            rank 0's stderr is a terminal.
    """

    _SCALE = 1.0e6  # µs per s, the bar's unit

    def __init__(self, comm, end_time: float, enabled: bool | None = None):
        if not (end_time > 0 and math.isfinite(end_time)):
            raise ValueError(f"Progress: end_time must be > 0 s, got {end_time!r}")
        self._bar = None
        if comm.rank != 0:
            return
        if enabled is None:
            enabled = sys.stderr.isatty()
        if not enabled:
            return
        from tqdm import tqdm

        self._bar = tqdm(total=end_time * self._SCALE, unit="µs", file=sys.stderr,
                         dynamic_ncols=True,
                         bar_format="{l_bar}{bar}| t = {n:.3f}/{total:.3f} µs "
                                    "[{elapsed}<{remaining}{postfix}]")
        self._t0 = time.perf_counter()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def update(self, sim) -> None:
        """Show the simulated time ``sim.t`` (s) and step count ``sim.n`` of a Simulation."""
        bar = self._bar
        if bar is None:
            return
        elapsed = max(time.perf_counter() - self._t0, 1e-12)
        bar.set_postfix_str(f"step {sim.n}, {sim.n / elapsed:.3g} steps/s", refresh=False)
        bar.update(min(sim.t * self._SCALE, bar.total) - bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
