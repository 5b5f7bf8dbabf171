"""Slide lines between FE bodies (ALGORITHM.md §5.2): two elastic blocks colliding in plane
strain, a one-body scene that never enters the stage, the rod on the plate of §4.2, and
serial-vs-mpirun agreement of the pair-by-pair (Gauss–Seidel) sweep."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import skip_unless_parallel
from mpi4py import MPI

from fesph_fenicsx.cases import PLATE_THICKNESS, ROD_ON_PLATE_V0, rod_target_scene, taylor_scene
from fesph_fenicsx.contact.surface import boundary_segments
from fesph_fenicsx.grid import points_in_cells
from fesph_fenicsx.materials import TAYLOR_STEEL
from fesph_fenicsx.scene import Body, RigidWall, Scene, gmsh_session
from fesph_fenicsx.solver import Settings, Simulation

#: Steel that stays elastic (Y0 far above the ~2 GPa of a 100 m/s impact) and never fails or
#: converts.
ELASTIC_STEEL = TAYLOR_STEEL.replace(name="elastic_steel", Y0=1e15, failure_strain=math.inf,
                                     conversion_strain=math.inf)
BLOCK = 4e-3  # m, side of the square blocks
GAP = 1e-5  # m between them at t = 0
#: Quads across and along a block (each split into two): 0.25 mm cells, 512 triangles a
#: block. At 8 × 8 the energy error read from v^{n+½} swings between 0 and 1.3 % after the
#: bounce (it depends on where in a vibration the run stops); at 16 × 16 it stays below 0.75 %.
N_BLOCK = (16, 16)
CELL = BLOCK / N_BLOCK[0]  # m
V0 = 50.0  # m/s
#: The contact lasts about one longitudinal-wave round trip through a block, 2 H / c_L
#: (1.55 µs); 3 µs covers it and the separation with a margin.
BLOCK_END_TIME = 3e-6  # s
N_TOP_MISMATCHED = (15, 16)  # quads of the top block: its interface nodes miss the bottom's


def blocks_scene(comm, blocks, walls=()) -> Scene:
    """Collective. Plane strain: square blocks [0, B] × [y₀, y₀ + B], each given as (name, y₀,
    v_y in m/s, (n_x, n_y) structured quads split into triangles); they share no nodes."""
    with gmsh_session(comm) as gmsh:
        model = None
        if comm.rank == 0:
            gmsh.model.add("blocks")
            occ = gmsh.model.occ
            surfaces = [occ.addRectangle(0.0, y0, 0.0, BLOCK, BLOCK) for _, y0, _, _ in blocks]
            occ.synchronize()
            for tag, (surface, (name, _, _, (nx, ny))) in enumerate(zip(surfaces, blocks), 1):
                for dim, curve in gmsh.model.getBoundary([(2, surface)], oriented=False):
                    x0, y0, _, x1, y1, _ = gmsh.model.getBoundingBox(dim, curve)
                    across = abs(x1 - x0) > abs(y1 - y0)
                    gmsh.model.mesh.setTransfiniteCurve(curve, (nx if across else ny) + 1)
                gmsh.model.mesh.setTransfiniteSurface(surface)
                gmsh.model.addPhysicalGroup(2, [surface], tag)
                gmsh.model.setPhysicalName(2, tag, name)
            gmsh.model.mesh.generate(2)
            model = gmsh.model
        bodies = {name: Body(ELASTIC_STEEL, (0.0, v)) for name, _, v, _ in blocks}
        return Scene.from_gmsh(model, comm, bodies, mode="plane_strain", walls=walls)


def two_blocks_scene(comm, v_bottom: float, v_top: float, n_bottom=N_BLOCK, n_top=N_BLOCK
                     ) -> Scene:
    """Collective. The square [0, B]² ("bottom", body 0) and the same square ``GAP`` above
    it ("top", body 1), moving along y at their own speeds (m/s)."""
    return blocks_scene(comm, [("bottom", 0.0, v_bottom, n_bottom),
                               ("top", BLOCK + GAP, v_top, n_top)])


def block_settings(end_time: float = BLOCK_END_TIME) -> Settings:
    return Settings(method="fe", erosion=False, end_time=end_time, rest_fraction=None)


def node_body(fe) -> np.ndarray:
    """The body index of each local node (a node belongs to the body of its cells)."""
    out = np.full(fe.n_nodes, -1, dtype=np.int64)
    out[fe.cells] = fe.body[:, None]
    return out


def body_motion(sim) -> list[tuple[float, np.ndarray]]:
    """Collective. (mass, centre-of-mass velocity) of each body, from the owned nodes."""
    fe = sim.fe
    o = fe.owned_nodes()
    m, v, body = fe.mass[o], fe.v[o], node_body(fe)[o]
    out = []
    for b in range(len(fe.body_tags)):
        sel = body == b
        mass = sim.comm.allreduce(float(m[sel].sum()))
        p = sim.comm.allreduce((m[sel, None] * v[sel]).sum(axis=0))
        out.append((mass, p / mass))
    return out


def momentum_scale(sim) -> float:
    """Collective. Σ m |v| over the nodes (kg m/s): the size that round-off in the momentum
    sums is relative to."""
    fe = sim.fe
    o = fe.owned_nodes()
    return sim.comm.allreduce(float((fe.mass[o] * np.hypot(*fe.v[o].T)).sum()))


def deepest_overlap(sim) -> float:
    """Collective. The largest depth (m) by which a node of one body lies inside another
    body: its distance to that body's boundary, for nodes inside one of its triangles."""
    fe = sim.fe
    parts = sim.comm.allgather((fe.global_node[fe.cells], fe.x[fe.cells], fe.body))
    gid = np.concatenate([p[0] for p in parts]).astype(np.int64)
    tri = np.concatenate([p[1] for p in parts])
    body = np.concatenate([p[2] for p in parts])
    deepest = 0.0
    for b in np.unique(body):
        own = body == b
        uniq, local = np.unique(gid[own].ravel(), return_inverse=True)  # 1D on NumPy 1 and 2
        xn = np.zeros((uniq.size, 2))
        xn[local] = tri[own].reshape(-1, 2)
        seg = boundary_segments(local.reshape(-1, 3), None, xn)
        a, d = xn[seg[:, 0]], xn[seg[:, 1]] - xn[seg[:, 0]]
        others = np.ascontiguousarray(np.unique(tri[~own].reshape(-1, 2), axis=0))
        flat = np.ascontiguousarray(tri[own].reshape(-1, 2))
        cells = np.arange(flat.shape[0], dtype=np.int64).reshape(-1, 3)
        pts = others[points_in_cells(others, flat, cells, np.zeros(0, dtype=np.bool_))]
        for p in pts:
            t = np.clip(((p - a) * d).sum(axis=1) / (d * d).sum(axis=1), 0.0, 1.0)
            deepest = max(deepest, float(np.hypot(*(a + t[:, None] * d - p).T).min()))
    return deepest


