"""The particle set and what the rates take from it (fesph_fenicsx.sph): storage and its
checks, ghost sets, the options of the rates, the planar volume and eq. (2), and the
fallback of the corrected derivative where the correction matrix is singular."""

from __future__ import annotations

import copy
import math
import pickle

import numpy as np
import pytest

from fesph_fenicsx import sph
from fesph_fenicsx.sph import FIELDS, GhostSet, ParticleSet, SPHOptions

from .helpers import COMM, DX, RHO0, make_block, on_rank0, run_fresh

BASE = dict(m=1.0, rho=RHO0, rho0=RHO0, x=[[0.1, 0.1]], v=[[0.0, 0.0]], h=0.1, h0=0.1)


# -- storage ----------------------------------------------------------------------------------


def test_append_keeps_data_and_grows_capacity():
    """Appends keep the earlier particles, fill optional fields with their defaults (source
    −1, stress 0), give unique ids, and grow the capacity geometrically (O(log n)
    reallocations for many single appends); fields are views that take assignments."""
    ps = ParticleSet()
    rng = np.random.default_rng(8)
    x1 = rng.uniform(0, 1, (10, 2))
    idx = ps.append(m=1.0, rho=RHO0, rho0=RHO0, x=x1, v=np.zeros((10, 2)), h=0.1, h0=0.1,
                    e=np.arange(10.0), mat=1, body=2)
    np.testing.assert_array_equal(idx, np.arange(10))
    cap1 = ps.capacity
    x_copy = ps.x.copy()
    x2 = rng.uniform(0, 1, (100, 2))
    idx2 = ps.append(m=2.0, rho=RHO0, rho0=RHO0, x=x2, v=np.ones((100, 2)), h=0.1, h0=0.1,
                     sdev=np.ones((100, 3, 3)), source=np.arange(100))
    assert ps.n == len(ps) == 110 and ps.capacity >= 110 and ps.capacity > cap1
    np.testing.assert_array_equal(idx2, np.arange(10, 110))
    np.testing.assert_array_equal(ps.x[:10], x_copy)
    np.testing.assert_array_equal(ps.x[10:], x2)
    np.testing.assert_array_equal(ps.e[:10], np.arange(10.0))
    assert np.all(ps.mat[:10] == 1) and np.all(ps.body[:10] == 2)
    assert np.all(ps.source[:10] == -1) and np.all(ps.source[10:] == np.arange(100))
    assert np.all(ps.sdev[:10] == 0.0) and np.all(ps.sdev[10:] == 1.0)
    assert len(np.unique(ps.id)) == 110 and ps.next_id == 110
    caps = set()
    for _ in range(300):
        ps.append(**BASE)
        caps.add(ps.capacity)
    assert len(caps) <= 4
    ps.rho = 2.0 * RHO0
    assert np.all(ps.rho == 2.0 * RHO0) and ps.rho.shape == (ps.n,)
    state = ps.point_state()
    state.e[:] = 7.0
    assert np.all(ps.e == 7.0)
    for name, (shape, dtype, _) in FIELDS.items():
        assert getattr(ps, name).shape == (ps.n, *shape) and getattr(ps, name).dtype == dtype


def test_field_views_follow_the_buffers():
    """A field read is always a view of the current storage: after growth by append or
    reserve (twice in a row, with no read between), a removal and a direct assignment; a
    deep copy and an unpickled copy have storage of their own."""
    ps = ParticleSet()
    ps.append(m=[1.0, 2.0, 3.0], rho=RHO0, rho0=RHO0, x=np.zeros((3, 2)), v=np.zeros((3, 2)),
              h=0.1, h0=0.1)
    assert ps.rho.shape == (3,)  # a read: the views are made
    for cap in (1000, 5000):  # two reallocations between reads
        ps.reserve(cap)
    assert ps.capacity == 5000
    ps.rho[:] = 7.0  # a write through a fresh view ...
    assert np.all(ps.rho == 7.0)  # ... is what the next read sees
    ps.append(m=4.0, rho=RHO0, rho0=RHO0, x=[[1.0, 1.0]], v=[[0.0, 0.0]], h=0.1, h0=0.1)
    assert ps.x.shape == (4, 2) and ps.rho.tolist() == [7.0, 7.0, 7.0, RHO0]
    ps.remove([0])
    assert ps.n == 3 and ps.m.tolist() == [2.0, 3.0, 4.0] and ps.id.tolist() == [1, 2, 3]
    ps.e = 5.0
    assert ps.e.tolist() == [5.0] * 3
    ps.x[1] = [0.5, 0.25]
    assert ps.kin[0][1].tolist() == [0.5, 0.25]  # the kernels' tuples see it
    for other in (copy.deepcopy(ps), pickle.loads(pickle.dumps(ps))):
        assert not np.shares_memory(other.x, ps.x)
        np.testing.assert_array_equal(other.x, ps.x)
        other.x[:] = 3.0
        assert np.all(other.x == 3.0) and not np.any(ps.x == 3.0)
        assert np.all(other.kin[0] == 3.0)
        other.append(**BASE)
        assert other.n == 4 and ps.n == 3 and other.next_id == 5


