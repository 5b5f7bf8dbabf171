"""Oracles of the FE kernels (fesph_fenicsx.fe.kernels, fesph_fenicsx._dolfinx.CellValuesForm)
against plain NumPy and against DOLFINx's own assembly.

The cell geometry, node means, velocity gradient, stable step, stress columns and the
cells' step (``cell_update``) are held to NumPy statements of the formulas of their
docstrings; the internal-force assembly from pre-packed cell values to DOLFINx's standard
``assemble_vector`` of the same form. Tolerances are a few eps of the magnitude of the terms
of each result (stated per check); they do not depend on the partition.

Every test builds the same small distorted rectangle on every rank (collective) and checks
each rank's own cells and nodes, so it runs unchanged under mpirun.
"""

from __future__ import annotations

import math

import dolfinx.fem
import numpy as np
import pytest
import ufl

from fesph_fenicsx import _dolfinx
from fesph_fenicsx.constitutive import PointState
from fesph_fenicsx.fe import FESolid, kernels
from fesph_fenicsx.materials import STEEL, PointParameters

from . import oracle_numpy as ref

EPS, TOL = ref.EPS, ref.TOL
EXTENT = (4e-3, 6e-3)  # m
VISC = (1.5, 0.06)  # (C_q, C_l) of the bulk viscosity, 1


@pytest.fixture
def fe(make_scene, mode) -> FESolid:
    """Collective. A distorted 5 × 7 rectangle of STEEL (it fails at ε̄ᵖ = 0.9)."""
    return FESolid(make_scene(mode, n=(5, 7), extent=EXTENT, distorted=True, material=STEEL),
                   [STEEL])


def node_table(fe: FESolid, seed: int, columns: int) -> np.ndarray:
    """Random values per input-mesh node: the same on the owner and ghost copies of a node
    and on any partition."""
    n_input = fe.comm.allreduce(int(fe.input_node.max(initial=-1)), op=max_op()) + 1
    return np.random.default_rng(seed).normal(size=(n_input, columns))[fe.input_node]


def max_op():
    from mpi4py import MPI
    return MPI.MAX


def moved(fe: FESolid, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Node positions moved by a random ~2 % of the cell size (cells stay valid, r = 0 stays
    on the axis) and random velocities (~100 m/s)."""
    t = node_table(fe, seed, 4)
    x = fe.x + 0.02 * 1e-3 * t[:, :2]
    x[:, 0] = np.where(fe.x[:, 0] == 0.0, 0.0, x[:, 0])
    return np.ascontiguousarray(x), np.ascontiguousarray(100.0 * t[:, 2:])


def geometry(fe: FESolid, x: np.ndarray) -> dict:
    """The cell geometry in NumPy (FESolid's docstrings) and the term magnitudes."""
    p = x[fe.cells]
    t1 = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
    t2 = (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1])
    area2 = t1 - t2
    a = 0.5 * np.abs(area2)
    edges = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]], axis=1)
    rc = p[:, :, 0].sum(axis=1) / 3.0
    return {"area2": area2, "area": 0.5 * fe.orientation * area2,
            "volume": 2.0 * math.pi * rc * a if fe.axisymmetric else a,
            "altitude": 2.0 * a / np.sqrt((edges**2).sum(axis=2).max(axis=1)),
            "sqrt_area": np.sqrt(a), "area_terms": 0.5 * (np.abs(t1) + np.abs(t2))}


