"""SPH (ALGORITHM.md §3.2): the kernel, the corrected derivative of eq. (1) on linear
fields, the symmetric form's conservation, ghosts in the sums; the elastic wave speed and a
free two-body collision run with the solver.

Particles are replicated on every rank, so every global quantity read here (positions,
velocities, momentum) is the same on all ranks without a reduction.
"""

from __future__ import annotations

import dolfinx.mesh
import numpy as np
import pytest
from conftest import DX, make_block, run_with_drift_bound
from mpi4py import MPI

from fesph_fenicsx import _dolfinx, sph
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.scene import Body, RigidWall, Scene
from fesph_fenicsx.solver import Settings, Simulation

MODES = ("axisymmetric", "plane_strain")
ELASTIC_STEEL = TAYLOR_STEEL.replace(name="elastic_steel", Y0=1e15)


@pytest.fixture(params=MODES)
def mode(request) -> str:
    return request.param


def split_block(ps: sph.ParticleSet, cut: float = 5 * DX):
    """The block's particles below y = cut as real particles, the others as ghosts:
    (indices of the real ones, the real ParticleSet, the GhostSet)."""
    real = ps.x[:, 1] < cut
    sl, gi = np.flatnonzero(real), np.flatnonzero(~real)
    sub = sph.ParticleSet()
    sub.append(m=ps.m[sl], rho=ps.rho[sl], rho0=ps.rho0[sl], x=ps.x[sl], v=ps.v[sl],
               h=ps.h[sl], h0=ps.h0[sl], sdev=ps.sdev[sl], p=ps.p[sl], q=ps.q[sl],
               c=ps.c[sl])
    ghosts = sph.GhostSet.checked(x=ps.x[gi], v=ps.v[gi], m=ps.m[gi], rho=ps.rho[gi],
                                  h=ps.h[gi], c=ps.c[gi], sdev=ps.sdev[gi], p=ps.p[gi],
                                  q=ps.q[gi], ids=gi)
    return sl, sub, ghosts


# -- kernel ------------------------------------------------------------------------------
def test_kernel_normalised_nonnegative_compact():
    """∫W dA = 1, W ≥ 0, W = 0 beyond 2h and W > 0 inside."""
    h = 2.0e-3
    dA = (h / 50.0) ** 2
    s = np.arange(-2.2 * h, 2.2 * h, h / 50.0) + h / 100.0  # cell centres, symmetric
    X, Y = np.meshgrid(s, s, indexing="ij")
    r = np.hypot(X, Y).ravel()
    W = sph.kernel_W(r, np.full_like(r, h))
    # Midpoint rule on a lattice 100 cells per support diameter; W is C², the quadrature
    # error is far below 1e-3.
    assert abs(W.sum() * dA - 1.0) < 1.0e-3
    assert np.all(W >= 0.0)
    assert np.all(W[r >= 2.0 * h] == 0.0)
    assert np.all(W[r < 1.99 * h] > 0.0)


def test_kernel_gradient_antisymmetric_and_consistent():
    """∇ᵢWᵢⱼ = −∇ⱼWⱼᵢ exactly, zero outside the support, and the derivative of W."""
    rng = np.random.default_rng(1)
    h = np.full(200, 1.0e-3)
    dx = rng.uniform(-2.5e-3, 2.5e-3, (200, 2))
    g_ij = sph.kernel_gradW(dx, h)
    g_ji = sph.kernel_gradW(-dx, h)
    np.testing.assert_array_equal(g_ij, -g_ji)  # exact: only the sign of dx changes
    r = np.hypot(dx[:, 0], dx[:, 1])
    assert np.all(g_ij[r >= 2.0e-3] == 0.0)
    # central finite difference of W along x; error O(δ²) ≈ 1e-8 relative to max |∇W|
    d = 1.0e-8
    fd = (sph.kernel_W(np.hypot(dx[:, 0] + d, dx[:, 1]), h)
          - sph.kernel_W(np.hypot(dx[:, 0] - d, dx[:, 1]), h)) / (2 * d)
    inside = r < 1.9e-3
    scale = np.max(np.abs(g_ij))
    np.testing.assert_allclose(g_ij[inside, 0], fd[inside], atol=1.0e-5 * scale)


