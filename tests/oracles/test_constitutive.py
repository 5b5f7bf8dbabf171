"""Oracles of the constitutive kernels (fesph_fenicsx.constitutive) against plain NumPy.

The compiled update, pressure, sound speed and viscosity are held to the NumPy statements
of the same formulas in ``oracle_numpy.py``. The two differ only in the order of a few sums
(matmul and einsum against explicit loops), so each result is compared at a few × eps of
the magnitude of the *terms* that enter it (not of the result, which can cancel):
TOL = 16 eps allows a few roundings per term, each amplified at most by a sum of three.
Where the arithmetic is the same operation for operation the comparison is exact.

Pure rank-local NumPy work: under mpirun every rank runs the same checks on its own.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

from fesph_fenicsx import constitutive
from fesph_fenicsx.constitutive import EOSLimitError, PointState
from fesph_fenicsx.materials import PRESETS, TAYLOR_STEEL, PointParameters

from . import oracle_numpy as ref

EPS, TOL = ref.EPS, ref.TOL
N = 400  # points per random state
FIELDS = ("rho", "e", "p", "sdev", "eps_p", "q")

#: (η range of the old and new densities, deviator size / Y₀): compression η > 0, tension
#: η < 0; above 1 part of the points yield.
CASES = {
    "compression-elastic": ((0.0, 0.2), 0.5),
    "compression-yielding": ((0.0, 0.2), 1.5),
    "tension-elastic": ((-0.1, 0.0), 0.5),
    "tension-yielding": ((-0.1, 0.0), 1.5),
    "mixed-yielding": ((-0.1, 0.3), 1.5),
}


@pytest.fixture(params=list(PRESETS.values()), ids=list(PRESETS))
def material(request):
    return request.param


def params(material, n: int) -> PointParameters:
    return PointParameters.gather([material], np.zeros(n, dtype=np.int64))


def copy_state(st: PointState) -> PointState:
    return PointState(*(getattr(st, f).copy() for f in FIELDS))


def random_step(rng, par: PointParameters, eta_range, stress):
    """A random state at tⁿ and the step data (state, ρⁿ⁺¹, D, W, Δt, q) for the points of
    ``par``: deviators up to ``stress`` Y₀ in von Mises norm, η of the old and new densities
    in ``eta_range``, energies of both signs, q ≥ 0 where tr D < 0 (as the viscosity gives)."""
    n = len(par)
    a = rng.normal(size=(n, 3, 3))
    s0 = ref.deviator(0.5 * (a + a.transpose(0, 2, 1)))
    s0 *= (stress * par.Y0 * rng.uniform(0.0, 1.0, n) / ref.von_mises(s0))[:, None, None]
    rho0 = par.rho0 / (1.0 - rng.uniform(*eta_range, n))
    rho1 = par.rho0 / (1.0 - rng.uniform(*eta_range, n))
    e0 = rng.uniform(-1e4, 1e5, n)  # J/kg
    st = PointState(rho=rho0, e=e0, p=ref.pressure(rho0, e0, par), sdev=s0,
                    eps_p=rng.uniform(0.0, 0.5, n), q=np.zeros(n))
    dt = 1e-8  # s
    a = rng.normal(size=(n, 3, 3))
    D = 1e4 * 0.5 * (a + a.transpose(0, 2, 1))  # 1/s: Δt|2G D| ~ Y₀/10 per step
    a = rng.normal(size=(n, 3, 3))
    W = 1e5 * 0.5 * (a - a.transpose(0, 2, 1))  # 1/s: a large spin rotates s noticeably
    trD = np.trace(D, axis1=1, axis2=2)
    q = np.where(trD < 0.0, rng.uniform(0.0, 1e8, n), 0.0)  # Pa
    return st, rho1, D, W, dt, q


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("with_failed", [False, True], ids=["intact", "failed"])
@pytest.mark.parametrize("with_q", [False, True], ids=["q0", "q"])
def test_update_matches_numpy(material, case, with_failed, with_q):
    """constitutive.update against the NumPy update, for every preset in compression,
    tension and both, elastic and yielding, with and without failed points and viscosity.
    Tolerance: TOL of each field's term magnitudes (module docstring)."""
    rng = np.random.default_rng(zlib.crc32(f"{material.name}-{case}-{with_failed}-{with_q}"
                                           .encode()))
    eta_range, stress = CASES[case]
    par = params(material, N)
    start, rho1, D, W, dt, q = random_step(rng, par, eta_range, stress)
    failed = rng.uniform(size=N) < 0.3 if with_failed else None
    q = q if with_q else None
    got, want = copy_state(start), copy_state(start)
    constitutive.update(got, rho1, D, W, dt, par, q, failed)
    ref.update(want, rho1, D, W, dt, par, q, failed)
    # The case exercises what it says.
    assert (want.eps_p > start.eps_p).any() == (stress > 1.0)
    if with_failed:
        np.testing.assert_array_equal(got.sdev[failed], 0.0)  # exactly: scaled by 0
        # the no-tension cut is taken at the same points
        np.testing.assert_array_equal(got.p[failed] == 0.0, want.p[failed] == 0.0)
    ref.assert_update_close(got, want, start, rho1, D, W, dt, par,
                            np.zeros(N) if q is None else q)


