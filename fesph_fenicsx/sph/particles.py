"""SPH particles as a struct of arrays, and the ghost points of FE cells (ALGORITHM.md §3.2, §5.1).

Conventions: SI units; positions and velocities (n, 2) with index 0 = x (or r ≥ 0), 1 = y
(or z); tensors (n, 3, 3) with index 2 = out of plane (θ in axisymmetric mode). In
axisymmetric mode a particle is a ring: ``m`` is the ring mass (it includes 2πr) and the 2D
sums use the planar volume V = m/(2π r ρ); in plane strain m is the mass per unit thickness
and V = m/ρ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..constitutive import PointState, cauchy_stress
from ..jit import kernel

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# name: (trailing shape, dtype, description with units)
FIELDS: dict[str, tuple[tuple[int, ...], type, str]] = {
    "mat": ((), np.int64, "material index into the simulation's material list"),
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
    "c": ((), np.float64, "bulk sound speed of the last rate evaluation, m/s"),
}

#: The groups of fields that compiled kernels take as one argument (:mod:`fesph_fenicsx.jit`):
#: kinematics, the stress state of the rates, and the constitutive state and history in the
#: order of :attr:`~fesph_fenicsx.constitutive.PointState.arrays` and ``.history``.
GROUPS = {"kin": ("x", "v", "h", "m"), "stress": ("rho", "p", "q", "sdev"),
          "state": ("rho", "e", "p", "sdev"), "history": ("eps_p", "q")}

_POSITIVE = ("m", "rho", "rho0", "h", "h0")
_FINITE = ("x", "v", "sdev", "p", "q", "e", "eps_p", "c")


@kernel
def _finite_row(a, i):  # pragma: no cover
    """Whether row i of an array holds only finite values."""
    for val in a[i].ravel():
        if not np.isfinite(val):
            return False
    return True


@kernel
def _first_invalid(positive, h0, finite, rest, rows):  # pragma: no cover
    """The first (row, field) of rows lo..hi − 1 (``rows``) that is not finite and > 0
    (``positive`` = (m, ρ, ρ₀, h) and h₀) or not finite (``finite`` = (x, v, s, p) and
    ``rest`` = (q, e, ε̄ᵖ, c)); (−1, −1) if none. Fields are numbered in the order of
    :data:`_POSITIVE` then :data:`_FINITE`."""
    x, v, sdev, p = finite
    for i in range(rows[0], rows[1]):
        for f in range(5):
            val = positive[f][i] if f < 4 else h0[i]
            if not (val > 0.0 and val < np.inf):
                return i, f
        for f, ok in enumerate((_finite_row(x, i), _finite_row(v, i), _finite_row(sdev, i),
                                np.isfinite(p[i]))):
            if not ok:
                return i, 5 + f
        for f in range(4):
            if not np.isfinite(rest[f][i]):
                return i, 9 + f
    return -1, -1


def _field_property(name: str, doc: str) -> property:
    def getter(self: ParticleSet) -> np.ndarray:
        return self._views()[name]

    def setter(self: ParticleSet, value: npt.ArrayLike) -> None:
        self._buf[name][: self.n] = value

    return property(getter, setter, doc=f"{doc}; view of the first n rows.")


class ParticleSet:
    """SPH particles as a struct of arrays with capacity-based storage.

    Every field of :data:`FIELDS` is a property returning a *view* of the first ``n`` rows
    of a buffer of length ``capacity``; assigning to it copies into the buffer.
    :meth:`append` grows the buffers geometrically (×2), so appending k particles costs O(k)
    amortised. Views taken before an append that grows the capacity refer to the old
    buffers: take them again. The views (and the tuples of them that the compiled kernels
    take) are made once per change of n or of the buffers: a step reads some 50 fields.

    Attributes:
        n: number of particles. capacity: rows allocated. next_id: the next particle id.
    """

    def __init__(self, capacity: int = 0):
        self.n = 0
        self.capacity = 0
        self.next_id = 0
        self._buf: dict[str, np.ndarray] = {}
        self._cache: dict | None = None
        self._allocate(int(capacity))

    def __getstate__(self) -> dict:  # copies and pickles: the buffers, not the views
        return {**self.__dict__, "_cache": None}

    def _allocate(self, capacity: int) -> None:
        new = {}
        for name, (shape, dtype, _) in FIELDS.items():
            arr = np.zeros((capacity, *shape), dtype=dtype)
            if name in self._buf:
                arr[: self.n] = self._buf[name][: self.n]
            new[name] = arr
        self._buf = new
        self.capacity = capacity
        self._cache = None

    def _views(self) -> dict[str, np.ndarray]:
        c = self._cache
        if c is None or c["n"] != self.n:
            c = self._cache = {k: b[: self.n] for k, b in self._buf.items()}
            c["n"] = self.n
        return c

    def reserve(self, capacity: int) -> None:
        """Make room for at least ``capacity`` particles (keeps the data)."""
        if capacity > self.capacity:
            self._allocate(max(capacity, 2 * self.capacity, 16))

    def __len__(self) -> int:
        return self.n

    def _group(self, name: str) -> tuple:
        c = self._views()
        key = "_" + name
        if key not in c:
            c[key] = tuple(c[k] for k in GROUPS[name])
        return c[key]

    @property
    def kin(self) -> tuple:
        """(x, v, h, m) as views (:data:`GROUPS`)."""
        return self._group("kin")

    @property
    def stress(self) -> tuple:
        """(ρ, p, q, s) as views (:data:`GROUPS`)."""
        return self._group("stress")

    @property
    def state(self) -> tuple:
        """(ρ, e, p, s) as views (:data:`GROUPS`)."""
        return self._group("state")

    @property
    def history(self) -> tuple:
        """(ε̄ᵖ, q) as views (:data:`GROUPS`)."""
        return self._group("history")

    def append(self, **fields) -> IntArray:
        """Append k particles (e.g. converted FE cells, paper §3.1); returns their indices.

        Args:
            fields: arrays (or scalars, broadcast to k) of :data:`FIELDS`: m (kg), rho and
                rho0 (kg/m³), x (k, 2) m, v (k, 2) m/s, h and h0 (m) are required; mat,
                body, sdev (Pa, default 0), p, q (Pa), e (J/kg), eps_p, c (m/s) and source
                are optional. ``id`` is assigned here.

        Raises:
            ValueError: naming the field, for an unknown or missing field, a shape that does
                not match, non-positive or non-finite m, rho, rho0, h, h0, or non-finite
                x, v, sdev, p, q, e, eps_p, c. Nothing is appended then.
        """
        unknown = set(fields) - set(FIELDS) | ({"id"} & set(fields))
        if unknown:
            raise ValueError(f"ParticleSet.append: unknown field(s) {sorted(unknown)}")
        missing = [f for f in ("m", "rho", "rho0", "x", "v", "h", "h0") if f not in fields]
        if missing:
            raise ValueError(f"ParticleSet.append: missing field(s) {missing}")
        x = np.atleast_2d(np.asarray(fields["x"], dtype=np.float64))
        k = x.shape[0]
        values = {}
        for name, (shape, dtype, _) in FIELDS.items():
            if name == "id":
                continue
            val = np.asarray(fields.get(name, -1 if name == "source" else 0), dtype=dtype)
            if val.ndim == 0 or val.shape == (k, *shape):  # (a scalar broadcasts when copied)
                values[name] = val
                continue
            try:
                values[name] = np.broadcast_to(val, (k, *shape))
            except ValueError as err:
                raise ValueError(f"ParticleSet.append: field {name!r} has shape "
                                 f"{val.shape}, expected {(k, *shape)}") from err
        n0, n1 = self.n, self.n + k
        self.reserve(n1)
        b = self._buf
        for name, val in values.items():
            b[name][n0:n1] = val
        row, f = _first_invalid((b["m"], b["rho"], b["rho0"], b["h"]), b["h0"],
                                (b["x"], b["v"], b["sdev"], b["p"]),
                                (b["q"], b["e"], b["eps_p"], b["c"]), (n0, n1))
        if row >= 0:  # (the rows beyond n are free again)
            name = (_POSITIVE + _FINITE)[f]
            if f < len(_POSITIVE):
                raise ValueError(f"ParticleSet.append: field {name!r} must be finite and "
                                 f"> 0, got {b[name][row]!r} for new particle {row - n0}")
            raise ValueError(f"ParticleSet.append: field {name!r} must be finite")
        self._buf["id"][n0:n1] = np.arange(self.next_id, self.next_id + k, dtype=np.int64)
        self.n = n1
        self.next_id += k
        return np.arange(n0, n1, dtype=np.int64)

    def remove(self, idx: npt.ArrayLike) -> None:
        """Delete particles ``idx`` (the order of the others is kept)."""
        keep = np.ones(self.n, dtype=bool)
        keep[np.asarray(idx, dtype=np.int64)] = False
        k = int(keep.sum())
        for name in FIELDS:
            self._buf[name][:k] = self._buf[name][: self.n][keep]
        self.n = k

    def cauchy(self, with_q: bool = True) -> Array:
        """σ = −(p + q) I + s, (n, 3, 3), Pa."""
        return cauchy_stress(self.sdev, self.p, self.q if with_q else None)

    def point_state(self) -> PointState:
        """A :class:`~fesph_fenicsx.constitutive.PointState` of *views* (updated in place)."""
        return PointState(*self.state, *self.history)


for _name, (_shape, _dtype, _doc) in FIELDS.items():
    setattr(ParticleSet, _name, _field_property(_name, _doc))
del _name, _shape, _dtype, _doc


@dataclass
class GhostSet:
    """Ghost ("virtual") points: active FE cells near the particles (ALGORITHM.md §5.1).

    They take part in the sums of real particles and receive nothing. All arrays (k,),
    (k, 2) or (k, 3, 3), contiguous float64 (ids int64): :meth:`checked` makes them so.

    Attributes:
        x: position (node mean), m. v: velocity (node mean), m/s.
        m: mass, kg (axisymmetric: ring mass). rho: density of the cell, kg/m³.
        h: smoothing length, m. c: bulk sound speed, m/s.
        sdev: deviatoric stress, Pa. p: pressure, Pa. q: viscosity pressure, Pa.
        ids: identity of each ghost (its rank-local FE cell, sorted); the neighbour list
            follows ghosts that come and go by their ids.
    """

    x: Array
    v: Array
    m: Array
    rho: Array
    h: Array
    c: Array
    sdev: Array
    p: Array
    q: Array
    ids: IntArray

    @classmethod
    def checked(cls, **fields) -> GhostSet:
        """A ghost set of any array-likes (scalars broadcast), as contiguous float64 arrays,
        with m, ρ, h > 0 checked (ValueError naming the field). The solver's own ghosts come
        from the cells' state and are made directly."""
        k = np.shape(fields["x"])[0]
        out = {}
        for name, shape in (("x", (2,)), ("v", (2,)), ("m", ()), ("rho", ()), ("h", ()),
                            ("c", ()), ("sdev", (3, 3)), ("p", ()), ("q", ())):
            value = np.asarray(fields.get(name, 0.0), dtype=np.float64)
            out[name] = np.array(np.broadcast_to(value, (k, *shape)), order="C")
        out["ids"] = np.array(np.broadcast_to(fields.get("ids", np.arange(k)), (k,)),
                              dtype=np.int64)
        for name in ("m", "rho", "h"):
            if not (out[name] > 0.0).all():
                raise ValueError(f"GhostSet: field {name!r} must be > 0")
        return cls(**out)

    def __len__(self) -> int:
        return self.x.shape[0]

    @property
    def kin(self) -> tuple:
        """(x, v, h, m)."""
        return self.x, self.v, self.h, self.m

    @property
    def stress(self) -> tuple:
        """(ρ, p, q, s)."""
        return self.rho, self.p, self.q, self.sdev


_NO_GHOSTS = GhostSet.checked(x=np.zeros((0, 2)))


def no_ghosts() -> GhostSet:
    """The ghost set of no points (shared: it has nothing to change)."""
    return _NO_GHOSTS


def planar_volume(m: Array, rho: Array, x: Array, mode: str, r_min: Array | float = 0.0
                  ) -> Array:
    """Planar volume of the 2D sums, m²: axisymmetric V = m/(2π max(r, r_min) ρ) (a ring of
    mass m at radius r); plane strain V = m/ρ (m per unit thickness)."""
    if mode == "axisymmetric":
        return m / (2.0 * np.pi * np.maximum(x[:, 0], r_min) * rho)
    return m / rho