# -- the corrected derivative (eq. 1) --------------------------------------------------------
def _set_linear_velocity(ps, a, B):
    ps.v = a[None, :] + ps.x @ B.T  # v_a = a_a + B_ab x_b, so L = B


def test_corrected_gradient_exact_for_linear_field(mode):
    """Eq. (1) reproduces the gradient of a linear velocity field exactly, inside and at the
    free surface (axisymmetric: with the mirrors, for the fields the axis symmetry allows)."""
    ps = make_block(mode, jitter=0.3, seed=3)
    opt = sph.SPHOptions()
    if mode == "axisymmetric":
        # Near the axis the mirrors carry (−v_r, v_z): the sum sees the field the axis
        # symmetry implies, which is linear only if v_r = b r and v_z = a + c z.
        B_axis = np.array([[3.0e3, 0.0], [0.0, -1.5e3]])  # 1/s
        _set_linear_velocity(ps, np.array([0.0, 7.0]), B_axis)
        r = sph.compute_rates(ps, mode, opt)
        assert r.n_mirrors > 0 and not r.fallback.any()
        # round-off: O(30) terms of size |B|·|A| with A ≈ I; 1e-10 leaves a wide margin
        np.testing.assert_allclose(r.L, np.broadcast_to(B_axis, r.L.shape),
                                   atol=1.0e-10 * np.abs(B_axis).max())
        np.testing.assert_allclose(r.D[:, 2, 2], ps.v[:, 0] / ps.x[:, 0], rtol=1.0e-12)
    B = np.array([[2.0e3, -1.0e3], [4.0e3, 5.0e2]])  # 1/s, general linear field
    _set_linear_velocity(ps, np.array([3.0, -2.0]), B)
    r = sph.compute_rates(ps, mode, opt)
    assert not r.fallback.any()
    # every particle whose support does not reach a mirror: interior and free surface
    far = ps.x[:, 0] > opt.support * ps.h.max() if mode == "axisymmetric" else slice(None)
    L = r.L[far]
    assert L.shape[0] > 20
    np.testing.assert_allclose(L, np.broadcast_to(B, L.shape), atol=1.0e-10 * np.abs(B).max())
    np.testing.assert_allclose(r.W[far][:, 0, 1], 0.5 * (B[0, 1] - B[1, 0]),
                               atol=1.0e-10 * np.abs(B).max())
    # continuity: dρ/dt = −ρ tr D
    np.testing.assert_allclose(r.drho_dt, -ps.rho * np.trace(r.D, axis1=1, axis2=2),
                               rtol=1.0e-14)
    # the free surface is really included (particles on the block boundary)
    edge = (ps.x[:, 1] < DX) | (ps.x[:, 1] > 9 * DX)
    assert np.any(edge & (far if mode == "axisymmetric" else True))


def test_corrected_divergence_exact_for_linear_stress():
    """Corrected momentum form: ∇·σ of a linear stress field is exact (v = 0: no Π)."""
    ps = make_block("plane_strain", jitter=0.3, seed=4)
    x, y = ps.x[:, 0], ps.x[:, 1]
    a, b, c = 2.0e11, -1.0e11, 5.0e10  # Pa/m
    ps.p = -(a * x + b * y)  # σ_xx = σ_yy = a x + b y (pure pressure part)
    s = np.zeros((ps.n, 3, 3))
    s[:, 0, 1] = s[:, 1, 0] = c * (x + y)
    ps.sdev = s
    r = sph.compute_rates(ps, "plane_strain", sph.SPHOptions(momentum_form="corrected"))
    expect = np.stack([(a + c) / ps.rho, (c + b) / ps.rho], axis=1)
    np.testing.assert_allclose(r.dv_dt, expect, atol=1.0e-10 * np.abs(expect).max())


