"""Physics of the pure SPH method (ALGORITHM.md §3.2, §7): wave speed, conservation, the
Taylor impact at the paper's 630 particles and under refinement, parallel runs, bad input.

Particles are replicated on every rank, so every global quantity read here (positions,
velocities, momentum) is the same on all ranks without a reduction.
"""

from __future__ import annotations

import math

import dolfinx.mesh
import numpy as np
import pytest
from conftest import assert_parallel_equals_serial
from mpi4py import MPI
from test_fe_physics import taylor_fe  # the FE Taylor run, cached once per session

from fesph_fenicsx import _dolfinx
from fesph_fenicsx.cases import TAYLOR_L0, taylor_scene
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.measures import taylor_measures
from fesph_fenicsx.scene import Body, RigidWall, Scene
from fesph_fenicsx.solver import InstabilityError, Settings, Simulation

ELASTIC_STEEL = TAYLOR_STEEL.replace(name="elastic_steel", Y0=1e15)
PAPER_LATTICE = (10, 63)  # particles across the radius and along the bar: 630 (paper §4.1)
FINE_LATTICE = (20, 126)  # 2 520 particles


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


# -- 1. elastic wave speed ------------------------------------------------------------------
def front_position(sim, v0, y_mid, dy):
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
    of the block are free and release the lateral stress. In a thin strip the front is then
    a plate wave: measured on a 20 mm × 2 mm strip (0.1 mm lattice) the half-speed point
    runs at 4 913 m/s, 4.5 % below c_L = 5 146 m/s and 1.8 % below the plane-strain plate
    speed √(E/(ρ(1 − ν²))) = 5 003 m/s (the S0 mode is dispersive, so the half-amplitude
    point lags its head). c_L and the plate speed differ by only 2.8 %, so a 3 % test
    against the plate speed would not tell the two apart. Instead the block is wide: on the
    mid-line the release waves from the free sides have not reached the front's half-speed
    point by 3 µs once the half-width is ≳ 6 mm. Measured at 0.2 mm spacing (mid-line,
    1.5 → 3 µs), by half-width: 4 mm −3.3 %, 6 mm −1.0 %, 8 mm +0.25 %, 10 mm +0.6 % of
    c_L (6 mm at 0.1 mm spacing: −0.1 %). The block is 16 mm wide (half-width 8 mm); 3 %
    covers the ±0.6 % scatter and the front's spreading (Monaghan viscosity, SPH
    dispersion) with margin.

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
        while sim.t < t_stop * (1 - 1e-12):
            sim.step()
        positions.append((sim.t, front_position(sim, v0, 0.5 * height, spacing)))
    (t1, x1), (t2, x2) = positions
    c_measured = (x2 - x1) / (t2 - t1)
    cL = ELASTIC_STEEL.c_longitudinal
    assert abs(c_measured / cL - 1) < 0.03, (c_measured, cL)


# -- 2. conservation in a free two-body collision --------------------------------------------
_COLLISION: dict = {}


def collision(comm):
    """Collective. Two SPH blocks of unequal size (6 and 3 mm long, 4 mm high, 0.2 mm
    lattice, 900 particles) touching at t = 0 collide in free flight (plane strain, no wall)
    for 8 µs (≈ 5 transits of the small block); run once per communicator size.

    They move at (+50, +10) and (−50, −30) m/s, so both momentum components are non-zero
    and the contact shears; the 100 m/s closing speed (≈ 2 GPa) yields the steel.
    Returns the momentum drift, its round-off bound (see the test) and the energy error.
    """
    if comm.size not in _COLLISION:
        height, spacing = 4e-3, 0.2e-3  # m
        blocks = [(6e-3, Body(TAYLOR_STEEL, (50.0, 10.0))),
                  (3e-3, Body(TAYLOR_STEEL, (-50.0, -30.0)))]
        sim = Simulation(block_scene(comm, blocks, height, spacing),
                         Settings(method="sph", end_time=8e-6, rest_fraction=None,
                                  lattice=block_lattice(blocks, height, spacing)))
        P = sim.particles
        p0 = sim.momentum()
        scale = 0.0  # Σ_steps Σ m|v|, kg m/s (per unit thickness)
        while sim.t < sim.settings.end_time * (1 - 1e-12):
            sim.step()
            scale += float((P.m * np.abs(P.v).sum(axis=1)).sum())
        _COLLISION[comm.size] = {
            "p0": p0, "drift": np.abs(sim.momentum() - p0), "steps": sim.n,
            "bound": 4.0 * np.finfo(float).eps * scale, "energy_error": sim.energy_error(),
            "ke_fraction": sim.kinetic_energy() / sim.KE0}
    return _COLLISION[comm.size]


