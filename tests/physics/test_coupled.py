"""The coupled FE–SPH method on small scenes: conversion of cells into particles
(ALGORITHM.md §4) conserves mass, momentum and energy, happens only on the sliding surface,
and the FE cells next to the particles complete their kernel sums as ghosts (§5.1).

The conversion stage is the solver's own (``Simulation.conversion``), called between steps;
the coupled Taylor impact is in test_taylor.py.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from mpi4py import MPI

from fesph_fenicsx import sph
from fesph_fenicsx.scene import RigidWall
from fesph_fenicsx.solver import Settings, Simulation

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
    sim.conversion()
    mass1, mom1, _ = fe_totals()
    P = sim.particles

    assert P.n == n_pick > 0
    assert sim.conversions == 1
    assert global_sum(comm, int((fe.active & pick).sum())) == 0
    assert sim.model.surface.converted[pick].all()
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
        """The active cells on the sliding surface, as the conversion stage sees it (nodes
        of converted cells, on the wall or near a particle)."""
        P = sim.particles
        dist = 2.0 * sim.model.particle_radius_max() if P.n else 0.0
        cand = np.flatnonzero(fe.active)
        out = np.zeros(fe.n_cells, dtype=bool)
        out[cand] = sim.model.surface.cells_on_surface(cand, P.x, dist)
        return out

    surf = on_surface()
    assert global_sum(comm, int((surf & wall_cell).sum())) == 1
    assert global_sum(comm, int((surf & (across | interior)).sum())) == 0

    sim.conversion()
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

    sim.conversion()
    assert sim.particles.n == 2
    assert global_sum(comm, int((fe.active & across).sum())) == 0
    assert global_sum(comm, int((fe.active & interior).sum())) == 2


# -- 3. ghosts complete the particles' kernel sums (§5.1) -----------------------------------
def correction_sums(P, mode, opt, ghosts):
    """The correction matrix Aᵢ = Σⱼ Vⱼ (xⱼ − xᵢ) ⊗ ∇ᵢWᵢⱼ and the velocity sums
    Gᵢ = Σⱼ Vⱼ (vⱼ − vᵢ) ⊗ ∇ᵢWᵢⱼ of eq. (1) over the real particles, the ``ghosts`` (x, v,
    m, ρ, h; or None) and, axisymmetric, the mirrors of both (r → −r, v_r → −v_r), by brute
    force: (n, 2, 2) each. Vⱼ is the planar volume, h_ij the mean h, support κ h_ij."""
    pts = [(P.x, P.v, P.m, P.rho, P.h)]
    if ghosts is not None:
        pts.append(ghosts)
    x, v, m, rho, h = (np.concatenate([np.asarray(p[k]) for p in pts]) for k in range(5))
    V = sph.planar_volume(m, rho, x, mode, opt.r_min_factor * h)
    if mode == "axisymmetric":
        flip = np.array([-1.0, 1.0])
        x, v = np.concatenate([x, x * flip]), np.concatenate([v, v * flip])
        V, h = np.concatenate([V, V]), np.concatenate([h, h])
    A, G = np.zeros((P.n, 2, 2)), np.zeros((P.n, 2, 2))
    for i in range(P.n):
        dx = P.x[i] - x  # xᵢ − xⱼ
        hij = 0.5 * (P.h[i] + h)
        near = (np.hypot(*dx.T) < opt.support * hij) & (np.hypot(*dx.T) > 0.0)
        g = sph.kernel_gradW(dx[near], 0.5 * opt.support * hij[near])
        A[i] = np.einsum("j,ja,jb->ab", V[near], -dx[near], g)
        G[i] = np.einsum("j,ja,jb->ab", V[near], v[near] - P.v[i], g)
    return A, G


@pytest.mark.parametrize("mode", ["plane_strain", "axisymmetric"])
def test_ghosts_complete_correction_matrix(make_scene, mode):
    """Particles of a 2 × 2-quad block converted inside the body: with the FE cells around
    them as ghosts A ≈ I; with the particles alone A is far from I (a truncated support)."""
    sim = Simulation(make_scene(mode, n=(12, 12), extent=(6e-3, 6e-3)),
                     Settings(method="coupled", convert_anywhere=True))
    fe, comm = sim.fe, sim.comm
    fe.v = smooth_velocity(fe.x)
    block = cells_in_box(fe, (2.5e-3, 2.5e-3), (3.5e-3, 3.5e-3))  # 8 cells off the axis
    fe.state.eps_p[block] = PAST_CONVERSION
    sim.conversion()
    P = sim.particles
    assert P.n == 8
    # This rank's ghosts of this state, as the step's first rate evaluation takes them;
    # every rank's together complete the sums (each rank sums its own in the run).
    mine = sim.particle_stage.ghosts.ghosts(for_momentum=False)
    parts = comm.allgather({k: getattr(mine, k) for k in ("x", "v", "m", "rho", "h", "c",
                                                          "sdev", "p", "q")})
    ghosts = sph.GhostSet.checked(**{k: np.concatenate([p[k] for p in parts])
                                     for k in parts[0]})
    assert len(ghosts) > 0
    opt = sim.settings.sph
    A_with, G_with = correction_sums(P, mode, opt, (ghosts.x, ghosts.v, ghosts.m,
                                                    ghosts.rho, ghosts.h))
    A_without, _ = correction_sums(P, mode, opt, None)
    # The A computed here is the one compute_rates uses: its corrected gradient L = G A⁻¹
    # agrees to round-off (sums of O(50) terms of size |∇v|; 1e-10 relative is loose).
    rates = sph.compute_rates(P, mode, opt, ghosts)
    assert not rates.fallback.any()
    L = G_with @ np.linalg.inv(A_with)
    assert np.allclose(L, rates.L, rtol=1e-10, atol=1e-10 * np.abs(rates.L).max())
    # Frobenius norms. A complete support of cells of 0.5 mm with h = 1.5 × cell size
    # reproduces I to the kernel's discretisation error (seen 0.009); 0.1 leaves room for
    # other meshes. Without ghosts each particle sees at most its 7 block-mates (seen ≥ 0.76).
    err_with = np.linalg.norm(A_with - np.eye(2), axis=(1, 2))
    err_without = np.linalg.norm(A_without - np.eye(2), axis=(1, 2))
    assert err_with.max() < 0.1, err_with
    assert err_without.min() > 0.3, err_without
