"""The controller interface shared by simulation, tuning and C export.

Every controller is a discrete-time system built once as a named :class:`casadi.Function`

    ``step(state, r, y, p) -> (u, state_next)``

with inputs named ``["state", "r", "y", "p"]`` and outputs ``["u", "state_next"]``:

- ``state``: the controller's internal state vector (length :attr:`Controller.n_state`);
- ``r``: the reference position in m.  A controller with ``preview_samples = P > 0`` receives
  ``r = r(t_{k+P})``, the reference P samples ahead (the trajectory is known in advance), and keeps
  the samples it needs in its own state; with ``P = 0`` it receives ``r(t_k)``.  A controller
  with ``n_reference = 2`` (a voltage table, :mod:`studio.controllers.table`) receives
  ``r = [r(t_{k+P}) in m, v_k in V]``, ``v_k`` the table's voltage for the command at sample k;
- ``y``: the measured position in m at sample k (after the sensor chain);
- ``p``: the controller parameters (length ``len(param_names)``), a flat vector so tuning can
  differentiate with respect to it;
- ``u``: the commanded voltage at the actuator in V for the interval ``[t_k, t_k + Ts)``;
  the controller saturates it to ``[u_min_V, u_max_V]`` itself (anti-windup lives inside).

The simulation (:mod:`studio.simulate`) and the C generator (:mod:`studio.codegen`) use only
:meth:`Controller.function`, :meth:`Controller.init` and :meth:`Controller.param_vector`, so what is
simulated and tuned is exactly what is exported.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from studio.controllers.domains import Domain, short_repr


@dataclass(frozen=True)
class ControlContext:
    """What every controller may know about its loop.

    Attributes
    ----------
    Ts_s : float
        Control period in s.
    u_min_V, u_max_V : float
        Voltage limits at the actuator in V (amplifier output clip).
    plant_params : dict
        The nominal model parameters (SI units; keys as in :mod:`studio.models.plant`), used by
        model-based controllers (feedforward, IMC).
    hysteresis : object or None
        The nominal hysteresis model (:class:`studio.models.hysteresis.Hysteresis`) or None.
    creep : object or None
        The nominal creep (:class:`studio.models.creep.Creep`) or None.
    delay_samples : int
        Computation delay of the loop in samples (known to the designer).
    """

    Ts_s: float
    u_min_V: float
    u_max_V: float
    plant_params: dict = field(default_factory=dict)
    hysteresis: object = None
    delay_samples: int = 0
    creep: object = None


class Controller(abc.ABC):
    """Abstract discrete-time controller.

    Subclasses set :attr:`name`, build their CasADi function in :meth:`_build` and list their
    tunable parameters.  ``__init__`` stores arguments only.
    """

    name: str = "controller"
    #: Reference samples of preview the step function needs (see module docstring).
    preview_samples: int = 0
    #: Rows of the ``r`` input: 1 (the reference), or 2 (the reference and a table voltage in V,
    #: see the module docstring).
    n_reference: int = 1
    #: Structural options a parameters file may record: constructor keyword -> its admissible
    #: values (:mod:`studio.controllers.domains`).  Objects (``feedforward=``) are never recorded.
    option_domains: dict = {}

    def __init__(self, context: ControlContext, params: dict | None = None):
        self.context = context
        self.params = dict(self.default_params())
        if params:
            unknown = set(params) - set(self.params)
            if unknown:
                from studio.errors import DesignError

                raise DesignError(
                    f"unknown parameter(s) {sorted(unknown)} for controller '{self.name}'; "
                    f"known: {list(self.params)}"
                )
            self.params.update({k: float(v) for k, v in params.items()})
        self._fun = None

    # -- what subclasses provide -------------------------------------------------------------
    @abc.abstractmethod
    def default_params(self) -> dict:
        """Default parameter values (name -> float, SI units in the names)."""

    @property
    @abc.abstractmethod
    def n_state(self) -> int:
        """Length of the controller state vector."""

    @abc.abstractmethod
    def _build(self, state: ca.SX, r: ca.SX, y: ca.SX, p: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Return ``(u, state_next)`` as SX expressions of the symbolic inputs."""

    def init(self) -> np.ndarray:
        """Initial controller state (plant at rest at x = 0, reference at its first value)."""
        return np.zeros(self.n_state)

    def tunable(self) -> dict:
        """Tunable parameters with bounds: name -> (lower, upper).  Default: none."""
        return {}

    def param_domains(self) -> dict:
        """Admissible values of every parameter: name -> :class:`.domains.Domain`.

        Default: the sign the tuner assumes from :meth:`tunable` (a positive lower bound:
        positive; 0: non-negative; see :meth:`Domain.from_bounds`), any finite number for a
        parameter that is not tuned, and a feedforward's own domains for its ``ff_`` parameters.
        Subclasses override what they know better.
        """
        bounds = self.tunable()
        out = {k: Domain.from_bounds(bounds.get(k)) for k in self.param_names}
        ff = getattr(self, "feedforward", None)
        if isinstance(ff, Controller):
            out.update({f"ff_{k}": d for k, d in ff.param_domains().items()})
        return out

    def param_rules(self, values: dict) -> list[tuple[str, str]]:
        """Rules across parameters, beyond :meth:`param_domains`: ``(name, what is wrong)``.

        ``values`` holds every parameter, each already in its domain.  Default: none.
        """
        return []

    def param_problems(self, values: dict) -> list[tuple[str, str]]:
        """Everything wrong with the parameter values ``values`` (name -> float; all names of
        :attr:`param_names`): domains first, then the rules (also a feedforward's, on its
        ``ff_`` parameters).  Empty: admissible.

        Returns
        -------
        list of (str, str)
            ``(parameter name, what is wrong)``.
        """
        out = [(k, f"must be {d.describe()}{f' ({d.reason})' if d.reason else ''}, "
                   f"got {short_repr(values[k])}")
               for k, d in self.param_domains().items() if not d.contains(values[k])]
        if out:
            return out
        out = list(self.param_rules(values))
        ff = getattr(self, "feedforward", None)
        if isinstance(ff, Controller):
            own = {k: values[f"ff_{k}"] for k in ff.param_names}
            out += [(f"ff_{k}", msg) for k, msg in ff.param_rules(own)]
        return out

    # -- shared machinery --------------------------------------------------------------------
    @property
    def param_names(self) -> list[str]:
        return list(self.params)

    def param_vector(self, params: dict | None = None) -> np.ndarray:
        """Parameters as the flat vector ``p`` (optionally overriding some values)."""
        merged = dict(self.params)
        if params:
            merged.update(params)
        return np.array([float(merged[k]) for k in self.param_names])

    def function(self) -> ca.Function:
        """The named CasADi step function ``step(state, r, y, p) -> (u, state_next)``."""
        if self._fun is None:
            n = max(self.n_state, 0)
            state = ca.SX.sym("state", n)
            r = ca.SX.sym("r", self.n_reference)
            y = ca.SX.sym("y")
            p = ca.SX.sym("p", len(self.param_names))
            u, state_next = self._build(state, r, y, p)
            self._fun = ca.Function(
                f"{self.name.replace('-', '_')}_step",
                [state, r, y, p],
                [u, state_next],
                ["state", "r", "y", "p"],
                ["u", "state_next"],
            )
        return self._fun

    def p(self, p: ca.SX, name: str) -> ca.SX:
        """The symbolic entry of ``p`` for parameter ``name`` (for use inside :meth:`_build`)."""
        return p[self.param_names.index(name)]

    def step(self, state, r: float, y: float, p=None):
        """Evaluate one step numerically: returns ``(u_V, state_next)``."""
        p = self.param_vector() if p is None else p
        u, s = self.function()(state, r, y, p)
        return float(u), np.array(s).ravel()


def saturate(u, u_min, u_max):
    """Clip ``u`` to ``[u_min, u_max]`` (CasADi or numpy)."""
    return ca.fmin(ca.fmax(u, u_min), u_max)