@pytest.mark.parametrize("layout", ["mixed", "broadcast", "strided"])
def test_update_layouts_match_numpy(layout):
    """constitutive.update for other layouts of its arguments against the NumPy update:
    points of all three presets in one table ("mixed"), one parameter column for every
    point ("broadcast": the table is broadcast), and non-contiguous ρⁿ⁺¹, D, W and q
    (Fortran-order and strided views: "strided"). Tolerance as for the update above."""
    rng = np.random.default_rng(zlib.crc32(layout.encode()))
    materials = list(PRESETS.values())
    index = rng.integers(0, 3, N) if layout == "mixed" else np.zeros(N, dtype=np.int64)
    par = PointParameters.gather(materials, index)
    start, rho1, D, W, dt, q = random_step(rng, par, (-0.1, 0.3), 1.5)
    failed = rng.uniform(size=N) < 0.2
    args = (rho1, D, W)
    if layout == "strided":
        wide = np.repeat(rho1, 2)  # a view of every other entry
        args = (wide[::2], np.asfortranarray(D), np.asfortranarray(W))
        q_arg = np.repeat(q, 2)[::2]
        assert not (args[0].flags.c_contiguous or args[1].flags.c_contiguous
                    or q_arg.flags.c_contiguous)
    else:
        q_arg = q
    given = PointParameters.gather(materials[:1], [0]) if layout == "broadcast" else par
    got, want = copy_state(start), copy_state(start)
    constitutive.update(got, *args, dt, given, q_arg, failed)
    ref.update(want, rho1, D, W, dt, par, q, failed)
    ref.assert_update_close(got, want, start, rho1, D, W, dt, par, q)


def limit_densities(rng, par: PointParameters) -> np.ndarray:
    """Densities around the EOS limit ρ_lim = ρ₀/(1 − 1/s) (a few ulps either side, where
    1 − sη is rounded to 0, a tiny value or below), ordinary ones, 0, negative, inf, NaN."""
    n = len(par)
    rho_lim = par.rho0 / (1.0 - 1.0 / par.s)
    rho = par.rho0 * rng.uniform(0.9, 1.5, n)
    k = np.arange(n)
    near = k % 5 == 0
    steps = rng.integers(-4, 5, n)
    for i in np.flatnonzero(near):
        r = rho_lim[i]
        for _ in range(abs(steps[i])):
            r = np.nextafter(r, np.inf if steps[i] > 0 else -np.inf)
        rho[i] = r
    special = np.array([0.0, -1.0, np.inf, np.nan, -0.0])
    pick = k % 37 == 3
    rho[pick] = special[np.arange(pick.sum()) % special.size]
    return rho