def run_blocks(comm, v_bottom: float, v_top: float, n_top=N_BLOCK, watch_overlap=False
               ) -> dict:
    """Collective. Run the two blocks through their collision; what the tests look at."""
    sim = Simulation(two_blocks_scene(comm, v_bottom, v_top, n_top=n_top), block_settings())
    p0, scale = sim.momentum(), momentum_scale(sim)
    overlap = [0.0]

    def watch(s):  # every few steps: the contact lasts ~100 of them
        if s.n % 4 == 0:
            overlap[0] = max(overlap[0], deepest_overlap(s))

    sim.run(watch if watch_overlap else None)
    after = body_motion(sim)
    return {"sim": sim, "dp": (sim.momentum() - p0) / scale, "after": after,
            "overlap": max(overlap[0], deepest_overlap(sim)),
            "v_bottom": float(after[0][1][1]), "v_top": float(after[1][1][1]),
            "pairs": sim.body_contact.pairs_corrected}


@pytest.fixture(scope="session")
def blocks():
    """Session-scoped: ``blocks(case, serial=False)`` -> :func:`run_blocks` of the case
    "head_on" (±50 m/s, matching meshes) or "at_rest" (the top block at −50 m/s onto the
    bottom one at rest, meshes that do not match at the interface), on COMM_WORLD (or
    COMM_SELF with ``serial``), each run once per session."""
    runs: dict[tuple, dict] = {}
    cases = {"head_on": (V0, -V0, N_BLOCK), "at_rest": (0.0, -V0, N_TOP_MISMATCHED)}

    def get(case: str, serial: bool = False) -> dict:
        key = (case, serial)
        if key not in runs:
            v_bottom, v_top, n_top = cases[case]
            runs[key] = run_blocks(MPI.COMM_SELF if serial else MPI.COMM_WORLD, v_bottom,
                                   v_top, n_top=n_top, watch_overlap=True)
        return runs[key]
    return get


