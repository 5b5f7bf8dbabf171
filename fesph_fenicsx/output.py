"""Output: ParaView time series, deformation figures, history tables and a progress bar.

What ParaView gets from :class:`ParaViewWriter` in ``out_dir``:

- ``fe.xdmf`` + ``frames/fe_NNNNNN.h5``: the FE mesh as it moves. Per frame, DOLFINx's
  ``XDMFFile`` writes the heavy data of the mesh (it moves) and the fields into a file of
  its own, and rank 0 appends the frame's grid to ``fe.xdmf``: one ``Temporal`` collection
  named ``fe`` of ``Uniform`` grids, each with its own geometry and every field of
  :data:`FE_FIELDS` — node velocity and displacement (P1), the others per cell. Threshold on
  ``active`` (1 = in the FE system and not failed) to hide eroded or converted cells.
- ``particles.xdmf`` + ``particles.h5`` (only if there are particles): the SPH particles of all
  ranks, gathered to rank 0 and written with h5py as a ``Temporal`` collection of ``Polyvertex``
  grids with the fields of :data:`PARTICLE_FIELDS`. A time at which there are no particles
  anywhere gets no grid.

Both XDMF files grow by appending (the cost of a frame does not grow with the frames
before it) and are whole after every frame, so a run that stops anywhere leaves a series
that reads back: in ParaView, or in Python with :func:`read_series`.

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

import dolfinx.fem
import numpy as np
import numpy.typing as npt

from . import _dolfinx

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
_FRAMES = "frames"  # the folder of the FE frames' heavy data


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
    """The :data:`PARTICLE_FIELDS` and the positions ("geometry") of a ParticleSet (copies).

    Args:
        particles: the ParticleSet. rank: the MPI rank holding it (the "rank" field).
    """
    n = len(particles)
    return {
        "geometry": np.array(particles.x, dtype=np.float64).reshape(n, 2),
        "velocity": np.array(particles.v, dtype=np.float64).reshape(n, 2),
        "pressure": np.array(particles.p, dtype=np.float64),
        "von_mises": von_mises(np.asarray(particles.sdev).reshape(n, 3, 3)),
        "plastic_strain": np.array(particles.eps_p, dtype=np.float64),
        "density": np.array(particles.rho, dtype=np.float64),
        "body": np.array(particles.body, dtype=np.int32),
        "active": np.ones(n, dtype=np.int32),
        "h": np.array(particles.h, dtype=np.float64),
        "id": np.array(particles.id, dtype=np.int64),
        "rank": np.full(n, rank, dtype=np.int32),
    }


def _gather_concat(comm, local: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """Collective. Concatenate every rank's arrays (in rank order) on rank 0; None elsewhere."""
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


def _data_item(parent: ET.Element, h5_name: str, dataset: str,
               layout: tuple[tuple[int, ...], np.dtype]) -> None:
    """An HDF DataItem of a dataset with the given (shape, dtype)."""
    shape, dtype = layout
    kind = "Int" if np.issubdtype(dtype, np.integer) else "Float"
    ET.SubElement(parent, "DataItem", Dimensions=" ".join(str(d) for d in shape),
                  NumberType=kind, Precision=str(np.dtype(dtype).itemsize),
                  Format="HDF").text = f"{h5_name}:{dataset}"


class _Series:
    """An XDMF temporal collection that grows by appending: rank 0 writes each grid before
    the closing tags, so a write costs the same at frame 1 000 as at frame 1 and the file
    is a whole XDMF after every frame."""

    _TAIL = b"</Grid>\n</Domain>\n</Xdmf>\n"

    def __init__(self, path: Path, name: str):
        self.path = path
        head = ('<?xml version="1.0" encoding="utf-8"?>\n<Xdmf Version="3.0">\n<Domain>\n'
                f'<Grid Name="{name}" GridType="Collection" CollectionType="Temporal">\n')
        path.write_bytes(head.encode() + self._TAIL)

    def append(self, grid: ET.Element) -> None:
        ET.indent(grid, space="  ")
        with open(self.path, "r+b") as f:
            f.seek(-len(self._TAIL), os.SEEK_END)
            f.write(ET.tostring(grid) + b"\n" + self._TAIL)
            f.truncate()