def test_eos_limit_detection_equals_check_compression():
    """The compiled limit test (``past_limit``, and the first bad point that ``pressures``,
    ``pressure`` and ``update`` report) equals check_compression's, point by point and in
    the first index and message, for densities a few ulps either side of the limit, 0,
    negative, inf and NaN. The same arithmetic both ways: exact. A bad point leaves the
    state as it was."""
    rng = np.random.default_rng(101)
    materials = list(PRESETS.values())
    par = PointParameters.gather(materials, rng.integers(0, 3, 200))
    rho = limit_densities(rng, par)
    bad = ref.past_limit(rho, par)
    assert 10 < bad.sum() < rho.size - 10  # both sides of the limit are exercised
    for i in range(rho.size):  # point by point, each against check_compression alone
        one = PointParameters(par.table[:, i:i + 1])
        kernel_bad = constitutive.past_limit(rho[i], par.rho0[i], par.s[i])
        try:
            constitutive.check_compression(rho[i:i + 1], one)
            rejected = False
        except EOSLimitError:
            rejected = True
        assert kernel_bad == rejected == bad[i], (i, rho[i])
    for lo in (0, int(np.flatnonzero(bad)[0]) + 1, int(np.flatnonzero(bad)[3])):
        sub = PointParameters(par.table[:, lo:])
        r = rho[lo:].copy()
        first = int(np.flatnonzero(bad[lo:])[0])
        with pytest.raises(EOSLimitError) as want:
            constitutive.check_compression(r, sub)
        assert want.value.index == first
        assert constitutive.pressures(r, np.zeros(r.size), sub.table)[1] == first
        with pytest.raises(EOSLimitError) as got:
            constitutive.pressure(r, np.zeros(r.size), sub)
        assert got.value.index == first and str(got.value) == str(want.value)
        st = PointState.at_rest(sub.rho0)
        before = copy_state(st)
        zeros = np.zeros((r.size, 3, 3))
        with pytest.raises(EOSLimitError) as got:
            constitutive.update(st, r, zeros, zeros, 1e-8, sub)
        assert got.value.index == first and str(got.value) == str(want.value)
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(st, f), getattr(before, f))


@pytest.mark.parametrize("eta_range", [(0.0, 0.5), (-0.3, 0.0)], ids=["compression", "tension"])
def test_pressure_matches_numpy(material, eta_range):
    """constitutive.pressure (and the point function cold_pressure) against NumPy, a scalar
    energy broadcast too. p = p_ref + Γ₀ρ₀e sums two terms of either sign: TOL of their
    magnitudes; p_ref and dp_ref/dη alone are products and quotients of factors away from
    cancellation (1 − sη ≥ ½ here): 8 eps relative."""
    rng = np.random.default_rng(zlib.crc32(f"p-{material.name}-{eta_range}".encode()))
    hi = eta_range[1] / material.s  # up to half the EOS limit in compression
    eta = rng.uniform(eta_range[0], hi if hi > 0 else 0.0, N)
    rho = material.rho0 / (1.0 - eta)
    e = rng.uniform(-1e5, 1e6, N)
    par = params(material, N)
    eta_k = 1.0 - par.rho0 / rho
    want = ref.cold_pressure(eta_k, par.rho0, par.c0, par.s, par.gamma0)
    for energy in (e, 2.5e4):
        got = constitutive.pressure(rho, energy, par)
        scale = np.abs(want[0]) + np.abs(par.gamma0 * par.rho0 * energy)
        assert np.all(np.abs(got - ref.pressure(rho, energy, par)) <= TOL * scale)
    for i in range(0, N, 7):
        got = constitutive.cold_pressure(eta_k[i], material.rho0, material.c0, material.s,
                                         material.gamma0)
        assert got == pytest.approx((want[0][i], want[1][i]), rel=8 * EPS, abs=0.0)