# -- conservation ---------------------------------------------------------------------------
def test_symmetric_form_conserves_momentum_and_energy_plane_strain():
    """The symmetric form's pair forces are equal and opposite and its pairwise energy rate
    closes Σ mᵢ(vᵢ·aᵢ + deᵢ/dt) = 0; the viscous heating is ≥ 0 and acts."""
    ps = make_block("plane_strain", seed=5, random_state=True)
    r = sph.compute_rates(ps, "plane_strain", sph.SPHOptions())
    f = ps.m[:, None] * r.dv_dt
    # Pairwise antisymmetric terms cancel up to round-off: a few ε times Σ|mᵢ aᵢ|.
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1.0e-13 * np.abs(f).sum())
    power = ps.m * (np.einsum("ni,ni->n", ps.v, r.dv_dt) + r.de_dt)
    scale = np.abs(ps.m * np.einsum("ni,ni->n", ps.v, r.dv_dt)).sum()
    assert abs(power.sum()) < 1.0e-12 * scale
    assert np.all(r.de_visc_dt >= 0.0)
    assert np.any(r.de_visc_dt > 0.0)


def test_ghosts_give_but_do_not_receive(mode):
    """Splitting a block into real particles and ghosts leaves the real particles' rates."""
    ps = make_block(mode, seed=7, random_state=True)
    full = sph.compute_rates(ps, mode)
    sl, sub, ghosts = split_block(ps)
    part = sph.compute_rates(sub, mode, ghosts=ghosts)
    assert part.n_ghosts == len(ghosts) == ps.n - sl.size
    for name in ("D", "dv_dt"):
        u, w = getattr(full, name)[sl], getattr(part, name)
        np.testing.assert_allclose(w, u, atol=1.0e-11 * np.abs(u).max(), err_msg=name)


def test_ghost_reaction_conserves_momentum_and_energy():
    """Plane strain: with the ghosts' reaction (Rates.ghost_force) applied to the ghosts,
    the pair forces conserve momentum, and the particles take the whole work of the pairs
    they form with ghosts, so Σ m(v·a + de/dt) + Σ F_g·v_g = 0 — both to round-off
    (a few ulp of the sum of the absolute terms)."""
    mode = "plane_strain"
    ps = make_block(mode, seed=7, random_state=True)
    _, sub, ghosts = split_block(ps)
    r = sph.compute_rates(sub, mode, sph.SPHOptions(), ghosts=ghosts)
    f_p = sub.m[:, None] * r.dv_dt
    assert np.abs(r.ghost_force).max() > 0.0
    mom = f_p.sum(axis=0) + r.ghost_force.sum(axis=0)
    assert np.abs(mom).max() < 1e-12 * np.abs(f_p).sum(), mom
    power = (np.einsum("ni,ni->n", f_p, sub.v) + sub.m * r.de_dt).sum() + np.einsum(
        "ni,ni->", r.ghost_force, np.asarray(ghosts.v))
    scale = np.abs(np.einsum("ni,ni->n", f_p, sub.v)).sum()
    assert abs(power) < 1e-11 * scale, (power, scale)


def test_artificial_stress_acts_only_in_tension():
    """Monaghan's artificial stress (an option, off by default) changes the rates in tension;
    under uniform compression (no tensile principal stress, R = 0) the rates equal those
    without it (to within 1e-3 of their size: the test of "changed")."""
    mode = "plane_strain"
    ps = make_block(mode, seed=3, random_state=False)
    for p, acts in ((-1.0e9, True), (1.0e9, False)):  # tension, compression
        ps.p = np.full(ps.n, p)
        off = sph.compute_rates(ps, mode, sph.SPHOptions())
        on = sph.compute_rates(ps, mode, sph.SPHOptions(artificial_stress=0.3))
        scale = np.abs(off.dv_dt).max()
        changed = np.abs(on.dv_dt - off.dv_dt).max() > 1e-3 * scale
        assert changed == acts, p


