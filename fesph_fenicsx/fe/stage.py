"""The FE solid's part of the explicit step (ALGORITHM.md §3.1, §6): the stable step, the
predictor, the cells' update with erosion, and the internal force."""

from __future__ import annotations

import numpy as np

from . import kernels


class FEStage:
    """Central difference for the FE nodes: v^{n+½} = v^{n−½} + Δt̄ M⁻¹(f_ext − f_int),
    x^{n+1} = xⁿ + Δt v^{n+½}; then the cells' strain rate and constitutive update at the
    mid-step geometry; then f_int at the new state.

    Attributes:
        f: the nodal forces f_int − f_ext of the last force evaluation, N.
        x_old, v_old: the nodes' xⁿ and v^{n−½} of the step under way.
        trD: tr D of the cells' last update, 1/s (the viscosity of the time step).
    """

    def __init__(self, model):
        self.model = model
        fe = model.fe
        s = model.settings
        self.visc = (float(s.Cq), float(s.Cl))
        self.erode = bool(s.erode)
        self.x_old = fe.x.copy()
        self.v_old = fe.v.copy()
        n = fe.n_cells
        self.trD = np.zeros(n)
        self._buffers = (np.empty((n, 3, 3)), np.empty((n, 3, 3)), self.trD, np.empty(n))
        self.f = np.zeros_like(fe.x)

    def stable_step(self) -> tuple[float, bool]:
        """The cells' CFL limit before the Courant number (s; inf without active cells on
        this rank) and whether the forces are finite."""
        fe = self.model.fe
        st = fe.state
        return kernels.stable_step(fe.mesh, fe.active, st.rho, st.p, fe.par.table, self.trD,
                                   self.visc, self.f)

    def predict(self, dt: float, dt_avg: float) -> None:
        """v^{n+½} (held components and nodes outside the FE system at zero), the walls, and
        x^{n+1}, in place; xⁿ and v^{n−½} are kept in :attr:`x_old`, :attr:`v_old`. The walls'
        work on the owned nodes is booked as ``contact`` and ``friction``, the work against
        gravity as ``gravity``."""
        model, fe = self.model, self.model.fe
        booked = kernels.predict(
            (fe.x, fe.v, self.x_old, self.v_old), self.f, fe.masses, (float(dt), float(dt_avg)),
            fe.fixed_flat, model.walls, model.gravity, fe.n_owned_nodes)
        for term, value in zip(("contact", "friction", "gravity"), booked):
            model.ledger.fe[term] += value

    def update(self, dt: float) -> None:
        """Collective. The cells' step (:func:`~fesph_fenicsx.fe.kernels.cell_update`); eroded
        cells are booked (mass, momentum, kinetic and internal energy) and leave the nodes'
        mass; an inverted cell or a density past the EOS limit is reported."""
        model = self.model
        fe = model.fe
        inverted, eos_bad, gone = fe.update_cells(self.x_old, dt, self.visc, self.erode,
                                                  self._buffers)
        if model.any_rank(gone.size):
            lost = fe.removed(gone)
            ledger = model.ledger
            ledger.fe["eroded_kinetic"] += lost["kinetic"]
            ledger.fe["eroded_internal"] += lost["internal"]
            ledger.eroded_mass += lost["mass"]
            ledger.eroded_momentum += lost["momentum"]
            with model.timers("mass"):
                fe.update_mass()
            model.boundary.changed()
        if inverted >= 0:
            area = fe.area()[inverted] / fe.area0[inverted]
            model.report(f"cell {inverted} inverted (area ratio {area:.3g}) at "
                         f"{fe.centroid()[inverted]} m")
        if eos_bad >= 0:
            c = eos_bad
            volume = float(fe.cell_volume()[c])
            if volume > 0:
                rho = fe.cell_mass[c] / volume
                what = (f"density {rho:.6g} kg/m^3 is past the Mie-Grueneisen limit (eta = "
                        f"{1 - fe.par.rho0[c] / rho:.4g}, 1/s = {1 / fe.par.s[c]:.4g})")
            else:  # (no density to speak of: the cell has no volume left)
                what = f"volume {volume:.3g} m^3, the cell has collapsed"
            model.report(f"cell {c} at {fe.centroid()[c]} m: {what}")

    def forces(self, external: np.ndarray | None) -> None:
        """Collective. f_int − f_ext at the new geometry (``external``: this rank's nodal
        forces from the particles on ghost cells, N)."""
        fe = self.model.fe
        fe.set_geometry()
        self.f = fe.internal_force(external)

