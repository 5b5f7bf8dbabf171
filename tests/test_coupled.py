"""The coupled FE–SPH method: conversion (ALGORITHM.md §4), the interface (§5) and the Taylor
impact of §7 with cells converting into particles."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from mpi4py import MPI

from fesph_fenicsx.cases import TAYLOR_L0, taylor_scene
from fesph_fenicsx.conversion import (
    _cell_particle_data_numpy,
    allgather_particle_data,
    cell_particle_data,
    conversion_candidates,
    sliding_surface_cells,
)
from fesph_fenicsx.fe import FESolid
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.measures import gather_boundary_edges, taylor_measures
from fesph_fenicsx.scene import RigidWall
from fesph_fenicsx.solver import InstabilityError, Settings, Simulation
from fesph_fenicsx.sph import (
    NeighbourSearch,
    _pair_sums_numpy,
    apply_correction,
    compute_rates,
    correction_inverse,
    planar_volume,
)

EPS = np.finfo(np.float64).eps
EXTENT = (4e-3, 6e-3)  # m, the rectangle [0, Lx] x [0, Ly] of the small scenes
N_QUADS = (8, 12)  # quads across and along it (each split into two triangles): 0.5 mm cells
DX, DY = EXTENT[0] / N_QUADS[0], EXTENT[1] / N_QUADS[1]
FLOOR = RigidWall((0.0, 0.0), (0.0, 1.0))  # the rigid wall y = 0 under the rectangle
PAST_CONVERSION = 0.6  # plastic strain set on cells that should convert, > 0.5 (§4)


def global_sum(comm, value):
    return comm.allreduce(value, op=MPI.SUM)


def cells_in_box(fe, lo, hi) -> np.ndarray:
    """Local cells whose centroid lies in the box [lo, hi] (m): a rank-independent choice."""
    c = fe.centroid()
    return np.all((c >= np.asarray(lo)) & (c <= np.asarray(hi)), axis=1)


def smooth_velocity(x: np.ndarray) -> np.ndarray:
    """A smooth, non-affine velocity field (m/s) of O(100 m/s), a function of the position
    only (so owners and ghost copies of a node on different ranks agree)."""
    X, Y = x[:, 0] / EXTENT[0], x[:, 1] / EXTENT[1]
    return np.stack([30.0 * np.sin(5.0 * Y + 0.3) + 20.0 * np.cos(4.0 * X),
                     -100.0 + 40.0 * np.cos(3.0 * X * Y + 7.0 * Y)], axis=1)


# -- 1. conversion conserves mass, momentum and energy ---------------------------------------
@pytest.mark.parametrize("mode", ["plane_strain", "axisymmetric"])
def test_conversion_conserves_mass_momentum_energy(make_scene, mode):
    """A band of cells across the body and a strip along its x = 0 side (the axis in
    axisymmetric mode) convert on a moving body: FE mass and momentum lost equal the
    particles' (§4: each node loses its share with its own velocity, the particle moves with
    the share-weighted mean), and the kinetic energy lost by averaging reappears as the
    particles' internal energy, so kinetic + internal + booked energy is unchanged."""
    sim = Simulation(make_scene(mode, n=N_QUADS, extent=EXTENT, velocity=(0.0, -100.0)),
                     Settings(method="coupled", convert_anywhere=True))
    fe, comm = sim.fe, sim.comm
    v = smooth_velocity(fe.x)
    v[fe.fixed] = 0.0
    fe.v = v
    fe.state.e[:] = 1e3 * (1.0 + np.arange(fe.n_cells) % 3)  # J/kg, so IE is not all zero
    pick = (cells_in_box(fe, (0.0, 2.0 * DY), (EXTENT[0], 4.0 * DY))
            | cells_in_box(fe, (0.0, 0.0), (DX, EXTENT[1])))
    fe.state.eps_p[pick] = PAST_CONVERSION
    n_pick = global_sum(comm, int(pick.sum()))
    o = fe.owned_nodes()

    def fe_totals():
        mass = global_sum(comm, float(fe.mass[o].sum()))
        mom = global_sum(comm, fe.momentum())
        mom_scale = global_sum(comm, float((fe.mass[o] * np.abs(fe.v[o]).max(axis=1)).sum()))
        return mass, mom, mom_scale

    mass0, mom0, mom_scale = fe_totals()
    ke0, ie0, total0 = sim.kinetic_energy(), sim.internal_energy(), sim.total_energy()
    sim._convert()
    mass1, mom1, _ = fe_totals()
    P = sim.particles

    assert P.n == n_pick > 0
    assert sim.conversions == 1
    assert global_sum(comm, int((fe.active & pick).sum())) == 0
    assert sim._converted[pick].all()
    # Mass: the same O(10²) positive node shares summed in two orders; each order is exact to
    # a few ulp of the total, so 16 eps of the body's mass is a round-off bound (seen: < 1).
    assert abs((mass0 - mass1) - P.m.sum()) <= 16 * EPS * mass0
    # Momentum: sums of O(10²) signed products m v; bounded by a few ulp of Σ m|v|
    # (16 eps of it; seen: < 1 eps), not of the net momentum (which may nearly cancel).
    p_particles = (P.m[:, None] * P.v).sum(axis=0)
    assert np.all(np.abs((mom0 - mom1) - p_particles) <= 16 * EPS * mom_scale)
    assert np.all(np.abs(sim.momentum() - mom0) <= 16 * EPS * mom_scale)
    # Energy: the averaging loss Σ ½m_a|v_a|² − ½m|v̄|² is a difference of O(10²) terms of
    # the size of the kinetic energy; 64 eps of KE + IE bounds the round-off (seen: < 1 eps).
    ke1, ie1 = sim.kinetic_energy(), sim.internal_energy()
    assert ke0 - ke1 > 1e-3 * ke0  # the averaging loss is real, not round-off ...
    assert abs((ke0 - ke1) - (ie1 - ie0)) <= 64 * EPS * (ke0 + ie0)  # ... and booked as IE
    assert abs(sim.total_energy() - total0) <= 64 * EPS * total0