def test_isolated_particle_feels_no_force():
    """A particle with nothing within its support has no pair: its correction matrix is
    singular (the uncorrected sum is taken, and it is empty), so it feels no force and has
    no strain rate — a free particle under a pressure keeps its velocity (plane strain: no
    hoop terms). The coupled method meets this case under mpirun at its first conversion
    (one particle, a rank whose cells are not near it, so no pair on that rank)."""
    ps = sph.ParticleSet()
    ps.append(m=7.89e-3, rho=7890.0, rho0=7890.0, x=[[1e-3, 1e-3]], v=[[3.0, -2.0]],
              h=1e-3, h0=1e-3, p=1e9, c=4500.0)
    r = sph.compute_rates(ps, "plane_strain")
    assert r.n_pairs == 0 and r.fallback.all()
    assert np.all(r.dv_dt == 0.0) and np.all(r.D == 0.0)


# -- the solver with particles -------------------------------------------------------------
def block_scene(comm, blocks, height, spacing, walls=()):
    """Collective. A plane-strain scene of rectangles side by side along x, all of one
    height (m), meshed together at ``spacing`` (m); block k = (width in m, Body) gets cell
    tag k + 1 (body index k). No boundary conditions: every side is free."""
    length = sum(w for w, _ in blocks)
    msh = dolfinx.mesh.create_rectangle(
        comm, [[0.0, 0.0], [length, height]],
        [round(length / spacing), round(height / spacing)], dolfinx.mesh.CellType.triangle,
        ghost_mode=dolfinx.mesh.GhostMode.none)
    tdim = msh.topology.dim
    n_cells = msh.topology.index_map(tdim).size_local
    xc = msh.geometry.x[_dolfinx.geometry_dofs(msh)[:n_cells]].mean(axis=1)[:, 0]
    ends = np.cumsum([w for w, _ in blocks])
    tags = 1 + np.searchsorted(ends, xc)
    ct = _dolfinx.meshtags(msh, tdim, np.arange(n_cells), tags)
    return Scene.from_dolfinx(msh, ct, None, {k + 1: b for k, (_, b) in enumerate(blocks)},
                              mode="plane_strain", walls=walls)


def block_lattice(blocks, height, spacing):
    """One lattice particle per spacing × spacing square of each block (body index k)."""
    return {k: (round(w / spacing), round(height / spacing)) for k, (w, _) in enumerate(blocks)}


def sph_front_position(sim, v0, y_mid, dy):
    """Distance from the wall x = 0 at which |v_x| crosses v0/2 along the row(s) of particles
    nearest the line y = y_mid, interpolated linearly between the last slowed particle and
    the next one (so the front is not quantised to the particle spacing)."""
    P = sim.particles
    d = np.abs(P.x[:, 1] - y_mid)
    row = d <= d.min() + 0.25 * dy
    order = np.argsort(P.x[row, 0])
    x, speed = P.x[row, 0][order], np.abs(P.v[row, 0][order])
    k = int(np.flatnonzero(speed < 0.5 * v0).max())
    if k + 1 == x.size:
        return float(x[k])
    return float(x[k] + (0.5 * v0 - speed[k]) / (speed[k + 1] - speed[k]) * (x[k + 1] - x[k]))


