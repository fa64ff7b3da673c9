"""A voltage table as the set-point path: learned (ILC) or optimal feedforward.

A periodic scan's reference is known before it starts, so the voltage that makes the stage follow
it can be computed (:mod:`studio.tune.optimal_ff`) or learned over trials
(:mod:`studio.learning.ilc`) and played back from a table.  :class:`TableFeedForward` is that
table as a controller: its ``r`` input has two rows (``n_reference = 2``,
:mod:`studio.controllers.base`), the reference ``r(t_k)`` in m and the table's voltage ``v_k``
in V for the command at sample k.  In the simulation the table is the second row of the
controller's reference input (:func:`studio.simulate.with_table`); in the generated C it is a
``static const float`` array indexed by the sample count.

Alone it plays the table back (saturated); in the feedforward slot of a feedback controller
(``ff-pid``, ``pid``, ``imc``, ``imc2dof``, ``fuzzy``) it replaces the inverse-model feedforward:
the feedback corrects around the table's voltage exactly as it corrects around the inverse
model's (:func:`studio.controllers.registry.with_table_feedforward`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from studio.controllers.base import ControlContext, Controller, saturate
from studio.errors import DesignError

class TableFeedForward(Controller):
    """Plays back a voltage table: ``u_k = sat(v_k)``, ``v_k`` the second row of ``r`` (V).

    As a feedforward (:meth:`inverse`) it returns ``(v_k, state, r(t_k))`` unsaturated, the form
    the hosts of :class:`studio.controllers.feedforward.FeedForward` call; it has no state, no
    parameters and no preview (the table is already aligned with the commands).
    """

    name = "table"
    n_reference = 2

    def __init__(self, context: ControlContext, params: dict | None = None):
        super().__init__(context, params)

    def default_params(self) -> dict:
        return {}

    @property
    def n_state(self) -> int:
        return 0

    def inverse(self, state, r, p):
        """``(u_ff, state_next, r_now)``: the table's voltage (V), the (empty) state, ``r(t_k)``."""
        return r[1], state, r[0]

    def _build(self, state, r, y, p):
        return saturate(r[1], self.context.u_min_V, self.context.u_max_V), state


def with_table(controller: Controller, rc, table_V, n_scenarios: int) -> "np.ndarray":
    """The ``r`` input of ``controller``: the reference row ``rc`` (N,), with the voltage table
    ``table_V`` ((N,) or (n_scenarios, N), V) as a second row when the controller takes one."""
    if controller.n_reference == 1:
        if table_V is not None:
            raise ValueError(f"controller '{controller.name}' takes no voltage table")
        return rc
    if table_V is None:
        raise ValueError(f"controller '{controller.name}' needs its voltage table (table_V)")
    v = np.asarray(table_V, float)
    rc = np.asarray(rc, float)
    if v.shape[-1] != rc.shape[-1] or v.ndim not in (1, 2) or (
            v.ndim == 2 and v.shape[0] != n_scenarios):
        raise ValueError(f"voltage table of shape {v.shape} for {n_scenarios} scenario(s) of "
                         f"{rc.shape[-1]} samples")
    if v.ndim == 1:
        return np.vstack([rc, v])
    return np.stack([np.vstack([rc, vi]) for vi in v])


def table_samples(u_applied_V, delay_samples: int):
    """The table that makes a loop with ``delay_samples`` of computation delay apply
    ``u_applied_V`` (V, held over ``[t_k, t_k + Ts)``): the command at k is applied at k + d, so
    ``v_k = u_applied(t_{k+d})``, the last d samples holding the last value (never applied
    within the horizon)."""
    import numpy as np

    u = np.asarray(u_applied_V, float)
    d = int(delay_samples)
    if d == 0:
        return u.copy()
    tail = np.repeat(u[..., -1:], d, axis=-1)
    return np.concatenate([u[..., d:], tail], axis=-1)