def test_two_body_momentum():
    """The symmetric form applies equal and opposite pair forces, so the total momentum
    changes only by round-off. Per step, v ← v + Δt̄ a rounds each velocity component to
    ≈ ε|v| (ε = 2.2e-16); the pair forces cancel in Σ m a to ≈ ε Σ m|Δv|, smaller since
    |Δv| ≪ |v| per step; Σ m v is summed with error ≈ ε Σ m|v|. Accumulated linearly
    (worst case, not a random walk) the drift is below C ε Σ_steps Σ m|v|; C = 4 covers the
    velocity update, the force cancellation and the sum. Measured: drift 2.7e-15 (x) and
    2.1e-14 (y) kg m/s per m against a bound of 3.1e-12 and |p| = 4.7 kg m/s per m."""
    r = collision(MPI.COMM_WORLD)
    assert (r["drift"] <= r["bound"]).all(), (
        f"momentum drift {r['drift']} kg m/s over {r['steps']} steps > {r['bound']:.3e} "
        f"(p0 = {r['p0']})")


def test_two_body_energy():
    """Kinetic + internal energy of the collision is conserved within 2 % (the bound the
    Taylor runs meet: 0.10 % for SPH, 0.05 % for FE). The pairwise energy rate is the one
    the symmetric form conserves in the continuous-time limit; what is left is the
    explicit scheme's time error, which a consistent leapfrog keeps bounded (O(Δt²)).
    Measured at the default settings: 5.6 % lost (1.1 % at CFL 0.1; 0.5 % with
    sph_energy="constitutive"); the loss matches Σ_steps ½Δt² Σ m|a|² to 6 %, i.e. the
    energy rate is evaluated with v^{n+½} instead of the time-centred velocity."""
    r = collision(MPI.COMM_WORLD)
    assert r["energy_error"] < 0.02, (
        f"energy error {r['energy_error']:.4%} after {r['steps']} steps "
        f"(KE/KE0 {r['ke_fraction']:.3f})")


# -- 3.-5. the Taylor impact, pure SPH -------------------------------------------------------
class _BlowUp(RuntimeError):
    pass


def _guard(sim, state):
    """Stop a run that is blowing up: total energy off by more than 10 % of E₀ or the time
    step collapsed below a tenth of its first value. Without this a blown-up run keeps
    finite values (nothing for InstabilityError to catch) and would crawl on with
    Δt ~ 1e-11 s until max_steps."""
    if sim.n == 1:
        state["dt0"] = sim.dt_prev
    if sim.n % 20:
        return
    err = sim.energy_error()
    if err > 0.1 or sim.dt_prev < 0.1 * state["dt0"]:
        P = sim.particles
        speed = np.sqrt((P.v**2).sum(axis=1))
        i = int(speed.argmax())
        raise _BlowUp(f"blew up by t = {sim.t * 1e6:.3f} us (step {sim.n}): energy error "
                      f"{err:.3g}, KE/KE0 {sim.kinetic_energy() / sim.KE0:.3g}, dt "
                      f"{sim.dt_prev:.3g} s (first {state['dt0']:.3g} s), fastest particle "
                      f"{i} at {P.x[i] * 1e3} mm, {speed[i]:.0f} m/s, density "
                      f"{P.rho.min():.0f}..{P.rho.max():.0f} kg/m^3")


_RUNS: dict = {}