def test_elastic_wave_speed():
    """The compression front in SPH runs at c_L = √((K + 4G/3)/ρ₀) within 3 %.

    The SPH particles have no roller BC (those are FE constraints), so the top and bottom
    of the block are free and release the lateral stress; in a thin strip the front would
    be a plate wave, whose speed differs from c_L by only 2.8 %. So the block is wide: on
    the mid-line the release waves from the free sides have not reached the front's
    half-speed point by 3 µs once the half-width is ≳ 6 mm (measured at 0.2 mm spacing,
    1.5 → 3 µs, by half-width: 4 mm −3.3 %, 6 mm −1.0 %, 8 mm +0.25 %, 10 mm +0.6 % of
    c_L; benchmarks/MEASUREMENTS.md). The block is 16 mm wide (half-width 8 mm); 3 % covers
    the ±0.6 % scatter and the front's spreading (Monaghan viscosity, SPH dispersion) with
    margin.

    Two front positions at 1.5 µs and 3 µs are differenced, so the start-up offset (the
    particles stop a half-spacing from the wall) cancels; 1 m/s keeps the EOS linear.
    """
    comm = MPI.COMM_WORLD
    v0, height, spacing = 1.0, 16e-3, 0.2e-3  # m/s, m, m
    blocks = [(20e-3, Body(ELASTIC_STEEL, (-v0, 0.0)))]
    scene = block_scene(comm, blocks, height, spacing,
                        walls=(RigidWall((0.0, 0.0), (1.0, 0.0)),))
    sim = Simulation(scene, Settings(method="sph", end_time=3e-6, rest_fraction=None,
                                     lattice=block_lattice(blocks, height, spacing)))
    positions = []
    for t_stop in (1.5e-6, 3.0e-6):
        sim.run(until=t_stop * (1 - 1e-12))
        positions.append((sim.t, sph_front_position(sim, v0, 0.5 * height, spacing)))
    (t1, x1), (t2, x2) = positions
    c_measured = (x2 - x1) / (t2 - t1)
    cL = ELASTIC_STEEL.c_longitudinal
    assert abs(c_measured / cL - 1) < 0.03, (c_measured, cL)


@pytest.fixture(scope="session")
def collision() -> dict:
    """Collective. Two SPH blocks of unequal size (6 and 3 mm long, 4 mm high, 0.2 mm
    lattice, 900 particles) touching at t = 0 collide in free flight (plane strain, no wall)
    for 8 µs (≈ 5 transits of the small block); run once per session.

    They move at (+50, +10) and (−50, −30) m/s, so both momentum components are non-zero
    and the contact shears; the 100 m/s closing speed (≈ 2 GPa) yields the steel.
    Returns the momentum drift, its round-off bound (see the test) and the energy error.
    """
    comm = MPI.COMM_WORLD
    height, spacing = 4e-3, 0.2e-3  # m
    blocks = [(6e-3, Body(TAYLOR_STEEL, (50.0, 10.0))),
              (3e-3, Body(TAYLOR_STEEL, (-50.0, -30.0)))]
    sim = Simulation(block_scene(comm, blocks, height, spacing),
                     Settings(method="sph", end_time=8e-6, rest_fraction=None,
                              lattice=block_lattice(blocks, height, spacing)))
    return run_with_drift_bound(sim)


def test_two_body_momentum(collision):
    """The symmetric form applies equal and opposite pair forces, so the total momentum
    changes only by round-off. Per step, v ← v + Δt̄ a rounds each velocity component to
    ≈ ε|v| (ε = 2.2e-16); the pair forces cancel in Σ m a to ≈ ε Σ m|Δv|, smaller since
    |Δv| ≪ |v| per step; Σ m v is summed with error ≈ ε Σ m|v|. Accumulated linearly
    (worst case, not a random walk) the drift is below C ε Σ_steps Σ m|v|; C = 4 covers the
    velocity update, the force cancellation and the sum (measured: drift 2.7e-15 (x) and
    2.1e-14 (y) kg m/s per m against a bound of 3.1e-12 and |p| = 4.7 kg m/s per m)."""
    r = collision
    assert r["n"] == 900 and r["steps"] > 100, r
    assert (r["drift"] <= r["bound"]).all(), (
        f"momentum drift {r['drift']} kg m/s over {r['steps']} steps > {r['bound']:.3e} "
        f"(p0 = {r['p0']})")


def test_two_body_energy(collision):
    """Kinetic + internal energy of the collision is conserved within 2 % (the bound the
    Taylor runs meet). The pairwise energy rate is the one the symmetric form conserves in
    the continuous-time limit; what is left is the explicit scheme's time error, which a
    consistent leapfrog keeps bounded (O(Δt²))."""
    r = collision
    assert r["energy_error"] < 0.02, (
        f"energy error {r['energy_error']:.4%} after {r['steps']} steps "
        f"(KE/KE0 {r['ke_fraction']:.3f})")
