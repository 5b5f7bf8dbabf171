"""Tests of fesph_fenicsx.fe: lumped mass, active cells, strain rate and the internal-force form.

Collective-safe: every assertion compares global sums (comm.allreduce) or checks each rank's
own nodes against data broadcast from the owner, so the same file runs under mpirun -n 2.
Random nodal data are drawn per *global* node index, so owners and ghosts agree and serial
and parallel runs see the same fields.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from mpi4py import MPI

from fesph_fenicsx.fe import FESolid
from fesph_fenicsx.materials import TAYLOR_STEEL

EPS = np.finfo(np.float64).eps
EXTENT = (4e-3, 6e-3)  # m, (R or Lx, L or Ly) of the rectangle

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


def test_one_rank_mass_and_nodes_equal_the_nodal_sums(fe):
    """update_mass and nodes_of (compiled / indexed on one rank) equal bit for bit the
    nodal-sum forms they replace, after random deactivations that leave some nodes with
    no active cell; deactivate(report=False) takes the same cells out."""
    rng = np.random.default_rng(53 + fe.comm.rank)
    fe.node_share = fe.node_share * rng.uniform(0.5, 2.0, fe.node_share.shape)
    for frac in (0.0, 0.3, 0.8, 1.0):
        cells = np.flatnonzero(rng.uniform(size=fe.n_cells) < frac)
        fe.deactivate(cells, report=False)
        fe.update_mass()
        mass = fe.nodal_sum(fe.node_share * fe.active[:, None])
        has_cell = np.bincount(fe.cells[fe.active].ravel(), minlength=fe.n_nodes) > 0
        mass[~has_cell & (mass < 1e-12 * max(1e-300, mass.max(initial=0)))] = 0.0
        inv = np.where(mass > 0.0, 1.0 / np.where(mass > 0.0, mass, 1.0), 0.0)
        assert np.array_equal(fe.mass, mass) and np.array_equal(fe.inv_mass, inv)
        assert np.array_equal(fe.node_active, mass > 0.0)
        gone = ~fe.active
        ref = fe.nodal_sum(np.repeat(gone.astype(float)[:, None], 3, axis=1)) > 0.5
        assert np.array_equal(fe.nodes_of(gone), ref)
        assert not fe.active[cells].any()
    assert not fe.active.any() and not fe.node_active.any() and not fe.mass.any()
    before = fe.active.copy()
    assert fe.deactivate(np.zeros(0, dtype=np.int64), report=False) is None
    assert np.array_equal(fe.active, before)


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


def test_fused_kinematics_and_density_match_their_parts(fe):
    """FESolid.kinematics and density_and_viscosity (one compiled pass each) give bit for
    bit what the separate kernels and the NumPy viscosity composition give, on a moved
    and compressed mesh with some cells deactivated."""
    from fesph_fenicsx import constitutive

    rng = np.random.default_rng(31 + fe.comm.rank)
    x_old = fe.x.copy()
    x_new = fe.x * (1.0 - 0.05 * rng.uniform(size=fe.x.shape)) + 1e-6
    v = rng.standard_normal(fe.x.shape) * 100.0
    fe.state.rho[:] = fe.par.rho0 * rng.uniform(0.98, 1.1, fe.n_cells)
    fe.state.p[:] = rng.uniform(-1e8, 1e9, fe.n_cells)
    fe.active[::4] = False
    D, W, trD, area = fe.kinematics(x_old, x_new, v)
    D_ref, W_ref = fe.velocity_gradient(0.5 * (x_old + x_new), v)
    assert np.array_equal(D, D_ref) and np.array_equal(W, W_ref)
    assert np.array_equal(trD, D_ref[:, 0, 0] + D_ref[:, 1, 1] + D_ref[:, 2, 2])
    assert np.array_equal(area, fe.area(x_new))
    assert (trD < 0).any() and (trD > 0).any()
    rho_new, q = fe.density_and_viscosity(x_new, trD, 1.5, 0.06)
    rho_ref = np.where(fe.active, fe.cell_mass / np.maximum(fe.cell_volume(x_new), 1e-300),
                       fe.state.rho)
    _, lq = fe.characteristic_lengths(x_new)
    cb = constitutive.bulk_sound_speed(fe.state.rho, fe.state.p, fe.par)
    q_ref = constitutive.artificial_viscosity_numpy(rho_ref, lq, trD, cb, 1.5, 0.06)
    assert np.array_equal(rho_new, rho_ref)
    np.testing.assert_allclose(q, q_ref, rtol=1e-15, atol=0.0)


def test_update_cells_equals_the_separate_stages(fe):
    """FESolid.update_cells (kinematics, inverted-cell test, density, viscosity and the
    constitutive update in one compiled call) advances the active cells' state bit for bit as
    the separate stages do, on a moved and compressed mesh with some cells deactivated (they
    keep their state); with an inverted active cell or a density past the EOS limit it
    reports it and leaves the state alone."""
    import copy

    from fesph_fenicsx import constitutive

    rng = np.random.default_rng(57 + fe.comm.rank)
    x_old = fe.x.copy()
    fe.x = x_old * (1.0 - 0.05 * rng.uniform(size=fe.x.shape)) + 1e-6
    fe.v = rng.standard_normal(fe.x.shape) * 100.0
    fe.state.rho[:] = fe.par.rho0 * rng.uniform(0.98, 1.1, fe.n_cells)
    fe.state.p[:] = rng.uniform(-1e8, 1e9, fe.n_cells)
    set_random_stress(fe, 5, scale=3e8)
    fe.active[::4] = False
    dt, Cq, Cl = 2e-8, 1.5, 0.06
    start = copy.deepcopy(fe.state)

    D, W, trD_ref, _ = fe.kinematics(x_old, fe.x, fe.v)
    rho_new, q = fe.density_and_viscosity(fe.x, trD_ref, Cq, Cl)
    constitutive.update(fe.state, rho_new, D, W, dt, fe.par, q)
    ref = copy.deepcopy(fe.state)
    assert (ref.eps_p > start.eps_p).any()  # some cells yield: the return is exercised

    fe.state = copy.deepcopy(start)
    status, trD = fe.update_cells(x_old, dt, Cq, Cl)
    act = fe.active
    assert status == 0 and np.array_equal(trD[act], trD_ref[act]) and not trD[~act].any()
    for f in ref.FIELDS:  # the active cells as the stages leave them, the others as they were
        assert np.array_equal(getattr(fe.state, f)[act], getattr(ref, f)[act]), f
        assert np.array_equal(getattr(fe.state, f)[~act], getattr(start, f)[~act]), f

    def unchanged():
        return all(np.array_equal(getattr(fe.state, f), getattr(start, f)) for f in ref.FIELDS)

    # An inverted active cell (its first node pushed across the opposite edge).
    fe.state = copy.deepcopy(start)
    c = int(np.flatnonzero(fe.active)[0])
    a, b, d = fe.cells[c]
    x_bad = fe.x.copy()
    fe.x[a] = 2.0 * (0.5 * (fe.x[b] + fe.x[d])) - fe.x[a]
    assert fe.update_cells(x_old, dt, Cq, Cl)[0] == 1 and unchanged()
    fe.x = x_bad

    # A nodal field with the wrong number of rows is refused (the kernels do not check).
    for call in (lambda: fe.update_cells(x_old[:-1], dt, Cq, Cl),
                 lambda: fe.kinematics(x_old[:-1], fe.x, fe.v)):
        with pytest.raises(ValueError, match="x_old"):
            call()
    assert unchanged()

    # A density past the Mie-Grueneisen limit (a cell squeezed to 1 % of its volume).
    fe.state = copy.deepcopy(start)
    fe.cell_mass = fe.cell_mass.copy()
    fe.cell_mass[c] *= 100.0
    assert fe.update_cells(x_old, dt, Cq, Cl)[0] == 2 and unchanged()


def test_internal_force_with_prepacked_stress_equals_dolfinx_packing(fe):
    """The internal force assembled from stress written straight into pre-packed coefficient
    rows (the layout checked at setup) is bit for bit the one from DOLFINx's own packing of
    the stress function, with a random stress, deactivated cells and external forces; and the
    setup's layout check rejects a wrong cell-to-dof map."""
    from fesph_fenicsx import _dolfinx

    assert fe._packed is not None  # this DOLFINx packs the DG0 stress as expected
    set_random_stress(fe, 11)
    fe.state.p[:] = global_random_nodes(fe, 2, ())[fe.cells[:, 0]] * 1e8
    fe.active[1::5] = False
    fe.x = fe.x * (1.0 + 0.01 * global_random_nodes(fe, 4))
    fe.set_geometry()
    ext = global_random_nodes(fe, 6) * 1e3
    for external in (None, ext):
        fast = fe.internal_force(external)
        packed, fe._packed = fe._packed, None
        try:
            ref = fe.internal_force(external)
        finally:
            fe._packed = packed
        assert np.array_equal(fast, ref)
        assert gmax(fe.comm, ref) > 0.0
    if fe.n_cells > 1:
        wrong = np.roll(fe.sdof, 1)
        assert _dolfinx.packed_cell_coefficients(fe._L, fe._sig, wrong) is None


