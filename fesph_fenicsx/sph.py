"""SPH particles, kernel, neighbour search and the corrected derivative (ALGORITHM.md §2.3, §3.2).

What is here:

- :class:`ParticleSet`: struct-of-arrays particle storage with geometric capacity growth, so
  FE cells can be converted into particles during a run (paper §3.1) without reallocating
  every step. Every field is exposed as a view of the first ``n`` rows.
- :func:`kernel_W`, :func:`kernel_gradW`: the 2D cubic B-spline, support 2h.
- :class:`NeighbourSearch`: candidate pairs with a Verlet skin from a compiled cell grid
  (``scipy.spatial.cKDTree`` for sparse clouds and the NumPy backend) over
  an *extended* point set = real particles + mirrors across r = 0 (axisymmetric) + ghost
  points (active FE cells, ALGORITHM.md §5.1) + mirrors of ghosts. A pair is kept only if at
  least one side is a real particle; ghosts and mirrors take part in the sums of real
  particles but receive nothing.
- :func:`compute_rates`: the single entry point. Corrected velocity gradient (paper eq. 1,
  Chen–Beraun–Jih) → D, W, continuity dρ/dt = −ρ tr D; momentum in the symmetric
  (momentum-conserving) form or in the paper's corrected form; Monaghan artificial viscosity
  and its heating; the energy rate consistent with the symmetric form.
- :func:`smoothing_length` (paper eq. 2) and :func:`particle_time_steps`.

Conventions: SI units; positions/velocities (n, 2) with index 0 = x (or r ≥ 0), 1 = y (or z);
tensors (n, 3, 3) with index 2 = out of plane (θ in axisymmetric). In axisymmetric mode a
particle is a ring: ``m`` is the ring mass (it includes 2πr) and the 2D sums use the planar
volume V = m/(2π r ρ) and planar mass m' = ρ V = m/(2π r); in plane strain m is the mass per
unit thickness and V = m/ρ.

Performance, measured when the list was built by ``cKDTree`` (the grid builds it faster,
benchmarks/MEASUREMENTS.md; 2-core container, numpy 1.24, numba 0.56, scipy 1.10) on a jittered
square lattice, h = 1.3 × spacing, ≈ 11 candidate and ≈ 10 active pairs per particle; µs per
particle per call, mean of 20 calls, symmetric / corrected momentum form::

    mode          n       cKDTree build   rates, list reused (numpy)   (numba)
    plane_strain  1 000   1.3-2.5         4.3 / 4.3                    1.1 / 1.3
    plane_strain  10 000  1.3-1.5         4.0 / 5.4                    1.1 / 1.4
    axisymmetric  1 000   1.5-1.6         2.9 / 3.6                    1.2 / 1.7
    axisymmetric  10 000  1.4-2.0         5.3 / 6.1                    1.6 / 2.8

"rates" is the whole :func:`compute_rates` (Verlet check + distance filter + extended arrays
+ pair sums + A⁻¹, D, W, momentum, energy). With numba the pair sums cost only ≈ 0.3 µs per
particle; the rest is NumPy bookkeeping (the candidate distance filter ≈ 0.6 µs). The NumPy
backend spends ≈ 3-4 µs per particle in ``np.bincount`` scatter-adds. Numba is therefore the
default backend (≈ 3.5× faster; 1-3 µs per particle at 10 000, under the 5 µs target); the
NumPy backend is kept as the readable reference and is tested to agree to round-off. A list
rebuild adds the build column on the steps that need it (with skin 0.1 a rebuild is needed
once some particle has moved 0.1 max h).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from .constitutive import PointState, cauchy_stress

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
GeometryMode = Literal["axisymmetric", "plane_strain"]
GEOMETRY_MODES = ("axisymmetric", "plane_strain")

#: Exponent ν of eq. (2), h = h₀(ρ₀/ρ)^(1/ν): rings in (r, z) fill 3D volume (ALGORITHM.md §3.2).
NU = {"axisymmetric": 3.0, "plane_strain": 2.0}

_TWO_PI = 2.0 * np.pi


def _check_mode(mode: str) -> None:
    if mode not in GEOMETRY_MODES:
        raise ValueError(f"geometry mode must be one of {GEOMETRY_MODES}, got {mode!r}")


# --------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SPHOptions:
    """Settings of the SPH rate evaluation (ALGORITHM.md §2.3, §3.2).

    Attributes:
        momentum_form: ``"symmetric"``: dvᵢ/dt = Σⱼ m′ⱼ(σᵢ/ρᵢ² + σⱼ/ρⱼ² − Πᵢⱼ I)·∇ᵢWᵢⱼ
            (+ hoop terms), momentum-conserving; ``"corrected"``: dvᵢ/dt = (∇·σ)ᵢ/ρᵢ with
            the corrected derivative of eq. (1) applied to σⱼ − σᵢ (+ hoop + viscosity).
            Default symmetric: ALGORITHM.md §3.2 reports the corrected form unstable in the
            Taylor case 1–2 µs after impact.
        alpha: Monaghan linear viscosity coefficient α, 1 (§2.3 [choice] 1).
        beta: Monaghan quadratic viscosity coefficient β, 1 (§2.3 [choice] 2).
        eps_visc: regulariser of μᵢⱼ, the 0.01 in |xᵢⱼ|² + 0.01 h̄², 1.
        skin: Verlet skin as a fraction of the largest support radius, 1: each point's
            candidates reach κ h + skin·κ·max(h) (see :class:`NeighbourSearch`).
        ghost_skin: Verlet skin of the coupled method's ghost-cell list
            (:class:`~fesph_fenicsx.interface.GhostSearch`), fraction of its reach, 1.
            Only how often the list is rebuilt depends on it, not which cells are ghosts:
            0.3 rebuilt the 658-cell coupled Taylor run's list 45 times against 119 at 0.1,
            same results to the bit (benchmarks/MEASUREMENTS.md).
        support: kernel support factor κ (support radius = κh), 1. The cubic B-spline has
            support 2h; κ ≠ 2 rescales it, W(r; κh/2).
        cond_tol: A is replaced by the identity (uncorrected sum) when
            |det A| / (½‖A‖_F²) < cond_tol (the ratio is 2σ₁σ₂/(σ₁² + σ₂²): 1 for A ∝ I,
            0 for rank-deficient A), or ‖A‖_F < 1e-8, 1.
        r_min_factor: in axisymmetric mode r is replaced by max(r, r_min_factor·h) in the
            planar volume m/(2πrρ), the hoop rate v_r/r and the hoop forces, 1.
        backend: ``"numba"`` (default, faster, see module docstring) or ``"numpy"``.
        artificial_stress: ε of Monaghan's (2000) artificial stress against the tensile
            instability: each pair adds (Rᵢ + Rⱼ) fᵢⱼ⁴ to σᵢ/ρᵢ² + σⱼ/ρⱼ², with
            R = −ε σ₊/ρ² from the positive (tensile) in-plane principal stresses and
            fᵢⱼ = W(rᵢⱼ)/W(Δp); 0 switches it off.
        art_q0: Δp/h of that reference distance (the particle spacing over h).
        axis_blend: axisymmetric: within axis_blend·h of the axis D_θθ blends linearly from
            v_r/r to D_rr, its value on the axis (0: off). Default 2 (the kernel support):
            without it near-axis rings of the Taylor foot are driven off the axis and the
            coupled run blows up; measurements in benchmarks/MEASUREMENTS.md.
    """

    momentum_form: Literal["symmetric", "corrected"] = "symmetric"
    alpha: float = 1.0  # 1
    beta: float = 2.0  # 1
    eps_visc: float = 0.01  # 1
    skin: float = 0.1  # 1, fraction of the support radius
    ghost_skin: float = 0.3  # 1, fraction of the ghost list's reach
    support: float = 2.0  # 1, support radius / h
    cond_tol: float = 1.0e-2  # 1
    r_min_factor: float = 0.05  # 1, fraction of h
    backend: Literal["numpy", "numba"] = "numba"
    artificial_stress: float = 0.0  # 1, Monaghan's ε (0: off)
    axis_blend: float = 2.0  # 1, fraction of h over which D_θθ blends to D_rr at the axis
    art_q0: float = 1.0 / 1.5  # 1, reference spacing / h of the artificial stress

    def __post_init__(self) -> None:
        if self.momentum_form not in ("symmetric", "corrected"):
            raise ValueError(
                "SPHOptions: field 'momentum_form' must be 'symmetric' or 'corrected', "
                f"got {self.momentum_form!r}")
        if self.backend not in ("numpy", "numba"):
            raise ValueError(
                f"SPHOptions: field 'backend' must be 'numpy' or 'numba', got {self.backend!r}")
        for name in ("alpha", "beta", "skin", "ghost_skin"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"SPHOptions: field {name!r} must be finite and >= 0, "
                                 f"got {value!r}")
        for name in ("eps_visc", "support", "r_min_factor"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"SPHOptions: field {name!r} must be finite and > 0, "
                                 f"got {value!r}")
        if not (np.isfinite(self.artificial_stress) and self.artificial_stress >= 0.0):
            raise ValueError("SPHOptions: field 'artificial_stress' must be >= 0, "
                             f"got {self.artificial_stress!r}")
        if not (0.0 < self.art_q0 < 2.0):
            raise ValueError(f"SPHOptions: field 'art_q0' must be in (0, 2), got {self.art_q0!r}")
        if not (0.0 <= self.cond_tol < 1.0):
            raise ValueError(f"SPHOptions: field 'cond_tol' must be in [0, 1), "
                             f"got {self.cond_tol!r}")


# --------------------------------------------------------------------------------------------
# Particle storage
# --------------------------------------------------------------------------------------------

# name: (trailing shape, dtype, description with units)
_FIELDS: dict[str, tuple[tuple[int, ...], type, str]] = {
    "mat": ((), np.int64, "material index into the scene's material list"),
    "body": ((), np.int64, "body index"),
    "id": ((), np.int64, "unique particle id (running counter, never reused)"),
    "source": ((), np.int64, "FE cell the particle came from (its index in the input mesh), "
                             "-1 if none"),
    "m": ((), np.float64, "mass, kg (axisymmetric: ring mass incl. 2πr; plane: kg/m)"),
    "rho": ((), np.float64, "density, kg/m³"),
    "rho0": ((), np.float64, "reference density of eq. (2), kg/m³"),
    "x": ((2,), np.float64, "position (x or r, y or z), m"),
    "v": ((2,), np.float64, "velocity, m/s"),
    "sdev": ((3, 3), np.float64, "deviatoric Cauchy stress, Pa"),
    "p": ((), np.float64, "pressure (EOS, without q), Pa"),
    "q": ((), np.float64, "artificial bulk viscosity pressure, Pa"),
    "e": ((), np.float64, "specific internal energy, J/kg"),
    "eps_p": ((), np.float64, "equivalent plastic strain, 1"),
    "h": ((), np.float64, "smoothing length, m"),
    "h0": ((), np.float64, "reference smoothing length of eq. (2), m"),
    "c": ((), np.float64, "sound speed used by the artificial viscosity and dt, m/s"),
}


def _field_property(name: str, doc: str) -> property:
    def getter(self: ParticleSet) -> np.ndarray:
        # The views of the first n rows are made once per change of n or of the buffers (a
        # copy or a pickle of the set leaves the views out, see __getstate__): a solver
        # step reads some 50 fields, and slicing anew cost 0.4 us a read.
        if self._views_n != self.n or self._views_of is not self._buf:
            self._views = {k: b[: self.n] for k, b in self._buf.items()}
            self._views_n, self._views_of = self.n, self._buf
        return self._views[name]

    def setter(self: ParticleSet, value: npt.ArrayLike) -> None:
        self._buf[name][: self.n] = value

    return property(getter, setter, doc=f"{doc}; view of the first n rows.")


@dataclass(eq=False)
class ParticleSet:
    """SPH particles as a struct of arrays with capacity-based storage.

    Every field of ``_FIELDS`` (mat, body, id, source, m, rho, rho0, x, v, sdev, p, q, e,
    eps_p, h, h0, c) is a property returning a *view* of the first ``n`` rows of a buffer of
    length ``capacity``; assigning to it copies into the buffer. :meth:`append` grows the
    buffers geometrically (×2), so appending k particles costs O(k) amortised. Views taken
    before an append that grows the capacity refer to the old buffers: take them again.
    """

    n: int = 0
    capacity: int = 0
    next_id: int = 0
    _buf: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    _views: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)
    _views_n: int | None = field(default=None, repr=False, compare=False)
    _views_of: dict | None = field(default=None, repr=False, compare=False)  # their buffers

    def __getstate__(self) -> dict:  # copies and pickles: the buffers, not the views
        state = self.__dict__.copy()
        state.update(_views={}, _views_n=None, _views_of=None)
        return state

    def __post_init__(self) -> None:
        if not self._buf:
            self._allocate(self.capacity)

    def _allocate(self, capacity: int) -> None:
        new = {}
        for name, (shape, dtype, _) in _FIELDS.items():
            arr = np.zeros((capacity, *shape), dtype=dtype)
            if name in self._buf:
                arr[: self.n] = self._buf[name][: self.n]
            new[name] = arr
        self._buf = new
        self.capacity = capacity
        self._views_n = None  # (views of the new buffers on the next read)

    def reserve(self, capacity: int) -> None:
        """Make room for at least ``capacity`` particles (keeps the data)."""
        if capacity > self.capacity:
            self._allocate(max(capacity, 2 * self.capacity, 16))

    def __len__(self) -> int:
        return self.n

    def append(self, *, m: npt.ArrayLike, rho: npt.ArrayLike, rho0: npt.ArrayLike,
               x: npt.ArrayLike, v: npt.ArrayLike, h: npt.ArrayLike, h0: npt.ArrayLike,
               mat: npt.ArrayLike = 0, body: npt.ArrayLike = 0,
               sdev: npt.ArrayLike | None = None, p: npt.ArrayLike = 0.0,
               q: npt.ArrayLike = 0.0, e: npt.ArrayLike = 0.0, eps_p: npt.ArrayLike = 0.0,
               c: npt.ArrayLike = 0.0, source: npt.ArrayLike = -1) -> IntArray:
        """Append k particles (e.g. converted FE cells, paper §3.1) and return their indices.

        Args:
            m: (k,) mass, kg (axisymmetric: ring mass including 2πr).
            rho: (k,) density, kg/m³. rho0: (k,) reference density of eq. (2), kg/m³.
            x: (k, 2) position, m (axisymmetric: r ≥ 0). v: (k, 2) velocity, m/s.
            h: (k,) smoothing length, m. h0: (k,) reference smoothing length, m.
            mat, body: material and body index. sdev: (k, 3, 3) deviatoric stress, Pa
                (default 0). p, q: pressure and viscosity, Pa. e: J/kg. eps_p: 1.
            c: sound speed, m/s. source: FE cell index or −1.
            Scalars broadcast to k.

        Raises:
            ValueError: naming the field, for non-positive or non-finite m, rho, rho0, h, h0,
                non-finite x or v, or shapes that do not match.
        """
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        k = x.shape[0]  # the number of new particles is set by the positions
        values: dict[str, np.ndarray] = {}
        given = dict(m=m, rho=rho, rho0=rho0, x=x, v=v, h=h, h0=h0, mat=mat, body=body,
                     sdev=0.0 if sdev is None else sdev, p=p, q=q, e=e,
                     eps_p=eps_p, c=c, source=source)
        for name, val in given.items():
            shape, dtype, _ = _FIELDS[name]
            arr = np.asarray(val, dtype=dtype)
            # whole arrays (most callers), or one value for all (the copy broadcasts it)
            if arr.shape == (k, *shape) or (arr.ndim == 0 and k):
                values[name] = arr
                continue
            try:
                values[name] = np.broadcast_to(arr, (k, *shape))
            except ValueError as err:
                raise ValueError(f"ParticleSet.append: field {name!r} has shape "
                                 f"{np.shape(val)}, expected {(k, *shape)}") from err
        n0, n1 = self.n, self.n + k
        sl = slice(n0, n1)
        checked = False
        if HAVE_NUMBA and 0 < k and n1 <= self.capacity:
            # Copy into the free rows first and check the copies in one compiled pass (the
            # rows count only once n moves on); the checks below name what is wrong.
            buf = self._buf
            for name, val in values.items():
                buf[name][sl] = val
            checked = _new_rows_ok(buf["m"], buf["rho"], buf["rho0"], buf["h"], buf["h0"],
                                   buf["x"], buf["v"], buf["sdev"], buf["p"], buf["q"],
                                   buf["e"], buf["eps_p"], buf["c"], n0, n1)
        if not checked:
            for name in ("m", "rho", "rho0", "h", "h0"):
                val = values[name]
                if not (val > 0.0).all() or not np.isfinite(val).all():
                    val = np.broadcast_to(val, (k,))
                    i = int(np.flatnonzero(~(np.isfinite(val) & (val > 0.0)))[0])
                    raise ValueError(f"ParticleSet.append: field {name!r} must be finite and "
                                     f"> 0, got {val[i]!r} for new particle {i}")
            for name in ("x", "v", "sdev", "p", "q", "e", "eps_p", "c"):
                if not np.isfinite(values[name]).all():
                    raise ValueError(f"ParticleSet.append: field {name!r} must be finite")
            self.reserve(n1)
            for name, val in values.items():
                self._buf[name][sl] = val
        self._buf["id"][sl] = np.arange(self.next_id, self.next_id + k, dtype=np.int64)
        self.n = n1
        self.next_id += k
        return np.arange(n0, n1, dtype=np.int64)

    def remove(self, idx: npt.ArrayLike) -> None:
        """Delete particles ``idx`` (order of the others is kept)."""
        keep = np.ones(self.n, dtype=bool)
        keep[np.asarray(idx, dtype=np.int64)] = False
        k = int(keep.sum())
        for name in _FIELDS:
            self._buf[name][:k] = self._buf[name][: self.n][keep]
        self.n = k

    def cauchy(self, with_q: bool = True) -> Array:
        """σ = −(p + q) I + s, (n, 3, 3), Pa."""
        return cauchy_stress(self.sdev, self.p, self.q if with_q else None)

    def planar_volume(self, mode: GeometryMode, r_min: Array | float = 0.0) -> Array:
        """Planar volume used in the 2D sums, m² (:func:`planar_volume`)."""
        return planar_volume(self.m, self.rho, self.x, mode, r_min)

    def point_state(self) -> PointState:
        """A :class:`~fesph_fenicsx.constitutive.PointState` of *views* (updated in place)."""
        return PointState(rho=self.rho, e=self.e, p=self.p, sdev=self.sdev, eps_p=self.eps_p,
                          q=self.q)

    def update_smoothing_length(self, mode: GeometryMode) -> None:
        """h ← h₀(ρ₀/ρ)^(1/ν) (paper eq. 2), in place."""
        self.h = smoothing_length(self.h0, self.rho0, self.rho, mode)


# The field properties (documented in _FIELDS) are attached here so there is one list.
for _name, (_shape, _dtype, _doc) in _FIELDS.items():
    setattr(ParticleSet, _name, _field_property(_name, _doc))
del _name, _shape, _dtype, _doc


@dataclass
class GhostSet:
    """Ghost ("virtual") points: active FE cells near the interface (ALGORITHM.md §5.1).

    They take part in the sums of real particles and receive nothing. Shapes as in
    :class:`ParticleSet`; all arrays (k,) or (k, 2) or (k, 3, 3).

    Attributes:
        x: position (cell centroid / node mean), m. v: velocity (node mean), m/s.
        m: mass, kg (axisymmetric: ring mass). rho: density m/V of the cell, kg/m³.
        h: smoothing length, m. c: sound speed, m/s.
        sdev: deviatoric stress, Pa. p: pressure, Pa. q: viscosity pressure, Pa.
        ids: optional identity (e.g. FE cell indices). The neighbour list is rebuilt when
            the ids (or, without ids, the number of ghosts) change.
    """

    x: Array
    v: Array
    m: Array
    rho: Array
    h: Array
    c: Array
    sdev: Array
    p: Array
    q: Array | None = None
    ids: IntArray | None = None

    def __post_init__(self) -> None:
        k = np.shape(self.x)[0]
        if self.q is None:
            self.q = np.zeros(k)
        for name in ("m", "rho", "h"):
            if np.any(~(np.asarray(getattr(self, name)) > 0.0)):
                raise ValueError(f"GhostSet: field {name!r} must be > 0")

    def __len__(self) -> int:
        x = self.x  # (an array but for sets made by hand: np.shape costs a microsecond)
        return x.shape[0] if isinstance(x, np.ndarray) else int(np.shape(x)[0])

    @classmethod
    def of_checked_arrays(cls, **fields) -> GhostSet:
        """A GhostSet of arrays whose m, ρ, h are known to be > 0 (the FE cells' own state:
        masses from ρ₀A₀, densities checked by the EOS), without the per-call checks."""
        g = cls.__new__(cls)
        g.__dict__.update(fields)
        return g

    def cauchy(self) -> Array:
        return cauchy_stress(self.sdev, self.p, self.q)


def planar_volume(m: Array, rho: Array, x: Array, mode: GeometryMode,
                  r_min: Array | float = 0.0) -> Array:
    """Planar volume of the 2D sums, m².

    Axisymmetric: V = m / (2π max(r, r_min) ρ) (a ring of mass m at radius r);
    plane strain: V = m/ρ (m per unit thickness).
    """
    _check_mode(mode)
    if mode == "axisymmetric":
        return m / (_TWO_PI * np.maximum(x[:, 0], r_min) * rho)
    return m / rho


def smoothing_length(h0: Array, rho0: Array, rho: Array, mode: GeometryMode) -> Array:
    """Paper eq. (2): h = h₀ (ρ₀/ρ)^(1/ν), ν = 3 axisymmetric, 2 plane strain (m).

    The root is :func:`~fesph_fenicsx.constitutive.eq2_root`, the one the compiled passes
    take, so every path gives the same bits (NumPy's own power may take a SIMD pow on some
    CPUs); ``h0 * (rho0 / rho) ** (1 / ν)`` without Numba."""
    _check_mode(mode)
    if not HAVE_NUMBA:
        return h0 * (rho0 / rho) ** (1.0 / NU[mode])
    h0, rho0, rho = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                          for a in (h0, rho0, rho)))
    out = _smoothing_length_loop(np.ascontiguousarray(h0).ravel(),
                                 np.ascontiguousarray(rho0).ravel(),
                                 np.ascontiguousarray(rho).ravel(), NU[mode])
    return out.reshape(h0.shape)[()]  # (a NumPy scalar for scalar arguments, as before)


def particle_time_steps(h: Array, c: Array, v: Array) -> Array:
    """Per-particle time-step limit dtᵢ = hᵢ / (cᵢ + |vᵢ|), s.

    The solver takes Δt = CFL · min over particles (and FE cells), ALGORITHM.md §3.1.
    """
    return h / (c + np.sqrt(np.einsum("ni,ni->n", v, v)) + 1.0e-300)


# --------------------------------------------------------------------------------------------
# Kernel
# --------------------------------------------------------------------------------------------


def kernel_W(r: Array, h: Array) -> Array:
    """2D cubic B-spline W(r, h), 1/m², support 2h.

    With q = r/h and σ = 10/(7πh²): W = σ(1 − 3/2 q² + 3/4 q³) for q < 1,
    σ/4 (2 − q)³ for 1 ≤ q < 2, 0 otherwise (Monaghan & Lattanzio 1985).
    """
    q = r / h
    sig = 10.0 / (7.0 * np.pi * h * h)
    w = np.where(q < 1.0, 1.0 - 1.5 * q * q + 0.75 * q**3, 0.25 * (2.0 - q) ** 3)
    return np.where(q < 2.0, sig * w, 0.0)


def kernel_dWdr(r: Array, h: Array) -> Array:
    """dW/dr of :func:`kernel_W`, 1/m³: σ/h(−3q + 9/4 q²) for q < 1, −3σ/(4h)(2 − q)² for
    1 ≤ q < 2, 0 otherwise."""
    q = r / h
    sig = 10.0 / (7.0 * np.pi * h * h)
    dw = np.where(q < 1.0, -3.0 * q + 2.25 * q * q, -0.75 * (2.0 - q) ** 2)
    return np.where(q < 2.0, sig / h * dw, 0.0)


def kernel_gradW(dx: Array, h: Array) -> Array:
    """∇ᵢWᵢⱼ = dW/dr · xᵢⱼ/|xᵢⱼ| for xᵢⱼ = xᵢ − xⱼ of shape (k, 2), 1/m³ (0 at r = 0)."""
    r = np.sqrt(np.einsum("ki,ki->k", dx, dx))
    f = np.where(r > 0.0, kernel_dWdr(r, h) / np.where(r > 0.0, r, 1.0), 0.0)
    return dx * f[:, None]


# --------------------------------------------------------------------------------------------
# Neighbour search
# --------------------------------------------------------------------------------------------


class NeighbourSearch:
    """Verlet-skin candidate pairs over the extended point set (real + mirrors + ghosts).

    Extended indexing: [0, n) real particles, then mirrors of real particles, then ghosts,
    then mirrors of ghosts. At a build, with R = κ·max(h)·(1 + skin + headroom), the
    candidates are the pairs i < j within R with a real side (real points come first, so
    i < n). Mirrors (axisymmetric) are made for every real or ghost point with r < R at
    build time. The headroom (default 0.25) is for points that come later with a larger h
    (ghosts of coarser FE cells): up to (1 + headroom)·max h they extend the list instead of
    rebuilding it; it costs only the mirrors of points within R of the axis (the pairs are
    chosen by reach, below, and the cell grid's side by the reaches too).

    Of those it keeps the pairs within (ρᵢ + ρⱼ)/2, each point's reach ρ = κ h + skin·κ·max h
    (R alone, set by the largest h, would keep several times the pairs needed where h
    varies). The list is reused while 2·d_max + κ·max(h_now) ≤ R and 2·d_max ≤ min(ρ − κ h_now)
    over the points, d_max the largest displacement of a real or ghost point since the
    build: then every pair with |xᵢⱼ| < κ h_ij now was kept at the build, and every point
    that now needs a mirror (r < κ max h) had one.
    It is rebuilt when that fails or when the mode changes, or the particles other than by
    an append; particles appended and ghosts that change (a conversion in the coupled
    method) are followed without a rebuild (:meth:`_extend`; the same tests hold after it).
    The candidates come from a cell grid (compiled; its side is half the largest reach) or a
    k-d tree (without Numba, and for sparse clouds).

    Attributes:
        n_builds: number of builds. n_extends: number of extensions. n_calls: number of
        :meth:`update` calls. t_build: time spent in builds and extensions, s.
    """

    def __init__(self, support: float = 2.0, skin: float = 0.1, headroom: float = 0.25,
                 comm=None):
        if not support > 0.0:
            raise ValueError(f"NeighbourSearch: 'support' must be > 0, got {support!r}")
        if not skin >= 0.0:
            raise ValueError(f"NeighbourSearch: 'skin' must be >= 0, got {skin!r}")
        if not headroom >= 0.0:
            raise ValueError(f"NeighbourSearch: 'headroom' must be >= 0, got {headroom!r}")
        self.support = float(support)
        self.skin = float(skin)
        self.headroom = float(headroom)
        # The pairs of real particle i are this rank's if i % size == rank (particles are
        # replicated; the sums over the pairs are added over the ranks, see reduce_sums).
        self.comm = comm if comm is not None and comm.size > 1 else None
        self._rank, self._size = ((self.comm.rank, self.comm.size) if self.comm is not None
                                  else (0, 1))
        self.n_builds = 0
        self.n_calls = 0
        self.t_build = 0.0
        self._key: tuple | None = None
        self.radius = 0.0
        self.mirror_real: IntArray = np.zeros(0, dtype=np.int64)
        self.mirror_ghost: IntArray = np.zeros(0, dtype=np.int64)
        self.pairs_i: IntArray = np.zeros(0, dtype=np.int64)
        self.pairs_j: IntArray = np.zeros(0, dtype=np.int64)
        self._x_real0 = np.zeros((0, 2))
        self._x_ghost0 = np.zeros((0, 2))
        self._reach_real = np.zeros(0)
        self._reach_ghost = np.zeros(0)
        self._margin = 0.0  # skin κ h_max of the build, m
        self._real_ids: IntArray | None = None
        self._ghost_ids: IntArray | None = None
        self.n_extends = 0

    @property
    def n_candidates(self) -> int:
        return int(self.pairs_i.shape[0])

    def _needs_build(self, key: tuple, x_real: Array, h_real: Array, x_ghost: Array,
                     h_ghost: Array) -> bool:
        if key != self._key:
            return True
        if HAVE_NUMBA:
            return bool(_needs_build_loop(x_real, self._x_real0, h_real, self._reach_real,
                                          x_ghost, self._x_ghost0, h_ghost, self._reach_ghost,
                                          float(self.support), float(self.radius)))
        d2 = 0.0
        if x_real.shape[0]:
            d = x_real - self._x_real0
            d2 = float(np.max(np.einsum("ni,ni->n", d, d)))
        if x_ghost.shape[0]:
            d = x_ghost - self._x_ghost0
            d2 = max(d2, float(np.max(np.einsum("ni,ni->n", d, d))))
        hmax = max(float(h_real.max(initial=0.0)), float(h_ghost.max(initial=0.0)))
        # Each point's own slack (see update): a pair that is now within κ h_ij was kept.
        slack = min(float((self._reach_real - self.support * h_real).min(initial=np.inf)),
                    float((self._reach_ghost - self.support * h_ghost).min(initial=np.inf)))
        dmax2 = 2.0 * np.sqrt(d2)
        return dmax2 + self.support * hmax > self.radius or dmax2 > slack

    def update(self, x_real: Array, h_real: Array, mode: GeometryMode,
               x_ghost: Array | None = None, h_ghost: Array | None = None,
               ghost_ids: IntArray | None = None, real_ids: IntArray | None = None) -> bool:
        """Bring the candidate list up to date; return True if it changed (rebuilt, or
        extended to appended particles and changed ghosts, see :meth:`_extend`; that needs
        ``real_ids``, the particles' identities, and ``ghost_ids``)."""
        _check_mode(mode)
        self.n_calls += 1
        x_ghost = np.zeros((0, 2)) if x_ghost is None else x_ghost
        h_ghost = np.zeros(0) if h_ghost is None else h_ghost
        n, ng = x_real.shape[0], x_ghost.shape[0]
        gid = None if ghost_ids is None else np.asarray(ghost_ids, dtype=np.int64)
        key = (mode, n, ng, None if gid is None else gid.tobytes())
        if not self._needs_build(key, x_real, h_real, x_ghost, h_ghost):
            return False
        t0 = time.perf_counter()
        if (key != self._key and self._extend(mode, x_real, h_real, x_ghost, h_ghost, gid,
                                              real_ids)):
            self._key = key
            self.n_extends += 1
            self.t_build += time.perf_counter() - t0
            if not self._needs_build(key, x_real, h_real, x_ghost, h_ghost):
                self._real_ids = None if real_ids is None else np.array(real_ids)
                self._ghost_ids = gid
                return True
            t0 = time.perf_counter()
        hmax = max(float(h_real.max(initial=0.0)), float(h_ghost.max(initial=0.0)))
        self.radius = self.support * hmax * (1.0 + self.skin + self.headroom)
        if mode == "axisymmetric":
            self.mirror_real = np.flatnonzero(x_real[:, 0] < self.radius)
            self.mirror_ghost = np.flatnonzero(x_ghost[:, 0] < self.radius)
        else:
            self.mirror_real = np.zeros(0, dtype=np.int64)
            self.mirror_ghost = np.zeros(0, dtype=np.int64)
        xe = self.extended(x_real, x_ghost)
        # Kept: the pairs with a real side (i < n) within (ρᵢ + ρⱼ)/2 of each other, with
        # each point's reach ρ = κ h + skin κ h_max (the one radius R is set by the largest
        # h, which inflates the list where h varies: 4.7 candidates per active pair in the
        # coupled half-space). Sorted by (i, j): a cache-friendly scatter, and an order that
        # does not depend on the tree's. The list holds every pair within κ h_ij while
        # 2 d_max ≤ min over points of (ρ − κ h), checked in _needs_build.
        margin = self.skin * self.support * hmax
        self._margin = margin
        self._reach_real = self.support * h_real + margin
        self._reach_ghost = self.support * h_ghost + margin
        reach = self.extended(self._reach_real, self._reach_ghost, "scalar")
        self.pairs_i, self.pairs_j = _candidate_pairs(xe, reach, n, self.radius,
                                                      self._rank, self._size)
        self._x_real0 = x_real.copy()
        self._x_ghost0 = x_ghost.copy()
        self._key = key
        self._real_ids = None if real_ids is None else np.array(real_ids)
        self._ghost_ids = gid
        self.n_builds += 1
        self.t_build += time.perf_counter() - t0
        return True

    def _extend(self, mode, x_real, h_real, x_ghost, h_ghost, ghost_ids, real_ids) -> bool:
        """Follow a conversion without a rebuild (see :meth:`_extend_steps`): with Numba in
        one compiled call (:func:`_extend_list_loop`, the same lists and reference arrays)
        that hands back only the new state (each NumPy call of the steps costs 1-3 µs, and
        there are some 60). Returns False (rebuild instead) when the extension does not
        apply; the state is then as it was."""
        if not (_ONE_CALL_EXTEND and HAVE_NUMBA):
            return self._extend_steps(mode, x_real, h_real, x_ghost, h_ghost, ghost_ids,
                                      real_ids)
        if (self._key is None or self._key[0] != mode or real_ids is None
                or self._real_ids is None or ghost_ids is None or self._ghost_ids is None):
            return False
        out = _extend_list_loop(
            np.ascontiguousarray(x_real, dtype=np.float64),
            np.ascontiguousarray(h_real, dtype=np.float64),
            np.ascontiguousarray(x_ghost, dtype=np.float64),
            np.ascontiguousarray(h_ghost, dtype=np.float64),
            np.ascontiguousarray(real_ids, dtype=np.int64), self._real_ids,
            np.ascontiguousarray(ghost_ids, dtype=np.int64), self._ghost_ids,
            self.mirror_real, np.ascontiguousarray(self.mirror_ghost, dtype=np.int64),
            self.pairs_i, self.pairs_j, self._x_real0, self._x_ghost0, self._reach_real,
            self._reach_ghost, self.support, self._margin, self.radius,
            mode == "axisymmetric", self._rank, self._size)
        if not out[0]:
            return False
        (_, self.mirror_real, self.mirror_ghost, self._x_real0, self._reach_real,
         self._x_ghost0, self._reach_ghost, self.pairs_i, self.pairs_j) = out
        return True

    def _extend_steps(self, mode, x_real, h_real, x_ghost, h_ghost, ghost_ids, real_ids
                      ) -> bool:
        """Follow a conversion without a rebuild: particles appended after the ones of the
        list (same ids in front), ghosts that left (their pairs go) and ghosts that came.
        Mirrors are kept and made for the new points with r < R; old pairs are re-indexed
        in order, the pairs with a new point (its reach ρ = κ h + the build's margin) come
        from the cell grid, and the two sorted lists are merged. New points' reference
        positions are their present ones. An old point has moved up to d_now (the d_max of
        now) from its reference, so a pair with a new point can later close in by
        2 d_max + d_now: its pairs are taken within (ρᵢ + ρⱼ)/2 + d_now, and the reuse test
        2 d_max ≤ ρ − κ h then covers them as it covers the pairs of the build. Returns False
        (rebuild instead) when that does not apply."""
        n0, ng0 = self._x_real0.shape[0], self._x_ghost0.shape[0]
        n, ng = x_real.shape[0], x_ghost.shape[0]
        if (not HAVE_NUMBA or self._key is None or self._key[0] != mode or real_ids is None
                or self._real_ids is None or ghost_ids is None or self._ghost_ids is None
                or n < n0 or n0 == 0 or not np.array_equal(real_ids[:n0], self._real_ids)):
            return False
        old_g, new_g = self._ghost_ids, ghost_ids
        if (old_g.size > 1 and not (old_g[1:] > old_g[:-1]).all()) or (
                new_g.size > 1 and not (new_g[1:] > new_g[:-1]).all()):
            return False  # the maps below need ids in increasing order
        margin = self._margin
        new_h = np.concatenate([h_real[n0:], h_ghost])
        if new_h.size and self.support * float(new_h.max()) + margin > self.radius:
            return False  # a new point reaches past the list's radius: rebuild
        # ghost maps: old position -> new position (-1: it left); the ghosts that came
        gmap = np.full(old_g.size, -1, dtype=np.int64)
        if old_g.size and ng:
            pos = np.minimum(np.searchsorted(new_g, old_g), ng - 1)
            gmap = np.where(new_g[pos] == old_g, pos, -1).astype(np.int64)
        came = np.ones(ng, dtype=bool)
        came[gmap[gmap >= 0]] = False
        # mirrors: the old ones (of ghosts that stayed) and the new points near the axis
        nmr0, mg0 = self.mirror_real.shape[0], self.mirror_ghost
        mr, mg = self.mirror_real, np.zeros(0, dtype=np.int64)
        if mode == "axisymmetric":
            mr = np.concatenate([mr, n0 + np.flatnonzero(x_real[n0:, 0] < self.radius)])
            kept = gmap[mg0]
            mg = np.union1d(kept[kept >= 0],
                            np.flatnonzero(came & (x_ghost[:, 0] < self.radius)))
        mg = mg.astype(np.int64)
        old_mirrors = (self.mirror_real, self.mirror_ghost)
        self.mirror_real, self.mirror_ghost = mr, mg
        xe = np.ascontiguousarray(self.extended(x_real, x_ghost), dtype=np.float64)
        if not np.isfinite(xe).all():  # the rebuild reports it
            self.mirror_real, self.mirror_ghost = old_mirrors
            return False
        # reference positions and reaches: the old points keep theirs
        stay = gmap >= 0
        x0g = x_ghost.copy()
        reach_g = self.support * h_ghost + margin
        x0g[gmap[stay]] = self._x_ghost0[stay]
        reach_g[gmap[stay]] = self._reach_ghost[stay]
        reach_r = np.concatenate([self._reach_real, self.support * h_real[n0:] + margin])
        reach = np.ascontiguousarray(self.extended(reach_r, reach_g, "scalar"),
                                     dtype=np.float64)
        side = _grid_side(reach)
        if not _grid_fits(xe, side):  # a sparse cloud: the rebuild takes the tree
            self.mirror_real, self.mirror_ghost = old_mirrors
            return False
        # The old points' largest displacement now: a pair with a new point, left out now,
        # can close in by its new point's move since now (≤ d_max later) plus the old
        # point's, ≤ d_max(later) + d_now; the new pairs are taken d_now wider.
        kg = gmap[stay]
        d_now = float(np.sqrt(max(
            _motion_bounds(np.ascontiguousarray(x_real[:n0]), self._x_real0, h_real[:n0],
                           self._reach_real, self.support)[0],
            _motion_bounds(np.ascontiguousarray(x_ghost[kg]), self._x_ghost0[stay],
                           np.ascontiguousarray(h_ghost[kg]), self._reach_ghost[stay],
                           self.support)[0])))
        mg_pos = np.full(ng, -1, dtype=np.int64)
        mg_pos[mg] = np.arange(mg.size)
        ti, tj = _translate_pairs_loop(self.pairs_i, self.pairs_j, n0, nmr0, ng0,
                                       np.ascontiguousarray(mg0, dtype=np.int64), n,
                                       mr.shape[0], ng, gmap, mg_pos)
        self._x_real0 = np.concatenate([self._x_real0, x_real[n0:]])
        self._reach_real = reach_r
        self._x_ghost0, self._reach_ghost = x0g, reach_g
        new_real = np.zeros(n, dtype=bool)
        new_real[n0:] = True
        new_e = np.ascontiguousarray(self.extended(new_real, came, "scalar"))
        ni, nj = _grid_pairs_loop(xe, reach, n, side, new_e, d_now, self._rank, self._size)
        self.pairs_i, self.pairs_j = _merge_pairs_loop(ti, tj, ni, nj)
        return True

    def reduce_sums(self, arrays: list[Array]) -> list[Array]:
        """Collective with a ``comm`` of several ranks (else the arrays as they are): each
        array of per-point sums over this rank's pairs, summed over the ranks in rank order
        on every rank, so that the replicated particles get the same bits everywhere."""
        if self.comm is None:
            return arrays
        flat = np.concatenate([np.asarray(a, dtype=np.float64).ravel() for a in arrays])
        parts = np.empty((self._size, flat.size))
        self.comm.Allgather(flat, parts)
        total = parts[0].copy()
        for r in range(1, self._size):
            total += parts[r]
        out, k = [], 0
        for a in arrays:
            out.append(total[k:k + a.size].reshape(a.shape))
            k += a.size
        return out

    def extended(self, a_real: np.ndarray, a_ghost: np.ndarray,
                 mirror: Literal["position", "vector", "tensor", "scalar"] = "position"
                 ) -> np.ndarray:
        """Concatenate real, mirrored real, ghost, mirrored ghost values of one field.

        ``mirror`` says how a value is reflected across r = 0 (R = diag(−1, 1, 1)):
        position/vector: first component negated; tensor: RσR (σ_rz, σ_rθ negated);
        scalar: unchanged.
        """
        mr, mg = a_real[self.mirror_real], a_ghost[self.mirror_ghost]
        if mirror in ("position", "vector"):
            mr = mr.copy()
            mg = mg.copy()
            mr[:, 0] *= -1.0
            mg[:, 0] *= -1.0
        elif mirror == "tensor":
            mr = mr.copy()
            mg = mg.copy()
            for t in (mr, mg):
                t[:, 0, 1:] *= -1.0
                t[:, 1:, 0] *= -1.0
        return np.concatenate([a_real, mr, a_ghost, mg])

    def active_pairs(self, xe: Array, he: Array
                     ) -> tuple[IntArray, IntArray, Array, Array]:
        """Candidate pairs with |xᵢⱼ| < κ h_ij, h_ij = (hᵢ + hⱼ)/2.

        Returns:
            (i, j, xᵢⱼ = xᵢ − xⱼ (k, 2) in m, h_ij (k,) in m), extended indexing, i < j, i real.
        """
        i, j = self.pairs_i, self.pairs_j
        if HAVE_NUMBA:
            return _active_pairs_loop(i, j, np.ascontiguousarray(xe), he, self.support)
        dx = xe[i] - xe[j]
        hij = 0.5 * (he[i] + he[j])
        r2 = np.einsum("ki,ki->k", dx, dx)
        keep = r2 < (self.support * hij) ** 2
        return i[keep], j[keep], dx[keep], hij[keep]


def _sorted_real_pairs_numpy(pairs: IntArray, n: int, x: Array, reach: Array
                             ) -> tuple[IntArray, IntArray]:
    """Pairs (i, j), i < j, with i < n and |xᵢ − xⱼ| < (reachᵢ + reachⱼ)/2, sorted by (i, j)
    (one sort of the keys i·N + j)."""
    pairs = pairs[pairs[:, 0] < n]
    d = x[pairs[:, 0]] - x[pairs[:, 1]]
    lim = 0.5 * (reach[pairs[:, 0]] + reach[pairs[:, 1]])
    pairs = pairs[np.einsum("ki,ki->k", d, d) < lim * lim]
    ne = int(pairs[:, 1].max(initial=0)) + 1
    ij = pairs[:, 0] * ne + pairs[:, 1]
    ij.sort()
    return np.divmod(ij, ne)


def _check_finite_points(xe: Array) -> None:
    """A non-finite position would index the cell grid out of bounds: stop with its name."""
    ok = np.isfinite(xe).all(axis=1)
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        raise FloatingPointError(f"neighbour search: point {k} of the extended set (reals "
                                 f"first, then mirrors and ghosts) has the non-finite "
                                 f"position {xe[k].tolist()} m (an unstable run?)")


def _grid_side(reach: Array) -> float:
    """The cell side of the candidate grid: half the largest reach, so a real point scans the
    5 × 5 cells around its own (its partners lie within (its reach + the largest)/2); with
    the largest reach as the side, its 3 × 3 cells would cover 1.44 times the area (timed in
    benchmarks/MEASUREMENTS.md)."""
    return 0.5 * float(reach.max(initial=0.0))


def _grid_fits(xe: Array, side: float) -> bool:
    """Whether a cell grid of ``side`` over the (finite) points is dense enough to use: at
    most 32 cells per point (8 of twice the side, the largest reach), i.e. not a sparse
    cloud with a far-flung particle (compiled: :func:`_grid_fits_loop`; needs Numba, as the
    grid does)."""
    return bool(_grid_fits_loop(np.ascontiguousarray(xe, dtype=np.float64), float(side)))


def _candidate_pairs(xe: Array, reach: Array, n: int, radius: float, rank: int = 0,
                     size: int = 1) -> tuple[IntArray, IntArray]:
    """The neighbour list's pairs: (i, j), i < j, i < n, |xᵢ − xⱼ| < (reachᵢ + reachⱼ)/2,
    sorted by (i, j); of those, the ones with i % size == rank. Compiled: a cell grid
    (:func:`_grid_pairs_loop`), faster than the k-d tree below and without the pairs of two
    ghosts or mirrors; NumPy backend and sparse clouds: a k-d tree's pairs within
    ``radius``, filtered and sorted."""
    xe = np.ascontiguousarray(xe, dtype=np.float64)
    _check_finite_points(xe)
    reach = np.ascontiguousarray(reach, dtype=np.float64)
    side = _grid_side(reach)
    if HAVE_NUMBA and radius > 0.0 and _grid_fits(xe, side):
        return _grid_pairs_loop(xe, reach, int(n), side, _NO_MASK, 0.0, int(rank), int(size))
    if xe.shape[0] > 1 and radius > 0.0:
        # An unbalanced, uncompacted tree builds and queries ~1.7x faster here (3 600
        # points, 1.4e5 pairs: 8.3 -> 4.9 ms); the pairs are the same, sorted after.
        tree = cKDTree(xe, balanced_tree=False, compact_nodes=False)
        pairs = tree.query_pairs(radius, output_type="ndarray").astype(np.int64)
    else:
        pairs = np.zeros((0, 2), dtype=np.int64)
    i, j = _sorted_real_pairs(pairs.reshape(-1, 2), n, xe, reach)
    if size > 1:
        mine = i % size == rank
        i, j = i[mine], j[mine]
    return i, j


def _sorted_real_pairs(pairs: IntArray, n: int, x: Array, reach: Array
                       ) -> tuple[IntArray, IntArray]:
    """:func:`_sorted_real_pairs_numpy`, compiled: the distance filter and a counting sort
    by i, then each i's few j sorted."""
    if HAVE_NUMBA:
        return _sorted_real_pairs_loop(np.ascontiguousarray(pairs), int(n),
                                       np.ascontiguousarray(x, dtype=np.float64),
                                       np.ascontiguousarray(reach, dtype=np.float64))
    return _sorted_real_pairs_numpy(pairs, n, x, reach)


def brute_force_pairs(x: Array, h: Array, support: float = 2.0) -> IntArray:
    """O(N²) reference: all i < j with |xᵢ − xⱼ| < κ(hᵢ + hⱼ)/2, shape (k, 2) (tests only)."""
    d = x[:, None, :] - x[None, :, :]
    r2 = np.einsum("ijk,ijk->ij", d, d)
    hij = 0.5 * (h[:, None] + h[None, :])
    i, j = np.nonzero(np.triu(r2 < (support * hij) ** 2, k=1))
    return np.stack([i, j], axis=1).astype(np.int64)


# --------------------------------------------------------------------------------------------
# Pair sums (the hot loop): NumPy (bincount scatter) and Numba backends, same results
# --------------------------------------------------------------------------------------------


@dataclass
class _PairSums:
    """Per-real-particle sums over pairs (see :func:`_pair_sums_numpy` for the formulas)."""

    A: Array  # (n, 2, 2) Σⱼ Vⱼ (xⱼ − xᵢ) ⊗ ∇ᵢWᵢⱼ, 1
    Gv: Array  # (n, 2, 2) Σⱼ Vⱼ (vⱼ − vᵢ) ⊗ ∇ᵢWᵢⱼ, 1/s
    Gs: Array  # (n, 3, 2) Σⱼ Vⱼ (σⱼ − σᵢ) ⊗ ∇ᵢWᵢⱼ for (rr, zz, rz), Pa/m (corrected form)
    Fs: Array  # (n, 2) Σⱼ m′ⱼ (σᵢ/ρᵢ² + σⱼ/ρⱼ²)·∇ᵢWᵢⱼ, m/s²
    Fv: Array  # (n, 2) −Σⱼ m′ⱼ Πᵢⱼ ∇ᵢWᵢⱼ, m/s²
    es: Array  # (n,) −½ Σⱼ m′ⱼ vᵢⱼ·(σᵢ/ρᵢ² + σⱼ/ρⱼ²)·∇ᵢWᵢⱼ, W/kg
    ev: Array  # (n,) ½ Σⱼ m′ⱼ Πᵢⱼ vᵢⱼ·∇ᵢWᵢⱼ ≥ 0, W/kg
    Fr: Array | None = None  # (ne, 2) reaction on non-real points (ghosts), N


def _w_shape(q: Array) -> Array:
    """The cubic B-spline without its normalisation, as a function of q = r/h."""
    return np.where(q < 1.0, 1.0 - 1.5 * q * q + 0.75 * q**3,
                    np.where(q < 2.0, 0.25 * (2.0 - q) ** 3, 0.0))


def artificial_stress(s3: Array, rho: Array, eps: float) -> Array:
    """Monaghan's artificial stress R = −ε σ₊/ρ² (in-plane columns rr, zz, rz), Pa m⁶/kg².

    σ₊ keeps the positive (tensile) principal stresses of the in-plane Cauchy stress s3.
    """
    c = 0.5 * (s3[:, 0] + s3[:, 1])
    hd = 0.5 * (s3[:, 0] - s3[:, 1])
    d = np.sqrt(hd * hd + s3[:, 2] ** 2)
    safe = np.where(d > 0.0, d, 1.0)
    cos2 = np.where(d > 0.0, hd / safe, 1.0)
    sin2 = np.where(d > 0.0, s3[:, 2] / safe, 0.0)
    r1 = -eps * np.maximum(c + d, 0.0) / rho**2
    r2 = -eps * np.maximum(c - d, 0.0) / rho**2
    mean, half = 0.5 * (r1 + r2), 0.5 * (r1 - r2)
    return np.stack([mean + half * cos2, mean - half * cos2, half * sin2], axis=1)


def _pair_sums_numpy(i: IntArray, j: IntArray, n: int, dx: Array, hij: Array, kappa: float,
                     Ve: Array, mpe: Array, rhoe: Array, ve: Array, se: Array, ce: Array,
                     alpha: float, beta: float, eps: float, corrected: bool,
                     art: Array | None = None, wq0: float = 0.0,
                     mring: Array | None = None, first_ghost: int = 0) -> _PairSums:
    """Pair sums by vectorised pair arrays and ``np.bincount`` scatter-adds.

    For a pair (i, j), xᵢⱼ = xᵢ − xⱼ, vᵢⱼ = vᵢ − vⱼ, g = ∇ᵢWᵢⱼ(xᵢⱼ, κh_ij/2) = −∇ⱼWⱼᵢ:

    - A: i gains −Vⱼ xᵢⱼ⊗g, j gains −Vᵢ xᵢⱼ⊗g (both are V_other (x_other − x_self)⊗∇_self W);
    - G_f: i and j both gain V_other (fⱼ − fᵢ) ⊗ g;
    - momentum: i gains m′ⱼ (Tᵢⱼ − Πᵢⱼ I) g, j gains −m′ᵢ (Tᵢⱼ − Πᵢⱼ I) g with
      Tᵢⱼ = σᵢ/ρᵢ² + σⱼ/ρⱼ² (in-plane 2×2);
    - energy: both gain −½ m′_other vᵢⱼ·Tᵢⱼ g and ½ m′_other Πᵢⱼ vᵢⱼ·g.

    Πᵢⱼ = (−α c̄ μ + β μ²)/ρ̄ for vᵢⱼ·xᵢⱼ < 0 (else 0), μ = h_ij vᵢⱼ·xᵢⱼ/(|xᵢⱼ|² + ε h_ij²).
    Only real particles (index < n) receive; ghosts and mirrors only give.
    """
    ne = Ve.shape[0]
    he = 0.5 * kappa * hij
    g = kernel_gradW(dx, he)
    idx = np.concatenate([i, j])

    def scatter(wi: Array, wj: Array) -> Array:  # (bincount of nothing is int64: cast)
        return np.bincount(idx, weights=np.concatenate([wi, wj]),
                           minlength=ne)[:n].astype(np.float64, copy=False)

    Vi, Vj = Ve[i], Ve[j]
    A = np.empty((n, 2, 2))
    Gv = np.empty((n, 2, 2))
    dv = ve[j] - ve[i]
    for a in range(2):
        for b in range(2):
            w = dx[:, a] * g[:, b]
            A[:, a, b] = -scatter(Vj * w, Vi * w)
            w = dv[:, a] * g[:, b]
            Gv[:, a, b] = scatter(Vj * w, Vi * w)
    Gs = np.zeros((n, 3, 2))
    if corrected:
        ds = se[j] - se[i]
        for a in range(3):
            for b in range(2):
                w = ds[:, a] * g[:, b]
                Gs[:, a, b] = scatter(Vj * w, Vi * w)
    # Monaghan viscosity
    vij = -dv
    vx = np.einsum("ki,ki->k", vij, dx)
    r2 = np.einsum("ki,ki->k", dx, dx)
    mu = np.where(vx < 0.0, hij * vx / (r2 + eps * hij * hij), 0.0)
    Pi = (-alpha * 0.5 * (ce[i] + ce[j]) * mu + beta * mu * mu) / (0.5 * (rhoe[i] + rhoe[j]))
    # symmetric stress term T g with T = σᵢ/ρᵢ² + σⱼ/ρⱼ²; s columns (rr, zz, rz)
    ri2, rj2 = rhoe[i] ** 2, rhoe[j] ** 2
    T = se[i] / ri2[:, None] + se[j] / rj2[:, None]
    if art is not None and wq0 > 0.0:
        fn = (_w_shape(np.sqrt(r2) / he) / wq0) ** 4
        T = T + (art[i] + art[j]) * fn[:, None]
    Tg = np.stack([T[:, 0] * g[:, 0] + T[:, 2] * g[:, 1],
                   T[:, 2] * g[:, 0] + T[:, 1] * g[:, 1]], axis=1)
    mi, mj = mpe[i], mpe[j]
    Fs = np.stack([scatter(mj * Tg[:, a], -mi * Tg[:, a]) for a in range(2)], axis=1)
    Fv = np.stack([scatter(-mj * Pi * g[:, a], mi * Pi * g[:, a]) for a in range(2)], axis=1)
    w_es = -0.5 * np.einsum("ki,ki->k", vij, Tg)
    es = scatter(mj * w_es, mi * w_es)
    w_ev = 0.5 * Pi * np.einsum("ki,ki->k", vij, g)
    ev = scatter(mj * w_ev, mi * w_ev)
    Fr = np.zeros((ne, 2))
    if mring is not None:
        # The force the real particle i feels from a ghost j, returned to j; the particle
        # takes the whole pair work (the ghost's cell has its own energy equation).
        far = j >= max(first_ghost, n)
        f = mj[far, None] * (Tg[far] - Pi[far, None] * g[far]) * mring[i[far], None]
        for a in range(2):
            Fr[:, a] = -np.bincount(j[far], weights=f[:, a], minlength=ne)
        es += np.bincount(i[far], weights=(mj * w_es)[far], minlength=ne)[:n]
        ev += np.bincount(i[far], weights=(mj * w_ev)[far], minlength=ne)[:n]
    return _PairSums(A=A, Gv=Gv, Gs=Gs, Fs=Fs, Fv=Fv, es=es, ev=ev, Fr=Fr)


_NO_MASK = np.zeros(0, dtype=np.bool_)
#: NeighbourSearch._extend in one compiled call (tests switch it off to compare it with the
#: steps it replaces).
_ONE_CALL_EXTEND = True
_NO_IDS = np.zeros(0, dtype=np.int64)  # no ghosts: the list still follows appends
_NO_MRING = np.zeros(0)  # no ghosts: no reactions to weigh
#: compute_rates does steps 2-4 in one compiled call where it can (tests switch it off to
#: compare with the separate kernels).
_FUSED = True
#: The ghost arguments of ``_extend_loop`` without ghosts: x, v, h, m, ρ, c, s, p, q.
_NO_GHOST_FIELDS = ((np.zeros((0, 2)),) * 2 + (np.zeros(0),) * 4 + (np.zeros((0, 3, 3)),)
                    + (np.zeros(0),) * 2)

try:  # Numba is optional: the NumPy backend gives the same numbers.
    import numba as _nb

    from .constitutive import eq2_root as _eq2_root

    @_nb.njit(cache=True)
    def _smoothing_length_loop(h0, rho0, rho, nu):  # pragma: no cover
        """h₀ (ρ₀/ρ)^(1/ν) per point (see :func:`smoothing_length`)."""
        out = np.empty(h0.shape[0])
        for i in range(h0.shape[0]):
            out[i] = h0[i] * _eq2_root(rho0[i] / rho[i], nu)
        return out

    @_nb.njit(cache=True)
    def _pack_sums(A, Gv, Fs, Fv, es, ev, acc, into):  # pragma: no cover
        """Copy the sums into the rows of ``acc`` (``into``) or back out of them:
        A00 A01 A10 A11, Gv (same order), Fs0 Fs1, Fv0 Fv1, es, ev."""
        for p in range(acc.shape[0]):
            for r in range(2):
                for c in range(2):
                    if into:
                        acc[p, 2 * r + c], acc[p, 4 + 2 * r + c] = A[p, r, c], Gv[p, r, c]
                    else:
                        A[p, r, c], Gv[p, r, c] = acc[p, 2 * r + c], acc[p, 4 + 2 * r + c]
                if into:
                    acc[p, 8 + r], acc[p, 10 + r] = Fs[p, r], Fv[p, r]
                else:
                    Fs[p, r], Fv[p, r] = acc[p, 8 + r], acc[p, 10 + r]
            if into:
                acc[p, 12], acc[p, 13] = es[p], ev[p]
            else:
                es[p], ev[p] = acc[p, 12], acc[p, 13]

    @_nb.njit(cache=True, fastmath=False, error_model="numpy")
    def _pair_loop(pi, pj, n, xe, he, kappa, Ve, mpe, rhoe, ve, se, ce, alpha, beta, eps,
                   corrected, art, wq0, mring, first_ghost, A, Gv, Gs, Fs, Fv, es, ev,
                   Fr):  # pragma: no cover
        """The pair sums over the Verlet candidates (pi, pj); a candidate farther apart
        than κ h_ij is skipped here (the filter of NeighbourSearch.active_pairs, same test,
        same order). Returns the number of active pairs.

        Each point's inputs (x, h, V, m′, ρ, c, v, σ/ρ²) are packed into one row of ``pt``
        and its sums (A, Gv, Fs, Fv, es, ev) into one row of ``acc``, so a partner j costs a
        cache line or two rather than one per array; σ/ρ² is made once per point (the same
        divisions the pairs made). The sums of point i = pi[k] are kept in locals over its
        run of pairs and written back when i changes. The lists are sorted by i with j > i,
        so every term of a sum is added in the order of the pairs: the same bits as adding
        into the arrays pair by pair (any other order gives the same sums to round-off)."""
        norm = 10.0 / (7.0 * np.pi)
        n_active = 0
        ne = xe.shape[0]
        pt = np.empty((ne, 12))  # x0 x1 h V m′ ρ c v0 v1, σ/ρ² rr zz rz
        for p in range(ne):
            rp2 = rhoe[p] * rhoe[p]
            pt[p, 0], pt[p, 1], pt[p, 2], pt[p, 3] = xe[p, 0], xe[p, 1], he[p], Ve[p]
            pt[p, 4], pt[p, 5], pt[p, 6] = mpe[p], rhoe[p], ce[p]
            pt[p, 7], pt[p, 8] = ve[p, 0], ve[p, 1]
            for c in range(3):
                pt[p, 9 + c] = se[p, c] / rp2
        acc = np.empty((n, 14))
        _pack_sums(A, Gv, Fs, Fv, es, ev, acc, True)
        gs = np.zeros((3, 2))  # Gs of the current i (corrected form)
        cur = -2  # the point whose sums are in the locals (-2: none yet; -1 ends the loop)
        a00 = a01 = a10 = a11 = v00 = v01 = v10 = v11 = 0.0  # A, Gv of the current i
        fs0 = fs1 = fv0 = fv1 = esa = eva = 0.0  # Fs, Fv, es, ev of the current i
        xa0 = xa1 = ha = Va = ma = ra = ca = va0 = va1 = sa0 = sa1 = sa2 = 0.0  # its inputs
        n_pairs = pi.shape[0]
        for k in range(n_pairs + 1):
            a = pi[k] if k < n_pairs else -1  # -1 past the last pair: write the last point
            if a != cur:
                if cur >= 0:  # write the finished point back
                    acc[cur, 0], acc[cur, 1], acc[cur, 2], acc[cur, 3] = a00, a01, a10, a11
                    acc[cur, 4], acc[cur, 5], acc[cur, 6], acc[cur, 7] = v00, v01, v10, v11
                    acc[cur, 8], acc[cur, 9], acc[cur, 10], acc[cur, 11] = fs0, fs1, fv0, fv1
                    acc[cur, 12], acc[cur, 13] = esa, eva
                    if corrected:
                        for c in range(3):
                            Gs[cur, c, 0], Gs[cur, c, 1] = gs[c, 0], gs[c, 1]
                if a < 0:
                    break
                cur = a
                a00, a01, a10, a11 = acc[a, 0], acc[a, 1], acc[a, 2], acc[a, 3]
                v00, v01, v10, v11 = acc[a, 4], acc[a, 5], acc[a, 6], acc[a, 7]
                fs0, fs1, fv0, fv1 = acc[a, 8], acc[a, 9], acc[a, 10], acc[a, 11]
                esa, eva = acc[a, 12], acc[a, 13]
                xa0, xa1, ha, Va, ma = pt[a, 0], pt[a, 1], pt[a, 2], pt[a, 3], pt[a, 4]
                ra, ca, va0, va1 = pt[a, 5], pt[a, 6], pt[a, 7], pt[a, 8]
                sa0, sa1, sa2 = pt[a, 9], pt[a, 10], pt[a, 11]
                if corrected:
                    for c in range(3):
                        gs[c, 0], gs[c, 1] = Gs[a, c, 0], Gs[a, c, 1]
            b = pj[k]
            x0 = xa0 - pt[b, 0]
            x1 = xa1 - pt[b, 1]
            hk = 0.5 * (ha + pt[b, 2])
            r2 = x0 * x0 + x1 * x1
            if not r2 < (kappa * hk) ** 2:
                continue
            n_active += 1
            r = np.sqrt(r2)
            h = 0.5 * kappa * hk
            q = r / h
            if q >= 2.0 or r == 0.0:
                continue
            if q < 1.0:
                dw = -3.0 * q + 2.25 * q * q
            else:
                dw = -0.75 * (2.0 - q) * (2.0 - q)
            f = norm / (h * h * h) * dw / r
            g0 = f * x0
            g1 = f * x1
            Vb = pt[b, 3]
            breal = b < n
            # correction matrix and velocity gradient sums
            dv0 = pt[b, 7] - va0
            dv1 = pt[b, 8] - va1
            a00 -= Vb * x0 * g0
            a01 -= Vb * x0 * g1
            a10 -= Vb * x1 * g0
            a11 -= Vb * x1 * g1
            v00 += Vb * dv0 * g0
            v01 += Vb * dv0 * g1
            v10 += Vb * dv1 * g0
            v11 += Vb * dv1 * g1
            if breal:
                acc[b, 0] -= Va * x0 * g0
                acc[b, 1] -= Va * x0 * g1
                acc[b, 2] -= Va * x1 * g0
                acc[b, 3] -= Va * x1 * g1
                acc[b, 4] += Va * dv0 * g0
                acc[b, 5] += Va * dv0 * g1
                acc[b, 6] += Va * dv1 * g0
                acc[b, 7] += Va * dv1 * g1
            if corrected:
                for c in range(3):
                    ds = se[b, c] - se[a, c]
                    gs[c, 0] += Vb * ds * g0
                    gs[c, 1] += Vb * ds * g1
                    if breal:
                        Gs[b, c, 0] += Va * ds * g0
                        Gs[b, c, 1] += Va * ds * g1
            # viscosity
            vx = -(dv0 * x0 + dv1 * x1)
            Pi = 0.0
            if vx < 0.0:
                mu = hk * vx / (r2 + eps * hk * hk)
                Pi = (-alpha * 0.5 * (ca + pt[b, 6]) * mu + beta * mu * mu) / (
                    0.5 * (ra + pt[b, 5]))
            T0 = sa0 + pt[b, 9]
            T1 = sa1 + pt[b, 10]
            T2 = sa2 + pt[b, 11]
            if wq0 > 0.0:
                if q < 1.0:
                    ws = 1.0 - 1.5 * q * q + 0.75 * q * q * q
                else:
                    ws = 0.25 * (2.0 - q) * (2.0 - q) * (2.0 - q)
                fn = ws / wq0
                fn = fn * fn
                fn = fn * fn
                T0 += (art[a, 0] + art[b, 0]) * fn
                T1 += (art[a, 1] + art[b, 1]) * fn
                T2 += (art[a, 2] + art[b, 2]) * fn
            t0 = T0 * g0 + T2 * g1
            t1 = T2 * g0 + T1 * g1
            mb = pt[b, 4]
            wE = 0.5 * (dv0 * t0 + dv1 * t1)  # −½ vᵢⱼ·Tg with vᵢⱼ = −dv
            wV = -0.5 * Pi * (dv0 * g0 + dv1 * g1)
            fs0 += mb * t0
            fs1 += mb * t1
            fv0 -= mb * Pi * g0
            fv1 -= mb * Pi * g1
            esa += mb * wE
            eva += mb * wV
            if breal:
                acc[b, 8] -= ma * t0
                acc[b, 9] -= ma * t1
                acc[b, 10] += ma * Pi * g0
                acc[b, 11] += ma * Pi * g1
                acc[b, 12] += ma * wE
                acc[b, 13] += ma * wV
            elif mring.shape[0] > 0 and b >= first_ghost:
                Fr[b, 0] -= mring[a] * mb * (t0 - Pi * g0)
                Fr[b, 1] -= mring[a] * mb * (t1 - Pi * g1)
                # The ghost's cell keeps its own energy equation: the particle takes the
                # whole pair work, so the pair's force and reaction do no unbooked work.
                esa += mb * wE
                eva += mb * wV
        _pack_sums(A, Gv, Fs, Fv, es, ev, acc, False)
        return n_active

    @_nb.njit(cache=True)
    def _sorted_real_pairs_loop(pairs, n, x, reach):  # pragma: no cover
        m = pairs.shape[0]
        pi = np.empty(m, dtype=np.int64)
        pj = np.empty(m, dtype=np.int64)
        k = 0
        for c in range(m):
            a, b = pairs[c, 0], pairs[c, 1]
            if a < n:
                d0 = x[a, 0] - x[b, 0]
                d1 = x[a, 1] - x[b, 1]
                lim = 0.5 * (reach[a] + reach[b])
                if d0 * d0 + d1 * d1 < lim * lim:
                    pi[k], pj[k] = a, b
                    k += 1
        return _sort_pairs_loop(pi[:k], pj[:k], n)

    @_nb.njit(cache=True)
    def _sort_pairs_loop(pi, pj, n):  # pragma: no cover
        """Pairs (pi, pj), pi < n, sorted by (i, j): a counting sort by i, then each i's
        few j sorted."""
        m = pi.shape[0]
        start = np.zeros(n + 1, dtype=np.int64)
        for k in range(m):
            start[pi[k] + 1] += 1
        for a in range(n):
            start[a + 1] += start[a]
        oi = np.empty(m, dtype=np.int64)
        oj = np.empty(m, dtype=np.int64)
        fill = start[:n].copy()
        for k in range(m):
            a = pi[k]
            oj[fill[a]] = pj[k]
            fill[a] += 1
        for a in range(n):
            oi[start[a]:start[a + 1]] = a
            oj[start[a]:start[a + 1]].sort()
        return oi, oj

    @_nb.njit(cache=True)
    def _extend_loop(x, v, h, m, rho, c, sdev, p, q, xg, vg, hg, mg, rhog, cg, sdevg, pg,
                     qg, mirror_real, mirror_ghost, axi, r_min_factor):  # pragma: no cover
        """The extended arrays of :func:`compute_rates` (real, mirrored real, ghost,
        mirrored ghost) in one pass, as :func:`_extended_numpy` builds them; and the real
        particles' Cauchy stress."""
        n, ng = x.shape[0], xg.shape[0]
        nmr, nmg = mirror_real.shape[0], mirror_ghost.shape[0]
        N = n + nmr + ng + nmg
        xe = np.empty((N, 2))
        ve = np.empty((N, 2))
        he = np.empty(N)
        Ve = np.empty(N)
        rhoe = np.empty(N)
        ce = np.empty(N)
        se = np.empty((N, 3))
        sig = np.empty((n, 3, 3))
        for part in range(2):
            if part == 0:
                xs, vs, hs, ms, rs, cs, ss, ps, qs = x, v, h, m, rho, c, sdev, p, q
                k0, kn, mir, km = 0, n, mirror_real, n
            else:
                xs, vs, hs, ms, rs, cs, ss, ps, qs = xg, vg, hg, mg, rhog, cg, sdevg, pg, qg
                k0, kn, mir, km = n + nmr, ng, mirror_ghost, n + nmr + ng
            for i in range(kn):
                k = k0 + i
                xe[k, 0], xe[k, 1] = xs[i, 0], xs[i, 1]
                ve[k, 0], ve[k, 1] = vs[i, 0], vs[i, 1]
                he[k] = hs[i]
                if axi:
                    Ve[k] = ms[i] / (_TWO_PI * max(xs[i, 0], r_min_factor * hs[i]) * rs[i])
                else:
                    Ve[k] = ms[i] / rs[i]
                rhoe[k] = rs[i]
                ce[k] = cs[i]
                ptot = ps[i] + qs[i]
                se[k, 0] = ss[i, 0, 0] - ptot
                se[k, 1] = ss[i, 1, 1] - ptot
                se[k, 2] = ss[i, 0, 1]
                if part == 0:
                    for a in range(3):
                        for b in range(3):
                            sig[i, a, b] = ss[i, a, b]
                        sig[i, a, a] -= ptot
            for j in range(mir.shape[0]):  # mirrors: r, v_r and σ_rz change sign
                i, k, src = mir[j], km + j, k0 + mir[j]
                xe[k, 0], xe[k, 1] = -xe[src, 0], xe[src, 1]
                ve[k, 0], ve[k, 1] = -ve[src, 0], ve[src, 1]
                he[k], Ve[k], rhoe[k], ce[k] = he[src], Ve[src], rhoe[src], ce[src]
                se[k, 0], se[k, 1], se[k, 2] = se[src, 0], se[src, 1], -se[src, 2]
        mpe = rhoe * Ve
        return xe, ve, he, Ve, rhoe, ce, se, mpe, sig

    @_nb.njit(cache=True)
    def _needs_build_loop(xr, xr0, hr, reach_r, xg, xg0, hg, reach_g, support,
                          radius):  # pragma: no cover
        """NeighbourSearch._needs_build past the key check, in one pass."""
        d2r, hr_max, slack_r = _motion_bounds(xr, xr0, hr, reach_r, support)
        d2g, hg_max, slack_g = _motion_bounds(xg, xg0, hg, reach_g, support)
        dmax2 = 2.0 * np.sqrt(max(d2r, d2g))
        return (dmax2 + support * max(hr_max, hg_max) > radius
                or dmax2 > min(slack_r, slack_g))

    @_nb.njit(cache=True)
    def _motion_bounds(x, x0, h, reach, support):  # pragma: no cover
        """(max |x − x0|², max h, min (reach − κh)) over the points."""
        d2, hmax, slack = 0.0, 0.0, np.inf
        for i in range(x.shape[0]):
            dx, dy = x[i, 0] - x0[i, 0], x[i, 1] - x0[i, 1]
            d2 = max(d2, dx * dx + dy * dy)
            hmax = max(hmax, h[i])
            slack = min(slack, reach[i] - support * h[i])
        return d2, hmax, slack

    @_nb.njit(cache=True)
    def _grid_shape(x, side):  # pragma: no cover
        """Columns and rows of a grid of square cells of ``side`` over the points (and the
        origin and the side, inflated by 1e-12 so a pair closer than c·side is never more
        than c cells apart)."""
        x0, y0, x1, y1 = x[0, 0], x[0, 1], x[0, 0], x[0, 1]
        for k in range(x.shape[0]):
            x0, y0 = min(x0, x[k, 0]), min(y0, x[k, 1])
            x1, y1 = max(x1, x[k, 0]), max(y1, x[k, 1])
        side = side * (1.0 + 1e-12)
        return int((x1 - x0) / side) + 1, int((y1 - y0) / side) + 1, x0, y0, side

    @_nb.njit(cache=True)
    def _grid_fits_loop(xe, side):  # pragma: no cover
        """:func:`_grid_fits`. The cell count is estimated in floating point first, so a
        point far enough away to overflow the grid's integer shape takes the tree too."""
        ne = xe.shape[0]
        if ne == 0 or not side > 0.0:
            return False
        lo0, lo1, hi0, hi1 = xe[0, 0], xe[0, 1], xe[0, 0], xe[0, 1]
        for b in range(ne):
            lo0, hi0 = min(lo0, xe[b, 0]), max(hi0, xe[b, 0])
            lo1, hi1 = min(lo1, xe[b, 1]), max(hi1, xe[b, 1])
        limit = 32 * ne + 256
        if ((hi0 - lo0) / side + 1.0) * ((hi1 - lo1) / side + 1.0) > 2.0 * limit:
            return False
        gx, gy = _grid_shape(xe, side)[:2]
        return gx * gy <= limit

    @_nb.njit(cache=True)
    def _bin_points(x, nx, ny, x0, y0, side):  # pragma: no cover
        """The points in the cells of a :func:`_grid_shape` grid (a counting sort): each
        point's column and row, and the members of cell c = col·ny + row, in index order,
        at ``members[start[c]:start[c + 1]]``."""
        N = x.shape[0]
        cx = np.empty(N, dtype=np.int64)
        cy = np.empty(N, dtype=np.int64)
        start = np.zeros(nx * ny + 1, dtype=np.int64)
        for k in range(N):
            cx[k] = int((x[k, 0] - x0) / side)
            cy[k] = int((x[k, 1] - y0) / side)
            start[cx[k] * ny + cy[k] + 1] += 1
        for c in range(nx * ny):
            start[c + 1] += start[c]
        fill = start[:-1].copy()
        members = np.empty(N, dtype=np.int64)
        for k in range(N):  # in index order: each cell's members are sorted
            c = cx[k] * ny + cy[k]
            members[fill[c]] = k
            fill[c] += 1
        return cx, cy, start, members

    @_nb.njit(cache=True)
    def _grid_pairs_loop(x, reach, n, side, new, extra, rank, size):  # pragma: no cover
        """Pairs (i, j), i < j, i < n, |xᵢ − xⱼ| < (reachᵢ + reachⱼ)/2, sorted by (i, j).

        The points are binned (a counting sort) in square cells of ``side``; each real
        point i looks for its partners j > i within (reachᵢ + the largest reach)/2, i.e.
        ⌈that/side⌉ cells around its own, and keeps them insertion-sorted. With a mask
        ``new`` (one flag per point) only the pairs with a new point are made, from the new
        points (real or not), within (reachᵢ + reachⱼ)/2 + ``extra``, and sorted after: a
        counting sort by i, then each i's j. Only the pairs with i % size == rank."""
        some = new.shape[0] > 0
        N = x.shape[0]
        if N == 0 or n == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        nx, ny, x0, y0, side = _grid_shape(x, side)
        cx, cy, start, members = _bin_points(x, nx, ny, x0, y0, side)
        rmax = 0.0
        for k in range(N):
            rmax = max(rmax, reach[k])
        pi = np.empty(16 * n + 16, dtype=np.int64)
        pj = np.empty(16 * n + 16, dtype=np.int64)
        buf = np.empty(256, dtype=np.int64)
        total = 0
        for k in range(N if some else n):
            if (some and not new[k]) or (not some and k % size != rank):
                continue
            rk = reach[k]
            w = math.ceil((0.5 * (rk + rmax) + extra) / side)
            m = 0
            for gx in range(max(cx[k] - w, 0), min(cx[k] + w + 1, nx)):
                for gy in range(max(cy[k] - w, 0), min(cy[k] + w + 1, ny)):
                    c = gx * ny + gy
                    for s in range(start[c], start[c + 1]):
                        q = members[s]
                        if some:
                            if q == k or (new[q] and q < k) or (q >= n and k >= n):
                                continue  # itself, found from q, or no real side
                        elif q <= k:
                            continue
                        d0, d1 = x[k, 0] - x[q, 0], x[k, 1] - x[q, 1]
                        lim = 0.5 * (rk + reach[q]) + extra
                        if d0 * d0 + d1 * d1 < lim * lim:
                            if m == buf.shape[0]:
                                nb = np.empty(2 * m, dtype=np.int64)
                                nb[:m] = buf[:m]
                                buf = nb
                            p = m  # insertion into the sorted buffer
                            while p > 0 and buf[p - 1] > q:
                                buf[p] = buf[p - 1]
                                p -= 1
                            buf[p] = q
                            m += 1
            if total + m > pi.shape[0]:
                gi = np.empty(2 * (total + m), dtype=np.int64)
                gj = np.empty(2 * (total + m), dtype=np.int64)
                gi[:total] = pi[:total]
                gj[:total] = pj[:total]
                pi, pj = gi, gj
            for a in range(m):
                q = buf[a]
                i = min(k, q)
                if i % size == rank:
                    pi[total] = i
                    pj[total] = max(k, q)
                    total += 1
        if not some:
            return pi[:total].copy(), pj[:total].copy()
        return _sort_pairs_loop(pi[:total], pj[:total], n)  # the new points' pairs

    @_nb.njit(cache=True)
    def _translate_pairs_loop(pi, pj, n0, nmr0, ng0, mirror_ghost0, n1, nmr1, ng1, gmap,
                              mg_pos):  # pragma: no cover
        """The candidate pairs in the extended indexing after particles were appended and
        the ghosts changed (see NeighbourSearch._extend); pairs with a ghost that left are
        dropped. Order preserving: the list stays sorted by (i, j)."""
        m = pi.shape[0]
        oi = np.empty(m, dtype=np.int64)
        oj = np.empty(m, dtype=np.int64)
        k = 0
        for c in range(m):
            j = pj[c]
            if j < n0:
                jn = j
            elif j < n0 + nmr0:
                jn = n1 + (j - n0)  # old mirrors stay in front of the new ones
            elif j < n0 + nmr0 + ng0:
                g = gmap[j - n0 - nmr0]
                jn = -1 if g < 0 else n1 + nmr1 + g
            else:
                g = gmap[mirror_ghost0[j - n0 - nmr0 - ng0]]
                jn = -1 if g < 0 or mg_pos[g] < 0 else n1 + nmr1 + ng1 + mg_pos[g]
            if jn >= 0:
                oi[k], oj[k] = pi[c], jn
                k += 1
        return oi[:k].copy(), oj[:k].copy()

    @_nb.njit(cache=True)
    def _merge_pairs_loop(ai, aj, bi, bj):  # pragma: no cover
        """Merge two disjoint pair lists sorted by (i, j)."""
        na, nb = ai.shape[0], bi.shape[0]
        oi = np.empty(na + nb, dtype=np.int64)
        oj = np.empty(na + nb, dtype=np.int64)
        p = q = 0
        for k in range(na + nb):
            if q >= nb or (p < na and (ai[p] < bi[q] or (ai[p] == bi[q] and aj[p] < bj[q]))):
                oi[k], oj[k] = ai[p], aj[p]
                p += 1
            else:
                oi[k], oj[k] = bi[q], bj[q]
                q += 1
        return oi, oj

    @_nb.njit(cache=True)
    def _active_pairs_loop(pi, pj, xe, he, support):  # pragma: no cover
        """NeighbourSearch.active_pairs in one compiled pass (same pairs, same order)."""
        m = pi.shape[0]
        keep = np.empty(m, dtype=np.bool_)
        dx = np.empty((m, 2))
        hij = np.empty(m)
        k = 0
        for c in range(m):
            a, b = pi[c], pj[c]
            d0 = xe[a, 0] - xe[b, 0]
            d1 = xe[a, 1] - xe[b, 1]
            hh = 0.5 * (he[a] + he[b])
            ok = d0 * d0 + d1 * d1 < (support * hh) ** 2
            keep[c] = ok
            if ok:
                dx[k, 0], dx[k, 1], hij[k] = d0, d1, hh
                k += 1
        return pi[keep], pj[keep], dx[:k].copy(), hij[:k].copy()

    @_nb.njit(cache=True)
    def _finish_loop(A, Gv, Gs, Fs, Fv, es, ev, x, v, h, rho, sig, axi, r_min_factor,
                     axis_blend, cond_tol, corrected):  # pragma: no cover
        """Step 3-4 of :func:`compute_rates` per particle, as its NumPy lines do them."""
        n = A.shape[0]
        D = np.zeros((n, 3, 3))
        Wsp = np.zeros((n, 3, 3))
        L = np.empty((n, 2, 2))
        drho = np.empty(n)
        dv = np.empty((n, 2))
        de = np.empty(n)
        bad = np.zeros(n, dtype=np.bool_)
        inv = np.empty((2, 2))
        for a in range(n):
            det = A[a, 0, 0] * A[a, 1, 1] - A[a, 0, 1] * A[a, 1, 0]
            fro2 = (A[a, 0, 0] ** 2 + A[a, 0, 1] ** 2 + A[a, 1, 0] ** 2 + A[a, 1, 1] ** 2)
            if fro2 > 1.0e-16 and abs(det) >= cond_tol * 0.5 * fro2:
                inv[0, 0] = A[a, 1, 1] / det
                inv[1, 1] = A[a, 0, 0] / det
                inv[0, 1] = -A[a, 0, 1] / det
                inv[1, 0] = -A[a, 1, 0] / det
            else:
                bad[a] = True
                inv[0, 0], inv[0, 1], inv[1, 0], inv[1, 1] = 1.0, 0.0, 0.0, 1.0
            for k in range(2):
                for b in range(2):
                    L[a, k, b] = Gv[a, k, 0] * inv[0, b] + Gv[a, k, 1] * inv[1, b]
            for k in range(2):
                for b in range(2):
                    D[a, k, b] = 0.5 * (L[a, k, b] + L[a, b, k])
                    Wsp[a, k, b] = 0.5 * (L[a, k, b] - L[a, b, k])
            r_eff = 1.0
            if axi:
                r_eff = max(x[a, 0], r_min_factor * h[a])
                dtt = v[a, 0] / r_eff
                if axis_blend > 0.0:
                    wgt = min(x[a, 0] / (axis_blend * h[a]), 1.0)
                    dtt = wgt * dtt + (1.0 - wgt) * D[a, 0, 0]
                D[a, 2, 2] = dtt
            trD = D[a, 0, 0] + D[a, 1, 1] + D[a, 2, 2]
            drho[a] = -rho[a] * trD
            if corrected:
                g = np.empty((3, 2))
                for k in range(3):
                    for b in range(2):
                        g[k, b] = Gs[a, k, 0] * inv[0, b] + Gs[a, k, 1] * inv[1, b]
                dv[a, 0] = (g[0, 0] + g[2, 1]) / rho[a] + Fv[a, 0]
                dv[a, 1] = (g[2, 0] + g[1, 1]) / rho[a] + Fv[a, 1]
                sd = 0.0
                for k in range(3):
                    for b in range(3):
                        sd += sig[a, k, b] * D[a, k, b]
                de[a] = sd / rho[a] + ev[a]
            else:
                dv[a, 0] = Fs[a, 0] + Fv[a, 0]
                dv[a, 1] = Fs[a, 1] + Fv[a, 1]
                de[a] = es[a] + ev[a]
            if axi:
                dv[a, 0] += (sig[a, 0, 0] - sig[a, 2, 2]) / (rho[a] * r_eff)
                dv[a, 1] += sig[a, 0, 1] / (rho[a] * r_eff)
                if not corrected:
                    de[a] += sig[a, 2, 2] * D[a, 2, 2] / rho[a]
        return D, Wsp, L, drho, dv, de, bad

    @_nb.njit(cache=True)
    def _ghost_force_loop(Fr, first, ng, mirror_ghost):  # pragma: no cover
        """The ghosts' reactions: rows first..first+ng of Fr, then each mirrored ghost's
        (rows after them) added to its ghost with r reflected, in mirror order (the order of
        ``np.add.at``, so the same sums to the bit)."""
        out = np.empty((ng, 2))
        for g in range(ng):
            out[g, 0] = Fr[first + g, 0]
            out[g, 1] = Fr[first + g, 1]
        for k in range(mirror_ghost.shape[0]):
            g = mirror_ghost[k]
            out[g, 0] += -Fr[first + ng + k, 0]
            out[g, 1] += Fr[first + ng + k, 1]
        return out

    @_nb.njit(cache=True)
    def _rates_loop(x, v, h, m, rho, c, sdev, p, q, xg, vg, hg, mg, rhog, cg, sdevg, pg, qg,
                    mirror_real, mirror_ghost, axi, r_min_factor, pi, pj, kappa, alpha, beta,
                    eps, corrected, mring, axis_blend, cond_tol):  # pragma: no cover
        """Steps 2–4 of :func:`compute_rates` in one call: the extended arrays, the pair
        sums, the finish and the ghosts' reactions, by the same kernels in the same order
        (so the same bits), without handing the intermediate arrays to Python (each array
        a compiled call returns costs about a microsecond). No artificial stress, one rank's
        whole list. Returns D, W, L, dρ/dt, dv/dt, de/dt, the viscous heating, the
        fallback mask, the ghost forces and the number of active pairs."""
        xe, ve, he, Ve, rhoe, ce, se, mpe, sig = _extend_loop(
            x, v, h, m, rho, c, sdev, p, q, xg, vg, hg, mg, rhog, cg, sdevg, pg, qg,
            mirror_real, mirror_ghost, axi, r_min_factor)
        n, ne, ng = x.shape[0], xe.shape[0], xg.shape[0]
        first = n + mirror_real.shape[0]
        A, Gv, Gs = np.zeros((n, 2, 2)), np.zeros((n, 2, 2)), np.zeros((n, 3, 2))
        Fs, Fv, es, ev = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n), np.zeros(n)
        Fr = np.zeros((ne, 2))
        n_active = _pair_loop(pi, pj, n, xe, he, kappa, Ve, mpe, rhoe, ve, se, ce, alpha,
                              beta, eps, corrected, np.zeros((1, 3)), 0.0, mring, first, A, Gv,
                              Gs, Fs, Fv, es, ev, Fr)
        D, Wsp, L, drho, dv, de, bad = _finish_loop(A, Gv, Gs, Fs, Fv, es, ev, x, v, h, rho,
                                                    sig, axi, r_min_factor, axis_blend,
                                                    cond_tol, corrected)
        return D, Wsp, L, drho, dv, de, ev, bad, _ghost_force_loop(Fr, first, ng,
                                                                    mirror_ghost), n_active

    @_nb.njit(cache=True)
    def _max_nan(a, start, out):  # pragma: no cover
        """max(out, a[start:]) with NumPy's NaN propagation."""
        for i in range(start, a.shape[0]):
            if np.isnan(a[i]):
                return np.nan
            if a[i] > out:
                out = a[i]
        return out

    @_nb.njit(cache=True)
    def _extend_list_loop(x_real, h_real, x_ghost, h_ghost, real_ids, real_ids0, new_g, old_g,
                          mr0, mg0, pairs_i, pairs_j, x_real0, x_ghost0, reach_real0,
                          reach_ghost0, support, margin, radius, axi, rank,
                          size):  # pragma: no cover
        """NeighbourSearch._extend_steps in one pass, with its tests in its order and the
        same kernels for the pairs: (ok, mirror_real, mirror_ghost, x_real0, reach_real,
        x_ghost0, reach_ghost, pairs_i, pairs_j), the new state if ok; the state is the
        caller's and is not touched."""
        e_i = np.zeros(0, dtype=np.int64)
        e_x = np.zeros((0, 2))
        e_f = np.zeros(0)
        fail = (False, e_i, e_i, e_x, e_f, e_x, e_f, e_i, e_i)
        n0, ng0 = x_real0.shape[0], x_ghost0.shape[0]
        n, ng = x_real.shape[0], x_ghost.shape[0]
        if n < n0 or n0 == 0 or real_ids.shape[0] < n0 or real_ids0.shape[0] != n0:
            return fail
        for i in range(n0):
            if real_ids[i] != real_ids0[i]:
                return fail
        for i in range(1, old_g.shape[0]):
            if not old_g[i] > old_g[i - 1]:
                return fail  # the maps below need ids in increasing order
        for i in range(1, ng):
            if not new_g[i] > new_g[i - 1]:
                return fail
        if n - n0 + ng > 0:  # a new point that reaches past the list's radius: rebuild
            hmax = _max_nan(h_ghost, 0, _max_nan(h_real, n0, -np.inf))
            if support * hmax + margin > radius:
                return fail
        # ghost maps: old position -> new position (-1: it left); the ghosts that came
        gmap = np.full(old_g.shape[0], -1, dtype=np.int64)
        came = np.ones(ng, dtype=np.bool_)
        q = 0
        for o in range(old_g.shape[0]):
            while q < ng and new_g[q] < old_g[o]:
                q += 1
            if q < ng and new_g[q] == old_g[o]:
                gmap[o] = q
                came[q] = False
        # mirrors: the old ones (of ghosts that stayed) and the new points near the axis
        nmr0 = mr0.shape[0]
        if axi:
            k = 0
            for i in range(n0, n):
                if x_real[i, 0] < radius:
                    k += 1
            mr = np.empty(nmr0 + k, dtype=np.int64)
            mr[:nmr0] = mr0
            k = nmr0
            for i in range(n0, n):
                if x_real[i, 0] < radius:
                    mr[k] = i
                    k += 1
            is_mg = np.zeros(ng, dtype=np.bool_)
            for a in range(mg0.shape[0]):
                if gmap[mg0[a]] >= 0:
                    is_mg[gmap[mg0[a]]] = True
            for g in range(ng):
                if came[g] and x_ghost[g, 0] < radius:
                    is_mg[g] = True
            mg = np.flatnonzero(is_mg).astype(np.int64)
        else:
            mr = mr0.copy()
            mg = e_i
        nmr, nmg = mr.shape[0], mg.shape[0]
        ne = n + nmr + ng + nmg
        xe = np.empty((ne, 2))
        xe[:n] = x_real
        for a in range(nmr):
            xe[n + a, 0], xe[n + a, 1] = -1.0 * x_real[mr[a], 0], x_real[mr[a], 1]
        xe[n + nmr:n + nmr + ng] = x_ghost
        for a in range(nmg):
            b = n + nmr + ng + a
            xe[b, 0], xe[b, 1] = -1.0 * x_ghost[mg[a], 0], x_ghost[mg[a], 1]
        for b in range(ne):
            if not (np.isfinite(xe[b, 0]) and np.isfinite(xe[b, 1])):
                return fail  # the rebuild reports it
        # reference positions and reaches: the old points keep theirs
        x0g = x_ghost.copy()
        reach_g = np.empty(ng)
        for g in range(ng):
            reach_g[g] = support * h_ghost[g] + margin
        for o in range(old_g.shape[0]):
            if gmap[o] >= 0:
                x0g[gmap[o], 0], x0g[gmap[o], 1] = x_ghost0[o, 0], x_ghost0[o, 1]
                reach_g[gmap[o]] = reach_ghost0[o]
        reach_r = np.empty(n)
        reach_r[:n0] = reach_real0
        for i in range(n0, n):
            reach_r[i] = support * h_real[i] + margin
        reach = np.empty(ne)
        reach[:n] = reach_r
        for a in range(nmr):
            reach[n + a] = reach_r[mr[a]]
        reach[n + nmr:n + nmr + ng] = reach_g
        for a in range(nmg):
            reach[n + nmr + ng + a] = reach_g[mg[a]]
        side = 0.5 * _max_nan(reach, 0, 0.0)  # _grid_side
        if not _grid_fits_loop(xe, side):  # a sparse cloud takes the tree at the rebuild
            return fail
        # The old points' largest displacement now: a pair with a new point, left out now,
        # can close in by its new point's move since now plus the old point's; the new
        # pairs are taken d_now wider.
        d2r = 0.0
        for i in range(n0):
            dx, dy = x_real[i, 0] - x_real0[i, 0], x_real[i, 1] - x_real0[i, 1]
            d2r = max(d2r, dx * dx + dy * dy)
        d2g = 0.0
        for o in range(old_g.shape[0]):
            g = gmap[o]
            if g >= 0:
                dx, dy = x_ghost[g, 0] - x_ghost0[o, 0], x_ghost[g, 1] - x_ghost0[o, 1]
                d2g = max(d2g, dx * dx + dy * dy)
        d_now = np.sqrt(max(d2r, d2g))
        mg_pos = np.full(ng, -1, dtype=np.int64)
        for a in range(nmg):
            mg_pos[mg[a]] = a
        ti, tj = _translate_pairs_loop(pairs_i, pairs_j, n0, nmr0, ng0, mg0, n, nmr, ng,
                                       gmap, mg_pos)
        x_real0_new = np.empty((n, 2))
        x_real0_new[:n0] = x_real0
        x_real0_new[n0:] = x_real[n0:]
        new_e = np.zeros(ne, dtype=np.bool_)
        new_e[n0:n] = True
        for a in range(nmr):
            new_e[n + a] = mr[a] >= n0
        for g in range(ng):
            new_e[n + nmr + g] = came[g]
        for a in range(nmg):
            new_e[n + nmr + ng + a] = came[mg[a]]
        ni, nj = _grid_pairs_loop(xe, reach, n, side, new_e, d_now, rank, size)
        pi, pj = _merge_pairs_loop(ti, tj, ni, nj)
        return (True, mr, mg, x_real0_new, reach_r, x0g, reach_g, pi, pj)

    @_nb.njit(cache=True)
    def _new_rows_ok(m, rho, rho0, h, h0, x, v, sdev, p, q, e, eps_p, c, lo,
                     hi):  # pragma: no cover
        """Whether rows lo..hi − 1 of the particle buffers hold a valid append: m, ρ, ρ₀, h,
        h₀ finite and > 0, the rest finite. ParticleSet.append's checks in one pass (the
        arrays one by one: a tuple of arrays makes Numba's dispatch ~100 µs slower)."""
        for i in range(lo, hi):
            for val in (m[i], rho[i], rho0[i], h[i], h0[i]):
                if not (val > 0.0 and val < np.inf):
                    return False
            for val in (x[i, 0], x[i, 1], v[i, 0], v[i, 1], p[i], q[i], e[i], eps_p[i], c[i]):
                if not np.isfinite(val):
                    return False
            for r in range(3):
                for t in range(3):
                    if not np.isfinite(sdev[i, r, t]):
                        return False
        return True

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False


def _pair_sums_numba(pi: IntArray, pj: IntArray, n: int, xe: Array, he: Array, kappa: float,
                     Ve: Array, mpe: Array, rhoe: Array, ve: Array, se: Array, ce: Array,
                     alpha: float, beta: float, eps: float, corrected: bool,
                     art: Array | None = None, wq0: float = 0.0,
                     mring: Array | None = None, first_ghost: int = 0
                     ) -> tuple[_PairSums, int]:
    """Same sums as :func:`_pair_sums_numpy`, one compiled sequential loop over the Verlet
    candidates (pi, pj) that does the distance filter of
    :meth:`NeighbourSearch.active_pairs` on the way (no pair arrays are built). Returns the
    sums and the number of active pairs."""
    if art is None:
        art, wq0 = np.zeros((1, 3)), 0.0
    out = _PairSums(A=np.zeros((n, 2, 2)), Gv=np.zeros((n, 2, 2)), Gs=np.zeros((n, 3, 2)),
                    Fs=np.zeros((n, 2)), Fv=np.zeros((n, 2)), es=np.zeros(n), ev=np.zeros(n),
                    Fr=np.zeros((Ve.shape[0], 2)))
    n_active = _pair_loop(
        pi, pj, n, np.ascontiguousarray(xe), he, float(kappa), Ve, mpe, rhoe,
        np.ascontiguousarray(ve), np.ascontiguousarray(se), ce, float(alpha), float(beta),
        float(eps), bool(corrected), np.ascontiguousarray(art), float(wq0),
        np.zeros(0) if mring is None else np.ascontiguousarray(mring), int(first_ghost),
        out.A, out.Gv, out.Gs, out.Fs, out.Fv, out.es, out.ev, out.Fr)
    return out, int(n_active)


# --------------------------------------------------------------------------------------------
# Corrected derivative (paper eq. 1)
# --------------------------------------------------------------------------------------------


def correction_inverse(A: Array, cond_tol: float = 1.0e-2) -> tuple[Array, npt.NDArray]:
    """A⁻¹ of the 2×2 correction matrices, with the identity where A is ill-conditioned.

    The fallback (the uncorrected sum) is taken where ‖A‖_F < 1e-8 or
    |det A| / (½‖A‖_F²) < cond_tol (an isolated particle has A = 0, two particles a rank-1 A).

    Args:
        A: (n, 2, 2), Aᵢ^{αβ} = Σⱼ Vⱼ (xⱼ^α − xᵢ^α) ∂Wᵢⱼ/∂xᵢ^β, dimensionless (≈ I inside).
        cond_tol: see :class:`SPHOptions`.

    Returns:
        (A⁻¹ (n, 2, 2), boolean mask of the particles that fell back).
    """
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    fro2 = np.einsum("nij,nij->n", A, A)
    bad = ~((fro2 > 1.0e-16) & (np.abs(det) >= cond_tol * 0.5 * fro2))
    safe = np.where(bad, 1.0, det)
    inv = np.empty_like(A)
    inv[:, 0, 0] = A[:, 1, 1] / safe
    inv[:, 1, 1] = A[:, 0, 0] / safe
    inv[:, 0, 1] = -A[:, 0, 1] / safe
    inv[:, 1, 0] = -A[:, 1, 0] / safe
    inv[bad] = np.eye(2)
    return inv, bad


def apply_correction(G: Array, A_inv: Array) -> Array:
    """Corrected gradient ∂f/∂x^β = Σ_α G^α A⁻¹_{αβ} (paper eq. 1), for G of shape (n, k, 2).

    With Gᵢ^β = Σⱼ Vⱼ (fⱼ − fᵢ) ∂Wᵢⱼ/∂x^β and a linear f = a + b·x, G^β = b_α A^{αβ}, so
    b = G A⁻¹ exactly: the gradient of a linear field is reproduced to round-off.
    """
    return np.einsum("nka,nab->nkb", G, A_inv)


# --------------------------------------------------------------------------------------------
# Rates
# --------------------------------------------------------------------------------------------


@dataclass
class Rates:
    """Output of :func:`compute_rates` for the n real particles.

    Attributes:
        D: (n, 3, 3) strain rate sym(L), 1/s; axisymmetric D_θθ = v_r/r, plane strain D₂₂ = 0.
        W: (n, 3, 3) spin skew(L), 1/s (in-plane only).
        L: (n, 2, 2) corrected in-plane velocity gradient L_{aβ} = ∂v_a/∂x_β, 1/s.
        drho_dt: (n,) continuity −ρ tr D, kg/(m³ s).
        dv_dt: (n, 2) acceleration, m/s².
        de_dt: (n,) specific internal-energy rate, W/kg, including ``de_visc_dt``.
            Symmetric form: −½ Σⱼ m′ⱼ vᵢⱼ·(σᵢ/ρᵢ² + σⱼ/ρⱼ² − Πᵢⱼ I)·∇ᵢWᵢⱼ (+ σ_θθ v_r/(ρr)
            in axisymmetric), which closes Σ mᵢ(dvᵢ/dt·vᵢ + deᵢ/dt) = 0 exactly in plane
            strain. Corrected form: σ:D/ρ + de_visc_dt.
        de_visc_dt: (n,) viscous heating ½ Σⱼ m′ⱼ Πᵢⱼ vᵢⱼ·∇ᵢWᵢⱼ ≥ 0, W/kg. When energy is
            integrated by ``constitutive.update`` (σ:D/ρ from D), add this separately.
        fallback: (n,) bool, particles whose A was singular (uncorrected sum used).
        n_pairs: active pairs (|xᵢⱼ| < κh_ij). n_candidates: pairs in the Verlet list (of
            this rank, when the search splits the pairs over ranks; n_pairs is the total).
        n_mirrors, n_ghosts: extended points. rebuilt: whether the list was rebuilt.
        ghost_force: (n_ghosts, 2) force on each ghost, N: minus the sum of the pair forces
            its pairs put on the real particles (mirrored ghosts folded back), so returning
            it to the FE cells conserves linear momentum exactly.
        timings: seconds per stage: "neighbours" (list update, and the distance filter on
            the NumPy backend; the Numba loop filters inside "pair_sums"), "extend"
            (extended arrays), "pair_sums", "finish" (A⁻¹, D, W, momentum), "total". On one
            rank without artificial stress the Numba backend does extend, pair sums and
            finish in one compiled call, all timed as "pair_sums" ("extend" and "finish"
            are 0 then).
    """

    D: Array
    W: Array
    L: Array
    drho_dt: Array
    dv_dt: Array
    de_dt: Array
    de_visc_dt: Array
    fallback: npt.NDArray
    n_pairs: int = 0
    n_candidates: int = 0
    n_mirrors: int = 0
    n_ghosts: int = 0
    rebuilt: bool = False
    timings: dict[str, float] = field(default_factory=dict)
    ghost_force: Array | None = None


def _in_plane(sig: Array) -> Array:
    """(n, 3, 3) → (n, 3) columns (σ₀₀, σ₁₁, σ₀₁)."""
    return np.stack([sig[:, 0, 0], sig[:, 1, 1], sig[:, 0, 1]], axis=1)


def _finish_numpy(S: _PairSums, x: Array, v: Array, h: Array, rho: Array, sig: Array,
                  axi: bool, opt: SPHOptions, corrected: bool):
    """Steps 3-4 of :func:`compute_rates` (the readable reference of the compiled loop)."""
    n = x.shape[0]
    r_eff = np.maximum(x[:, 0], opt.r_min_factor * h) if axi else None
    A_inv, bad = correction_inverse(S.A, opt.cond_tol)
    L = apply_correction(S.Gv, A_inv)
    D = np.zeros((n, 3, 3))
    Wsp = np.zeros((n, 3, 3))
    D[:, :2, :2] = 0.5 * (L + L.transpose(0, 2, 1))
    Wsp[:, :2, :2] = 0.5 * (L - L.transpose(0, 2, 1))
    if axi:
        D[:, 2, 2] = v[:, 0] / r_eff
        if opt.axis_blend > 0.0:
            # Within axis_blend·h of the axis, v_r/r is noise over a small r, while on the
            # axis D_θθ = ∂v_r/∂r exactly: blend linearly to D_rr so hoop and radial rates
            # stay consistent there (otherwise σ_rr − σ_θθ drives rings off the axis).
            wgt = np.minimum(x[:, 0] / (opt.axis_blend * h), 1.0)
            D[:, 2, 2] = wgt * D[:, 2, 2] + (1.0 - wgt) * D[:, 0, 0]
    trD = D[:, 0, 0] + D[:, 1, 1] + D[:, 2, 2]
    drho = -rho * trD
    # momentum
    if corrected:
        gs = apply_correction(S.Gs, A_inv)  # (n, 3, 2): ∂(σrr, σzz, σrz)/∂(r, z)
        div = np.stack([gs[:, 0, 0] + gs[:, 2, 1], gs[:, 2, 0] + gs[:, 1, 1]], axis=1)
        dv = div / rho[:, None] + S.Fv
        de = np.einsum("nij,nij->n", sig, D) / rho + S.ev
    else:
        dv = S.Fs + S.Fv
        de = S.es + S.ev
    if axi:
        dv[:, 0] += (sig[:, 0, 0] - sig[:, 2, 2]) / (rho * r_eff)
        dv[:, 1] += sig[:, 0, 1] / (rho * r_eff)
        if not corrected:
            de += sig[:, 2, 2] * D[:, 2, 2] / rho  # the hoop rate the stress sees
    return D, Wsp, L, drho, dv, de, bad


def _finish_numba(S: _PairSums, x: Array, v: Array, h: Array, rho: Array, sig: Array,
                  axi: bool, opt: SPHOptions, corrected: bool):
    """Steps 3-4 of :func:`compute_rates`, one compiled loop over the particles."""
    return _finish_loop(S.A, S.Gv, S.Gs, S.Fs, S.Fv, S.es, S.ev, x, np.ascontiguousarray(v),
                        h, rho, np.ascontiguousarray(sig), axi, float(opt.r_min_factor),
                        float(opt.axis_blend), float(opt.cond_tol), corrected)


def _f64c(a) -> Array:
    return np.ascontiguousarray(a, dtype=np.float64)


def _extended_numpy(particles: ParticleSet, g: GhostSet | None, search: NeighbourSearch,
                    mode: GeometryMode, r_min_factor: float):
    """Extended arrays of :func:`compute_rates` (real, mirrored real, ghost, mirrored
    ghost): x, v, h, planar volume V, ρ, c, in-plane σ (rr, zz, rz), planar mass m′ = ρV;
    and the real particles' Cauchy stress. The NumPy reference of ``_extend_loop``."""
    x, v, h, rho = particles.x, particles.v, particles.h, particles.rho
    V = planar_volume(particles.m, rho, x, mode, r_min_factor * h)
    sig = particles.cauchy()
    s3 = _in_plane(sig)
    if g is None:
        xg, hg, vg, Vg, rhog, cg, s3g = (np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)),
                                         np.zeros(0), np.zeros(0), np.zeros(0),
                                         np.zeros((0, 3)))
    else:
        xg, hg = _f64c(g.x), _f64c(g.h)
        vg, rhog, cg = _f64c(g.v), _f64c(g.rho), _f64c(g.c)
        Vg = planar_volume(_f64c(g.m), rhog, xg, mode, r_min_factor * hg)
        s3g = _in_plane(g.cauchy())
    ext = search.extended
    xe = ext(x, xg, "position")
    ve = ext(v, vg, "vector")
    he = ext(h, hg, "scalar")
    Ve = ext(V, Vg, "scalar")
    rhoe = ext(rho, rhog, "scalar")
    ce = ext(particles.c, cg, "scalar")
    se = ext(s3, s3g, "scalar")
    n, ng = x.shape[0], xg.shape[0]
    nmr, nmg = search.mirror_real.shape[0], search.mirror_ghost.shape[0]
    if nmr:
        se[n:n + nmr, 2] *= -1.0  # σ_rz → −σ_rz on mirrors
    if nmg:
        se[n + nmr + ng:, 2] *= -1.0
    mpe = rhoe * Ve  # planar mass m′ = ρV (kg/m² per radian... i.e. m/(2πr)); plane: m
    return xe, ve, he, Ve, rhoe, ce, se, mpe, sig


