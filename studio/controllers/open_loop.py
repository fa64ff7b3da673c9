"""Open-loop "controllers": a given voltage sequence, or the static inverse of the reference."""

from __future__ import annotations

import casadi as ca

from studio.controllers.base import Controller, saturate
from studio.controllers.domains import POSITIVE


class OpenLoopVoltage(Controller):
    """Applies the voltage it is given: the ``r`` channel carries the voltage in V (not a position).

    Used for ``studio simulate --voltage FILE`` and for identification records; no saturation
    (the voltage is the one *at the actuator*).
    """

    name = "open-loop"

    def default_params(self):
        return {}

    @property
    def n_state(self):
        return 0

    def _build(self, state, r, y, p):
        return r, state


class StaticInverse(Controller):
    """Open loop through the static gain: ``u = K r / T``, saturated to the voltage limits (V)."""

    name = "static-inverse"

    def default_params(self):
        lp = self.context.plant_params
        return {"K_N_per_m": lp["K_N_per_m"], "T_N_per_V": lp["T_N_per_V"]}

    def param_domains(self):
        """Both positive, as in a problem file's plant (``T`` divides)."""
        return {"K_N_per_m": POSITIVE, "T_N_per_V": POSITIVE}

    @property
    def n_state(self):
        return 0

    def _build(self, state, r, y, p):
        u = self.p(p, "K_N_per_m") * r / self.p(p, "T_N_per_V")
        return saturate(u, self.context.u_min_V, self.context.u_max_V), state
