"""The FE solid (ALGORITHM.md §3.1, §6): lumped mass, deactivation, the strain rate and the
internal-force form on small rectangles; the elastic wave speed and an elastic bounce off
the rigid wall; erosion's booking.

Collective-safe: every assertion compares global sums (comm.allreduce) or checks each rank's
own nodes against data broadcast from the owner, so the same file runs under mpirun -n 2.
Random nodal data are drawn per *global* node index, so owners and ghosts agree and serial
and parallel runs see the same fields.
"""

from __future__ import annotations

import math

import dolfinx.mesh
import numpy as np
import pytest
from mpi4py import MPI

from fesph_fenicsx import _dolfinx
from fesph_fenicsx.cases import taylor_scene
from fesph_fenicsx.fe import FESolid
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.scene import Body, RigidWall, Scene
from fesph_fenicsx.solver import Settings, Simulation

EPS = np.finfo(np.float64).eps
EXTENT = (4e-3, 6e-3)  # m, (R or Lx, L or Ly) of the rectangle
ELASTIC_STEEL = TAYLOR_STEEL.replace(name="elastic_steel", Y0=1e15)

# Two resolutions so the partition (and the cells on it) changes; both stay small.
RESOLUTIONS = [(4, 6), (7, 5)]


@pytest.fixture(params=RESOLUTIONS, ids=lambda n: f"{n[0]}x{n[1]}")
def resolution(request):
    return request.param


@pytest.fixture(params=[False, True], ids=["regular", "distorted"])
def distorted(request):
    return request.param


@pytest.fixture
def fe(make_scene, mode, resolution, distorted) -> FESolid:
    scene = make_scene(mode, n=resolution, extent=EXTENT, distorted=distorted)
    return FESolid(scene, [TAYLOR_STEEL])


def global_random_nodes(fe: FESolid, seed: int, shape=(2,)) -> np.ndarray:
    """Random values per global node (identical on owners and ghosts, on any partition)."""
    n_global = fe.V.dofmap.index_map.size_global
    table = np.random.default_rng(seed).normal(size=(n_global, *shape))
    return table[fe.global_node]


def global_cell_index(fe: FESolid) -> np.ndarray:
    imap = fe.msh.topology.index_map(fe.msh.topology.dim)
    return imap.local_to_global(np.arange(fe.n_cells, dtype=np.int32))


def set_random_stress(fe: FESolid, seed: int, scale: float = 1e9) -> None:
    """σ = a random symmetric tensor (Pa) per cell, drawn by global cell index; p = q = 0."""
    n_global = fe.msh.topology.index_map(fe.msh.topology.dim).size_global
    a = np.random.default_rng(seed).normal(size=(n_global, 3, 3))[global_cell_index(fe)]
    fe.state.sdev[:] = scale * 0.5 * (a + a.transpose(0, 2, 1))
    fe.state.p[:] = 0.0
    fe.state.q[:] = 0.0


def stress_power(sig: np.ndarray, D: np.ndarray) -> np.ndarray:
    """σ:D per cell for the stored components rr, zz, θθ, rz (D in the same layout)."""
    return (sig[:, 0, 0] * D[:, 0, 0] + sig[:, 1, 1] * D[:, 1, 1] + sig[:, 2, 2] * D[:, 2, 2]
            + 2.0 * sig[:, 0, 1] * D[:, 0, 1])


def gmax(comm, a) -> float:
    return comm.allreduce(float(np.max(np.abs(a), initial=0.0)), op=MPI.MAX)


def gsum(comm, a) -> float:
    return comm.allreduce(float(np.sum(a)), op=MPI.SUM)