def compute_rates(particles: ParticleSet, mode: GeometryMode,
                  options: SPHOptions | None = None, ghosts: GhostSet | None = None,
                  search: NeighbourSearch | None = None) -> Rates:
    """SPH rates of the real particles (ALGORITHM.md §3.2).

    1. Neighbours: ``search`` (kept by the caller between steps so its Verlet list is
       reused; a fresh one, i.e. a rebuild, if None) over real + mirrors + ghosts.
    2. Pair sums: A, Σ Vⱼ(vⱼ − vᵢ)⊗∇W, the symmetric stress and viscosity terms.
    3. Corrected velocity gradient L = G A⁻¹ (eq. 1), D = sym L, W = skew L, axisymmetric
       D_θθ = v_r/max(r, f h); continuity dρ/dt = −ρ tr D.
    4. Momentum, ``options.momentum_form``:
       symmetric: dvᵢ/dt = Σⱼ m′ⱼ(σᵢ/ρᵢ² + σⱼ/ρⱼ² − Πᵢⱼ I)·∇ᵢWᵢⱼ;
       corrected: dvᵢ/dt = (∇·σ)ᵢ/ρᵢ − Σⱼ m′ⱼ Πᵢⱼ ∇ᵢWᵢⱼ with ∇σ from eq. (1) on σⱼ − σᵢ;
       axisymmetric both add a_r += (σ_rr − σ_θθ)/(ρr), a_z += σ_rz/(ρr).
       Here σ = −(p + q)I + s, in-plane 2×2 block; σ_θθ enters only the hoop terms.

    Args:
        particles: the real particles (``c`` must hold the sound speed for the viscosity).
        mode: "axisymmetric" or "plane_strain".
        options: :class:`SPHOptions` (defaults if None).
        ghosts: FE cells taking part in the sums (receive nothing), or None.
        search: neighbour-list cache, or None.

    Returns:
        :class:`Rates`.
    """
    _check_mode(mode)
    opt = SPHOptions() if options is None else options
    if search is None:
        search = NeighbourSearch(support=opt.support, skin=opt.skin)
    elif search.support != opt.support:
        raise ValueError("compute_rates: search.support differs from options.support")
    t0 = time.perf_counter()
    n = particles.n
    axi = mode == "axisymmetric"
    x, v, h, rho = particles.x, particles.v, particles.h, particles.rho
    g = ghosts
    ng = 0 if g is None else len(g)
    xg = np.zeros((0, 2)) if g is None else np.asarray(g.x, dtype=np.float64)
    hg = np.zeros(0) if g is None else np.asarray(g.h, dtype=np.float64)
    rebuilt = search.update(x, h, mode, xg, hg, _NO_IDS if g is None else g.ids,
                            particles.id)
    # extended arrays
    t1 = time.perf_counter()
    compiled = opt.backend == "numba" and HAVE_NUMBA
    if compiled:  # the ghost arguments of the compiled loops
        gf = _NO_GHOST_FIELDS if g is None else (
            xg, _f64c(g.v), hg, _f64c(g.m), _f64c(g.rho), _f64c(g.c), _f64c(g.sdev),
            _f64c(g.p), _f64c(g.q))
    if _FUSED and compiled and search.comm is None and not opt.artificial_stress > 0.0:
        # steps 2-4 in one compiled call (the same kernels as below)
        D, Wsp, L, drho, dv, de, ev, bad, ghost_force, n_pairs = _rates_loop(
            x, v, h, particles.m, rho, particles.c, particles.sdev, particles.p, particles.q,
            *gf, search.mirror_real, search.mirror_ghost, axi, float(opt.r_min_factor),
            search.pairs_i, search.pairs_j, float(opt.support), float(opt.alpha),
            float(opt.beta), float(opt.eps_visc), opt.momentum_form == "corrected",
            particles.m if ng else _NO_MRING, float(opt.axis_blend), float(opt.cond_tol))
        t2 = time.perf_counter()
        return Rates(D=D, W=Wsp, L=L, drho_dt=drho, dv_dt=dv, de_dt=de, de_visc_dt=ev,
                     ghost_force=ghost_force, fallback=bad, n_pairs=int(n_pairs),
                     n_candidates=search.n_candidates,
                     n_mirrors=search.mirror_real.shape[0] + search.mirror_ghost.shape[0],
                     n_ghosts=ng, rebuilt=rebuilt,
                     timings={"neighbours": t1 - t0, "extend": 0.0, "pair_sums": t2 - t1,
                              "finish": 0.0, "total": t2 - t0})
    if compiled:
        xe, ve, he, Ve, rhoe, ce, se, mpe, sig = _extend_loop(
            x, v, h, particles.m, rho, particles.c, particles.sdev, particles.p, particles.q,
            *gf, search.mirror_real, search.mirror_ghost, axi, float(opt.r_min_factor))
    else:
        xe, ve, he, Ve, rhoe, ce, se, mpe, sig = _extended_numpy(particles, g, search, mode,
                                                                 opt.r_min_factor)
    nmr, nmg = search.mirror_real.shape[0], search.mirror_ghost.shape[0]
    corrected = opt.momentum_form == "corrected"
    art, wq0 = None, 0.0
    if opt.artificial_stress > 0.0:
        art = artificial_stress(se, rhoe, opt.artificial_stress)  # mirrors: R_rz flips with σ_rz
        wq0 = float(_w_shape(np.array([opt.art_q0]))[0])
    common = (opt.support, Ve, mpe, rhoe, ve, se, ce, opt.alpha, opt.beta, opt.eps_visc,
              corrected, art, wq0, particles.m if ng else None, n + search.mirror_real.shape[0])
    t2 = time.perf_counter()
    if opt.backend == "numba" and HAVE_NUMBA:  # the distance filter is inside the loop
        t3 = t2
        S, n_pairs = _pair_sums_numba(search.pairs_i, search.pairs_j, n, xe, he, *common)
    else:
        i, j, dx, hij = search.active_pairs(xe, he)
        t3 = time.perf_counter()
        S = _pair_sums_numpy(i, j, n, dx, hij, *common)
        n_pairs = int(i.shape[0])
    if search.comm is not None:  # this rank's pairs only: add the sums over the ranks
        if S.Fr is None:
            S.Fr = np.zeros((xe.shape[0], 2))
        *sums, count = search.reduce_sums([S.A, S.Gv, S.Gs, S.Fs, S.Fv, S.es, S.ev, S.Fr,
                                           np.array([float(n_pairs)])])
        S = _PairSums(*sums)
        n_pairs = int(count[0])
    t4 = time.perf_counter()
    corrected_vg = _finish_numba if opt.backend == "numba" and HAVE_NUMBA else _finish_numpy
    D, Wsp, L, drho, dv, de, bad = corrected_vg(S, x, v, h, rho, sig, axi, opt, corrected)
    t5 = time.perf_counter()
    timings = {"neighbours": (t1 - t0) + (t3 - t2), "extend": t2 - t1, "pair_sums": t4 - t3,
               "finish": t5 - t4, "total": t5 - t0}
    ghost_force = np.zeros((ng, 2))
    if ng and S.Fr is not None:
        if opt.backend == "numba" and HAVE_NUMBA:
            ghost_force = _ghost_force_loop(S.Fr, n + nmr, ng, search.mirror_ghost)
        else:
            ghost_force = S.Fr[n + nmr:n + nmr + ng].copy()
            if nmg:  # a mirrored ghost's reaction goes to its ghost, reflected back
                fm = S.Fr[n + nmr + ng:].copy()
                fm[:, 0] *= -1.0
                np.add.at(ghost_force, search.mirror_ghost, fm)
    return Rates(D=D, W=Wsp, L=L, drho_dt=drho, dv_dt=dv, de_dt=de, de_visc_dt=S.ev,
                 ghost_force=ghost_force,
                 fallback=bad, n_pairs=n_pairs, n_candidates=search.n_candidates,
                 n_mirrors=nmr + nmg, n_ghosts=ng, rebuilt=rebuilt, timings=timings)
