"""Uniaxial strain (issue 17): a strip of the §4.1 steel between two ``roller_x`` planes
(which hold FE nodes and mirror the particles) hits a rigid wall, or a second strip coming
the other way (the symmetric impact), and the state behind the wave is the jump
conditions' state. Every method with its default settings, at 0.1 mm cells and particles.

Above the elastic limit (500 m/s each way): for the linear Us–up Hugoniot the
Mie–Grüneisen EOS is built on, the shocked material is at rest (in the frame of the wall or
of the symmetry plane), its pressure is p_H = ρ₀(c₀ + s u)u = 17.75 GPa and the plastic shock
runs into the strip at U_s = c₀ + s u = 4 500 m/s. The strength adds the deviator to the
axial stress, −σ_yy = p + |s_yy| with |s_yy| ≤ 2Y₀/3 (1.9 % of p_H), and sends an elastic
precursor ahead (σ_HEL = 0.65 GPa, 16 m/s), which the front at u/2 does not see. Tolerance
2 % (issue 17's). Measured: p/p_H 1.000–1.001 (fe, coupled) and 0.998–0.999 (sph),
U_s/(c₀ + s u) 0.997–0.999 (fe, coupled) and 1.000–1.001 (sph), −σ_yy − p = −0.01–0.03 GPa
(fe) and 0.21 GPa (sph), the shocked material within 0.8 m/s of rest, no conversion in
``coupled``; one strip or two alike. Below it (5 m/s): an elastic wave at
c_L = √((K + 4G/3)/ρ₀) = 5 146 m/s, within 2 % (measured +0.05 % fe, +0.5 % sph). Between
the two (100 m/s): the elastic precursor at c_L carrying the Hugoniot elastic limit σ_HEL
ahead of the plastic shock.
"""

from __future__ import annotations

import numpy as np
import pytest
from mpi4py import MPI

from fesph_fenicsx.materials import TAYLOR_STEEL as STEEL
from fesph_fenicsx.scene import Body, RigidWall, Scene, gmsh_session
from fesph_fenicsx.solver import Settings, Simulation

WIDTH, LENGTH, SPACING = 1e-3, 10e-3, 0.1e-3  # m
SIDES = 5  # the facet tag of both long sides, one roller_x group
TIMES = (0.5e-6, 1.2e-6)  # s: the fronts at these times give the wave speed


def strip_scene(comm, speed: float, two: bool, spacing: float = SPACING) -> Scene:
    """Collective. The strip [0, WIDTH] × [0, LENGTH] ("strip", structured quads of
    SPACING split into triangles) moving at −speed onto the wall y = 0; with ``two`` a
    second one below, [0, WIDTH] × [−LENGTH, 0] ("other"), moving at +speed, with nodes of
    its own (the strips meet through the slide line between bodies), and no wall. All long
    sides are one roller_x group, "sides" (two planes for the particles)."""
    with gmsh_session(comm) as gmsh:
        model = None
        if comm.rank == 0:
            gmsh.model.add("strips")
            occ = gmsh.model.occ
            starts = (0.0, -LENGTH) if two else (0.0,)
            surfaces = [occ.addRectangle(0.0, y0, 0.0, WIDTH, LENGTH) for y0 in starts]
            occ.synchronize()
            sides = []
            for tag, (surface, name) in enumerate(zip(surfaces, ("strip", "other")), 1):
                for dim, curve in gmsh.model.getBoundary([(2, surface)], oriented=False):
                    x0, y0, _, x1, y1, _ = gmsh.model.getBoundingBox(dim, abs(curve))
                    across = abs(x1 - x0) > abs(y1 - y0)
                    gmsh.model.mesh.setTransfiniteCurve(
                        abs(curve), round((WIDTH if across else LENGTH) / spacing) + 1)
                    if not across:
                        sides.append(abs(curve))
                gmsh.model.mesh.setTransfiniteSurface(surface)
                gmsh.model.addPhysicalGroup(2, [surface], tag)
                gmsh.model.setPhysicalName(2, tag, name)
            gmsh.model.addPhysicalGroup(1, sides, SIDES)
            gmsh.model.setPhysicalName(1, SIDES, "sides")
            gmsh.model.mesh.generate(2)
            model = gmsh.model
        bodies = {"strip": Body(STEEL, (0.0, -speed))}
        if two:
            bodies["other"] = Body(STEEL, (0.0, speed))
        walls = () if two else (RigidWall((0.0, 0.0), (0.0, 1.0)),)
        return Scene.from_gmsh(model, comm, bodies, {"sides": "roller_x"},
                               mode="plane_strain", walls=walls)


