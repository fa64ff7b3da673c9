"""Settings of ``studio run``: :class:`FlowOptions`, from the problem's ``[flow]`` table."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from studio.controllers.registry import (DESIGNABLE, PERIODIC, RC_BASES, TABLE_HOSTS,
                                         THESIS_CONTROLLERS)
from studio.errors import StudioError
from studio.limits import (MAX_FILTER_ORDER, MAX_ITERATIONS, MAX_PARTICLES, MAX_SAMPLES,
                           MAX_TRIALS)

__all__ = ["CONTROLLERS", "ILC", "OPTIMAL_FF", "FlowOptions"]


#: the controllers of the thesis, in the order of its Table 2
CONTROLLERS = THESIS_CONTROLLERS

#: the name of the learning "controller" in ``[flow] controllers``: not tuned, but learned over
#: trials (:func:`studio.learning.ilc.run_ilc`) on a table host, stage ``learn:ilc``
ILC = "ilc"
#: the optimal feedforward in ``[flow] controllers``: not tuned, but optimised over the known
#: trajectory (:func:`studio.tune.optimal_ff.optimal_feedforward`), stage ``optimize:optimal-ff``
OPTIMAL_FF = "optimal-ff"
#: the names in ``[flow] controllers`` that are voltage tables, not tuned controllers
TABLES = (ILC, OPTIMAL_FF)


@dataclass(frozen=True)
class FlowOptions:
    """Settings of :func:`run_flow` (the heavy ones; see the module docstring for the defaults).

    Attributes
    ----------
    controllers : tuple of str
        Controllers to tune and compare; ``"ilc"`` (:data:`ILC`) adds iterative learning of a
        voltage table over trials (stage ``learn:ilc``), ``"optimal-ff"`` (:data:`OPTIMAL_FF`)
        the nominal optimal feedforward played open loop (stage ``optimize:optimal-ff``):
        neither is tuned nor in the controllers' comparison.
    filter_order : int or None
        IMC-family filter order (>= 2, the plant's relative degree); None: the comparison's
        designs (:data:`studio.tune.compare.DESIGNS`: slow-pole filters of order 3 for imc and
        imc2dof, order 2 for mimc).
    tune_optimizer : {"gradient", "pso"}
        Tuning optimiser.
    tune_objective : {"worst", "mean"}
        Aggregation over the variation scenarios.
    tune_max_iter : int or None
        Tuning iterations (None: the tuner's default).
    tune_horizon_s : float or None
        Simulated time of the tuning objective, s (None: the tuner's default).
    jit : bool
        Compile the tuning objective to machine code (faster for long horizons; for short ones
        the compile time dominates).
    lsq_max_iter : int
        Most residual evaluations of the least-squares fit.
    lsq_start : {"box", "auto", "problem"}
        Start of the least-squares fit: the geometric centre of the PSO box (the same knowledge
        the swarm starts from, so the comparison is fair), or the fitter's own choice.
    pso_particles, pso_max_iter, pso_stall_iterations : int
        Swarm size, iteration limit and stall limit.  The thesis' swarm (10 particles, at most
        2000 iterations, stall 500) is what ``studio identify --method pso`` and
        ``studio bench identify`` run; the flow's default budget is 300 iterations with a stall
        limit of 100, which keeps ``studio run`` within minutes (measured: the thesis' budget
        costs about 600 s here and the stall rule does not fire on this record).
    pso_init : {"random", "sobol"}
        Initial swarm.
    validation_fraction : float
        Share of a measured record kept for validation (its end), in (0, 1).
    codegen_precision : {"float", "double"}
        Arithmetic of the exported C (the C6713 has single- and double-precision hardware).
    codegen_steps : int
        Samples of the recorded loop inputs the instruction count (callgrind) runs over.
    codegen_sil_horizon_s : float or None
        Simulated time of the software-in-the-loop check, s (None: the whole benchmark).
    design_model : {"nominal", "identified"}
        The model the controllers are designed on: the problem's (``[plant]``,
        ``[hysteresis]``, ``[creep]``), or the one least squares identifies from the record of
        the truth (the loop always runs on the truth, ``[truth]`` or the problem's model).
    ilc_trials : int
        Learning trials after the first of ``"ilc"`` (>= 1).
    ilc_base : str
        The controller under the learned table: one of
        :data:`studio.controllers.registry.TABLE_HOSTS`; ``"ff"`` is the table alone (no
        feedback), any other must be among ``controllers`` (its tuned parameters are used).
    rc_base : str or None
        The tracking controller ``"rc"`` plugs into (one of
        :data:`studio.controllers.registry.RC_BASES`, its default parameters for the problem);
        None: the repetitive module's own (feedforward + a PI sized by the stage's resonance,
        for lightly damped stages).
    """

    controllers: tuple = CONTROLLERS
    filter_order: int | None = None
    tune_optimizer: str = "gradient"
    tune_objective: str = "worst"
    tune_max_iter: int | None = None
    tune_horizon_s: float | None = None
    jit: bool = True
    lsq_max_iter: int = 200
    lsq_start: str = "box"
    pso_particles: int = 10
    pso_max_iter: int = 300
    pso_stall_iterations: int = 100
    pso_init: str = "random"
    validation_fraction: float = 0.3
    codegen_precision: str = "float"
    codegen_steps: int = 10_000
    codegen_sil_horizon_s: float | None = None
    design_model: str = "nominal"
    ilc_trials: int = 10
    ilc_base: str = "ff"
    rc_base: str | None = None

    @property
    def tuned_controllers(self) -> tuple:
        """The controllers that are tuned, simulated and compared: ``controllers`` without
        the voltage tables :data:`ILC` and :data:`OPTIMAL_FF`."""
        return tuple(c for c in self.controllers if c not in TABLES)

    @property
    def learns(self) -> bool:
        """Whether ``controllers`` names :data:`ILC`."""
        return ILC in self.controllers

    @property
    def optimizes(self) -> bool:
        """Whether ``controllers`` names :data:`OPTIMAL_FF`."""
        return OPTIMAL_FF in self.controllers

    @classmethod
    def from_problem(cls, problem, **overrides) -> "FlowOptions":
        """Defaults, then the problem's flow settings, then ``overrides`` (None values skipped).

        Raises
        ------
        StudioError
            A setting of the wrong type (one line naming the problem file and key).
        """
        values = {}
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key, val in problem.flow.items():
            if key not in fields:
                raise StudioError(f"unknown key; allowed: {sorted(fields)}",
                                  where=f"{problem.path}: flow.{key}")
            values[key] = coerce_option(key, val, fields[key].default,
                                         f"{problem.path}: flow.{key}")
        values.update({k: v for k, v in overrides.items() if v is not None})
        opts = cls(**values)
        opts.check()
        periodic = [c for c in opts.controllers if c in PERIODIC]
        if periodic and problem.reference_period_s() is None:
            raise StudioError(f"{periodic} repeat the reference's period; the problem's "
                              f"reference '{problem.reference.signal}' is not periodic: remove "
                              "them or use a sine, triangle or rectified_sine reference",
                              where=f"{problem.path}: flow.controllers")
        return opts

    def check(self) -> None:
        """Refuse settings no stage can use (one-line :class:`StudioError`)."""
        unknown = [c for c in self.controllers if c not in DESIGNABLE and c not in TABLES]
        if unknown or not self.controllers:
            raise StudioError(f"controllers: unknown {unknown or 'none given'}; choose from "
                              f"{list(DESIGNABLE)}, '{ILC}' or '{OPTIMAL_FF}'")
        self._check_rc()
        tables = [c for c in TABLES if c in self.controllers]
        if tables and not self.tuned_controllers:
            raise StudioError(f"controllers: {tables} need at least one tuned controller beside "
                              "them (the comparison and the C export are of tuned "
                              "controllers); add 'ff', say")
        if self.ilc_base not in TABLE_HOSTS:
            raise StudioError(f"ilc_base: '{self.ilc_base}' has no set-point path for a table; "
                              f"choose from {list(TABLE_HOSTS)}")
        if self.learns and self.ilc_base != "ff" and self.ilc_base not in self.controllers:
            raise StudioError(f"ilc_base '{self.ilc_base}' is a feedback controller: add it to "
                              "controllers (its tuned parameters run under the table), or use "
                              "'ff'")
        if not 1 <= self.ilc_trials <= MAX_TRIALS:
            raise StudioError(f"ilc_trials must be in [1, {MAX_TRIALS}] (the studio's limit "
                              f"MAX_TRIALS), got {self.ilc_trials}")
        if self.filter_order is not None and self.filter_order < 2:
            raise StudioError(f"filter_order {self.filter_order} is below the plant's relative "
                              "degree (2): the IMC would be improper; use 2 or more")
        if self.codegen_precision not in ("float", "double"):
            raise StudioError("codegen_precision: choose 'float' or 'double'")
        if not 0.0 < self.validation_fraction < 1.0:
            raise StudioError("validation_fraction must be in (0, 1)")
        if self.design_model not in ("nominal", "identified"):
            raise StudioError("design_model: choose 'nominal' (the problem's [plant] and "
                              "[hysteresis]) or 'identified' (least squares on the record)")
        if self.lsq_start not in ("box", "auto", "problem"):
            raise StudioError("lsq_start: choose 'box', 'auto' or 'problem'")
        if self.filter_order is not None and self.filter_order > MAX_FILTER_ORDER:
            raise StudioError(f"filter_order must be <= {MAX_FILTER_ORDER} (the studio's limit "
                              f"MAX_FILTER_ORDER), got {self.filter_order}")
        bounds = {"pso_particles": MAX_PARTICLES, "pso_max_iter": MAX_ITERATIONS,
                  "pso_stall_iterations": MAX_ITERATIONS, "lsq_max_iter": MAX_ITERATIONS,
                  "codegen_steps": MAX_SAMPLES, "tune_max_iter": MAX_ITERATIONS}
        for name, most in bounds.items():
            value = getattr(self, name)
            if value is None:
                continue
            if value < 1:
                raise StudioError(f"{name} must be >= 1, got {value}")
            if value > most:
                raise StudioError(f"{name} must be <= {most} (the studio's limit), got {value}")
        for name in ("tune_horizon_s", "codegen_sil_horizon_s"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise StudioError(f"{name} must be > 0 s, got {value}")

    def _check_rc(self) -> None:
        """``rc_base`` a base the repetitive controller takes; ``rc`` tuned on the worst case."""
        if self.rc_base is not None and self.rc_base not in RC_BASES:
            raise StudioError(f"rc_base: '{self.rc_base}' cannot carry the repetitive "
                              f"controller; choose from {list(RC_BASES)}")
        periodic = [c for c in self.controllers if c in PERIODIC]
        if periodic and self.tune_objective != "worst":
            raise StudioError(f"tune_objective: {periodic} are tuned for the worst scenario's "
                              "last period; use 'worst', or leave rc out of controllers")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["controllers"] = list(self.controllers)
        return d


def coerce_option(key, val, default, where):
    if isinstance(default, bool):
        ok = isinstance(val, bool)
    elif isinstance(default, tuple):
        ok = isinstance(val, list) and all(isinstance(v, str) for v in val)
        val = tuple(val) if ok else val
    elif isinstance(default, int) or key == "tune_max_iter":
        ok = isinstance(val, int) and not isinstance(val, bool)
    elif isinstance(default, float) or key in ("tune_horizon_s", "codegen_sil_horizon_s"):
        ok = isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val)
        val = float(val) if ok else val
    else:
        ok = isinstance(val, str)
    if not ok:
        raise StudioError(f"flow setting of the wrong type ({val!r}); expected a value like "
                          f"{default!r}", where=where)
    return val