# -- mass ----------------------------------------------------------------------------------------
def test_total_mass(fe, mode):
    """Σ nodal mass = Σ cell mass = ρ₀ × (π R² L or Lx Ly), to round-off.

    The distortion leaves the sides straight and the ring volume of a triangle is exactly
    2π r_c A (Pappus), so the discrete body has exactly the rectangle's (ring) volume.
    """
    comm = fe.comm
    rho0 = TAYLOR_STEEL.rho0
    o = fe.owned_nodes()
    m_nodes = gsum(comm, fe.mass[o])
    m_cells = gsum(comm, fe.cell_mass)
    R, L = EXTENT
    exact = rho0 * (math.pi * R * R * L if mode == "axisymmetric" else R * L)
    # Round-off: sums of O(100) positive terms, each a product of a few rounded factors.
    n = comm.allreduce(fe.n_cells)
    rtol = 8 * n * EPS
    assert m_nodes == pytest.approx(m_cells, rel=rtol)
    assert m_cells == pytest.approx(exact, rel=rtol)
    # Per cell: ρ₀ 2π r_c A (axisymmetric ring) or ρ₀ A, from the geometry directly.
    p = fe.x[fe.cells]
    area = 0.5 * np.abs((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                        - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
    vol = 2.0 * math.pi * p[:, :, 0].mean(axis=1) * area if mode == "axisymmetric" else area
    np.testing.assert_allclose(fe.cell_mass, rho0 * vol, rtol=16 * EPS)
    # Each cell's node shares add up to its mass (row-sum lumping conserves mass).
    np.testing.assert_allclose(fe.node_share.sum(axis=1), fe.cell_mass, rtol=16 * EPS)
    assert np.all(fe.node_share > 0.0)


def central_cell(fe: FESolid) -> tuple[int, int]:
    """Collective. (owner rank, local index) of the cell whose centroid is nearest the middle
    of the rectangle (an interior cell with neighbours all round)."""
    d = np.linalg.norm(fe.centroid() - 0.5 * np.asarray(EXTENT), axis=1)
    k = int(np.argmin(d)) if d.size else -1
    best = fe.comm.allreduce((float(d[k]) if d.size else math.inf, fe.comm.rank),
                             op=MPI.MINLOC)
    owner = best[1]
    return owner, fe.comm.bcast(k if fe.comm.rank == owner else None, root=owner)


def test_deactivation_removes_mass_and_force(fe):
    """Deactivating one interior cell takes exactly its node shares off its nodes and
    exactly its element force off the internal force."""
    comm = fe.comm
    set_random_stress(fe, seed=7)
    fe.set_geometry()
    f_before = fe.internal_force()
    m_before = fe.mass.copy()
    owner, k = central_cell(fe)
    mine = comm.rank == owner

    # The target cell's own element force: assemble with only its stress non-zero.
    sdev = fe.state.sdev.copy()
    fe.state.sdev[:] = 0.0
    if mine:
        fe.state.sdev[k] = sdev[k]
    f_cell = fe.internal_force()
    fe.state.sdev[:] = sdev

    # Its nodes (global indices) and mass shares, from the owner to every rank.
    share = comm.bcast(dict(zip(fe.global_node[fe.cells[k]].tolist(),
                                fe.node_share[k].tolist())) if mine else None, root=owner)
    lost = fe.deactivate(np.array([k] if mine else [], dtype=np.int64))
    fe.update_mass()
    f_after = fe.internal_force()
    assert gsum(comm, fe.active) == comm.allreduce(fe.n_cells) - 1
    assert comm.allreduce(lost["mass"]) == pytest.approx(sum(share.values()), rel=4 * EPS)

    # Mass: exactly the cell's shares leave its nodes (owned and ghost copies alike).
    expected = np.array([share.get(int(g), 0.0) for g in fe.global_node])
    # Round-off: a nodal mass is a sum of ≤ 8 shares; removing one changes it by the share
    # up to a few ulps of the nodal mass.
    tol = 16 * EPS * gmax(comm, m_before)
    assert gmax(comm, (m_before - fe.mass) - expected) <= tol
    o = fe.owned_nodes()
    assert gsum(comm, m_before[o] - fe.mass[o]) == pytest.approx(sum(share.values()),
                                                                 rel=1e-12)

    # Force: the difference is that cell's element force, and nothing else moves.
    touched = np.isin(fe.global_node, list(share))
    assert np.all(f_cell[~touched] == 0.0)  # zero stress assembles to exactly zero
    assert comm.allreduce(int(np.count_nonzero(np.any(f_cell != 0.0, axis=1) & touched)
                              if mine else 0)) == 3
    # Round-off: each nodal force sums ≤ 8 element contributions of size ≲ max|f|.
    tol = 64 * EPS * max(gmax(comm, f_before), gmax(comm, f_cell))
    assert gmax(comm, (f_before - f_after) - f_cell) <= tol


# -- strain rate ---------------------------------------------------------------------------------
def test_velocity_gradient_exact_for_linear_field(fe, mode):
    """v = a + B x gives D = sym B, W = skew B in every cell, and in axisymmetric mode
    D_θθ = v_r(x_c)/r_c (the hoop rate at the centroid); no out-of-plane shear."""
    a = np.array([3.0, -2.0])  # m/s
    B = np.array([[1.5e3, -4.0e3], [2.5e3, -1.0e3]])  # 1/s
    v = a + fe.x @ B.T
    D, W = fe.velocity_gradient(fe.x, v)
    xc = fe.centroid()
    D_exp = np.zeros((fe.n_cells, 3, 3))
    W_exp = np.zeros((fe.n_cells, 3, 3))
    D_exp[:, :2, :2] = 0.5 * (B + B.T)
    W_exp[:, :2, :2] = 0.5 * (B - B.T)
    if mode == "axisymmetric":
        D_exp[:, 2, 2] = (a[0] + xc @ B[0]) / xc[:, 0]
    # Round-off: ∇v = Σ v_a ∇φ_a with |∇φ_a| ≤ 1/altitude, so the error is a few eps of
    # max|v|/altitude (the cancellation of the constant part a).
    l_alt, _ = fe.characteristic_lengths()
    scale = np.abs(v).max() / l_alt.min()
    np.testing.assert_allclose(D[:, :2, :2], D_exp[:, :2, :2], rtol=0, atol=32 * EPS * scale)
    np.testing.assert_allclose(W, W_exp, rtol=0, atol=32 * EPS * scale)
    # The hoop rate is a centroid average over r_c: a few eps relative.
    np.testing.assert_allclose(D[:, 2, 2], D_exp[:, 2, 2], rtol=16 * EPS,
                               atol=16 * EPS * np.abs(a).max() / xc[:, 0].min())
    np.testing.assert_array_equal(D[:, 2, :2], 0.0)
    np.testing.assert_array_equal(W[:, 2, :], 0.0)
    # D and W are symmetric and skew by construction (exactly).
    np.testing.assert_array_equal(D, D.transpose(0, 2, 1))
    np.testing.assert_array_equal(W, -W.transpose(0, 2, 1))


# -- internal force ------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_power_consistency(fe, seed):
    """Σ_nodes f_int·v = Σ_cells σ:D V_cell for random σ and v.

    The one-point UFL form is exact for P1 (the integrands are linear in r), so the discrete
    virtual power equals the cell-wise stress power with D from velocity_gradient (θθ rate
    v_r(x_c)/r_c, volume 2π r_c A): this pins the form to the strain-rate definition.
    """
    comm = fe.comm
    set_random_stress(fe, seed)
    v = 100.0 * global_random_nodes(fe, seed + 100)  # m/s
    fe.set_geometry()
    f = fe.internal_force()
    o = fe.owned_nodes()
    power_nodes = gsum(comm, np.einsum("ni,ni->n", f[o], v[o]))
    D, _ = fe.velocity_gradient(fe.x, v)
    sig = fe.state.cauchy()
    V = fe.cell_volume(fe.x)
    power_cells = gsum(comm, stress_power(sig, D) * V)
    # Round-off: relative to the sum of |terms| (random signs make the total much smaller).
    absD = np.abs(D)
    scale = gsum(comm, (np.abs(sig[:, 0, 0]) * absD[:, 0, 0] + np.abs(sig[:, 1, 1]) * absD[:, 1, 1]
                        + np.abs(sig[:, 2, 2]) * absD[:, 2, 2]
                        + 2 * np.abs(sig[:, 0, 1]) * absD[:, 0, 1]) * V)
    assert abs(power_nodes - power_cells) <= 256 * EPS * scale
    assert abs(power_cells) > 1e-3 * scale  # the identity is not trivially 0 = 0


def test_rigid_motion_does_no_work(fe, mode):
    """A rigid motion (plane strain: translation + rotation; axisymmetric: axial translation)
    has D = 0, so the internal force does no power on it."""
    comm = fe.comm
    set_random_stress(fe, seed=3)
    fe.set_geometry()
    f = fe.internal_force()
    if mode == "axisymmetric":
        v = np.zeros_like(fe.x)
        v[:, 1] = 10.0  # m/s along the axis
    else:
        omega = 2.0e3  # 1/s
        v = np.array([1.0, -2.0]) + omega * np.stack([-fe.x[:, 1], fe.x[:, 0]], axis=1)
    o = fe.owned_nodes()
    power = gsum(comm, np.einsum("ni,ni->n", f[o], v[o]))
    scale = gsum(comm, np.abs(f[o]).sum(axis=1) * np.abs(v[o]).max(axis=1))
    assert abs(power) <= 256 * EPS * scale
    D, _ = fe.velocity_gradient(fe.x, v)
    l_alt, _ = fe.characteristic_lengths()
    assert gmax(comm, D) <= 32 * EPS * np.abs(v).max() / l_alt.min()


# -- the explicit FE run ---------------------------------------------------------------------
def strip_scene(comm, length=20e-3, height=1e-3, n=200, v0=1.0):
    """A plane-strain strip moving at -v0 along x onto the wall x = 0; rollers top and
    bottom hold v_y = 0, so the strip is in uniaxial strain."""
    msh = dolfinx.mesh.create_rectangle(comm, [[0.0, 0.0], [length, height]],
                                        [n, max(1, round(n * height / length))],
                                        dolfinx.mesh.CellType.triangle,
                                        ghost_mode=dolfinx.mesh.GhostMode.none)
    tdim = msh.topology.dim
    ncells = msh.topology.index_map(tdim).size_local
    ct = _dolfinx.meshtags(msh, tdim, np.arange(ncells), np.ones(ncells))
    facets = dolfinx.mesh.locate_entities_boundary(
        msh, tdim - 1, lambda x: np.isclose(x[1], 0.0) | np.isclose(x[1], height))
    ft = _dolfinx.meshtags(msh, tdim - 1, facets, np.full(facets.size, 2))
    return Scene.from_dolfinx(msh, ct, ft, {1: Body(ELASTIC_STEEL, (-v0, 0.0))},
                              {2: "roller_y"}, mode="plane_strain",
                              walls=(RigidWall((0.0, 0.0), (1.0, 0.0)),))


def front_position(sim, v0):
    """Collective. Distance from the wall where the strip's speed has dropped by v0/2."""
    fe = sim.fe
    o = fe.owned_nodes()
    x, vx = fe.x[o, 0], fe.v[o, 0]
    slowed = x[np.abs(vx) < 0.5 * v0]
    return sim.comm.allreduce(float(slowed.max()) if slowed.size else 0.0, op=MPI.MAX)


def test_elastic_wave_speed():
    """The compression front runs at c_L = √((K + 4G/3)/ρ₀) within 2 %.

    Two front positions at 1.5 µs and 3 µs are differenced, so the start-up offset and the
    front's smearing over a few cells cancel; 1 m/s keeps the EOS linear.
    """
    comm = MPI.COMM_WORLD
    v0 = 1.0
    sim = Simulation(strip_scene(comm, v0=v0), Settings(end_time=3e-6, rest_fraction=None))
    positions = []
    for t_stop in (1.5e-6, 3.0e-6):
        sim.run(until=t_stop * (1 - 1e-12))
        positions.append((sim.t, front_position(sim, v0)))
    (t1, x1), (t2, x2) = positions
    c_measured = (x2 - x1) / (t2 - t1)
    cL = ELASTIC_STEEL.c_longitudinal
    assert abs(c_measured / cL - 1) < 0.02, (c_measured, cL)


def test_elastic_bounce_energy():
    """An elastic bar bouncing off the rigid wall keeps its total energy within 0.5 %."""
    comm = MPI.COMM_WORLD
    scene = taylor_scene(comm, 1, material=ELASTIC_STEEL, v0=50.0)
    sim = Simulation(scene, Settings(end_time=25e-6, rest_fraction=None))
    sim.run()
    # The bar has bounced: its momentum now points away from the wall.
    assert sim.momentum()[1] > 0.5 * abs(sim.history[0]["momentum_y"])
    assert sim.energy_error() < 5e-3


def test_erosion_is_booked():
    """Erosion's deletion books what it removes: after cells are deleted on one rank only
    (as happens when only one rank's cells fail), the mass, kinetic and internal energy
    they take are booked, the balance still closes within 1 % (the Taylor run's bound), and
    history rows keep being written on every rank (one collective per booked key, present
    only on the eroding rank, would hang there).

    The cells are deleted as the FE stage deletes eroded cells, through the public API:
    FESolid.deactivate, the booking into the model's ledger, update_mass and the boundary's
    change notice."""
    comm = MPI.COMM_WORLD
    sim = Simulation(taylor_scene(comm, 1), Settings(method="fe", end_time=10e-6,
                                                     rest_fraction=None,
                                                     history_interval=1e-7))
    for _ in range(50):
        sim.step()
    fe, ledger = sim.fe, sim.model.ledger
    mass0 = comm.allreduce(float(fe.mass[fe.owned_nodes()].sum()))
    cells = np.flatnonzero(fe.active)[:3] if comm.rank == 0 else np.zeros(0, np.int64)
    lost_local = float(fe.node_share[cells].sum())
    lost = fe.deactivate(cells)
    ledger.fe["eroded_kinetic"] += lost["kinetic"]
    ledger.fe["eroded_internal"] += lost["internal"]
    ledger.eroded_mass += lost["mass"]
    ledger.eroded_momentum += lost["momentum"]
    fe.update_mass()
    sim.model.boundary.changed()
    rows = len(sim.history)
    sim.run()
    assert len(sim.history) > rows
    total_lost = comm.allreduce(lost_local)
    mass1 = comm.allreduce(float(fe.mass[fe.owned_nodes()].sum()))
    # Mass: the node shares of the deleted cells, to round-off of the sums.
    assert abs((mass0 - mass1) - total_lost) < 1e-12 * mass0
    assert abs(comm.allreduce(ledger.eroded_mass) - total_lost) < 1e-12 * mass0
    assert sim.history[-1]["booked_eroded_kinetic"] > 0.0
    assert sim.energy_error() < 1e-2