# -- 1. two identical blocks, head on ----------------------------------------------------------
def test_head_on_conserves_momentum(blocks):
    """Two blocks at ±50 m/s: the slide line exchanges equal and opposite impulses, so both
    momentum components stay zero to round-off of the nodal sums (1e-12 of Σ m|v|, a few
    hundred steps of ~1e-16 each)."""
    r = blocks("head_on")
    assert r["pairs"] > 0
    assert np.all(np.abs(r["dp"]) < 1e-12), r["dp"]


def test_head_on_energy_balance(blocks):
    """Energy closes within 1 %: the impulses' work is booked (the plastic impact of the two
    surface node layers takes about 1/(2 n_y) = 3 % of E₀, so an unbooked loss would fail
    the bound); what remains is the integrator's error when a node layer stops in one step
    (~0.3 %, as against a rigid wall) and the half-step lag of the kinetic energy counted from
    v^{n+½} (≤ 0.4 % for the free vibrations left after the bounce at this resolution)."""
    sim = blocks("head_on")["sim"]
    booked = sim.booked_totals()["body_contact"]
    assert 0.01 * sim.E0 < booked < 0.05 * sim.E0, (booked, sim.E0)
    assert sim.energy_error() < 0.01, sim.energy_error()


def test_head_on_blocks_bounce_symmetrically(blocks):
    """By symmetry the centre-of-mass velocities end equal and opposite (equal masses and the
    momentum bound above: to 1e-11 of v₀) and reversed: the blocks bounced apart with most
    of their speed (an elastic bounce keeps all but the vibration energy left in the blocks
    and the surface layers' impact loss: 89 % of v₀ here; 75 % is asked)."""
    (m_b, v_b), (m_t, v_t) = blocks("head_on")["after"]
    assert math.isclose(m_b, m_t, rel_tol=1e-12)
    assert np.all(np.abs(v_b + v_t) < 1e-11 * V0), (v_b, v_t)
    assert v_b[1] < -0.75 * V0 and v_t[1] > 0.75 * V0, (v_b, v_t)


def test_head_on_no_interpenetration(blocks):
    """During and after the collision no node of one block lies inside the other by more
    than 1 % of a cell: the predictor form keeps the overlap of xⁿ (about zero for surfaces
    that touched then), so only round-off-level and curvature overlaps are allowed."""
    r = blocks("head_on")
    assert r["overlap"] < 0.01 * CELL, r["overlap"] / CELL


