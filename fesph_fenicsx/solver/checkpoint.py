"""Checkpoint and restart: the whole state of a Simulation in one file, continued bit for bit.

A checkpoint is one file written by rank 0: the scene as its input mesh (node coordinates
and cells in the order given to DOLFINx, the tags by input index, bodies, boundaries, mode,
walls), the settings, and every rank's Simulation pickled. DOLFINx objects (the mesh and
what lives on it: function spaces, functions, forms) and the communicator do not pickle;
they are saved as their path in the Simulation's object graph (arrays that are views into
them, as the mesh geometry, also with their values). :func:`restart` builds the mesh again
from the same input on the same number of ranks — DOLFINx then gives every rank the same
cells and nodes in the same order, which it checks — makes a new Simulation on it, and
unpickles the saved one with the new Simulation's DOLFINx objects in those paths. Nothing is
recomputed, so a restarted run takes the same steps with the same bits as the run it
continues.
"""

from __future__ import annotations

import io
import os
import pickle
import types
from pathlib import Path

import numpy as np

from .. import _dolfinx

#: Packages whose objects are rebuilt at restart, not pickled.
_FOREIGN = ("dolfinx", "ufl", "basix", "ffcx", "petsc4py", "mpi4py")
FORMAT = 1  # the file's layout version


def _is_foreign(obj) -> bool:
    from ..scene import Scene

    module = type(obj).__module__
    return (isinstance(obj, Scene) or module.startswith(_FOREIGN)
            or module == _dolfinx.__name__)


def _foreign(root) -> list[tuple[str, object]]:
    """(path, object) of every DOLFINx object, wrapper of one (:mod:`.._dolfinx`) and array
    viewing memory that is not NumPy's or Numba's, reachable from ``root`` through
    attributes, dicts, lists, tuples and bound methods, each once, in a fixed order. The
    Scene is one such object (rebuilt whole)."""
    found, seen = [], set()
    stack = [(root, "")]
    while stack:
        obj, path = stack.pop()
        if id(obj) in seen or isinstance(obj, (int, float, str, bytes, bool, type(None),
                                               np.generic, types.FunctionType, type)):
            continue
        seen.add(id(obj))
        if _is_foreign(obj):
            found.append((path, obj))
        elif isinstance(obj, np.ndarray):
            base = obj
            while isinstance(base, np.ndarray) and base.base is not None:
                base = base.base
            # A view of memory owned elsewhere: DOLFINx's (a PyCapsule in 0.5, a memoryview
            # in 0.9), not Numba's (the arrays its kernels return).
            if not isinstance(base, np.ndarray) and not type(base).__module__.startswith(
                    ("numba", "_nrt_python")):
                found.append((path, obj))
        elif isinstance(obj, dict):
            stack += [(v, f"{path}[{k!r}]") for k, v in reversed(list(obj.items()))]
        elif isinstance(obj, (list, tuple)):
            stack += [(v, f"{path}[{k}]") for k, v in reversed(list(enumerate(obj)))]
        elif isinstance(obj, types.MethodType):
            stack.append((obj.__self__, f"{path}.__self__"))
        elif hasattr(obj, "__dict__"):
            stack += [(v, f"{path}.{k}") for k, v in reversed(list(vars(obj).items()))]
    return found


class _Pickler(pickle.Pickler):
    def __init__(self, file, root):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self._paths = {id(obj): path for path, obj in _foreign(root)}

    def persistent_id(self, obj):
        path = self._paths.get(id(obj))
        if path is None:
            return None
        if isinstance(obj, np.ndarray):
            return ("array", path, np.array(obj, copy=True))
        return ("object", path)


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, root):
        super().__init__(file)
        self._objects = dict(_foreign(root))

    def persistent_load(self, pid):
        kind, path, *value = pid
        obj = self._objects.get(path)
        if obj is None:
            raise ValueError(f"restart: the new run has no {path!r} (the checkpoint is of "
                             "another version of the package)")
        if kind == "array":
            obj[...] = value[0]
        return obj


# -- the scene as its input mesh ----------------------------------------------------------------
def _scene_data(scene) -> dict | None:
    """Collective. The scene's input mesh, tags and fields, on rank 0 (None elsewhere)."""
    msh, comm = scene.msh, scene.comm
    geo = np.asarray(_dolfinx.geometry_dofs(msh), dtype=np.int64)
    node_in = _dolfinx.input_node_index(msh)
    cell_in = _dolfinx.input_cell_index(msh, geo.shape[0])
    tagged = np.full(geo.shape[0], -1, dtype=np.int64)
    tagged[scene.cell_tags.indices] = scene.cell_tags.values
    fnodes = _facet_input_nodes(msh, geo, node_in)[scene.facet_tags.indices]
    local = (node_in, scene.x0[:, :msh.geometry.dim], cell_in, node_in[geo], tagged, fnodes,
             np.asarray(scene.facet_tags.values))
    parts = comm.gather(local, root=0)
    ghosted = comm.allreduce(msh.topology.index_map(msh.topology.dim).num_ghosts) > 0
    if comm.rank != 0:
        return None
    n_nodes = 1 + max(int(p[0].max(initial=-1)) for p in parts)
    n_cells = 1 + max(int(p[2].max(initial=-1)) for p in parts)
    x = np.zeros((n_nodes, msh.geometry.dim))
    cells = np.zeros((n_cells, geo.shape[1]), dtype=np.int64)
    cell_tag = np.full(n_cells, -1, dtype=np.int64)
    facets = {}
    for node_i, x0, cell_i, cell_nodes, tags, fn, fv in parts:
        x[node_i] = x0
        cells[cell_i] = cell_nodes
        cell_tag[cell_i[tags >= 0]] = tags[tags >= 0]
        facets.update(zip(map(tuple, np.sort(fn, axis=1).tolist()), fv.tolist()))
    return {"x": x, "cells": cells, "cell_tag": cell_tag, "facets": facets,
            "ghosted": ghosted, "ranks": comm.size,
            "fields": {k: getattr(scene, k) for k in ("bodies", "body_names", "boundaries",
                                                      "mode", "walls")}}