def test_groups_are_views_in_the_documented_order():
    """kin, stress, state and history are tuples of the fields of GROUPS (views), the same
    tuple while the set is unchanged and a new one after an append."""
    ps = make_block("plane_strain", nx=3, ny=2, random_state=True)
    for group, names in sph.particles.GROUPS.items():
        tup = getattr(ps, group)
        assert len(tup) == len(names)
        for arr, name in zip(tup, names):
            assert np.shares_memory(arr, getattr(ps, name)), (group, name)
            np.testing.assert_array_equal(arr, getattr(ps, name))
    kin = ps.kin
    assert ps.kin is kin
    ps.append(**BASE)
    assert ps.kin is not kin and ps.kin[0].shape == (7, 2)
    st = ps.point_state()
    assert np.shares_memory(st.rho, ps.rho) and np.shares_memory(st.eps_p, ps.eps_p)
    sig = ps.cauchy()
    np.testing.assert_allclose(np.trace(sig, axis1=1, axis2=2) / 3.0,
                               -(ps.p + ps.q) + np.trace(ps.sdev, axis1=1, axis2=2) / 3.0,
                               rtol=1e-12, atol=1e-3)
    np.testing.assert_array_equal(ps.cauchy(with_q=False)[:, 0, 1], ps.sdev[:, 0, 1])


def test_ids_are_never_reused():
    """A removal does not free ids: later particles get new ones."""
    ps = ParticleSet()
    ps.append(**{**BASE, "x": np.zeros((4, 2)), "v": np.zeros((4, 2))})
    ps.remove([1, 2])
    ps.append(**BASE)
    assert ps.id.tolist() == [0, 3, 4] and ps.next_id == 5


@pytest.mark.parametrize("field,value", [("h0", 0.0), ("h", -1.0), ("m", 0.0),
                                         ("rho", np.nan), ("rho0", -1.0)])
def test_append_rejects_bad_values(field, value):
    """A non-positive or NaN mass, density or smoothing length is refused, naming it."""
    with pytest.raises(ValueError, match=rf"'{field}' must be finite and > 0"):
        ParticleSet().append(**{**BASE, field: value})


@pytest.mark.parametrize("field,value", [("h0", 0.0), ("h", -1.0), ("m", np.inf),
                                         ("rho", np.nan), ("rho0", -1.0), ("x", np.nan),
                                         ("v", np.inf), ("sdev", np.nan), ("p", np.inf),
                                         ("q", np.nan), ("e", -np.inf), ("eps_p", np.nan),
                                         ("c", np.nan)])
def test_append_into_free_rows_rejects_bad_values_and_keeps_the_set(field, value):
    """An append that fits the capacity is copied first and checked then: a bad value (in
    any row) still raises the ValueError naming the field, and the set is as it was (n,
    next id, capacity, data)."""
    ps = ParticleSet()
    ps.reserve(64)
    ps.append(**BASE)
    before = {name: getattr(ps, name).copy() for name in FIELDS}
    k = 3
    kw = dict(m=np.ones(k), rho=np.full(k, RHO0), rho0=RHO0, x=np.full((k, 2), 0.2),
              v=np.zeros((k, 2)), h=0.1, h0=np.full(k, 0.1), sdev=np.zeros((k, 3, 3)),
              p=np.zeros(k), q=0.0, e=np.zeros(k), eps_p=0.0, c=np.zeros(k))
    bad = np.array(np.broadcast_to(kw[field], np.shape(np.asarray(kw[field]))), dtype=float)
    bad.reshape(-1)[-1] = value  # the last row (or the one value for all)
    kw[field] = bad
    with pytest.raises(ValueError, match=repr(field)):
        ps.append(**kw)
    assert (ps.n, ps.next_id, ps.capacity) == (1, 1, 64)
    for name, val in before.items():
        assert np.array_equal(getattr(ps, name), val), name