def velocity_gradient(fe: FESolid, x: np.ndarray, v: np.ndarray):
    """(D, W, the magnitude max|v| Σ|∇φ| of L's terms) with L = Σ_a v_a ⊗ ∇φ_a,
    ∇φ_a = (y_b − y_c, x_c − x_b)/(2A); axisymmetric D_θθ = v̄_r/r̄ at the centroid."""
    p, u = x[fe.cells], v[fe.cells]
    area2 = geometry(fe, x)["area2"]
    grad = np.empty((fe.n_cells, 3, 2))
    for k in range(3):
        b, c = (k + 1) % 3, (k + 2) % 3
        grad[:, k, 0] = p[:, b, 1] - p[:, c, 1]
        grad[:, k, 1] = p[:, c, 0] - p[:, b, 0]
    grad /= area2[:, None, None]
    L = np.einsum("nai,naj->nij", u, grad)
    D, W = np.zeros((fe.n_cells, 3, 3)), np.zeros((fe.n_cells, 3, 3))
    D[:, :2, :2] = 0.5 * (L + L.transpose(0, 2, 1))
    W[:, :2, :2] = 0.5 * (L - L.transpose(0, 2, 1))
    if fe.axisymmetric:
        D[:, 2, 2] = u[:, :, 0].mean(axis=1) / p[:, :, 0].mean(axis=1)
    scale = np.abs(u).max(axis=(1, 2)) * np.abs(grad).sum(axis=1).max(axis=1)
    return D, W, scale


def assert_close(got, want, atol, what: str) -> None:
    """|got − want| ≤ atol entrywise (atol broadcast against the entries)."""
    err = np.abs(np.asarray(got) - np.asarray(want))
    atol = np.broadcast_to(atol, err.shape)
    ok = err <= atol
    k = int(np.argmax(np.where(ok, 0.0, err / np.where(atol > 0, atol, 1e-300))))
    assert ok.all(), (f"{what}: {np.count_nonzero(~ok)} of {ok.size} off, e.g. entry {k}: "
                      f"{err.ravel()[k]:.3g} against {atol.ravel()[k]:.3g}")