def _facet_input_nodes(msh, geo, node_in) -> np.ndarray:
    """The input node indices of every local facet's two vertices."""
    vertex_node = np.empty(msh.topology.index_map(0).size_local
                           + msh.topology.index_map(0).num_ghosts, dtype=np.int64)
    vertex_node[_dolfinx.cell_vertices(msh)[:geo.shape[0]].ravel()] = geo[:, :3].ravel()
    return node_in[vertex_node[_dolfinx.facet_vertices(msh)]]


def _rebuild_scene(comm, data: dict):
    """Collective. The scene again, from ``_scene_data`` (given on rank 0)."""
    from ..scene import Scene

    head = comm.bcast({k: data[k] for k in ("ghosted", "ranks", "fields", "facets")}
                      if comm.rank == 0 else None, root=0)
    if head["ranks"] != comm.size:
        raise ValueError(f"restart: the checkpoint was written on {head['ranks']} rank(s); "
                         f"restart it on as many (this run has {comm.size})")
    x = data["x"] if comm.rank == 0 else np.zeros((0, 2))
    cells = data["cells"] if comm.rank == 0 else np.zeros((0, 3), dtype=np.int64)
    msh = _dolfinx.create_p1_mesh(comm, cells, x, ghosted=head["ghosted"])
    geo = np.asarray(_dolfinx.geometry_dofs(msh), dtype=np.int64)
    cell_in = _dolfinx.input_cell_index(msh, geo.shape[0])
    cell_tag = comm.bcast(data["cell_tag"] if comm.rank == 0 else None, root=0)[cell_in]
    keep = np.flatnonzero(cell_tag >= 0)
    ct = _dolfinx.meshtags(msh, msh.topology.dim, keep, cell_tag[keep])
    node_in = _dolfinx.input_node_index(msh)
    pairs = np.sort(_facet_input_nodes(msh, geo, node_in), axis=1)
    value = np.array([head["facets"].get(tuple(p), -1) for p in pairs.tolist()],
                     dtype=np.int64)
    keep = np.flatnonzero(value >= 0)
    ft = _dolfinx.meshtags(msh, msh.topology.dim - 1, keep, value[keep])
    f = head["fields"]
    return Scene(msh, ct, ft, f["bodies"], f["body_names"], f["boundaries"], f["mode"],
                 f["walls"])


# -- checkpoint and restart -----------------------------------------------------------------------
def write(sim, path: str | os.PathLike) -> Path:
    """Collective. Write ``sim``'s whole state to the file ``path`` (rank 0 writes it, via a
    temporary file renamed at the end: an interrupted write leaves the last checkpoint)."""
    path = Path(path)
    comm = sim.comm
    scene = _scene_data(sim.model.scene)
    buffer = io.BytesIO()
    _Pickler(buffer, sim).dump(sim)
    blobs = comm.gather(buffer.getvalue(), root=0)
    if comm.rank == 0:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            pickle.dump({"format": FORMAT, "scene": scene, "settings": sim.settings,
                         "ranks": blobs}, f,
                        protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
    comm.barrier()
    return path


def read(path: str | os.PathLike, comm, history_measures=None):
    """Collective. The Simulation saved in ``path`` by :func:`write`, on ``comm``, with
    ``history_measures`` (functions are not saved: pass the run's own again)."""
    from .simulation import Simulation

    path = Path(path)
    data, problem = None, None
    if comm.rank == 0:
        try:
            with open(path, "rb") as f:
                data = pickle.load(f)
            if not isinstance(data, dict) or data.get("format") != FORMAT:
                problem = "not a checkpoint of this version of fesph_fenicsx"
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError) as err:
            problem = f"cannot read it: {err}"
    problem = comm.bcast(problem, root=0)
    if problem:
        raise ValueError(f"restart: checkpoint {str(path)!r}: {problem}")
    scene = _rebuild_scene(comm, data["scene"] if comm.rank == 0 else None)
    settings = comm.bcast(data["settings"] if comm.rank == 0 else None, root=0)
    blob = comm.scatter(data["ranks"] if comm.rank == 0 else None, root=0)
    fresh = Simulation(scene, settings, history_measures=history_measures)
    sim = _Unpickler(io.BytesIO(blob), fresh).load()
    sim.history_measures = history_measures
    same = (np.array_equal(sim.fe.input_cell, fresh.fe.input_cell)
            and np.array_equal(sim.fe.input_node, fresh.fe.input_node))
    if not comm.allreduce(int(not same)) == 0:
        raise ValueError(f"restart: checkpoint {str(path)!r}: DOLFINx distributed the mesh "
                         "differently from the run that wrote it (cells or nodes in another "
                         "order); restart with the same DOLFINx and partitioner")
    return sim

