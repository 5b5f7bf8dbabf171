"""Run settings (SI units) and the error a run stops with."""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

from .. import constitutive
from ..coupling.conversion import H_FACTOR
from ..sph.rates import SPHOptions

METHODS = ("fe", "sph", "coupled")


class InstabilityError(RuntimeError):
    """The run produced a non-finite value or an impossible state; the message says where."""


@dataclass(frozen=True)
class Settings:
    """Run settings (SI units).

    Attributes:
        method: "fe" (erosion), "sph" or "coupled".
        end_time: simulated time to stop at, s.
        cfl: Courant number, 0 < CFL <= 1 (default 0.5, ALGORITHM.md §3.1 [choice]).
        rest_fraction: stop once the kinetic energy falls below this fraction of its
            initial value (None: run to end_time).
        Cq, Cl: quadratic and linear bulk-viscosity coefficients (§2.3).
        history_interval: simulated time between history rows, s (None: end_time/400).
        erosion: erode failed cells (§6); None means "only for method fe".
        max_steps: safety limit on the number of steps (an integer >= 1); a run that
            reaches it stops with ``Simulation.status`` "max_steps", not finished.
        dt_min_fraction: stop (InstabilityError) when the time step falls below this
            fraction of the first one, as LS-DYNA's DTMIN does.
        max_energy_error: stop (InstabilityError) when the energy error passes this
            fraction (looked at every 20 steps), as LS-DYNA's ENDENG does; None: never.
            Default 0.15: above every demo's largest (0.096, the pure-SPH half-space) and
            below what the runs that go wrong reach (benchmarks/MEASUREMENTS.md).
        dt: a fixed time step, s (None: the CFL step of every step). A fixed step above
            the stable one (Courant number 1) at any step stops the run with a ValueError
            naming both, the time and the step.
        gravity: a uniform body acceleration (g_x, g_y), m/s² (axisymmetric: along the axis
            only, g_x = 0); its work is booked (``gravity``, ``particle_gravity``: the
            change of the bodies' potential energy).
        friction: Coulomb coefficients of the slide lines between bodies (methods fe and
            coupled): {(slave body name, master body name): μ}. Between FE bodies the first
            body's nodes carry the friction on the second's segments (one way: name the
            smaller or finer body first); a particle of either body sliding on an FE
            surface of the other gets it too. Pairs not named slide freely; particles
            against particles have none. (A wall's coefficient is the wall's:
            ``RigidWall(friction=...)``.)
        sph: options of the SPH rate evaluation (kernel, viscosity, momentum form).
        h_factor: h₀ / (cell or lattice size), ALGORITHM.md §3.2 [choice] 1.2–1.5.
        lattice: method "sph" only: body index -> (n_x, n_y) particle counts on a regular
            lattice over the body (default: one particle per cell, same state as the cell).
        convert_anywhere: method "coupled": convert past the conversion strain anywhere, not
            only on a sliding surface (for comparison).
        ghost_momentum: method "coupled": ghost cells act in the particles' momentum sums too,
            and their push is returned to the FE nodes (momentum-conserving two-way
            coupling); False: ghosts only complete the velocity gradient and the FE feels
            the particles through the slide lines alone.
        slide_positions: method "coupled": let the slide line also move particle and nodes
            back onto the contact (eq. 3's positional step); off, it corrects velocities only
            (a particle that appears overlapping its neighbours' cells is not kicked out).
        sph_energy: how particles integrate their internal energy: "pairwise" (the rate of
            the symmetric momentum form, which conserves total energy with it) or
            "constitutive" (σ:D/ρ from the corrected D, as FE cells do, plus the viscous
            heating). See benchmarks/MEASUREMENTS.md for the choice. With
            ``sph.momentum_form = "adjoint"`` take "constitutive": its forces are the exact
            adjoint of that σ:D.
    """

    method: str = "fe"
    end_time: float = 100e-6  # s
    cfl: float = 0.5
    rest_fraction: float | None = 0.01
    Cq: float = constitutive.CQ_DEFAULT
    Cl: float = constitutive.CL_DEFAULT
    history_interval: float | None = None  # s
    erosion: bool | None = None
    max_steps: int = 10_000_000
    dt_min_fraction: float = 1e-3
    max_energy_error: float | None = 0.15
    dt: float | None = None  # s
    gravity: tuple[float, float] = (0.0, 0.0)  # m/s²
    friction: dict | None = None
    sph: SPHOptions = dataclasses.field(default_factory=SPHOptions)
    h_factor: float = H_FACTOR
    lattice: dict | None = None
    sph_energy: str = "pairwise"
    convert_anywhere: bool = False
    ghost_momentum: bool = True
    slide_positions: bool = False

    def __post_init__(self) -> None:
        self._check_types()
        if self.method not in METHODS:
            raise ValueError(f"Settings: field 'method' must be one of {METHODS}, "
                             f"got {self.method!r}")
        if not (self.end_time > 0 and math.isfinite(self.end_time)):
            raise ValueError(f"Settings: field 'end_time' must be > 0 s, got {self.end_time!r}")
        if not (0 < self.cfl <= 1):
            raise ValueError(f"Settings: field 'cfl' must be in (0, 1], got {self.cfl!r}")
        if self.rest_fraction is not None and not (0 < self.rest_fraction < 1):
            raise ValueError("Settings: field 'rest_fraction' must be in (0, 1) or None, "
                             f"got {self.rest_fraction!r}")
        for name in ("Cq", "Cl"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"Settings: field {name!r} must be finite and >= 0, "
                                 f"got {getattr(self, name)!r}")
        if self.history_interval is not None and not (
                self.history_interval > 0 and math.isfinite(self.history_interval)):
            raise ValueError("Settings: field 'history_interval' must be > 0 s, got "
                             f"{self.history_interval!r}")
        if not (0 < self.dt_min_fraction < 1):
            raise ValueError("Settings: field 'dt_min_fraction' must be in (0, 1), "
                             f"got {self.dt_min_fraction!r}")
        if self.max_energy_error is not None and not (
                self.max_energy_error > 0 and math.isfinite(self.max_energy_error)):
            raise ValueError("Settings: field 'max_energy_error' must be > 0 and finite, or "
                             f"None, got {self.max_energy_error!r}")
        if self.dt is not None and not (self.dt > 0 and math.isfinite(self.dt)):
            raise ValueError(f"Settings: field 'dt' must be > 0 s and finite, or None, got "
                             f"{self.dt!r}")
        g = self.gravity
        if (isinstance(g, (str, bytes)) or not hasattr(g, "__len__") or len(g) != 2
                or not all(isinstance(c, numbers.Real) and not isinstance(c, bool)
                           and math.isfinite(c) for c in g)):
            raise ValueError(f"Settings: field 'gravity' must be two finite numbers (m/s^2), "
                             f"got {g!r}")
        object.__setattr__(self, "gravity", (float(g[0]), float(g[1])))
        for pair, mu in (self.friction or {}).items():
            if not (isinstance(pair, tuple) and len(pair) == 2
                    and all(isinstance(n, str) for n in pair) and pair[0] != pair[1]):
                raise ValueError("Settings: field 'friction' takes (body name, other body "
                                 f"name) keys, got {pair!r}")
            if isinstance(mu, bool) or not isinstance(mu, numbers.Real) or not (
                    mu >= 0 and math.isfinite(mu)):
                raise ValueError(f"Settings: field 'friction': the coefficient of {pair} must "
                                 f"be a finite number >= 0, got {mu!r}")
        if self.max_steps < 1:
            raise ValueError(f"Settings: field 'max_steps' must be >= 1, got {self.max_steps!r}")
        if not (self.h_factor > 0 and math.isfinite(self.h_factor)):
            raise ValueError(f"Settings: field 'h_factor' (h0 / cell size) must be > 0, "
                             f"got {self.h_factor!r}")
        if self.sph_energy not in ("pairwise", "constitutive"):
            raise ValueError("Settings: field 'sph_energy' must be 'pairwise' or "
                             f"'constitutive', got {self.sph_energy!r}")
        if self.lattice is not None and self.method != "sph":
            raise ValueError("Settings: field 'lattice' is only for method 'sph'")

    def _check_types(self) -> None:
        """Numbers are real numbers (not strings or bools), counts integers, switches bools:
        a TypeError naming the field, before any comparison can fail without one."""
        reals = ("end_time", "cfl", "Cq", "Cl", "dt_min_fraction", "h_factor")
        optional = ("rest_fraction", "history_interval", "max_energy_error", "dt")
        for name in reals + optional:
            value = getattr(self, name)
            if value is None and name in optional:
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise TypeError(f"Settings: field {name!r} must be a number, got {value!r} "
                                f"({type(value).__name__})")
        steps = self.max_steps
        if isinstance(steps, bool) or not (
                isinstance(steps, numbers.Integral)
                or (isinstance(steps, float) and math.isfinite(steps) and steps.is_integer())):
            raise TypeError(f"Settings: field 'max_steps' must be an integer, got {steps!r} "
                            f"({type(steps).__name__})")
        for name in ("convert_anywhere", "ghost_momentum", "slide_positions", "erosion"):
            value = getattr(self, name)
            if not (isinstance(value, bool) or (value is None and name == "erosion")):
                raise TypeError(f"Settings: field {name!r} must be True or False, got "
                                f"{value!r} ({type(value).__name__})")
        for name in ("method", "sph_energy"):
            if not isinstance(getattr(self, name), str):
                raise TypeError(f"Settings: field {name!r} must be a string, got "
                                f"{getattr(self, name)!r}")
        if not isinstance(self.sph, SPHOptions):
            raise TypeError(f"Settings: field 'sph' must be an SPHOptions, got {self.sph!r}")

    @property
    def erode(self) -> bool:
        return self.method == "fe" if self.erosion is None else self.erosion