def test_cell_geometry_and_node_means_match_numpy(fe):
    """cell_values (signed area, volume, smallest altitude, √|A|) and node_means (all cells,
    an index list, a mask) against NumPy on a moved mesh. Tolerance: the area is a difference
    of two products, at 4 eps of their magnitudes; the volume, altitude and √A a few
    roundings more, 8 eps relative; a node mean adds three values, 2 eps of the largest."""
    x, v = moved(fe, 11)
    g = geometry(fe, x)
    assert_close(fe.area(x), g["area"], 4 * EPS * g["area_terms"], "area")
    vol_terms = g["area_terms"] * (2.0 * math.pi * x[fe.cells][:, :, 0].mean(axis=1)
                                   if fe.axisymmetric else 1.0)
    assert_close(fe.cell_volume(x), g["volume"], 8 * EPS * vol_terms, "volume")
    alt, sq = fe.characteristic_lengths(x)
    assert_close(alt, g["altitude"], 8 * EPS * g["altitude"] * g["area_terms"]
                 / (0.5 * np.abs(g["area2"])), "altitude")
    assert_close(sq, g["sqrt_area"], 4 * EPS * np.sqrt(g["area_terms"]), "sqrt area")
    assert np.all(g["area"] > 0.0)  # the moved cells keep their orientation
    # The default positions are the solid's own: its initial area.
    assert_close(fe.area(), fe.area0, 4 * EPS * fe.area0, "area0")
    rng = np.random.default_rng(12 + fe.comm.rank)
    c = fe.cells
    mean = (v[c[:, 0]] + v[c[:, 1]] + v[c[:, 2]]) / 3.0
    pick = rng.permutation(fe.n_cells)[: fe.n_cells // 3]
    mask = rng.uniform(size=fe.n_cells) < 0.5
    atol = 2 * EPS * np.abs(v).max()
    for which, want in ((None, mean), (pick, mean[pick]), (mask, mean[mask])):
        assert_close(fe.node_mean(v, which), want, atol, "node mean")
    assert_close(fe.centroid(x), x[c].mean(axis=1), 2 * EPS * np.abs(x).max(), "centroid")


def test_velocity_gradient_matches_numpy(fe):
    """velocity_gradient against NumPy: L = Σ_a v_a ⊗ ∇φ_a is a sum of three terms in an
    order einsum chooses, so D and W agree at TOL of the terms' magnitude; the hoop rate is
    a ratio of node means, 4 eps relative; the out-of-plane shear is exactly 0."""
    x, v = moved(fe, 13)
    D, W = fe.velocity_gradient(x, v)
    D_ref, W_ref, scale = velocity_gradient(fe, x, v)
    atol = TOL * scale[:, None, None]
    assert np.all(np.abs(D[:, :2, :2] - D_ref[:, :2, :2]) <= atol)
    assert np.all(np.abs(W - W_ref) <= atol)
    assert np.all(np.abs(D[:, 2, 2] - D_ref[:, 2, 2]) <= 4 * EPS * np.abs(D_ref[:, 2, 2]))
    np.testing.assert_array_equal(D[:, :2, 2], 0.0)
    np.testing.assert_array_equal(D[:, 2, :2], 0.0)


def stable_step(fe: FESolid, rho, p, trD, Cq, Cl) -> float:
    """min over the active cells of l/(Q + √(Q² + c_L²)), Q = C_l c_b + C_q² l max(−tr D, 0),
    c_L² = c_b² + 4G/(3ρ), l the smallest altitude; inf for none (np.min lets NaN through)."""
    l_alt = geometry(fe, fe.x)["altitude"]
    cb = ref.bulk_sound_speed(rho, p, fe.par)
    cL = np.sqrt(cb * cb + 4.0 * fe.par.G / (3.0 * rho))
    Q = Cl * cb + Cq**2 * l_alt * np.maximum(-trD, 0.0)
    return float(np.min((l_alt / (Q + np.sqrt(Q * Q + cL * cL)))[fe.active], initial=np.inf))


def test_stable_step_matches_numpy(fe):
    """kernels.stable_step against NumPy, for both viscosity settings, with inactive cells
    (the smallest one among them), a NaN in an active cell (NaN) and no active cell (inf);
    and its finite-force flag against np.isfinite. One min over a few terms per cell: a few
    roundings, 8 eps relative."""
    rng = np.random.default_rng(17 + fe.comm.rank)
    n = fe.n_cells
    rho = STEEL.rho0 * rng.uniform(0.9, 1.2, n)
    p = ref.pressure(rho, rng.uniform(0.0, 1e5, n), fe.par)
    trD = rng.normal(scale=1e5, size=n)
    f = rng.normal(size=fe.x.shape)

    def step(visc):
        return kernels.stable_step(fe.mesh, fe.active, rho, p, fe.par.table, trD, visc, f)

    for visc in (VISC, (0.0, 0.0)):
        dt, ok = step(visc)
        assert ok and dt == pytest.approx(stable_step(fe, rho, p, trD, *visc), rel=8 * EPS)
    fe.active[np.argmin(geometry(fe, fe.x)["altitude"])] = False
    fe.active[::5] = False
    assert step(VISC)[0] == pytest.approx(stable_step(fe, rho, p, trD, *VISC), rel=8 * EPS)
    f[-1, 1] = np.inf
    assert not step(VISC)[1]
    rho[np.flatnonzero(fe.active)[-1]] = math.nan
    assert math.isnan(step(VISC)[0]) and math.isnan(stable_step(fe, rho, p, trD, *VISC))
    fe.active[:] = False
    assert step(VISC)[0] == math.inf == stable_step(fe, rho, p, trD, *VISC)


def test_stress_columns_match_numpy(fe):
    """kernels.stress_columns (the rows the force form reads) against the Cauchy stress with
    q of the active cells, zero for the others, into shuffled rows: each entry is one
    product and one subtraction, the same in NumPy: exact."""
    rng = np.random.default_rng(32 + fe.comm.rank)
    st, n = fe.state, fe.n_cells
    s = rng.standard_normal((n, 3, 3)) * 1e8
    st.sdev[:] = 0.5 * (s + s.transpose(0, 2, 1))
    st.p[:] = rng.standard_normal(n) * 1e9
    st.q[:] = np.abs(rng.standard_normal(n)) * 1e7
    fe.active[1::3] = False
    sig = st.sdev.copy()
    for a in range(3):
        sig[:, a, a] -= st.p + st.q
    want = np.stack([sig[:, 0, 0], sig[:, 1, 1], sig[:, 2, 2], sig[:, 0, 1]], axis=1)
    want[~fe.active] = 0.0
    np.testing.assert_array_equal(fe.stress_for_forces(), want)
    rows = rng.permutation(n).astype(np.int64)
    out = np.full((n, 4), np.nan)
    kernels.stress_columns(st.sdev, st.p, st.q, fe.active, rows, out)
    np.testing.assert_array_equal(out[rows], want)


def copy_state(st: PointState) -> PointState:
    return PointState(*(a.copy() for a in (*st.arrays, *st.history)))


def step_data(fe: FESolid, seed: int):
    """A compressed, moved mesh with random velocities and a random state (yielding
    deviators, pressures of both signs, plastic strains near the failure strain), some cells
    inactive and some failed: (x_old, x, v, state)."""
    rng = np.random.default_rng(seed + fe.comm.rank)
    x_old, v = moved(fe, seed)
    x = np.ascontiguousarray(x_old * (1.0 - 0.03 * (1.0 + node_table(fe, seed + 1, 2))))
    x[:, 0] = np.where(x_old[:, 0] == 0.0, 0.0, x[:, 0])
    n, st = fe.n_cells, fe.state
    st.rho[:] = fe.par.rho0 * rng.uniform(0.98, 1.1, n)
    st.e[:] = rng.uniform(0.0, 1e5, n)
    st.p[:] = ref.pressure(st.rho, st.e, fe.par)
    a = rng.normal(size=(n, 3, 3))
    st.sdev[:] = ref.deviator(0.5 * (a + a.transpose(0, 2, 1))) * 0.8 * STEEL.Y0
    st.eps_p[:] = rng.uniform(0.85, 0.9, n)
    fe.active[::4] = False
    fe.failed[2::5] = True
    return x_old, x, v


def test_cell_update_matches_the_numpy_composition(fe):
    """kernels.cell_update (through FESolid.update_cells) against its NumPy composition:
    D, W at the mid-step geometry ½(xⁿ + xⁿ⁺¹), tr D and the signed areas at xⁿ⁺¹ (TOL of
    their terms), ρⁿ⁺¹ = m/V (4 eps relative), the bulk viscosity with l = √|A| and c_b of
    the old state (TOL of q plus its sensitivity to tr D's round-off), then the constitutive
    update of the active cells with those inputs (the update oracle's tolerances); inactive
    cells keep their state exactly; erosion: failed cells with area ratio < 0.05 leave (here
    by a larger A₀), cells reaching the failure strain fail."""
    x_old, x, v = step_data(fe, 57)
    start = copy_state(fe.state)
    active0, failed0 = fe.active.copy(), fe.failed.copy()
    area0 = fe.area0.copy()
    squeeze = np.flatnonzero(active0 & failed0)[:2]
    area0[squeeze] *= 30.0  # these failed cells are at 1/30 of their "initial" area
    n, dt = fe.n_cells, 2e-8
    buffers = (np.empty((n, 3, 3)), np.empty((n, 3, 3)), np.empty(n), np.empty(n))
    fe.x, fe.v = x, v
    fe.area0 = area0
    inverted, eos, gone = fe.update_cells(x_old, dt, VISC, True, buffers)
    newly_failed = fe.comm.allreduce(int((fe.failed & ~failed0).sum()))  # (collective first)
    assert inverted == -1 and eos == -1
    np.testing.assert_array_equal(gone, squeeze)
    np.testing.assert_array_equal(fe.active, active0 & ~np.isin(np.arange(n), squeeze))
    act = fe.active
    D, W, trD, area = buffers
    # kinematics at the mid-step geometry, areas at the new one
    D_ref, W_ref, scale = velocity_gradient(fe, 0.5 * (x_old + x), v)
    atol = TOL * scale[act, None, None]
    assert np.all(np.abs(D[act, :2, :2] - D_ref[act, :2, :2]) <= atol)
    assert np.all(np.abs(W[act] - W_ref[act]) <= atol)
    trD_scale = 3 * scale + np.abs(D_ref[:, 2, 2])
    assert_close(trD[act], np.trace(D_ref, axis1=1, axis2=2)[act], TOL * trD_scale[act], "trD")
    np.testing.assert_array_equal(trD[~act], 0.0)
    g = geometry(fe, x)
    assert_close(area[act], g["area"][act], 4 * EPS * g["area_terms"][act], "area")
    # density and viscosity
    st = fe.state
    rho_ref = fe.cell_mass / g["volume"]
    assert_close(st.rho[act], rho_ref[act], 4 * EPS * rho_ref[act], "density")
    cb = ref.bulk_sound_speed(start.rho, start.p, fe.par)
    length = g["sqrt_area"]
    q_ref = ref.artificial_viscosity(rho_ref, length, np.trace(D_ref, axis1=1, axis2=2), cb,
                                     *VISC)
    dq = rho_ref * length * (2 * VISC[0] ** 2 * length * np.abs(trD) + VISC[1] * cb)
    assert_close(st.q[act], q_ref[act], TOL * (np.abs(q_ref) + dq * trD_scale)[act], "q")
    assert (q_ref[act] > 0).any() and (q_ref[act] == 0).any()
    # the constitutive update of the active cells from their inputs
    want = PointState(*(a[act].copy() for a in (*start.arrays, *start.history)))
    failed_act = failed0[act]
    par = PointParameters(fe.par.table[:, act])
    ref.update(want, st.rho[act], D[act], W[act], dt, par, st.q[act], failed_act)
    got = PointState(*(a[act] for a in (*st.arrays, *st.history)))
    ref.assert_update_close(got, want, PointState(*(a[act] for a in (*start.arrays,
                                                                     *start.history))),
                            st.rho[act], D[act], W[act], dt, par, st.q[act])
    assert (want.eps_p > start.eps_p[act]).any()  # the return map is exercised
    for name, a, b in zip(("rho", "e", "p", "sdev", "eps_p", "q"),
                          (*st.arrays, *st.history), (*start.arrays, *start.history)):
        np.testing.assert_array_equal(a[~act], b[~act], err_msg=name)
    # erosion: the cells of the failure strain fail now, the others keep their flag
    np.testing.assert_array_equal(fe.failed, failed0 | (act & (st.eps_p >= STEEL.failure_strain)))
    assert newly_failed > 0


def test_cell_update_reports_like_numpy(fe):
    """The cells' step reports the first active cell that inverted (area ratio ≤ 0; here a
    cell whose reference orientation is flipped) and goes on, and the first active cell
    whose m/V is past the EOS limit (then nothing of the state is written), as the NumPy
    tests of the signed areas and of check_compression find them."""
    x_old, x, v = step_data(fe, 61)
    fe.failed[:] = False
    n = fe.n_cells
    buffers = (np.empty((n, 3, 3)), np.empty((n, 3, 3)), np.empty(n), np.empty(n))
    act = np.flatnonzero(fe.active)
    orientation = fe.orientation.copy()
    orientation[act[len(act) // 2:]] *= -1.0  # these cells now count as inverted
    fe.orientation, fe.x, fe.v = orientation, x, v

    def step():
        return fe.update_cells(x_old, 2e-8, VISC, True, buffers)

    start = copy_state(fe.state)
    g = geometry(fe, x)
    ratio = 0.5 * orientation * g["area2"] / fe.area0
    inverted, eos, gone = step()
    assert inverted == int(np.flatnonzero(fe.active & (ratio <= 0.0))[0]) == act[len(act) // 2]
    assert eos == -1 and gone.size == 0
    assert not np.array_equal(fe.state.e[act], start.e[act])  # the step went on
    fe.state = copy_state(start)
    fe.cell_mass = fe.cell_mass.copy()
    fe.cell_mass[act[-3:]] *= 100.0  # squeezed to 1 % of their volume
    fe.cell_mass[act[1]] *= 1.001  # and one a little denser
    rho_new = np.where(fe.active, fe.cell_mass / g["volume"], fe.state.rho)
    bad = fe.active & ref.past_limit(rho_new, fe.par)
    inverted, eos, gone = step()
    assert eos == int(np.flatnonzero(bad)[0]) == act[-3]
    for a, b in zip((*fe.state.arrays, *fe.state.history), (*start.arrays, *start.history)):
        np.testing.assert_array_equal(a, b)


def force_form(fe: FESolid, fn):
    """∫σ:∇w dV of a DG0 stress ``fn`` (rr, zz, θθ, rz) with one-point quadrature, written
    here from ALGORITHM.md §3.1 (axisymmetric: 2π r dA and the hoop term σ_θθ w_r/r)."""
    w = ufl.TestFunction(fe.V)
    dxq = ufl.dx(metadata={"quadrature_degree": 1})
    plane = fn[0] * w[0].dx(0) + fn[1] * w[1].dx(1) + fn[3] * (w[0].dx(1) + w[1].dx(0))
    if fe.axisymmetric:
        r = ufl.SpatialCoordinate(fe.msh)[0]
        return _dolfinx.form(2.0 * math.pi * (plane * r + fn[2] * w[0]) * dxq)
    return _dolfinx.form(plane * dxq)


def test_cell_values_form_equals_dolfinx_assembly(fe):
    """_dolfinx.CellValuesForm, assembled from values written per cell into its pre-packed
    array, equals dolfinx.fem.assemble_vector of the same form with the values in the DG0
    function (DOLFINx packs them itself): the same generated kernel on the same data in the
    same cell loop, so exactly. And FESolid.internal_force (with an external force) equals
    that standard assembly of the stress (reverse and forward scattered under MPI) at
    64 eps of the largest force: each nodal force sums ≤ 8 cell contributions of its own
    compiled form."""
    rng = np.random.default_rng(71 + fe.comm.rank)
    fe.x, _ = moved(fe, 71)
    fe.set_geometry()
    S = _dolfinx.dg0_vector_space(fe.msh, 4)
    fn = dolfinx.fem.Function(S)
    L = force_form(fe, fn)
    cell_dofs = np.ascontiguousarray(_dolfinx.cell_dofs(S)[: fe.n_cells, 0], dtype=np.int64)
    packed = _dolfinx.CellValuesForm(L, fn, cell_dofs)
    values = rng.normal(size=(fe.n_cells, 4)) * 1e9
    packed.cell_values[:] = values
    got = np.zeros(fe.V.dofmap.index_map.size_local * 2 + fe.V.dofmap.index_map.num_ghosts * 2)
    packed.assemble(got)
    fn.x.array.reshape(-1, 4)[cell_dofs] = values
    want = dolfinx.fem.assemble_vector(L).array
    # The solid's internal force against the standard assembly of its stress (collective).
    st = fe.state
    s = rng.standard_normal((fe.n_cells, 3, 3)) * 1e8
    st.sdev[:] = 0.5 * (s + s.transpose(0, 2, 1))
    st.p[:] = rng.standard_normal(fe.n_cells) * 1e9
    fe.active[::3] = False
    external = node_table(fe, 72, 2) * 1e3
    f = fe.internal_force(external)
    fn.x.array.reshape(-1, 4)[cell_dofs] = fe.stress_for_forces()
    b = dolfinx.fem.assemble_vector(L)
    b.array[:] -= external.ravel()
    if fe.comm.size > 1:
        _dolfinx.scatter_reverse_add(b)
        _dolfinx.scatter_forward(b)
    f_want = b.array.reshape(-1, 2)
    scale = fe.comm.allreduce(float(np.abs(f_want).max()), op=max_op())
    np.testing.assert_array_equal(got, want)
    assert np.abs(want).max() > 0.0
    assert_close(f, f_want, 64 * EPS * scale, "internal force")