@pytest.mark.parametrize("mode", ["plane_strain", "axisymmetric"])
def test_cell_particle_kernel_matches_numpy(make_scene, mode):
    """cell_particle_data (one compiled pass) gives bit for bit, dtype for dtype, what its
    NumPy reference gives, for no cell, one, two, a shuffled third and all cells of a moved
    mesh with random velocities and state; cells out of range still raise IndexError."""
    fe = FESolid(make_scene(mode, n=N_QUADS, extent=EXTENT), [TAYLOR_STEEL])
    rng = np.random.default_rng(41 + fe.comm.rank)
    fe.x = fe.x * (1.0 + 0.03 * rng.uniform(size=fe.x.shape))
    fe.v = rng.normal(0.0, 100.0, fe.x.shape)
    fe.node_share = fe.node_share * rng.uniform(0.5, 2.0, fe.node_share.shape)
    st = fe.state
    st.rho[:] = fe.par.rho0 * rng.uniform(0.9, 1.2, fe.n_cells)
    st.sdev[:] = rng.normal(0.0, 1e8, st.sdev.shape)
    st.p[:] = rng.normal(0.0, 1e9, fe.n_cells)
    st.e[:] = rng.uniform(0.0, 1e5, fe.n_cells)
    st.eps_p[:] = rng.uniform(0.0, 1.0, fe.n_cells)
    picks = [np.zeros(0, dtype=np.int64), np.array([fe.n_cells - 1]), np.array([3, 1]),
             rng.permutation(fe.n_cells)[: fe.n_cells // 3], np.arange(fe.n_cells)]
    for cells in picks:
        got = cell_particle_data(fe, cells)
        ref = _cell_particle_data_numpy(fe, cells)
        assert got.keys() == ref.keys()
        for key, val in ref.items():
            assert got[key].dtype == val.dtype and np.array_equal(got[key], val), key
    assert not np.array_equal(cell_particle_data(fe, picks[-1])["e"], st.e)  # lost > 0
    with pytest.raises(IndexError):
        cell_particle_data(fe, np.array([fe.n_cells]))


def test_conversion_candidates_match_numpy():
    """The compiled candidate search is np.flatnonzero(active & (ε̄ᵖ ≥ strain)), NaN strain
    excluded, ties included."""
    rng = np.random.default_rng(43)
    active = rng.uniform(size=500) < 0.7
    eps_p = rng.uniform(0.0, 1.0, 500)
    strain = np.where(rng.uniform(size=500) < 0.5, 0.5, np.inf)
    eps_p[::17] = np.nan
    eps_p[5::23] = 0.5
    got = conversion_candidates(active, eps_p, strain)
    with np.errstate(invalid="ignore"):
        ref = np.flatnonzero(active & (eps_p >= strain))
    assert got.dtype == np.int64 and np.array_equal(got, ref) and ref.size > 10
    assert conversion_candidates(active[:0], eps_p[:0], strain[:0]).size == 0


def test_allgather_particle_data_orders_by_source_on_one_rank():
    """One rank: data already in source order come back as they are (the same arrays),
    other orders sorted by source, stably."""
    comm = MPI.COMM_SELF
    data = {"m": np.array([1.0, 2.0, 3.0]), "source": np.array([4, 9, 11]), "mat": 0}
    assert allgather_particle_data(comm, data) is data
    data = {"m": np.array([1.0, 2.0, 3.0, 4.0]), "source": np.array([9, 4, 11, 4]),
            "mat": 0}
    out = allgather_particle_data(comm, data)
    assert np.array_equal(out["source"], [4, 4, 9, 11])
    assert np.array_equal(out["m"], [2.0, 4.0, 1.0, 3.0]) and out["mat"] == 0


# -- 2. the sliding-surface condition ---------------------------------------------------------
@pytest.mark.parametrize("mode", ["plane_strain", "axisymmetric"])
def test_conversion_only_on_sliding_surface(make_scene, mode):
    """With the surface condition (§4), a cell past the conversion strain in the interior
    stays FE; a cell with an edge on the wall converts; then its neighbours are on the
    sliding surface (shared nodes with a converted cell), and the one across the quad's
    diagonal, which had a single node on the wall, converts in turn: the surface moved in."""
    scene = dataclasses.replace(make_scene(mode, n=N_QUADS, extent=EXTENT), walls=(FLOOR,))
    sim = Simulation(scene, Settings(method="coupled", convert_anywhere=False))
    fe, comm = sim.fe, sim.comm
    xq = 0.5 * EXTENT[0] + 0.5 * DX  # centre of a quad column in the middle of the body
    wall_cell = cells_in_box(fe, (xq - 0.5 * DX, 0.0), (xq + 0.5 * DX, 0.5 * DY))
    across = cells_in_box(fe, (xq - 0.5 * DX, 0.5 * DY), (xq + 0.5 * DX, DY))
    interior = cells_in_box(fe, (xq - 0.5 * DX, 5.0 * DY), (xq + 0.5 * DX, 6.0 * DY))
    assert [global_sum(comm, int(m.sum())) for m in (wall_cell, across, interior)] == [1, 1, 2]
    for mask in (wall_cell, across, interior):
        fe.state.eps_p[mask] = PAST_CONVERSION

    def on_surface():
        return sliding_surface_cells(fe, sim._surface_nodes())

    surf = on_surface()
    assert global_sum(comm, int((surf & wall_cell).sum())) == 1
    assert global_sum(comm, int((surf & (across | interior)).sum())) == 0

    sim._convert()
    assert sim.particles.n == 1
    assert global_sum(comm, int((fe.active & wall_cell).sum())) == 0
    assert global_sum(comm, int((fe.active & (across | interior)).sum())) == 3
    # Every active cell sharing an edge (two nodes, matched by global id) with the converted
    # cell is now on the sliding surface.
    gids = np.concatenate(comm.allgather(fe.global_node[fe.cells[wall_cell]].ravel()))
    edge_neighbour = fe.active & (np.isin(fe.global_node[fe.cells], gids).sum(axis=1) >= 2)
    surf = on_surface()
    assert global_sum(comm, int(edge_neighbour.sum())) >= 2
    assert global_sum(comm, int((edge_neighbour & ~surf).sum())) == 0
    assert global_sum(comm, int((surf & across).sum())) == 1

    sim._convert()
    assert sim.particles.n == 2
    assert global_sum(comm, int((fe.active & across).sum())) == 0
    assert global_sum(comm, int((fe.active & interior).sum())) == 2


# -- 3. ghosts complete the particles' kernel sums (§5.1) -----------------------------------
def correction_sums(P, mode, opt, ghosts):
    """Collective-free. The correction matrix Aᵢ = Σⱼ Vⱼ (xⱼ − xᵢ) ⊗ ∇ᵢWᵢⱼ and the velocity
    sums Gᵢ = Σⱼ Vⱼ (vⱼ − vᵢ) ⊗ ∇ᵢWᵢⱼ over real particles + ghosts, (n, 2, 2) each.

    :class:`~fesph_fenicsx.sph.Rates` does not expose A, so this takes the pipeline of
    :func:`compute_rates` (neighbour search, planar volumes, the NumPy pair sums)."""
    search = NeighbourSearch(support=opt.support, skin=opt.skin)
    xg = np.zeros((0, 2)) if ghosts is None else np.asarray(ghosts.x)
    hg = np.zeros(0) if ghosts is None else np.asarray(ghosts.h)
    vg = np.zeros((0, 2)) if ghosts is None else np.asarray(ghosts.v)
    search.update(P.x, P.h, mode, xg, hg)
    V = planar_volume(P.m, P.rho, P.x, mode, opt.r_min_factor * P.h)
    Vg = (np.zeros(0) if ghosts is None else
          planar_volume(np.asarray(ghosts.m), np.asarray(ghosts.rho), xg, mode,
                        opt.r_min_factor * hg))
    xe = search.extended(P.x, xg, "position")
    he = search.extended(P.h, hg, "scalar")
    Ve = search.extended(V, Vg, "scalar")
    ve = search.extended(P.v, vg, "vector")
    i, j, dx, hij = search.active_pairs(xe, he)
    ne = xe.shape[0]
    S = _pair_sums_numpy(i, j, P.n, dx, hij, opt.support, Ve, Ve, np.ones(ne), ve,
                         np.zeros((ne, 3)), np.zeros(ne), 0.0, 0.0, opt.eps_visc, False)
    return S.A, S.Gv


@pytest.mark.parametrize("mode", ["plane_strain", "axisymmetric"])
def test_ghosts_complete_correction_matrix(make_scene, mode):
    """Particles of a 2 × 2-quad block converted inside the body: with the FE cells around
    them as ghosts A ≈ I; with the particles alone A is far from I (a truncated support)."""
    sim = Simulation(make_scene(mode, n=(12, 12), extent=(6e-3, 6e-3)),
                     Settings(method="coupled", convert_anywhere=True))
    fe = sim.fe
    fe.v = smooth_velocity(fe.x)
    block = cells_in_box(fe, (2.5e-3, 2.5e-3), (3.5e-3, 3.5e-3))  # 8 cells off the axis
    fe.state.eps_p[block] = PAST_CONVERSION
    sim._convert()
    P = sim.particles
    assert P.n == 8
    sim._particle_rates()  # finds the ghosts of this state, as the step does
    ghosts = sim._last_ghosts
    assert ghosts is not None and len(ghosts) > 0
    opt = sim.settings.sph
    A_with, G_with = correction_sums(P, mode, opt, ghosts)
    A_without, _ = correction_sums(P, mode, opt, None)
    # The A computed here is the one compute_rates uses: its corrected gradient L = G A⁻¹
    # agrees to round-off (sums of O(50) terms of size |∇v|; 1e-10 relative is loose).
    rates = compute_rates(P, mode, opt, ghosts)
    L = apply_correction(G_with, correction_inverse(A_with, opt.cond_tol)[0])
    assert np.allclose(L, rates.L, rtol=1e-10, atol=1e-10 * np.abs(rates.L).max())
    # Frobenius norms. A complete support of cells of 0.5 mm with h = 1.5 × cell size
    # reproduces I to the kernel's discretisation error (seen 0.009); 0.1 leaves room for
    # other meshes. Without ghosts each particle sees at most its 7 block-mates (seen ≥ 0.76).
    err_with = np.linalg.norm(A_with - np.eye(2), axis=(1, 2))
    err_without = np.linalg.norm(A_without - np.eye(2), axis=(1, 2))
    assert err_with.max() < 0.1, err_with
    assert err_without.min() > 0.3, err_without


# -- 4. Taylor impact, coupled, 658 triangles -------------------------------------------------
_RUNS: dict = {}


def taylor_run(comm, method: str) -> dict:
    """Collective. Run (once per method and communicator size) the Taylor impact of §7 at the
    paper's resolution to rest; measures in mm, particles included in the outline."""
    key = (method, comm.size)
    if key not in _RUNS:
        sim = Simulation(taylor_scene(comm, 1), Settings(method=method))
        error = None
        try:
            sim.run()
        except InstabilityError as err:  # reported by the tests, not raised at collection
            error = str(err)
        P = sim.particles
        radius = float(sim.particle_radius().mean()) if P.n else 0.0
        m = taylor_measures(gather_boundary_edges(sim.fe), 0.0, TAYLOR_L0, points=P.x,
                            point_radius=radius)
        fe = sim.fe
        area = fe.area()[fe.active]
        _RUNS[key] = {**{k: v * 1e3 for k, v in m.items()}, "error": error, "t": sim.t,
                      "steps": sim.n, "energy_error": sim.energy_error(),
                      "ke_fraction": sim.kinetic_energy() / sim.KE0, "particles": P.n,
                      "active_cells": global_sum(comm, int(fe.active.sum())),
                      "min_area": comm.allreduce(float(area.min(initial=np.inf)), op=MPI.MIN),
                      "calls": dict(sim.timers.calls), "end_time": sim.settings.end_time}
    return _RUNS[key]


def test_taylor_coupled_paper_resolution():
    """The coupled Taylor bar (658 triangles) runs to rest with the FE region intact.

    L within 7.5 % of the paper's 19.8 mm (an independent calculation of this model gives
    ≈ 18.9 mm, ALGORITHM.md §7) and within 3 % of this project's FE run of the same scene
    (the conversion should change the outline only near the foot). D in [10.8, 15.1] mm and
    W in [7.6, 9.5] mm: the paper's coupled 12.0 / 8.4 and the experiment's 13.7 / 8.6 mm,
    widened by 10 % (the scatter of D and W with the triangulation and the foot measure)."""
    comm = MPI.COMM_WORLD
    r = taylor_run(comm, "coupled")
    fe = taylor_run(comm, "fe")
    assert r["error"] is None, r["error"]
    assert r["t"] < r["end_time"] and r["ke_fraction"] < 0.01, r  # came to rest
    assert abs(r["L"] / 19.8 - 1) < 0.075, r
    assert abs(r["L"] / fe["L"] - 1) < 0.03, (r, fe)
    assert 10.8 <= r["D"] <= 15.1, r
    assert 7.6 <= r["W"] <= 9.5, r
    assert r["energy_error"] < 0.02, r
    assert r["particles"] > 0 and r["active_cells"] > 0, r
    assert r["min_area"] > 0.0, r


def test_run_in_pieces_takes_the_same_steps():
    """run(until=...) stops at the first step that reaches the time and goes on from there:
    a coupled Taylor run to rest in 1 µs pieces ends at the same step with the same bits as
    a run in one call (the rest test still falls on every 20th step; under MPI both scenes
    are split alike, see test_partition.py), and a finished run takes no more steps."""
    def make():
        return Simulation(taylor_scene(MPI.COMM_WORLD, 1),
                          Settings(method="coupled", rest_fraction=0.6))
    whole = make()
    assert whole.run() is True and whole.finished
    pieces, calls, times = make(), 0, [0.0]
    while True:
        until = pieces.t + 1e-6
        if pieces.run(callback=lambda sim: times.append(sim.t), until=until):
            break
        calls += 1
        assert times[-2] < until <= times[-1]  # stopped at the first step that reached it
    assert calls > 5 and pieces.t < pieces.settings.end_time  # stopped at rest, in pieces
    assert (pieces.n, pieces.t, pieces.particles.n) == (whole.n, whole.t, whole.particles.n)
    assert np.array_equal(pieces.fe.x, whole.fe.x)
    assert np.array_equal(pieces.particles.v, whole.particles.v)
    n = pieces.n
    assert pieces.run() is True and pieces.n == n
    with pytest.raises(ValueError, match="'until'"):
        make().run(until=math.nan)


def test_taylor_coupled_parallel_equals_serial():
    """Under mpirun the distributed coupled run equals a serial run of the same scene (each
    rank repeats it on COMM_SELF): L, D, W within 1 % and the particle count within 10 %.
    Conversion is a threshold on ε̄ᵖ, so round-off in the summation order can flip a cell's
    conversion by a step or two; the outline then moves by much less than a cell."""
    comm = MPI.COMM_WORLD
    if comm.size == 1:
        pytest.skip("needs mpirun -n 2 (the suite runs again under mpirun)")
    par = taylor_run(comm, "coupled")
    ser = taylor_run(MPI.COMM_SELF, "coupled")
    assert par["error"] is None and ser["error"] is None, (par["error"], ser["error"])
    for k in ("L", "D", "W"):
        assert math.isclose(par[k], ser[k], rel_tol=0.01), (k, par, ser)
    assert math.isclose(par["particles"], ser["particles"], rel_tol=0.10), (par, ser)


# -- 6. a scene pays only for what it uses ---------------------------------------------------
PARTICLE_STAGES = ("sph_rates", "neighbours", "ghosts", "slide_lines")


def test_one_call_slide_pass_equals_separate_steps(monkeypatch):
    """The one-rank slide lines in compiled calls (the surface rebuilt in one pass; each step's
    gather, pushed-out segments, candidate list, search, in-cell test, correction and
    write-back into the FE nodes in one call) leave the coupled Taylor run where the
    separate steps leave it, bit for bit, after surfaces have been rebuilt and pairs
    corrected: particles, nodes, booked energy, the surface and its node maps, and the
    candidate list's state."""
    import fesph_fenicsx.solver as solver

    comm = MPI.COMM_WORLD
    if comm.size > 1:  # (and the mesh partition, so the local arrays, can differ per run)
        pytest.skip("the one-call pass is the one-rank path: under mpirun both runs take "
                    "the separate steps")
    out = []
    for one_call in (True, False):
        monkeypatch.setattr(solver, "_ONE_CALL_SLIDE", one_call)
        sim = Simulation(taylor_scene(comm, 1), Settings(method="coupled", end_time=6e-6,
                                                          rest_fraction=None))
        sim.run()
        gids, ex, seg = sim._segments if sim._segments is not None else sim._surface_segments()
        sp = sim._slide_pairs
        out.append((sim.particles.x.copy(), sim.particles.v.copy(), sim.fe.x.copy(),
                    sim.fe.v.copy(), gids, seg, ex.mine, ex.order, ex.local, ex.pos, sp.a, sp.b,
                    sp._xa0, sp._xb0,
                    (sim.slide_line_pairs, sim.booked_particles["slide_line"], sim.conversions,
                     sp.n_builds, sp._radius, sp._key)))
    a, b = out
    assert a[-1] == b[-1] and a[-1][0] > 0 and a[-1][2] > 3, (a[-1], b[-1])
    for u, w in zip(a[:-1], b[:-1]):
        assert u.shape == w.shape and u.dtype == w.dtype and np.array_equal(u, w)


def _run_to_slide_contact(one_call: bool) -> Simulation:
    """A coupled Taylor run stepped until its slide lines corrected pairs (particles are
    still inside the pushed-out surface: the correction moves velocities only), with the
    slide-line path chosen."""
    import fesph_fenicsx.solver as solver

    solver._ONE_CALL_SLIDE = one_call
    sim = Simulation(taylor_scene(MPI.COMM_SELF, 1), Settings(method="coupled", end_time=1.0,
                                                              rest_fraction=None))
    while sim.slide_line_pairs == 0:
        sim.step()
    return sim


@pytest.mark.parametrize("fault", ["zero_length", "massless"])
def test_one_call_slide_lines_report_faults_as_the_separate_steps(monkeypatch, fault):
    """The one-rank slide lines in one call stop with the error of the separate steps: a
    surface segment of zero length (its global nodes named) or a massless node in a contact
    pair (the pair, slave and nodes named), before anything moves."""
    import fesph_fenicsx.solver as solver

    monkeypatch.setattr(solver, "_ONE_CALL_SLIDE", True)  # restored after the test
    errors = []
    for one_call in (True, False):
        sim = _run_to_slide_contact(one_call)
        _, ex, seg = sim._segments
        rows = ex.mine[ex.order]
        fe, P = sim.fe, sim.particles
        if fault == "zero_length":
            fe.x[rows[seg[3, 1]]] = fe.x[rows[seg[3, 0]]]
        else:
            fe.mass[rows] = 0.0
        before = [u.copy() for u in (fe.x, fe.v, P.x, P.v)]
        with pytest.raises(ValueError) as err:
            sim._slide_lines()
        for u, w in zip(before, (fe.x, fe.v, P.x, P.v)):
            assert np.array_equal(u, w)
        errors.append((type(err.value), str(err.value)))
    assert errors[0] == errors[1]
    assert ("segment 3 (global nodes" in errors[0][1] if fault == "zero_length"
            else "needs a mass > 0" in errors[0][1]), errors[0]


def _particle_run(case: str) -> Simulation:
    """The runs that compare the particles' one-call predictor and update with the NumPy
    steps: the coupled Taylor impact (both energy forms), pure SPH on the paper's lattice,
    and a plane-strain collision of two blocks, one of them pressed onto a floor."""
    from test_sph_physics import block_lattice, block_scene

    from fesph_fenicsx.scene import Body

    comm = MPI.COMM_WORLD
    if case == "plane_strain":
        blocks = [(2e-3, Body(TAYLOR_STEEL, (50.0, 10.0))),
                  (1e-3, Body(TAYLOR_STEEL, (-50.0, -300.0)))]
        return Simulation(block_scene(comm, blocks, 1e-3, 0.2e-3, walls=(FLOOR,)),
                          Settings(method="sph", end_time=1e-6, rest_fraction=None,
                                   lattice=block_lattice(blocks, 1e-3, 0.2e-3)))
    if case == "sph":
        return Simulation(taylor_scene(comm, 1), Settings(
            method="sph", lattice={0: (10, 63)}, end_time=3e-6, rest_fraction=None))
    return Simulation(taylor_scene(comm, 1), Settings(
        method="coupled", end_time=6e-6, rest_fraction=None,
        sph_energy="constitutive" if case == "coupled_constitutive" else "pairwise"))


@pytest.mark.parametrize("case", ["coupled", "coupled_constitutive", "sph", "plane_strain"])
def test_one_call_particle_steps_equal_the_numpy_steps(monkeypatch, case):
    """The particles' predictor and constitutive update in one compiled call each leave a
    run where the NumPy steps leave it, bit for bit: every particle field, the FE nodes, the
    booked energies, the time and the step count."""
    import fesph_fenicsx.solver as solver

    if MPI.COMM_WORLD.size > 1:  # the mesh partition, so the particle order, can differ
        pytest.skip("compares two runs, whose partitions can differ under mpirun")
    out = []
    for one_call in (True, False):
        monkeypatch.setattr(solver, "_ONE_CALL_PARTICLES", one_call)
        sim = _particle_run(case)
        sim.run()
        P = sim.particles
        out.append(({k: b[:P.n].copy() for k, b in P._buf.items()},
                    (sim.fe.x.copy(), sim.fe.v.copy()),
                    (sim.t, sim.n, sim.conversions, dict(sim.booked_particles))))
    (a, fa, ra), (b, fb, rb) = out
    assert ra == rb, (ra, rb)
    assert a["m"].shape[0] > 0 and ra[1] > 10
    if case in ("sph", "plane_strain"):  # the walls acted on particles
        assert ra[3]["particle_contact"] > 0.0, ra
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
    for u, w in zip(fa, fb):
        assert np.array_equal(u, w)


def _small_sph_run() -> Simulation:
    """A pure-SPH Taylor rod (4 × 20 particles, on this rank alone) after 30 steps: the
    impact has compressed and yielded the particles at the wall."""
    sim = Simulation(taylor_scene(MPI.COMM_SELF, 1), Settings(method="sph",
                                                              lattice={0: (4, 20)}))
    for _ in range(30):
        sim.step()
    assert sim.particles.eps_p.max() > 0.0
    return sim


def _snapshot(sim):
    P = sim.particles
    return ({k: b.copy() for k, b in P._buf.items()}, dict(sim.booked_particles))


def _restore(sim, snap):
    bufs, booked = snap
    for k, b in bufs.items():
        sim.particles._buf[k][...] = b
    sim.booked_particles.clear()
    sim.booked_particles.update(booked)


def test_one_call_particle_predictor_reflects_and_meets_walls_as_the_numpy_steps(
        monkeypatch):
    """The one-call predictor of the particles gives the NumPy steps' v^{n−½}, v^{n+½},
    x^{n+1} and wall work, bit for bit, with rings driven across the axis (reflected) and
    particles driven into the floor (stopped on it)."""
    import fesph_fenicsx.solver as solver

    sim = _small_sph_run()
    P = sim.particles
    dt = sim.dt_prev
    axis = np.argsort(P.x[:, 0])[:3]
    floor = np.argsort(P.x[:, 1])[:4]
    P.x[axis, 0] = 1e-7
    sim.a_particles[axis, 0] = -1e4 / dt  # about 1 m/s·Δt past the axis in one step
    sim.a_particles[floor, 1] = -1e5 / dt
    snap = _snapshot(sim)
    out = []
    for one_call in (True, False):
        monkeypatch.setattr(solver, "_ONE_CALL_PARTICLES", one_call)
        _restore(sim, snap)
        v_old, v = sim._sph_predict(dt, dt)
        out.append((v_old.copy(), v.copy(), P.x.copy(), P.v.copy(),
                    sim.booked_particles["particle_contact"]))
    for u, w in zip(*out):
        assert np.array_equal(u, w)
    x, v = out[0][2], out[0][3]
    assert (x[axis, 0] > 0.0).all() and (v[axis, 0] > 0.0).all()  # reflected
    assert out[0][4] > snap[1].get("particle_contact", 0.0)  # the floor took work
    assert np.array_equal(out[0][0], snap[0]["v"][:P.n])


@pytest.mark.parametrize("fault", [None, "eos_limit"])
@pytest.mark.parametrize("energy", ["pairwise", "constitutive"])
def test_one_call_particle_update_equals_the_numpy_steps(monkeypatch, energy, fault):
    """The one-call constitutive update of the particles (continuity, the shared update,
    the energy, eq. (2) for h) writes what the NumPy steps write, bit for bit, in both
    energy forms and with fewer previous energy rates than particles (particles added since);
    a particle past the EOS limit leaves the state unchanged and the same pending error,
    naming the particle, both ways."""
    import fesph_fenicsx.solver as solver

    sim = _small_sph_run()
    sim.settings = dataclasses.replace(sim.settings, sph_energy=energy)
    P = sim.particles
    rates = sim._particle_rates()
    sim._particle_rates = lambda *args, **kwargs: rates  # the same rates for both paths
    sim._de_at_n = sim._de_at_n[:-5].copy()
    if fault:
        par = sim._particle_par()
        P.rho[3] = 1.01 * par.rho0[3] * par.s[3] / (par.s[3] - 1.0)
    snap = _snapshot(sim)
    out = []
    for one_call in (True, False):
        monkeypatch.setattr(solver, "_ONE_CALL_PARTICLES", one_call)
        _restore(sim, snap)
        sim._pending_error = None
        sim._sph_update(sim.dt_prev)
        out.append(({k: b[:P.n].copy() for k, b in P._buf.items()}, sim._pending_error))
    (a, err_a), (b, err_b) = out
    assert err_a == err_b
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    changed = [k for k in a if not np.array_equal(a[k], snap[0][k][:P.n])]
    if fault:
        assert err_a.startswith("particle 3 at ") and "Mie-Grueneisen limit" in err_a, err_a
        assert changed == ["h"], changed  # only eq. (2), from the unchanged density
    else:
        assert err_a is None
        assert {"rho", "e", "p", "sdev", "h"} <= set(changed), changed


def test_particle_radius_follows_the_particle_set():
    """Simulation.particle_radius() is kept between steps but always equals h₀/(2 h_factor)
    of the current particles (new ones included) and cannot be written into."""
    sim = Simulation(taylor_scene(MPI.COMM_WORLD, 1), Settings(method="coupled",
                                                                end_time=4e-6,
                                                                rest_fraction=None))
    counts = set()

    def check(sim):
        P = sim.particles
        r = sim.particle_radius()
        assert np.array_equal(r, 0.5 * P.h0 / sim.settings.h_factor)
        assert sim._particle_radius_max() == (r.max() if P.n else 0.0)
        counts.add(P.n)

    sim.run(callback=check)
    assert len(counts) > 2  # particles were added during the run
    with pytest.raises(ValueError):
        sim.particle_radius()[0] = 1.0


def test_fe_run_has_no_particle_stages():
    """An FE-only run never enters a particle or coupling stage."""
    calls = taylor_run(MPI.COMM_WORLD, "fe")["calls"]
    assert {k: calls[k] for k in (*PARTICLE_STAGES, "conversion") if calls.get(k)} == {}


def test_coupled_run_before_conversion_has_no_particle_stages():
    """A coupled run before its first conversion (the first steps of the impact) has no
    neighbour search, ghosts or slide lines. The conversion check itself runs once a step
    (a mask of the cells past ε_conv and one allreduce, no search)."""
    sim = Simulation(taylor_scene(MPI.COMM_WORLD, 1), Settings(method="coupled"))
    steps = 5
    for _ in range(steps):
        sim.step()
    assert sim.particles.n == 0 and sim.conversions == 0
    calls = sim.timers.calls
    assert {k: calls[k] for k in PARTICLE_STAGES if calls.get(k)} == {}
    assert calls.get("conversion", 0) <= steps


def test_time_step_is_the_smaller_of_the_fe_and_particle_limits():
    """Each step reports its two stable steps; the step taken is the smaller one, the same
    on every rank; a limit without cells or particles is inf."""
    sim = Simulation(taylor_scene(MPI.COMM_WORLD, 1),
                     Settings(method="coupled", end_time=1.0, rest_fraction=None))
    seen_particles = False
    for _ in range(300):
        had_particles = sim.particles.n > 0  # the limits are taken at the step's start
        sim.step()
        lim = sim.dt_limits
        assert sim.dt_prev == min(lim["fe"], lim["particles"])
        assert math.isfinite(lim["fe"])
        assert math.isfinite(lim["particles"]) == had_particles
        seen_particles |= had_particles
        assert sim.comm.allgather(lim) == [lim] * sim.comm.size
    assert seen_particles, "no conversion in 300 steps"
    sph = Simulation(taylor_scene(MPI.COMM_WORLD, 1),
                     Settings(method="sph", lattice={0: (10, 63)}))
    sph.step()
    assert sph.dt_limits["fe"] == math.inf and sph.dt_prev == sph.dt_limits["particles"]


def test_erosion_on_one_rank_resets_the_slide_surface_on_every_rank():
    """A coupled run with erosion: a cell that erodes on one rank changes the FE surface of
    all; every rank drops its cached surface (the rebuild is collective; a rank-local reset
    left the ranks in different collectives: a hang under mpirun) and the next steps run."""
    comm = MPI.COMM_WORLD
    sim = Simulation(taylor_scene(comm, 1), Settings(method="coupled", erosion=True,
                                                     end_time=1.0, rest_fraction=None))
    while sim.particles.n == 0:
        sim.step()
    sim.step()
    assert sim._segments is not None
    fe = sim.fe
    area = fe.area(fe.x)
    if comm.rank == 0:  # one cell of rank 0 fails and is about to invert
        c = int(np.flatnonzero(fe.active)[-1])
        fe.failed[c] = True
        area[c] = 0.01 * fe.area0[c]
    n_active = comm.allreduce(int(fe.active.sum()))
    sim._check_cells(area)
    assert comm.allreduce(int(fe.active.sum())) == n_active - 1
    assert sim._segments is None  # on every rank
    for _ in range(3):
        sim.step()
    assert comm.allreduce(sim.eroded_mass) > 0.0


# -- 7. bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize("value", [0.0, -0.5, math.nan], ids=["zero", "negative", "nan"])
def test_conversion_strain_must_be_positive(value):
    with pytest.raises(ValueError, match="'conversion_strain'"):
        TAYLOR_STEEL.replace(conversion_strain=value)


def test_coupled_needs_a_convertible_material(make_scene):
    scene = make_scene("plane_strain",
                       material=TAYLOR_STEEL.replace(conversion_strain=math.inf))
    with pytest.raises(ValueError, match="conversion_strain = inf"):
        Simulation(scene, Settings(method="coupled"))


def test_conversion_negative_node_mass_stops_the_run(make_scene):
    """The solver's guard: a conversion that leaves a node with negative mass stops the run
    at the next step with the node named. Negative mass cannot come from valid cell shares,
    so the fault is injected (one active neighbour's shares made negative). The slide line's
    own zero/negative-mass guard is tested in tests/test_interface.py::test_zero_mass_guard.
    """
    sim = Simulation(make_scene("plane_strain", n=N_QUADS, extent=EXTENT),
                     Settings(method="coupled", convert_anywhere=True))
    fe = sim.fe
    fe.state.eps_p[cells_in_box(fe, (0.0, 0.0), (DX, DY))] = PAST_CONVERSION
    fe.node_share[cells_in_box(fe, (DX, 0.0), (2.0 * DX, DY))] *= -10.0
    sim._convert()
    with pytest.raises(InstabilityError, match="negative mass"):
        sim.step()


def test_stage_timers_count_time_and_are_read_only():
    """StageTimers: each stage adds its wall time and calls (reused stage objects), add()
    books time measured elsewhere, the snapshots cannot be written into (a write that would
    be lost raises), and the table lists every stage."""
    import time

    from fesph_fenicsx.solver import StageTimers

    t = StageTimers()
    for _ in range(3):
        with t("a"):
            time.sleep(0.002)
    with t("b"):
        pass
    t.add("a", 0.5, calls=2)
    assert t.calls == {"a": 5, "b": 1}
    assert 0.5 + 3 * 0.002 <= t.seconds["a"] < 0.5 + 3 * 0.002 + 1.0
    assert 0.0 <= t.seconds["b"] < t.seconds["a"]
    with pytest.raises(TypeError):
        t.seconds["a"] += 1.0
    assert t.calls.get("never", 0) == 0
    table = t.table()
    assert table.index("\na ") < table.index("\nb ")  # by time, largest first


def test_one_call_fe_predictor_equals_the_separate_steps(monkeypatch):
    """The FE nodes' one-call predictor gives the separate steps' v^{n−½}, v^{n+½}, x^{n+1},
    x_old and wall work bit for bit, with nodes driven into the floor (stopped on it), held
    components (the axis), after conversions."""
    import fesph_fenicsx.solver as solver

    sim = Simulation(taylor_scene(MPI.COMM_SELF, 1), Settings(method="coupled"))
    while sim.conversions == 0:
        sim.step()
        assert sim.n < 400, "no conversion in the first 400 steps"
    fe = sim.fe
    dt = sim.dt_prev
    low = np.argsort(fe.x[:, 1])[:6]
    sim.f[low, 1] = 1e3 * fe.mass[low] / dt  # a push down, into the floor, this step
    start = (fe.x.copy(), fe.v.copy(), sim.f.copy(), dict(sim.booked))
    out = []
    for one_call in (True, False):
        monkeypatch.setattr(solver, "_ONE_CALL_FE", one_call)
        fe.x, fe.v, sim.f = start[0].copy(), start[1].copy(), start[2].copy()
        sim.booked.clear()
        sim.booked.update(start[3])
        v_old, v = sim._fe_predict(dt, dt)
        out.append((v_old.copy(), v.copy(), fe.x.copy(), fe.v.copy(), sim._x_old.copy(),
                    sim.booked["contact"]))
    for u, w in zip(*out):
        assert np.array_equal(u, w)
    assert out[0][5] > start[3].get("contact", 0.0)  # the floor took work
    assert fe.fixed.any() and not out[0][1][fe.fixed].any()


def _coupled_taylor_run(end_time: float):
    """The coupled Taylor impact run to ``end_time`` (s) on this rank's mesh, and a copy of
    its particles' fields (the runs that compare one-rank paths with the separate stages)."""
    sim = Simulation(taylor_scene(MPI.COMM_WORLD, 1), Settings(method="coupled",
                                                                end_time=end_time,
                                                                rest_fraction=None))
    sim.run()
    P = sim.particles
    return sim, {k: b[:P.n].copy() for k, b in P._buf.items()}


def test_ghost_state_reuse_equals_fresh_ghosts(monkeypatch):
    """The first rate call of a step takes the ghosts' state from the force call before it
    (only the node means are new) and leaves the coupled Taylor run where fresh ghosts
    leave it, bit for bit; and fe_ghosts_moved equals fe_ghosts field for field after the
    nodes moved with the state unchanged."""
    import fesph_fenicsx.solver as solver
    from fesph_fenicsx.interface import fe_ghosts, fe_ghosts_moved

    if MPI.COMM_WORLD.size > 1:  # one-rank path; two runs' partitions can differ
        pytest.skip("the ghost-state reuse is the one-rank path")
    out, reused = [], []
    real = solver.fe_ghosts_moved
    monkeypatch.setattr(solver, "fe_ghosts_moved",
                        lambda fe, g: reused.append(1) or real(fe, g))
    monkeypatch.setattr(solver, "_ONE_CALL_RATE_UPDATE", False)  # (it reuses inside)
    for reuse in (True, False):
        monkeypatch.setattr(solver, "_REUSE_GHOST_STATE", reuse)
        sim, fields = _coupled_taylor_run(6e-6)
        out.append((fields, sim.fe.x.copy(), sim.fe.v.copy(), sim.n, sim.conversions,
                    dict(sim.booked_particles)))
        if reuse:
            assert len(reused) > sim.n // 2  # most steps took the state over
    a, b = out
    assert a[3:] == b[3:] and a[4] > 3
    for k in a[0]:
        assert np.array_equal(a[0][k], b[0][k]), k
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])

    fe, hf = sim.fe, sim.settings.h_factor
    g0 = fe_ghosts(fe, sim.ghost_search.cells, hf)
    fe.x = fe.x + 1e-7 * fe.v
    fe.v = 1.01 * fe.v
    g1, g2 = fe_ghosts_moved(fe, g0), fe_ghosts(fe, sim.ghost_search.cells, hf)
    for f in ("x", "v", "m", "rho", "h", "c", "sdev", "p", "q", "ids"):
        assert np.array_equal(getattr(g1, f), getattr(g2, f)), f
    assert not np.array_equal(g1.x, g0.x)