def points(sim):
    """Collective. (y, v_y, p, σ_yy) of the particles, or of the FE cells (their centroid
    and mean node velocity) when there are none, gathered."""
    P = sim.particles
    if P.n:
        return P.x[:, 1], P.v[:, 1], P.p, P.sdev[:, 1, 1] - P.p - P.q
    fe, comm = sim.model.fe, sim.model.comm
    st = fe.state
    parts = (fe.x[fe.cells].mean(axis=1)[:, 1], fe.v[fe.cells][:, :, 1].mean(axis=1), st.p,
             st.sdev[:, 1, 1] - st.p - st.q)
    return tuple(np.concatenate(comm.allgather(a)) for a in parts)


def front(y, vy, speed, level=None):
    """Distance from the impact plane y = 0 at which the material's speed toward it
    crosses ``level`` (default speed/2), interpolated between the last slowed point and the
    first that is not."""
    level = 0.5 * speed if level is None else level
    keep = y > 0.0
    order = np.argsort(y[keep])
    y, s = y[keep][order], -vy[keep][order]
    k = int(np.flatnonzero(s > level)[0])
    if k == 0:
        return float(y[0])
    return float(y[k - 1] + (level - s[k - 1]) / (s[k] - s[k - 1]) * (y[k] - y[k - 1]))


def impact(method: str, speed: float, two: bool) -> dict:
    """Collective. The run to TIMES[-1]: the wave speed into the strip (the front's lab
    speed plus the strip's), and the mean state of the points between a quarter and three
    quarters of the way from the impact plane to the front."""
    comm = MPI.COMM_WORLD
    lattice = None
    if method == "sph":
        counts = (round(WIDTH / SPACING), round(LENGTH / SPACING))
        lattice = {0: counts, 1: counts} if two else {0: counts}
    sim = Simulation(strip_scene(comm, speed, two), Settings(
        method=method, end_time=TIMES[-1], rest_fraction=None, lattice=lattice))
    fronts = []
    for t in TIMES:
        sim.run(until=t * (1 - 1e-12))
        y, vy, p, syy = points(sim)
        fronts.append((sim.t, front(y, vy, speed)))
    (t1, y1), (t2, y2) = fronts
    behind = (y > 0.25 * y2) & (y < 0.75 * y2)
    return {"U": (y2 - y1) / (t2 - t1) + speed, "p": float(p[behind].mean()),
            "syy": float(syy[behind].mean()), "v": float(vy[behind].mean()),
            "points": int(behind.sum()), "particles": sim.particles.n,
            "energy_error": sim.energy_error()}


@pytest.mark.parametrize("two", [False, True], ids=["on-a-wall", "two-strips"])
@pytest.mark.parametrize("method", ["fe", "sph", "coupled"])
def test_shocked_state_is_the_hugoniot(method, two):
    """Collective. 500 m/s: p within 2 % of p_H, the shocked material at rest (within 1 % of
    u), −σ_yy − p between 0 and 2Y₀/3 (plus 2 % of p_H), U_s within 2 % of c₀ + s u; in
    ``coupled`` no cell converts (the interface, a wall or the other strip's slide line,
    does not shake the cells past the conversion strain)."""
    u = 500.0
    r = impact(method, u, two)
    p_h, u_s = STEEL.rho0 * (STEEL.c0 + STEEL.s * u) * u, STEEL.c0 + STEEL.s * u
    assert r["points"] > 100, r
    assert r["p"] == pytest.approx(p_h, rel=0.02), r
    assert abs(r["v"]) < 0.01 * u, r
    assert -0.02 * p_h < -r["syy"] - r["p"] < 2.0 * STEEL.Y0 / 3.0 + 0.02 * p_h, r
    assert r["U"] == pytest.approx(u_s, rel=0.02), r
    if method == "coupled":
        assert r["particles"] == 0, r