def taylor_sph(comm, lattice=PAPER_LATTICE):
    """Collective. Run (once per communicator size and lattice) the pure-SPH Taylor impact
    to rest; L, D, W (mm) from the particles, each widened by its half-spacing."""
    key = (comm.size, tuple(lattice))
    if key not in _RUNS:
        sim = Simulation(taylor_scene(comm, 1), Settings(method="sph", lattice={0: lattice}))
        state: dict = {}
        blow_up = None
        try:
            sim.run(callback=lambda s: _guard(s, state))
        except (_BlowUp, InstabilityError) as err:
            blow_up = str(err)
        P = sim.particles
        m = taylor_measures(np.zeros((0, 2, 2)), 0.0, TAYLOR_L0, points=P.x,
                            point_radius=float(sim.particle_radius().mean()))
        _RUNS[key] = {**{k: v * 1e3 for k, v in m.items()}, "n": P.n,
                      "energy_error": sim.energy_error(), "t": sim.t, "steps": sim.n,
                      "ke_fraction": sim.kinetic_energy() / sim.KE0, "blow_up": blow_up}
    return _RUNS[key]


def test_taylor_sph_paper_resolution():
    """630 particles (10 × 63, the paper's SPH run) come to rest with the paper's shape.

    L within 7.5 % of the paper's SPH 19.8 mm: the independent calculation of this model
    gives 18.5–18.8 mm with SPH and ≈ 18.9 mm with FE (ALGORITHM.md §3.2, §7), 5–7 % short.
    L within 3 % of the project's FE run at the paper's resolution: the same model in two
    discretisations; they differ by the particles' half-spacing at the top and the foot's
    shape. D and W in bands spanning the paper's SPH (11.3 / 9.2 mm) and the experiment
    (13.7 / 8.6 mm) widened by 10 %: D in [10.2, 15.1], W in [7.7, 10.1] mm. Energy
    balance within 2 %. Measured: L 19.53, D 13.94, W 8.49 mm, energy error 0.10 %, at rest
    (KE 0.99 % of KE₀) at 42.4 µs (before the hoop-energy fix; now L 19.51, D 13.95,
    W 8.50 mm, energy error 1.4 %); the comparison with FE is
    :func:`test_taylor_sph_length_vs_fe`."""
    comm = MPI.COMM_WORLD
    r = taylor_sph(comm)
    assert r["n"] == 630, r
    assert r["blow_up"] is None, r
    assert r["ke_fraction"] < 0.01, r  # came to rest
    assert abs(r["L"] / 19.8 - 1) < 0.075, r
    assert 10.2 <= r["D"] <= 15.1, r
    assert 7.7 <= r["W"] <= 10.1, r
    assert r["energy_error"] < 0.02, r


def test_taylor_sph_length_vs_fe():
    """L of the 630-particle run within 3 % of the project's FE result at the paper's
    resolution (the same model in two discretisations; the issue's band). Measured:
    19.51 vs 18.96 mm, +2.93 % — a thin margin (it was 3.02 % until the hoop energy rate
    used the same blended hoop rate as the stress)."""
    comm = MPI.COMM_WORLD
    r, fe = taylor_sph(comm), taylor_fe(comm)
    assert abs(r["L"] / fe["L"] - 1) < 0.03, (r, fe)


@pytest.mark.slow
def test_taylor_sph_refinement():
    """2 520 particles (20 × 126) run to rest without blowing up, and L, D, W change by less
    than 5 % from the 630-particle run (the FE run changes D and W by less than that under
    the same refinement, test_fe_physics). :func:`_guard` stops a blown-up run, so a
    blow-up fails in ≈ 20 s instead of crawling on at Δt ~ 1e-11 s. Measured: at rest at
    44.4 µs, L 19.27, D 14.50, W 8.21 mm (−1.3, +4.0, −3.3 % from 630), energy error
    0.69 %. Before the near-axis hoop-rate blend of the SPH rates it blew up at 27–29 µs
    (tension down to −10 GPa by 25 µs, a particle near the foot at r ≈ 0.4–0.7 mm,
    z ≈ 0.4–1.8 mm past 900 m/s, Δt collapsing), as ALGORITHM.md §3.2 records for an
    independent implementation."""
    comm = MPI.COMM_WORLD
    coarse, fine = taylor_sph(comm), taylor_sph(comm, FINE_LATTICE)
    assert fine["blow_up"] is None, fine["blow_up"]
    assert fine["ke_fraction"] < 0.01, fine
    for k in ("L", "D", "W"):
        assert abs(fine[k] / coarse[k] - 1) < 0.05, (k, coarse, fine)