def test_append_rejects_unknown_missing_and_misshapen_fields():
    """Unknown fields (and ``id``, which the set assigns), missing required fields and a
    shape that does not match the number of particles are refused, naming them."""
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['colour'\]"):
        ParticleSet().append(**BASE, colour=1)
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['id'\]"):
        ParticleSet().append(**BASE, id=7)
    with pytest.raises(ValueError, match=r"missing field\(s\) \['h0'\]"):
        ParticleSet().append(**{k: v for k, v in BASE.items() if k != "h0"})
    with pytest.raises(ValueError, match=r"'v' has shape \(3, 2\), expected \(2, 2\)"):
        ParticleSet().append(**{**BASE, "x": np.zeros((2, 2)), "v": np.zeros((3, 2))})


def test_ghost_set_checked():
    """GhostSet.checked broadcasts scalars into contiguous float64 arrays (ids int64,
    default 0..k−1) and refuses a mass, density or h that is not > 0; no_ghosts is empty."""
    g = GhostSet.checked(x=[[0.0, 1.0], [2.0, 3.0]], m=1.0, rho=RHO0, h=0.1, p=5)
    assert len(g) == 2 and g.ids.tolist() == [0, 1] and g.ids.dtype == np.int64
    for name in ("x", "v", "m", "rho", "h", "c", "sdev", "p", "q"):
        arr = getattr(g, name)
        assert arr.dtype == np.float64 and arr.flags.c_contiguous and arr.shape[0] == 2
    assert g.sdev.shape == (2, 3, 3) and g.p.tolist() == [5.0, 5.0]
    assert g.kin[0] is g.x and g.stress[3] is g.sdev
    for name in ("m", "rho", "h"):
        with pytest.raises(ValueError, match=f"'{name}' must be > 0"):
            GhostSet.checked(**{"x": np.zeros((1, 2)), "m": 1.0, "rho": 1.0, "h": 1.0,
                                name: 0.0})
    assert len(sph.no_ghosts()) == 0


# -- options ----------------------------------------------------------------------------------


@pytest.mark.parametrize("field,value", [("momentum_form", "bogus"), ("alpha", -1.0),
                                         ("beta", np.nan), ("skin", -0.1), ("support", 0.0),
                                         ("cond_tol", 1.5), ("cond_tol", -0.1),
                                         ("eps_visc", 0.0), ("r_min_factor", -1.0),
                                         ("ghost_skin", -1.0), ("artificial_stress", np.inf),
                                         ("axis_blend", np.nan), ("art_q0", 2.0)])
def test_options_validation(field, value):
    """Every field of SPHOptions is checked, and the message names it."""
    with pytest.raises(ValueError, match=f"'{field}'"):
        SPHOptions(**{field: value})


def test_options_kernel_args():
    """The options' kernel tuple has the documented order (the momentum form as its index
    in MOMENTUM_FORMS); the artificial stress's W(Δp) is 0 when it is off, and the adjoint
    form refuses it by name."""
    args = SPHOptions(alpha=0.5, momentum_form="corrected").kernel_args("axisymmetric")
    assert args[0] is True and args[3] == 0.5 and args[6] == 1 and args[10] == 0.0
    assert SPHOptions(momentum_form="adjoint").kernel_args("plane_strain")[6] == 2
    assert SPHOptions(artificial_stress=0.3).kernel_args("plane_strain")[10] > 0.0
    with pytest.raises(ValueError, match="'artificial_stress'"):
        SPHOptions(momentum_form="adjoint", artificial_stress=0.3)


# -- planar volume and eq. (2) ----------------------------------------------------------------