@pytest.mark.parametrize("method", ["fe", "sph"])
def test_elastic_wave_runs_at_the_longitudinal_speed(method):
    """Collective. 5 m/s onto the wall (σ ≈ 0.2 GPa, below σ_HEL = 0.65 GPa): the wave runs
    at c_L within 2 %, and the material behind it is at rest."""
    u = 5.0
    r = impact(method, u, two=False)
    assert r["U"] == pytest.approx(STEEL.c_longitudinal, rel=0.02), r
    assert abs(r["v"]) < 0.02 * u, r


#: The elastic precursor of uniaxial strain (elastic–perfectly plastic, von Mises):
#: σ_HEL = (K + 4G/3) Y₀ / (2G) = 0.653 GPa with K = ρ₀c₀², its particle speed σ_HEL/(ρ₀c_L).
K_BULK = STEEL.rho0 * STEEL.c0 ** 2
SIGMA_HEL = (K_BULK + 4.0 * STEEL.G / 3.0) * STEEL.Y0 / (2.0 * STEEL.G)
U_HEL = SIGMA_HEL / (STEEL.rho0 * STEEL.c_longitudinal)


@pytest.mark.parametrize(("method", "spacing", "tol"), [("fe", 0.1e-3, 0.02),
                                                        ("sph", 0.05e-3, 0.03)])
def test_elastic_precursor_and_the_hugoniot_elastic_limit(method, spacing, tol):
    """Collective. 100 m/s onto the wall (p ≈ 3 GPa, above σ_HEL): an elastic precursor of
    speed jump U_HEL = 16.1 m/s runs ahead at c_L, the plastic shock behind it at about
    c₀ + s u; between them (the middle 40 % of the gap at 1.6 µs, 2.2 mm wide) −σ_yy is
    σ_HEL. Tolerances, issue 17's: 2 % fe (measured +1.5 %, the precursor at c_L +0.4 %),
    3 % sph at 0.05 mm (measured +2.4 % and +0.9 %; at 0.1 mm the plateau is 22 particles
    long and the viscosity's overshoot puts it at +7.5 %)."""
    u = 100.0
    comm = MPI.COMM_WORLD
    lattice = ({0: (round(WIDTH / spacing), round(LENGTH / spacing))} if method == "sph"
               else None)
    sim = Simulation(strip_scene(comm, u, False, spacing), Settings(
        method=method, end_time=1.6e-6, rest_fraction=None, lattice=lattice))
    fronts = []
    for t in (1.0e-6, 1.6e-6):
        sim.run(until=t * (1 - 1e-12))
        y, vy, _, syy = points(sim)
        fronts.append((sim.t, front(y, vy, u, u - 0.5 * U_HEL),
                       front(y, vy, u, 0.5 * (u - U_HEL))))
    (t1, e1, p1), (t2, e2, p2) = fronts
    assert (e2 - e1) / (t2 - t1) + u == pytest.approx(STEEL.c_longitudinal, rel=tol)
    assert (p2 - p1) / (t2 - t1) + u == pytest.approx(STEEL.c0 + STEEL.s * u, rel=0.02)
    plateau = (y > p2 + 0.3 * (e2 - p2)) & (y < e2 - 0.3 * (e2 - p2))
    assert plateau.sum() > 50
    assert -syy[plateau].mean() == pytest.approx(SIGMA_HEL, rel=tol)
