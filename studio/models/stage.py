"""A complete stage model: the linear part, the hysteresis, creep and a structural mode.

A problem holds two of them: the *design model* (``[plant]``, ``[hysteresis]``, ``[creep]``,
``[mode]``), which the controllers are designed on, and the *truth* (``[truth]``), the stage the loop runs
on.  Without ``[truth]`` the truth is the design model.  :func:`parse_stage` reads either from a
problem file and raises a one-line :class:`~studio.errors.ProblemError` naming the key.

Problem-file sections of a stage (keys with units; the truth's are under ``[truth]``)::

    [plant]       mass_kg, damping_Ns_per_m, stiffness_N_per_m, gain_N_per_V
    [hysteresis]  model = "none" | "dahl1" | "dahl2" | "dahln" | "bouc-wen" | "bouc-wen-x" | ...
                  and the model's parameters (its class names them)
    [creep]       model = "modes": gains = [...] (fractions of the static displacement),
                                   time_constants_s = [...]
                  model = "logarithmic": gamma_per_decade, t0_s, decades (eq. 1 of the thesis)
    [mode]        frequency_Hz, damping_ratio: a structural mode between the actuator and the
                  measured position (optional; the truth's is ``[truth.mode]``)

In ``[truth]`` every ``[plant]`` key is optional (unset ones are the design model's); a
``[truth.hysteresis]`` table replaces the design's hysteresis model as a whole, and so do
``[truth.creep]`` and ``[truth.mode]``; without them the truth has the design's creep and mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from studio.errors import ProblemError
from studio.models.creep import CREEP_MODELS, Creep
from studio.models.hysteresis import MODELS, hysteresis_class, make_hysteresis
from studio.models.mode import StructuralMode
from studio.models.plant import PLANT_KEYS, LinearParams, Plant

__all__ = ["StageSpec", "parse_stage", "parse_hysteresis", "parse_creep", "parse_mode"]


@dataclass(frozen=True)
class StageSpec:
    """A stage model (SI values).

    Attributes
    ----------
    linear : LinearParams
    hysteresis_model : str
        ``"none"`` or a model name of :data:`studio.models.hysteresis.MODELS`.
    hysteresis_params : dict
    creep_params : dict
        :class:`~studio.models.creep.Creep` parameters (``creep_g1``, ``creep_tau1_s``...);
        empty: no creep.
    mode_params : dict
        ``mode_frequency_Hz``, ``mode_damping_ratio``; empty: no structural mode.
    """

    linear: LinearParams
    hysteresis_model: str = "none"
    hysteresis_params: dict = field(default_factory=dict)
    creep_params: dict = field(default_factory=dict)
    mode_params: dict = field(default_factory=dict)

    def hysteresis(self):
        return make_hysteresis(self.hysteresis_model, self.hysteresis_params)

    def creep(self):
        return Creep.from_params(self.creep_params) if self.creep_params else None

    def mode(self):
        if not self.mode_params:
            return None
        return StructuralMode(self.mode_params["mode_frequency_Hz"],
                              self.mode_params["mode_damping_ratio"])

    def plant(self, sign_eps: float | None = None) -> Plant:
        return Plant(self.linear, self.hysteresis(), sign_eps=sign_eps, creep=self.creep(),
                     mode=self.mode())

    def params(self) -> dict:
        """Every parameter value, named as :attr:`studio.models.plant.Plant.param_names`."""
        d = self.linear.as_dict()
        d.update(self.hysteresis_params)
        d.update(self.creep_params)
        d.update(self.mode_params)
        return d

    def with_params(self, values: dict) -> "StageSpec":
        """A copy with some parameter values replaced (same structure)."""
        lin = {k: values.get(k, v) for k, v in self.linear.as_dict().items()}
        pick = (lambda d: {k: float(values.get(k, v)) for k, v in d.items()})
        return StageSpec(LinearParams(**lin), self.hysteresis_model,
                         pick(self.hysteresis_params), pick(self.creep_params),
                         pick(self.mode_params))

    def to_dict(self) -> dict:
        return {"linear": self.linear.as_dict(), "hysteresis_model": self.hysteresis_model,
                "hysteresis_params": dict(self.hysteresis_params),
                "creep_params": dict(self.creep_params), "mode_params": dict(self.mode_params)}

    def describe(self) -> str:
        """One line: the model families of this stage."""
        parts = [f"hysteresis {self.hysteresis_model}"]
        if self.creep_params:
            c = self.creep()
            parts.append(f"creep {c.n_modes} mode(s), {100 * sum(c.gains):.3g} %")
        if self.mode_params:
            parts.append(f"structural mode {self.mode_params['mode_frequency_Hz']:.4g} Hz")
        return ", ".join(parts)


def _err(path, key, msg):
    return ProblemError(msg, where=f"{path}: {key}")


def _num(section, key, path, prefix, positive=False):
    if key not in section:
        raise _err(path, f"{prefix}.{key}", "missing key")
    v = section[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _err(path, f"{prefix}.{key}", f"expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise _err(path, f"{prefix}.{key}", f"must be > 0, got {v!r}")
    return float(v)


def _table(section, path, prefix):
    if not isinstance(section, dict):
        raise _err(path, prefix, f"[{prefix}] must be a table")
    return section


def parse_hysteresis(section: dict, path: str, prefix: str = "hysteresis") -> tuple[str, dict]:
    """``(model, params)`` of a ``[hysteresis]`` table (the model names its keys and rules)."""
    section = _table(section, path, prefix)
    model = section.get("model", "none")
    if model not in ["none", *MODELS]:
        raise _err(path, f"{prefix}.model",
                   f"unknown model {model!r}; choose one of {['none', *MODELS]}")
    if model == "none":
        names, structure = [], ()
    else:
        cls = hysteresis_class(model)
        structure = cls.structure_keys
        try:
            names = cls.names_for(section)
        except ValueError as exc:
            key = exc.args[0] if exc.args else "model"
            msg = exc.args[1] if len(exc.args) > 1 else f"{model} needs a valid {key}"
            raise _err(path, f"{prefix}.{key}", msg) from None
    for key in section:
        if key == "model" or key in structure:
            continue
        if key not in names:
            raise _err(path, f"{prefix}.{key}",
                       f"unknown key for model {model!r}; expected {names}")
    params = {k: _num(section, k, path, prefix) for k in names}
    if model != "none":
        obj = hysteresis_class(model)(dict(params, **{k: section[k] for k in structure}))
        for key, msg in obj.problems():
            raise _err(path, f"{prefix}.{key}", msg)
    return model, params


def parse_creep(section: dict, path: str, prefix: str = "creep") -> dict:
    """The :class:`~studio.models.creep.Creep` parameters of a ``[creep]`` table."""
    section = _table(section, path, prefix)
    model = section.get("model")
    if model not in CREEP_MODELS:
        raise _err(path, f"{prefix}.model", f"choose one of {list(CREEP_MODELS)}, got {model!r}")
    allowed = {"modes": {"model", "gains", "time_constants_s"},
               "logarithmic": {"model", "gamma_per_decade", "t0_s", "decades"}}[model]
    for key in section:
        if key not in allowed:
            raise _err(path, f"{prefix}.{key}",
                       f"unknown key for creep model {model!r}; allowed: {sorted(allowed)}")
    if model == "modes":
        lists = {}
        for key in ("gains", "time_constants_s"):
            v = section.get(key)
            if not isinstance(v, list) or not v or any(
                    isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                    for x in v):
                raise _err(path, f"{prefix}.{key}", "expected a non-empty list of numbers")
            lists[key] = [float(x) for x in v]
        if len(lists["gains"]) != len(lists["time_constants_s"]):
            raise _err(path, f"{prefix}.gains", "need one gain per time constant")
        creep = Creep(lists["gains"], lists["time_constants_s"])
    else:
        decades = section.get("decades")
        if isinstance(decades, bool) or not isinstance(decades, int) or not 1 <= decades <= 12:
            raise _err(path, f"{prefix}.decades", "expected an integer from 1 to 12")
        creep = Creep.logarithmic(_num(section, "gamma_per_decade", path, prefix),
                                  _num(section, "t0_s", path, prefix, positive=True), decades)
    for key, msg in creep.problems():
        raise _err(path, f"{prefix}.{key}", msg)
    return creep.params


def parse_mode(section: dict, path: str, prefix: str = "truth.mode") -> dict:
    """The parameters of a structural mode table (``frequency_Hz``, ``damping_ratio``).

    Parameters
    ----------
    section : dict
        The table: ``frequency_Hz`` (Hz, > 0) and ``damping_ratio`` (> 0).
    path : str
        The problem file, named in errors.
    prefix : str
        The table's name in errors (``"mode"`` for the design model's, ``"truth.mode"``).

    Returns
    -------
    dict
        ``{"mode_frequency_Hz": ..., "mode_damping_ratio": ...}``.

    Raises
    ------
    ProblemError
        One line naming ``<prefix>.<key>``: an unknown or missing key, a value that is not a
        finite number > 0.
    """
    section = _table(section, path, prefix)
    for key in section:
        if key not in ("frequency_Hz", "damping_ratio"):
            raise _err(path, f"{prefix}.{key}",
                       "unknown key; allowed: ['damping_ratio', 'frequency_Hz']")
    return {"mode_frequency_Hz": _num(section, "frequency_Hz", path, prefix, positive=True),
            "mode_damping_ratio": _num(section, "damping_ratio", path, prefix, positive=True)}


def parse_stage(plant: dict, hysteresis: dict | None, creep: dict | None, path: str,
                mode: dict | None = None) -> StageSpec:
    """The design model of a problem file: ``[plant]``, ``[hysteresis]``, ``[creep]``, ``[mode]``.

    Parameters
    ----------
    plant, hysteresis, creep, mode : dict or None
        The tables (``plant`` required; None: no hysteresis, creep or structural mode).
    path : str
        The problem file, named in errors.

    Returns
    -------
    StageSpec
    """
    plant = _table(plant, path, "plant")
    for key in plant:
        if key not in PLANT_KEYS:
            raise _err(path, f"plant.{key}", f"unknown key; allowed: {list(PLANT_KEYS)}")
    lin = LinearParams(**{PLANT_KEYS[k]: _num(plant, k, path, "plant", positive=True)
                          for k in PLANT_KEYS})
    model, hparams = parse_hysteresis(hysteresis if hysteresis is not None else {"model": "none"},
                                      path)
    cparams = parse_creep(creep, path) if creep is not None else {}
    mparams = parse_mode(mode, path, "mode") if mode is not None else {}
    return StageSpec(lin, model, hparams, cparams, mparams)


def parse_truth(section: dict, design: StageSpec, path: str) -> StageSpec:
    """The ``[truth]`` table: the design model with the overrides it names."""
    section = _table(section, path, "truth")
    allowed = set(PLANT_KEYS) | {"hysteresis", "creep", "mode"}
    for key in section:
        if key not in allowed:
            raise _err(path, f"truth.{key}", f"unknown key; allowed: {sorted(allowed)}")
    lin = design.linear.as_dict()
    for key, name in PLANT_KEYS.items():
        if key in section:
            lin[name] = _num(section, key, path, "truth", positive=True)
    model, hparams = design.hysteresis_model, dict(design.hysteresis_params)
    if "hysteresis" in section:
        model, hparams = parse_hysteresis(section["hysteresis"], path, "truth.hysteresis")
    cparams = dict(design.creep_params)
    if "creep" in section:
        cparams = parse_creep(section["creep"], path, "truth.creep")
    mparams = dict(design.mode_params)
    if "mode" in section:
        mparams = parse_mode(section["mode"], path, "truth.mode")
    return StageSpec(LinearParams(**lin), model, hparams, cparams, mparams)