def test_taylor_sph_parallel_equals_serial():
    """Under mpirun the run on COMM_WORLD equals a serial run (each rank repeats it on
    COMM_SELF) within 0.5 % on L, D, W; only the gathering of the FE cells the lattice is
    tested against differs, so they should agree far closer."""
    assert_parallel_equals_serial(taylor_sph)


# -- 6. bad input ----------------------------------------------------------------------------
def triangle_scene(comm):
    """Collective. A 4 mm square cut along its diagonal into two bodies: body 0 (tag 1) is
    the triangle below y = x, so its bounding box is twice its area."""
    msh = dolfinx.mesh.create_rectangle(comm, [[0.0, 0.0], [4e-3, 4e-3]], [8, 8],
                                        dolfinx.mesh.CellType.triangle,
                                        ghost_mode=dolfinx.mesh.GhostMode.none)
    tdim = msh.topology.dim
    n_cells = msh.topology.index_map(tdim).size_local
    xc = msh.geometry.x[_dolfinx.geometry_dofs(msh)[:n_cells]].mean(axis=1)
    tags = np.where(xc[:, 1] < xc[:, 0], 1, 2)
    ct = _dolfinx.meshtags(msh, tdim, np.arange(n_cells), tags)
    return Scene.from_dolfinx(msh, ct, None, {1: Body(TAYLOR_STEEL), 2: Body(TAYLOR_STEEL)},
                              mode="plane_strain")


@pytest.mark.parametrize(("scene", "lattice", "words"), [
    ("taylor", {0: (0, 5)}, ("lattice", "(0, 5)")),
    ("taylor", {3: (10, 63)}, ("lattice", "body 3")),
    ("taylor", {0: (1, 63)}, ("lattice", "(1, 63)", "body 0")),  # below 2 per direction
    ("triangle", {0: (3, 3), 1: (8, 8)}, ("lattice", "3 x 3", "body 0")),  # does not fit
])
def test_bad_lattice(scene, lattice, words):
    """A lattice with no particles along a side, for a body that does not exist, or that
    covers the body's area badly (one point for a triangle: the box is twice the body)."""
    comm = MPI.COMM_WORLD
    sc = taylor_scene(comm, 1) if scene == "taylor" else triangle_scene(comm)
    with pytest.raises(ValueError) as info:
        Simulation(sc, Settings(method="sph", lattice=lattice))
    for w in words:
        assert w in str(info.value), (w, str(info.value))


@pytest.mark.parametrize("h_factor", [0.0, -1.5, math.nan])
def test_bad_h_factor(h_factor):
    with pytest.raises(ValueError, match="field 'h_factor'"):
        Settings(method="sph", h_factor=h_factor)


@pytest.mark.parametrize("rho", [-1.0, 0.0, math.nan])
def test_bad_particle_density_stops_run(rho):
    """A particle whose density is not positive and finite stops the run with an
    InstabilityError that names the time, the step, the particle and its position."""
    comm = MPI.COMM_WORLD
    sim = Simulation(taylor_scene(comm, 1), Settings(method="sph", lattice={0: (4, 20)}))
    sim.step()
    P = sim.particles
    P.rho[3] = rho
    where = f"x = {P.x[3]} m"
    with pytest.raises(InstabilityError) as info:
        sim.step()
    msg = str(info.value)
    for w in (f"t = {sim.t:.6e} s", f"step {sim.n}", "particle 3", where):
        assert w in msg, (w, msg)


def test_non_finite_particle_velocity_stops_run_with_time_and_step():
    """A particle velocity gone non-finite (an acceleration blew up) moves the particle to a
    non-finite position before the next health check: the neighbour search stops the run
    with an InstabilityError naming the time, the step and the point, never a crash."""
    comm = MPI.COMM_WORLD
    sim = Simulation(taylor_scene(comm, 1), Settings(method="sph", lattice={0: (4, 20)}))
    sim.step()
    sim.a_particles[5] = np.nan
    with pytest.raises(InstabilityError) as info:
        for _ in range(2):
            sim.step()
    msg = str(info.value)
    assert "step" in msg and "t = " in msg and ("non-finite" in msg or "particle 5" in msg)