@pytest.mark.parametrize("flag, method", [("_ONE_CALL_FORCES", "_forces_one_call"),
                                          ("_ONE_CALL_RATE_UPDATE", "_rate_update_one_call")])
def test_one_call_rate_calls_equal_the_separate_stages(monkeypatch, flag, method):
    """Each rate call of a coupled step in one compiled call leaves the coupled Taylor run
    where the separate stages leave it, bit for bit: every particle field, the FE nodes and
    forces, the accelerations, the booked energies and the neighbour list's builds. The
    force call: sound speeds, ghost fields, the neighbour list's reuse test, rates, the
    ghosts' reaction. The first rate call and the update after it: the ghost list's reuse
    test, the ghosts' node means, the neighbour list's reuse test, rates, the particles'
    update. Most calls took the one-call path; force calls after a conversion (new ghost
    cells) and first calls with a list to rebuild did not."""
    import fesph_fenicsx.solver as solver

    if MPI.COMM_WORLD.size > 1:  # one-rank path; two runs' partitions can differ
        pytest.skip("the one-call rate calls are the one-rank path")
    out, taken = [], []
    real = getattr(solver.Simulation, method)

    def counted(self, *args):
        res = real(self, *args)
        taken.append(res is not None and res is not False)
        return res

    monkeypatch.setattr(solver.Simulation, method, counted)
    for one_call in (True, False):
        monkeypatch.setattr(solver, flag, one_call)
        sim, fields = _coupled_taylor_run(8e-6)
        out.append((fields, sim.fe.x.copy(), sim.fe.v.copy(), sim.f.copy(),
                    sim.a_particles.copy(),
                    (sim.n, sim.conversions, dict(sim.booked_particles),
                     sim.search.n_builds, sim.search.n_extends, sim.ghost_search.n_builds)))
        if one_call:  # (each call with particles asks)
            assert len(taken) > 100 and sum(taken) > 0.6 * len(taken), taken
            # the force calls after a conversion (new ghost cells) take the stages; the
            # first calls, where the ghost or neighbour list is rebuilt
            skipped = len(taken) - sum(taken)
            assert skipped >= (sim.conversions if flag == "_ONE_CALL_FORCES" else 1), taken
    a, b = out
    assert a[5] == b[5] and a[5][1] > 3
    for k in a[0]:
        assert np.array_equal(a[0][k], b[0][k]), k
    for u, w in zip(a[1:5], b[1:5]):
        assert np.array_equal(u, w)