def test_node_mean_kernel_matches_numpy(fe):
    """FESolid.node_mean (compiled for (n, 2) float fields) gives bit for bit the NumPy
    expression, for all cells, an index list and a boolean mask, and other fields go the
    NumPy way."""
    rng = np.random.default_rng(37 + fe.comm.rank)
    field = rng.standard_normal((fe.n_nodes, 2)) * 1e-3
    c = fe.cells
    ref = (field[c[:, 0]] + field[c[:, 1]] + field[c[:, 2]]) / 3.0
    assert np.array_equal(fe.node_mean(field), ref)
    pick = rng.permutation(fe.n_cells)[: fe.n_cells // 3]
    assert np.array_equal(fe.node_mean(field, pick), ref[pick])
    mask = rng.uniform(size=fe.n_cells) < 0.5
    assert np.array_equal(fe.node_mean(field, mask), ref[mask])
    scalar = field[:, 0].copy()
    assert np.array_equal(fe.node_mean(scalar),
                          (scalar[c[:, 0]] + scalar[c[:, 1]] + scalar[c[:, 2]]) / 3.0)
    assert np.array_equal(fe.centroid(), fe.node_mean(fe.x))
    with pytest.raises(IndexError):  # bad cells still fail as NumPy indexing does
        fe.node_mean(field, np.array([fe.n_cells]))
    with pytest.raises(IndexError):
        fe.node_mean(field, np.ones(fe.n_cells + 1, dtype=bool))


def test_stress_columns_kernel_matches_stress_for_forces(fe):
    """The compiled fill of the stress function equals stress_for_forces, dof by dof."""
    from fesph_fenicsx.fe import _stress_columns_kernel

    rng = np.random.default_rng(32 + fe.comm.rank)
    s = rng.standard_normal((fe.n_cells, 3, 3)) * 1e8
    fe.state.sdev[:] = 0.5 * (s + s.transpose(0, 2, 1))
    fe.state.p[:] = rng.standard_normal(fe.n_cells) * 1e9
    fe.state.q[:] = np.abs(rng.standard_normal(fe.n_cells)) * 1e7
    fe.active[1::3] = False
    out = np.full((fe.sdof.max() + 1, 4), np.nan)
    _stress_columns_kernel(fe.state.sdev, fe.state.p, fe.state.q, fe.active, fe.sdof, out)
    assert np.array_equal(out[fe.sdof], fe.stress_for_forces())