def test_head_on_equals_bounce_off_a_rigid_wall(blocks):
    """By symmetry the midplane of the head-on collision acts as a rigid frictionless wall:
    the blocks come back at the speed of one block bouncing off a wall from GAP/2 (within
    1 %: the top mesh is a translated, not a mirrored, copy of the bottom one, so its
    diagonals differ and the two are not the same discrete problem)."""
    comm = MPI.COMM_WORLD
    wall = RigidWall((0.0, BLOCK + 0.5 * GAP), (0.0, -1.0))
    sim = Simulation(blocks_scene(comm, [("block", 0.0, V0, N_BLOCK)], walls=(wall,)),
                     block_settings())
    sim.run()
    v_wall = float(body_motion(sim)[0][1][1])
    assert v_wall < -0.5 * V0, v_wall
    v_contact = blocks("head_on")["v_bottom"]
    assert math.isclose(v_contact, v_wall, rel_tol=0.01), (v_contact, v_wall)


# -- 2. one block at rest --------------------------------------------------------------------
def test_block_onto_block_at_rest(blocks):
    """The top block at 50 m/s onto the bottom one at rest, on meshes that do not match at
    the interface (16 vs 15 quads across, so nodes hit segments inside, 0 < ξ < 1):
    momentum is conserved to round-off, the moving block slows down and the one at rest
    moves off (1-D elastic theory exchanges the velocities; with the vibration energy left
    and the impact loss the striker keeps ~6 % of v₀ and the struck block gets ~94 % here:
    bounds 25 % and 75 %); no overlap beyond 1 % of a cell and energy within 1 %, as head
    on."""
    r = blocks("at_rest")
    assert r["pairs"] > 0
    assert np.all(np.abs(r["dp"]) < 1e-12), r["dp"]
    assert r["v_top"] > -0.25 * V0, r  # slowed down (from -v0)
    assert r["v_bottom"] < -0.75 * V0, r  # speeds up downwards (from 0)
    assert r["overlap"] < 0.01 * CELL, r["overlap"] / CELL
    assert r["sim"].energy_error() < 0.01, r["sim"].energy_error()


# -- 3. a scene pays only for what it uses ----------------------------------------------------
def test_one_body_never_enters_body_contact():
    """A one-body scene (the Taylor bar on its wall) never calls the body-contact stage."""
    sim = Simulation(taylor_scene(MPI.COMM_WORLD, 1), Settings(method="fe"))
    for _ in range(5):
        sim.step()
    assert sim.body_contact is None
    assert "body_contact" not in [name for name, _ in sim.plan()["predict"]]
    assert sim.timers.calls.get("body_contact", 0) == 0
    assert sim.booked_totals()["body_contact"] == 0.0


# -- 4. the rod on the plate --------------------------------------------------------------------
ROD_CELL = 2.5e-3  # m: 32 + 96 triangles


def test_rod_on_plate_coarse():
    """The §4.2 rod at 1.5 km/s onto the plate, FE with erosion on, 3 µs on 2.5 mm cells:
    the z momentum (with what erosion took) is conserved to round-off (1e-12 of Σ m|v|; the
    axis holds only v_r); the rod tip has gone below the plate's initial top z = 0 (the
    interface moves at ~1 km/s, a few mm in 3 µs) while the plate's bottom stays above
    z = −H − 1 cell (not punched through); the energy balance closes within 2 % (the
    contact books ~3 % of E₀, so an unbooked loss would fail; the rest is the surface layers'
    one-step stop and the half-step lag of the kinetic energy on cells this coarse)."""
    comm = MPI.COMM_WORLD
    sim = Simulation(rod_target_scene(comm, "plate", cell_size=ROD_CELL),
                     Settings(method="fe", end_time=3e-6, rest_fraction=None))
    pz0, scale = float(sim.momentum()[1]), momentum_scale(sim)
    assert math.isclose(pz0, -body_motion(sim)[0][0] * ROD_ON_PLATE_V0, rel_tol=1e-12)
    sim.run()
    assert sim.body_contact.pairs_corrected > 0
    eroded = comm.allreduce(float(sim.model.ledger.eroded_momentum[1]))
    pz = float(sim.momentum()[1]) + eroded
    assert abs(pz - pz0) < 1e-12 * scale, (pz - pz0) / scale
    fe = sim.fe
    z, body = fe.x[:, 1], node_body(fe)
    rod_tip = comm.allreduce(float(z[body == 0].min(initial=np.inf)), op=MPI.MIN)
    bottom = comm.allreduce(float(z[body == 1].min(initial=np.inf)), op=MPI.MIN)
    assert rod_tip < 0.0, rod_tip
    assert bottom > -PLATE_THICKNESS - ROD_CELL, bottom
    assert sim.energy_error() < 0.02, sim.energy_error()