class ParaViewWriter:
    """XDMF/HDF5 time series of the FE mesh and the particles for ParaView (and Python:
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
        msh = fe.msh
        V0 = _dolfinx.dg0_space(msh)
        self._dof0 = _dolfinx.cell_dofs(V0)[: fe.n_cells, 0]
        self._functions = {}
        for name in FE_FIELDS:
            f = dolfinx.fem.Function(fe.V if name in NODE_FIELDS else V0)
            f.name = name
            self._functions[name] = f
        self._x0 = np.asarray(fe.scene.x0)[fe.geo_of_node, :2]
        self.fe_path = self.out_dir / f"{_FE_NAME}.xdmf"
        self.particles_path = self.out_dir / f"{_PARTICLE_NAME}.xdmf"
        self.frames_dir = self.out_dir / _FRAMES
        self._fe_series = self._particle_series = None
        if comm.rank == 0:
            self.frames_dir.mkdir(exist_ok=True)
            self._fe_series = _Series(self.fe_path, _FE_NAME)
            self.particles_path.unlink(missing_ok=True)
            self.particles_path.with_suffix(".h5").unlink(missing_ok=True)
        comm.barrier()
        self.times: list[float] = []
        self.particle_steps: list[tuple[float, int]] = []  # (time s, number of particles)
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
        self._write_fe(t)
        self._write_particles(t)
        self.times.append(float(t))

    def _write_fe(self, t: float) -> None:
        """One DOLFINx XDMF file set per frame in frames/ (its heavy data; DOLFINx rewrites
        a file's whole XML at each write, so one file per frame keeps that small), and its
        grid appended to fe.xdmf."""
        fe = self.fe
        fe.set_geometry()  # the mesh geometry must be the current node positions
        values = {**cell_fields(fe), "velocity": fe.v, "displacement": fe.x - self._x0}
        for name, f in self._functions.items():
            if name in NODE_FIELDS:
                f.x.array.reshape(-1, 2)[:] = values[name]
            else:
                f.x.array[self._dof0] = values[name]
                _dolfinx.scatter_forward(f.x)  # owned cell values -> ghost cells
        stem = f"{_FE_NAME}_{len(self.times):06d}"
        path = self.frames_dir / f"{stem}.xdmf"
        with _dolfinx.xdmf_file(self.comm, str(path), "w") as xdmf:
            xdmf.write_mesh(fe.msh)
            for f in self._functions.values():
                xdmf.write_function(f, t)
        if self.comm.rank == 0:
            self._fe_series.append(self._frame_grid(path, t))
            path.unlink()  # (its grid is in fe.xdmf now; the .h5 stays)

    def _frame_grid(self, path: Path, t: float) -> ET.Element:
        """Rank 0: one Uniform grid of the frame (geometry, topology, every field) from the
        XML DOLFINx wrote, its heavy data named from out_dir."""
        grids = ET.parse(path).getroot().find("Domain").findall("Grid")
        mesh = next(g for g in grids if g.get("GridType") == "Uniform")
        series = {g.get("Name"): g.find("Grid") for g in grids
                  if g.get("CollectionType") == "Temporal"}
        grid = ET.Element("Grid", Name=_FE_NAME, GridType="Uniform")
        ET.SubElement(grid, "Time", Value=repr(float(t)))
        grid.append(mesh.find("Topology"))
        grid.append(mesh.find("Geometry"))
        for name in FE_FIELDS:
            grid.append(series[name].find("Attribute"))
        for item in grid.iter("DataItem"):
            if item.get("Format") == "HDF":
                item.text = f"{_FRAMES}/{item.text.strip()}"
        return grid

    def _write_particles(self, t: float) -> None:
        # Every rank takes part in the gather if any rank has a particle set.
        if not self.comm.allreduce(int(self.particles is not None)):
            return
        local = (_empty_particle_fields() if self.particles is None
                 else particle_fields(self.particles, self.comm.rank))
        data = _gather_concat(self.comm, local)
        if self.comm.rank != 0 or not len(data["id"]):
            return
        import h5py

        h5_path = self.particles_path.with_suffix(".h5")
        k = len(self.particle_steps)
        n = len(data["id"])
        arrays = {"geometry": data["geometry"],
                  "connectivity": np.arange(n, dtype=np.int64).reshape(n, 1)}
        for name in PARTICLE_FIELDS:
            value = data[name]
            if name == "velocity":  # ParaView vectors have 3 components
                value = np.column_stack([value, np.zeros(n)])
            arrays[name] = value
        group = f"step_{k:06d}"
        with h5py.File(h5_path, "w" if k == 0 else "a") as h5:
            g = h5.create_group(group)
            g.attrs["time"] = float(t)
            for name, value in arrays.items():
                g.create_dataset(name, data=value)
        if self._particle_series is None:
            self._particle_series = _Series(self.particles_path, _PARTICLE_NAME)
        self._particle_series.append(self._particle_grid(t, n, group, arrays, h5_path.name))
        self.particle_steps.append((float(t), n))

    @staticmethod
    def _particle_grid(t: float, n: int, group: str, arrays, h5_name: str) -> ET.Element:
        grid = ET.Element("Grid", Name=_PARTICLE_NAME, GridType="Uniform")
        ET.SubElement(grid, "Time", Value=repr(float(t)))
        topo = ET.SubElement(grid, "Topology", TopologyType="Polyvertex",
                             NumberOfElements=str(n), NodesPerElement="1")
        layout = {k: (v.shape, v.dtype) for k, v in arrays.items()}
        _data_item(topo, h5_name, f"/{group}/connectivity", layout["connectivity"])
        geo = ET.SubElement(grid, "Geometry", GeometryType="XY")
        _data_item(geo, h5_name, f"/{group}/geometry", layout["geometry"])
        for name in PARTICLE_FIELDS:
            kind = "Vector" if name == "velocity" else "Scalar"
            att = ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind,
                                Center="Node")
            _data_item(att, h5_name, f"/{group}/{name}", layout[name])
        return grid

    def close(self) -> None:
        """Collective. Close the writer (idempotent; every frame is complete on disk as soon
        as :meth:`write` returns)."""
        self._closed = True


def read_series(path: str | os.PathLike) -> list[dict]:
    """The frames of a series that :class:`ParaViewWriter` wrote (``fe.xdmf`` or
    ``particles.xdmf``), in time order: each a dict with ``time`` (s), ``points`` (n, 2)
    m, ``cells`` ((m, 3) node indices of the triangles; None for particles) and ``fields``
    (name -> array: per cell or per point, vectors with 3 components as ParaView has them).
    (meshio's TimeSeriesReader reads every frame on the first frame's points; this reads
    each frame's own.) Any rank may call it; it reads with h5py."""
    import h5py

    path = Path(path)
    files: dict[str, h5py.File] = {}

    def read(item: ET.Element) -> np.ndarray:
        name, dataset = item.text.strip().split(":")
        if name not in files:
            files[name] = h5py.File(path.parent / name, "r")
        return files[name][dataset][()]

    frames = []
    try:
        for grid in ET.parse(path).getroot().find("Domain").find("Grid").findall("Grid"):
            topo = grid.find("Topology")
            points = read(grid.find("Geometry/DataItem"))[:, :2]
            cells = (None if topo.get("TopologyType") == "Polyvertex"
                     else read(topo.find("DataItem")))
            fields = {a.get("Name"): read(a.find("DataItem")) for a in grid.findall("Attribute")}
            frames.append({"time": float(grid.find("Time").get("Value")), "points": points,
                           "cells": cells,
                           "fields": {k: v.reshape(len(v), -1)[:, 0] if v.ndim == 2
                                      and v.shape[1] == 1 else v for k, v in fields.items()}})
    finally:
        for f in files.values():
            f.close()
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