def test_planar_volume_and_smoothing_length(mode):
    """The planar volume of the 2D sums is m/(2πrρ) (a ring) or m/ρ; eq. (2) gives
    h = h₀(ρ₀/ρ)^(1/ν) with ν = 3 (axisymmetric) or 2; an unknown mode is refused."""
    ps = make_block(mode, nx=3, ny=3)
    V = sph.planar_volume(ps.m, ps.rho, ps.x, mode)
    np.testing.assert_allclose(V, DX**2, rtol=1e-14)  # the blocks are built with V = DX²
    nu = sph.NU[mode]
    assert nu == (3.0 if mode == "axisymmetric" else 2.0)
    h = sph.smoothing_length(np.array([1.0e-3]), np.array([RHO0]),
                             np.array([RHO0 * 2.0**nu]), mode)
    np.testing.assert_allclose(h, 0.5e-3, rtol=1e-14)
    np.testing.assert_array_equal(sph.smoothing_length(ps.h0, ps.rho0, ps.rho0, mode), ps.h0)
    assert sph.smoothing_length(1e-3, RHO0, RHO0, mode) == pytest.approx(1e-3, rel=1e-15)
    with pytest.raises(ValueError, match="geometry mode"):
        sph.smoothing_length(h, h, h, "3d_bogus")


def test_planar_volume_near_the_axis():
    """Axisymmetric: r is replaced by max(r, r_min) in the ring's planar volume."""
    m, rho = np.array([1.0, 1.0]), np.array([2.0, 2.0])
    x = np.array([[0.0, 0.0], [0.5, 0.0]])
    V = sph.planar_volume(m, rho, x, "axisymmetric", r_min=0.25)
    np.testing.assert_allclose(V, [1 / (2 * math.pi * 0.25 * 2), 1 / (2 * math.pi * 0.5 * 2)])


# -- singular correction ----------------------------------------------------------------------


def lone_particles(mode: str, x) -> ParticleSet:
    ps = ParticleSet()
    x = np.asarray(x, dtype=float)
    m = RHO0 * DX**2 * (2 * np.pi * x[:, 0] if mode == "axisymmetric" else 1.0)
    ps.append(m=m, rho=RHO0, rho0=RHO0, x=x, v=[[1.0, -2.0], [-3.0, 0.5]][:len(x)], h=DX,
              h0=DX, p=1.0e8, c=4500.0)
    return ps


def test_singular_correction_falls_back(mode):
    """Two particles alone (a rank-1 correction matrix) fall back to the uncorrected sum,
    and their rates are finite, in both momentum forms; in axisymmetric mode a particle
    near the axis that sees only its own mirror falls back too."""
    ps = lone_particles(mode, [[5.0e-3, 5.0e-3], [5.8e-3, 5.3e-3]])
    for form in ("symmetric", "corrected"):
        r = sph.compute_rates(ps, mode, SPHOptions(momentum_form=form))
        assert r.n_pairs == 1 and r.fallback.all()
        for name in ("D", "W", "drho_dt", "dv_dt", "de_dt"):
            assert np.all(np.isfinite(getattr(r, name))), name
    if mode == "axisymmetric":
        ps.x = [[0.3e-3, 5.0e-3], [0.3e-3, 15.0e-3]]
        r = sph.compute_rates(ps, mode)
        assert r.n_mirrors == 2 and r.fallback.all()
        assert np.all(np.isfinite(r.dv_dt)) and np.all(np.isfinite(r.D))


LONE = """
import numpy as np
from fesph_fenicsx import sph
for mode in ("plane_strain", "axisymmetric"):
    for x in ([[5e-3, 5e-3]], [[5e-3, 5e-3], [15e-3, 5e-3]]):
        x = np.array(x)
        ps = sph.ParticleSet()
        m = 7800.0 * 1e-6 * (2 * np.pi * x[:, 0] if mode == "axisymmetric" else 1.0)
        ps.append(m=m, rho=7800.0, rho0=7800.0, x=x, v=np.ones_like(x), h=1e-3, h0=1e-3,
                  p=1e8, c=4500.0)
        r = sph.compute_rates(ps, mode)
        assert r.n_pairs == 0 and r.n_candidates == 0 and r.fallback.all(), r
        assert np.isfinite(r.dv_dt).all() and np.isfinite(r.D).all()
        np.testing.assert_array_equal(r.D[:, :2, :2], 0.0)
print("ok")
"""