@pytest.mark.parametrize("eta_range", [(0.0, 0.5), (-0.3, 0.0)], ids=["compression", "tension"])
def test_bulk_sound_speed_matches_numpy(material, eta_range):
    """constitutive.bulk_sound_speed (and the point function sound_speed) against NumPy, in
    compression and tension. c_b² sums two terms of either sign: compared at TOL of the sum
    of their magnitudes; a scalar pressure broadcasts."""
    rng = np.random.default_rng(zlib.crc32(f"c-{material.name}-{eta_range}".encode()))
    hi = eta_range[1] / material.s
    eta = rng.uniform(eta_range[0], hi if hi > 0 else 0.0, N)
    rho = material.rho0 / (1.0 - eta)
    par = params(material, N)
    p = ref.pressure(rho, rng.uniform(-1e5, 1e6, N), par)
    want = ref.bulk_sound_speed(rho, p, par)
    got = constitutive.bulk_sound_speed(rho, p, par)
    _, dp = ref.cold_pressure(eta, par.rho0, par.c0, par.s, par.gamma0)
    c2_scale = (np.abs(dp) + np.abs(p) * par.gamma0) * par.rho0 / rho**2
    assert np.all(np.abs(got**2 - want**2) <= TOL * c2_scale)
    for i in range(0, N, 11):
        c = constitutive.sound_speed(rho[i], p[i], material.rho0, material.c0, material.s,
                                     material.gamma0)
        assert c == got[i]  # the array function is this point function
    np.testing.assert_allclose(constitutive.bulk_sound_speed(rho, 0.0, par),
                               ref.bulk_sound_speed(rho, 0.0, par), rtol=TOL, atol=0.0)


def test_bulk_sound_speed_clips_and_propagates_nan():
    """A tension so large that c_b² < 0 gives exactly 0 (clipped, as np.maximum does); a
    NaN density or pressure gives NaN (np.maximum lets it through); the ordinary points
    agree with NumPy at TOL relative."""
    par = params(TAYLOR_STEEL, 6)
    r0 = TAYLOR_STEEL.rho0
    rho = np.array([r0, 0.5 * r0, math.nan, r0, 1.2 * r0, 0.9 * r0])
    p = np.array([0.0, -1e12, 0.0, math.nan, -1e14, 1e9])  # Pa
    got = constitutive.bulk_sound_speed(rho, p, par)
    want = ref.bulk_sound_speed(rho, p, par)
    np.testing.assert_allclose(got, want, rtol=TOL, atol=0.0)  # (NaN == NaN here)
    assert got[1] == 0.0 and got[4] == 0.0 and np.isnan(got[2]) and np.isnan(got[3])


def test_artificial_viscosity_matches_numpy():
    """constitutive.artificial_viscosity (and the point function bulk_viscosity) against
    NumPy for several coefficient pairs: two terms of the same sign for tr D < 0, so a few
    roundings relative; exactly 0 for tr D ≥ 0, −0 and NaN."""
    rng = np.random.default_rng(5)
    rho = rng.uniform(7e3, 9e3, N)
    length = rng.uniform(1e-4, 1e-3, N)
    trD = rng.normal(scale=1e5, size=N)
    trD[:3] = (0.0, -0.0, math.nan)
    cb = rng.uniform(3e3, 5e3, N)
    for Cq, Cl in ((1.5, 0.06), (0.0, 0.0), (2.0, 0.1)):
        q = constitutive.artificial_viscosity(rho, length, trD, cb, Cq, Cl)
        want = ref.artificial_viscosity(rho, length, trD, cb, Cq, Cl)
        np.testing.assert_allclose(q, want, rtol=TOL, atol=0.0)
        assert np.all(q[~(trD < 0.0)] == 0.0)
        for i in range(0, N, 13):
            assert constitutive.bulk_viscosity(rho[i], length[i], trD[i], cb[i], Cq, Cl) == q[i]
    assert (trD < 0).sum() > N // 3