def test_one_call_time_step_equals_the_separate_checks(monkeypatch):
    """The time step's limits and health checks in one compiled call give the separate
    calls' step, FE and particle limits bit for bit on a coupled run with particles, and stop
    a run with the same message for a bad particle and for non-finite forces."""
    import fesph_fenicsx.solver as solver
    from fesph_fenicsx import InstabilityError

    sim = Simulation(taylor_scene(MPI.COMM_SELF, 1), Settings(method="coupled"))
    while sim.conversions < 3:
        sim.step()
        assert sim.n < 600, "fewer than 3 conversions in the first 600 steps"
    P = sim.particles
    snap = (P.rho.copy(), sim.f.copy())

    def both(setup):
        out = []
        for one_call in (True, False):
            monkeypatch.setattr(solver, "_ONE_CALL_TIME_STEP", one_call)
            P.rho[:], sim.f[:] = snap
            sim._pending_error = None
            setup()
            try:
                out.append((sim._time_step(), dict(sim.dt_limits)))
            except InstabilityError as err:
                out.append(str(err))
        assert out[0] == out[1], out
        return out[0]

    dt, limits = both(lambda: None)
    assert 0.0 < dt < math.inf and math.isfinite(limits["fe"])
    assert math.isfinite(limits["particles"])
    assert "particle 1 " in both(lambda: P.rho.__setitem__(1, np.nan))
    assert "non-finite internal force" in both(lambda: sim.f.__setitem__((4, 1), np.inf))
