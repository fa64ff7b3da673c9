"""The outcome of a tuning run, :class:`TuneResult`, shared by the generic tuner
(:mod:`studio.tune.tuner`) and the repetitive controller's grid (:mod:`studio.tune.repetitive`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

__all__ = ["MAX_SATURATION_FRACTION", "TuneResult", "design_record"]

#: the fraction of samples at a voltage limit a tuned design may have (reported constraint)
MAX_SATURATION_FRACTION = 0.02


@dataclass
class TuneResult:
    """Outcome of a tuning run (all errors in m, voltages in V, times in s).

    ``feedforward`` is the set-point path the feedback was tuned with: ``"inverse"`` (the
    controller's inverse-model feedforward) or ``"optimal"`` (the nominal optimal-feedforward
    table, :func:`studio.tune.tuner.tune`); with ``"optimal"``, ``params`` holds every
    parameter of the named controller, its ``ff_*`` ones at their defaults (unused: the table
    replaces that model).
    """

    controller: str
    options: dict
    params: dict
    tuned: list
    objective: str
    optimizer: str
    rms_m: float
    pp_m: float
    worst_rms_m: float
    mean_rms_m: float
    scenario_rms_m: list
    scenario_pp_m: list
    u_min_V: float
    u_max_V: float
    saturation_fraction: float
    margins: dict
    constraints: dict
    evaluations: int
    wall_s: float
    converged: bool
    message: str
    history: list = field(default_factory=list)
    feedforward: str = "inverse"
    #: what a controller's own tuner adds (``rc``: its stability factors, Q filter, memory)
    extra: dict = field(default_factory=dict)
    #: what the design saw (:func:`design_record`): the design model, its uncertainty set and
    #: the design objective's RMS there (m); every other error above is the truth's
    design: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.feedforward == "inverse":   # the inverse model's results read as before
            del d["feedforward"]
        if not self.extra:
            del d["extra"]
        if not self.design:
            del d["design"]
        return d

    def summary(self) -> dict:
        """The ``--json`` object of ``studio tune``."""
        keys = ["controller", "params", "objective", "rms_m", "pp_m", "worst_rms_m", "u_min_V",
                "u_max_V", "margins", "evaluations", "wall_s"]
        d = {k: getattr(self, k) for k in keys}
        d.update({"options": self.options, "optimizer": self.optimizer,
                  "mean_rms_m": self.mean_rms_m, "constraints": self.constraints,
                  "converged": self.converged, "message": self.message})
        if self.feedforward != "inverse":
            d["feedforward"] = self.feedforward
        if self.extra:
            d["extra"] = self.extra
        if self.design:
            d["design"] = self.design
        return d


def design_record(design_problem, rms_m=None) -> dict:
    """What a design step saw: the design model, the uncertainty set it was designed over and,
    when given, the design objective's full-horizon RMS per design scenario (m).

    Parameters
    ----------
    design_problem : studio.problem.Problem
        The design view (:meth:`studio.problem.Problem.design_view`).
    rms_m : sequence of float, optional
        RMS of the designed loop on the design model, per design scenario (nominal first), m.
    """
    v = design_problem.variation
    d = {"model": design_problem.design_stage().describe(),
         "uncertainty": {"parameters": list(v.parameters),
                         "relative": (list(v.relative) if isinstance(v.relative, (list, tuple))
                                      else v.relative),
                         "design": v.design},
         "n_scenarios": len(design_problem.scenarios())}
    if rms_m is not None:
        rms = [float(x) for x in rms_m]
        d.update({"rms_m": rms[0], "worst_rms_m": max(rms), "scenario_rms_m": rms})
    return d
