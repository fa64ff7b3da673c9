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
model's (:func:`with_table_feedforward`).
"""

from __future__ import annotations

import casadi as ca

from studio.controllers.base import ControlContext, Controller, saturate
from studio.errors import DesignError

#: controllers whose set-point path (a ``feedforward=`` slot) a table can take, and how to build
#: each with one: registry name -> (registry name of the host, its structural options)
TABLE_HOSTS: dict[str, tuple[str, dict]] = {
    "ff": ("table", {}),
    "ff-pid": ("ff-pid", {}),
    "pid": ("ff-pid", {}),
    "imc": ("imc", {}),
    "imc2dof": ("imc", {}),
    "fuzzy": ("fuzzy", {}),
}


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


def _host(controller: Controller) -> Controller:
    """Mark ``controller`` as taking the table's two reference rows."""
    controller.n_reference = 2
    controller._fun = None
    return controller


def with_table_feedforward(name: str, context: ControlContext, params: dict | None = None,
                           **options) -> Controller:
    """The controller ``name`` with a voltage table as its set-point path.

    Parameters
    ----------
    name : str
        One of :data:`TABLE_HOSTS` (``"ff"`` gives the table alone).
    context : ControlContext
    params : dict, optional
        The feedback part's parameters; the inverse model's ``ff_*`` parameters of a tuned
        controller are dropped (the table replaces that model).
    **options
        The host's structural options (``filter_order=`` for ``imc``/``imc2dof``, ...).

    Returns
    -------
    Controller
        With ``n_reference = 2``; its name is ``"<name>+table"`` spelled ``<name>-table``.

    Raises
    ------
    DesignError
        A controller without a set-point path (``mimc``, ``imc2dof-filter``, ...).
    """
    from studio.controllers.registry import make_controller

    if name not in TABLE_HOSTS:
        raise DesignError(f"controller '{name}' has no set-point path a voltage table can take; "
                          f"use one of {', '.join(TABLE_HOSTS)}")
    host, extra = TABLE_HOSTS[name]
    table = TableFeedForward(context)
    if host == "table":
        return table
    own = {k: v for k, v in (params or {}).items() if not k.startswith("ff_")}
    opts = dict(extra, **options)
    opts.pop("feedforward", None)
    if host == "ff-pid":
        opts.pop("with_feedforward", None)
    ctrl = make_controller(host, context, own or None, feedforward=table, **opts)
    ctrl.name = f"{name}-table"
    ctrl.options = {k: v for k, v in opts.items()}
    return _host(ctrl)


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
