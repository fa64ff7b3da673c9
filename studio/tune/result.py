"""The outcome of a tuning run, :class:`TuneResult`, shared by the generic tuner
(:mod:`studio.tune.tuner`) and the repetitive controller's grid (:mod:`studio.tune.repetitive`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

__all__ = ["MAX_SATURATION_FRACTION", "TuneResult"]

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

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.feedforward == "inverse":   # the inverse model's results read as before
            del d["feedforward"]
        if not self.extra:
            del d["extra"]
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
        return d