# -- 5. serial vs mpirun -------------------------------------------------------------------------
def test_head_on_parallel_equals_serial(blocks):
    """Under mpirun the distributed collision equals a serial run (each rank repeats it on
    COMM_SELF): the final centre-of-mass velocities agree within 1e-10 relative, room for
    the summation order of the distributed assembly only. The one Gauss–Seidel sweep of the
    slide line corrects the pairs one after the other, so the result depends on their order
    (reversing it moves v by 2e-3); the order follows the input mesh's node numbers, the
    same on any partition."""
    skip_unless_parallel()
    par, ser = blocks("head_on"), blocks("head_on", serial=True)
    for k in ("v_bottom", "v_top"):
        assert math.isclose(par[k], ser[k], rel_tol=1e-10), (k, par[k], ser[k])


def test_block_at_rest_parallel_equals_serial(blocks):
    """Under mpirun the non-matching collision of test 2 (nodes hitting segments inside)
    gives the serial struck-block velocity to round-off (1e-10 relative). The sweep corrects
    pairs one after the other, so their order matters (reversing it moves this result by
    ~2e-4): it follows the input mesh's node numbers, not DOLFINx's partition-dependent
    global numbers."""
    skip_unless_parallel()
    par, ser = blocks("at_rest"), blocks("at_rest", serial=True)
    assert math.isclose(par["v_bottom"], ser["v_bottom"], rel_tol=1e-10), (par, ser)


def coupled_rod_state(comm) -> dict:
    """Rod on plate, coupled, 1 mm cells, 150 steps (≈ 5.7 µs, ~130 particles, slide lines
    and body contacts every step): particles in their own order, FE nodes by input index."""
    sim = Simulation(rod_target_scene(comm, "plate", cell_size=1e-3),
                     Settings(method="coupled", end_time=1.0, rest_fraction=None))
    for _ in range(150):
        sim.step()
    fe, P = sim.fe, sim.particles
    o = slice(0, fe.n_owned_nodes)
    parts = comm.allgather((fe.input_node[o], fe.x[o]))
    order = np.argsort(np.concatenate([p[0] for p in parts]))
    return {"x_nodes": np.concatenate([p[1] for p in parts])[order], "x_p": P.x.copy(),
            "v_p": P.v.copy(), "source": P.source.copy(),
            "slide_pairs": sim.slide_lines.pairs_corrected}


def test_coupled_rod_parallel_equals_serial_particle_by_particle():
    """Under mpirun the coupled rod run equals a serial run particle by particle (same order,
    positions and velocities within 1e-10 relative, the summation order of the distributed
    assembly only). The slide lines correct particles one after the other, so the particles'
    order must not follow the partition: converted cells are appended in input-mesh order."""
    skip_unless_parallel()
    par, ser = coupled_rod_state(MPI.COMM_WORLD), coupled_rod_state(MPI.COMM_SELF)
    assert par["x_p"].shape[0] > 50 and np.array_equal(par["source"], ser["source"])
    assert par["slide_pairs"] == ser["slide_pairs"]
    for key, scale in (("x_nodes", 0.05), ("x_p", 0.05), ("v_p", ROD_ON_PLATE_V0)):
        err = float(np.abs(par[key] - ser[key]).max()) / scale
        assert err < 1e-10, (key, err)