def test_particles_without_neighbours_fall_back():
    """Particles without a single neighbour (one alone, or two beyond each other's
    support: no candidate pair) get the uncorrected sum of nothing: zero in-plane
    velocity gradient, finite rates. Run in a fresh interpreter, so that a crash of the
    compiled pair loop fails this test only."""
    out = on_rank0(lambda: run_fresh(LONE, timeout=120))
    assert out.returncode == 0 and out.stdout.strip() == "ok", (
        f"exit {out.returncode}: {out.stderr[-2000:]}")


# -- particle data of cells -----------------------------------------------------------------------


def test_allgather_particle_data_orders_by_source_on_one_rank():
    """One rank: data already in source order come back as they are (the same dict),
    other orders sorted by source, stably, scalars kept."""
    from mpi4py import MPI

    from fesph_fenicsx.coupling.conversion import allgather_particle_data

    data = {"m": np.array([1.0, 2.0, 3.0]), "source": np.array([4, 9, 11]), "mat": 0}
    assert allgather_particle_data(MPI.COMM_SELF, data) is data
    data = {"m": np.array([1.0, 2.0, 3.0, 4.0]), "source": np.array([9, 4, 11, 4]),
            "mat": 0}
    out = allgather_particle_data(MPI.COMM_SELF, data)
    assert np.array_equal(out["source"], [4, 4, 9, 11])
    assert np.array_equal(out["m"], [2.0, 4.0, 1.0, 3.0]) and np.all(out["mat"] == 0)


def test_allgather_particle_data_of_all_ranks():
    """Collective: every rank's data, in input-cell order whatever rank held which cell,
    a scalar of each rank broadcast over its particles."""
    from fesph_fenicsx.coupling.conversion import allgather_particle_data

    src = np.arange(COMM.rank, 12, COMM.size)[::-1]  # rank r holds cells r, r + size, ...
    data = {"m": src * 1.0, "source": src}
    if COMM.size > 1:
        data["body"] = COMM.rank
    out = allgather_particle_data(COMM, data)
    np.testing.assert_array_equal(out["source"], np.arange(12))
    np.testing.assert_array_equal(out["m"], np.arange(12.0))
    if COMM.size > 1:
        np.testing.assert_array_equal(out["body"], np.arange(12) % COMM.size)


def test_cell_particle_data_of_cells(make_scene, mode):
    """The particle data of cells: mass of the cell's node shares, position at the node
    mean, the share-weighted velocity (momentum kept), the cell's state; no cell gives
    empty arrays; a cell out of range is an IndexError."""
    from fesph_fenicsx.coupling import cell_particle_data
    from fesph_fenicsx.fe import FESolid
    from fesph_fenicsx.materials import TAYLOR_STEEL

    fe = FESolid(make_scene(mode, distorted=True), [TAYLOR_STEEL])
    fe.v = np.column_stack([np.sin(300 * fe.x[:, 1]), -50.0 + fe.x[:, 0] * 1e3])
    cells = np.arange(fe.n_cells)[::2]
    d = cell_particle_data(fe, cells, 1.5)
    share = fe.node_share[cells]
    np.testing.assert_allclose(d["m"], share.sum(axis=1), rtol=1e-14)
    np.testing.assert_allclose(d["x"], fe.x[fe.cells[cells]].mean(axis=1), rtol=1e-14)
    mom = (share[:, :, None] * fe.v[fe.cells[cells]]).sum(axis=1)
    np.testing.assert_allclose(d["m"][:, None] * d["v"], mom, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(d["h0"], 1.5 * np.sqrt(fe.area0[cells]), rtol=1e-14)
    assert (d["e"] >= 0).all() and (d["e"] > 0).any()  # the averaging loss, J/kg
    np.testing.assert_array_equal(d["source"], fe.input_cell[cells])
    ps = ParticleSet()
    ps.append(**d)
    assert ps.n == cells.size
    assert cell_particle_data(fe, np.zeros(0, dtype=np.int64))["m"].shape == (0,)
    with pytest.raises(IndexError):
        cell_particle_data(fe, np.array([fe.n_cells]))
