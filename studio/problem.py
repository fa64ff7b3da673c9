"""Problem files: declarative TOML describing a stage, its I/O chain, a reference and a study.

A problem file has the sections ``[plant]``, ``[hysteresis]``, ``[reference]``, ``[control]``,
``[actuator]``, ``[sensor]``, ``[variation]`` and optionally ``[creep]``, ``[mode]``, ``[truth]``,
``[design_variation]``, ``[simulation]``, ``[identification]``, ``[flow]`` and ``[device]`` (see
README.md for every key).  :func:`load_problem` validates everything and raises
:class:`studio.errors.ProblemError` with one line naming the file and the key.

The design model (``[plant]``, ``[hysteresis]``, ``[creep]``, ``[mode]``) is what every design
step sees, under the design-side uncertainty (:meth:`Problem.design_view`); the truth
(``[truth]``, varied by ``[variation]``) produces records, trials and the reported metrics.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from studio.errors import ProblemError, StudioError
from studio.device.spec import DeviceSpec, parse_device
from studio.limits import number
from studio.models.hysteresis import make_hysteresis
from studio.models.plant import PLANT_KEYS, LinearParams, Plant
from studio.models.stage import StageSpec, parse_stage, parse_truth


@dataclass(frozen=True)
class ReferenceSpec:
    """Reference trajectory: ``signal`` name for :func:`studio.signals.make_signal` and its options."""

    signal: str = "rectified_sine"
    duration_s: float = 10.0
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ActuatorSpec:
    """DAC -> amplifier -> actuator chain.

    ``u_actuator = clip(gain * quantise(clip(u_cmd / gain, dac_min_V, dac_max_V)), u_min_V, u_max_V)``.
    ``ideal = true`` skips the DAC (no quantisation, no DAC clip) but keeps the voltage limits.
    """

    ideal: bool = False
    dac_bits: int = 16
    dac_min_V: float = -10.0
    dac_max_V: float = 10.0
    amplifier_gain: float = 10.0
    u_min_V: float = -20.0
    u_max_V: float = 100.0

    @property
    def dac_lsb_V(self) -> float:
        return (self.dac_max_V - self.dac_min_V) / 2 ** self.dac_bits


@dataclass(frozen=True)
class SensorSpec:
    """Position sensor: noise, ADC quantisation over ``[range_min_m, range_max_m]``, delay.

    ``delay_samples`` is the computation delay of the loop: the voltage computed from the
    measurement at sample k is applied from sample k + delay_samples on.
    """

    ideal: bool = False
    range_min_m: float = -100e-6
    range_max_m: float = 100e-6
    adc_bits: int = 16
    noise_rms_m: float = 1e-9
    delay_samples: int = 1

    @property
    def adc_lsb_m(self) -> float:
        return (self.range_max_m - self.range_min_m) / 2 ** self.adc_bits


@dataclass(frozen=True)
class VariationSpec:
    """Parameter-variation set for robust tuning.

    ``design``: ``corners`` (all 2^n sign combinations of +-relative), ``grid`` (``grid_points``
    per parameter), ``montecarlo`` (``n_samples`` uniform draws within +-relative, seeded).  The
    nominal case is always scenario 0.
    """

    parameters: tuple = ("mass_kg", "damping_Ns_per_m", "stiffness_N_per_m")
    relative: float = 0.02
    design: str = "corners"
    grid_points: int = 3
    n_samples: int = 16


@dataclass(frozen=True)
class SimulationSpec:
    """Integrator options: ``integrator`` (``exp``: exact linear part, the default; ``rk4``),
    ``substeps`` per control period (0: automatic, refined until the run agrees with its
    converged reference within ``tolerance_m`` RMS, at most ``max_substeps``; see
    :mod:`studio.simulate`) and the sign used by the hysteresis model (``exact``, or ``smooth``
    with ``sign_eps_m_per_s``)."""

    integrator: str = "exp"
    substeps: int = 0
    sign: str = "exact"
    sign_eps_m_per_s: float = 1e-6
    tolerance_m: float = 2e-11
    max_substeps: int = 64


@dataclass(frozen=True)
class IdentificationSpec:
    """Identification study: the record (path relative to the problem file, or generated with
    ``excitation`` for ``duration_s``), and the parameters to fit."""

    record: str = ""
    excitation: str = "multisine"
    duration_s: float = 2.0
    fit: tuple = ("mass_kg", "damping_Ns_per_m", "stiffness_N_per_m", "gain_N_per_V")
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Problem:
    """A validated problem (all values SI)."""

    name: str
    path: str
    sha256: str
    seed: int
    description: str
    linear: LinearParams
    hysteresis_model: str
    hysteresis_params: dict
    reference: ReferenceSpec
    Ts_s: float
    actuator: ActuatorSpec
    sensor: SensorSpec
    variation: VariationSpec
    simulation: SimulationSpec
    identification: IdentificationSpec
    #: settings of the design flow (``studio run``), validated by :class:`studio.flow.FlowOptions`
    flow: dict = field(default_factory=dict)
    #: creep of the design model (``[creep]``; empty: none)
    creep_params: dict = field(default_factory=dict)
    #: structural mode of the design model (``[mode]``; empty: none)
    mode_params: dict = field(default_factory=dict)
    #: the stage the loop runs on (``[truth]``); None: the design model
    truth: StageSpec | None = None
    #: how to address a PI controller (``[device]``, :mod:`studio.device.spec`); None: not given
    device: DeviceSpec | None = None
    #: the design-side uncertainty (``[design_variation]``); None: ``[variation]``'s parameters
    #: that the design model has, with the same widths (:meth:`design_view`)
    design_variation: VariationSpec | None = None

    # -- the design model and the truth ---------------------------------------------------
    def design_stage(self) -> StageSpec:
        """The model the controllers are designed on (``[plant]``, ``[hysteresis]``, ``[creep]``)."""
        return StageSpec(self.linear, self.hysteresis_model, dict(self.hysteresis_params),
                         dict(self.creep_params), dict(self.mode_params))

    def truth_stage(self) -> StageSpec:
        """The stage the loop runs on: ``[truth]``, else the design model."""
        return self.truth if self.truth is not None else self.design_stage()

    @property
    def has_truth(self) -> bool:
        """Whether the loop runs on a stage other than the design model."""
        return self.truth is not None and self.truth != self.design_stage()

    def hysteresis(self):
        """The design model's hysteresis."""
        return make_hysteresis(self.hysteresis_model, self.hysteresis_params)

    def _sign_eps(self, smooth):
        use_smooth = self.simulation.sign == "smooth" if smooth is None else smooth
        return self.simulation.sign_eps_m_per_s if use_smooth else None

    def plant(self, smooth: bool | None = None) -> Plant:
        """The design model as a plant; ``smooth`` overrides the problem's sign choice."""
        return self.design_stage().plant(self._sign_eps(smooth))

    def truth_plant(self, smooth: bool | None = None) -> Plant:
        """The truth as a plant (what simulation, tuning and every metric run on)."""
        return self.truth_stage().plant(self._sign_eps(smooth))

    def plant_params(self) -> dict:
        """The design model's parameter values (what a controller may know)."""
        return self.design_stage().params()

    def truth_params(self) -> dict:
        return self.truth_stage().params()

    def design_variation_spec(self) -> VariationSpec:
        """The uncertainty the design sees, on the design model's parameters.

        ``[design_variation]`` when the problem gives it; otherwise ``[variation]`` restricted
        to the parameters the design model has (a truth-only parameter, the Bouc-Wen strength of
        a truth whose design model is Dahl, say, is not the design's to vary), with the same
        relative widths and design."""
        if self.design_variation is not None:
            return self.design_variation
        v = self.variation
        have = self.design_stage().params()
        widths = (list(v.relative) if isinstance(v.relative, (list, tuple))
                  else [v.relative] * len(v.parameters))
        keep = [(p, w) for p, w in zip(v.parameters, widths) if PLANT_KEYS.get(p, p) in have]
        rel = (tuple(w for _, w in keep) if isinstance(v.relative, (list, tuple))
               else v.relative)
        return dataclasses.replace(v, parameters=tuple(p for p, _ in keep), relative=rel)

    def design_view(self) -> "Problem":
        """The problem as a design step sees it: the loop's plant is the design model and the
        scenarios are the design-side uncertainty (:meth:`design_variation_spec`) around it.

        Every design step (the tuner's objective and margins, rc's ranking, the ILC law and its
        certificate, the optimal feedforward, IMC's internal model) runs on this view, so that no
        design reads ``[truth]``; the truth produces records, trials and the reported metrics
        only.  The view keeps the problem's name, path and hash (a design's files name the
        problem it was made for)."""
        return dataclasses.replace(self, truth=None, variation=self.design_variation_spec(),
                                   design_variation=None)

    def with_design(self, values: dict) -> "Problem":
        """This problem with the design model's parameter values replaced (an identified
        model, say); the truth stays the stage it was."""
        stage = self.design_stage().with_params(values)
        return dataclasses.replace(self, linear=stage.linear,
                                   hysteresis_params=stage.hysteresis_params,
                                   creep_params=stage.creep_params,
                                   mode_params=stage.mode_params, truth=self.truth_stage())

    def time_s(self) -> np.ndarray:
        n = int(round(self.reference.duration_s / self.Ts_s))
        return np.arange(n + 1) * self.Ts_s

    def reference_m(self, t_s: np.ndarray | None = None) -> np.ndarray:
        from studio.signals import make_signal

        t = self.time_s() if t_s is None else t_s
        return make_signal(self.reference.signal, t, **self.reference.options)

    def reference_period_s(self) -> float | None:
        """Period of the reference in s (None for an aperiodic one), see
        :func:`studio.signals.period_s`."""
        from studio.signals import period_s

        return period_s(self.reference.signal, **self.reference.options)

    def scenarios(self) -> list[dict]:
        """Overrides of the truth's parameters per scenario; scenario 0 is nominal (an empty
        dict).  ``[variation] relative`` is one width for all parameters or one per parameter."""
        v = self.variation
        names = [PLANT_KEYS.get(k, k) for k in v.parameters]
        nominal = self.truth_params()
        out = [{}]
        widths = (list(v.relative) if isinstance(v.relative, (list, tuple))
                  else [v.relative] * len(names))
        if not names or not any(widths):
            return out
        if v.design == "corners":
            combos = itertools.product([-1.0, 1.0], repeat=len(names))
        elif v.design == "grid":
            levels = np.linspace(-1.0, 1.0, v.grid_points)
            combos = (c for c in itertools.product(levels, repeat=len(names)) if any(c))
        else:
            rng = np.random.default_rng(self.seed)
            combos = rng.uniform(-1.0, 1.0, size=(v.n_samples, len(names)))
        for c in combos:
            out.append({n: nominal[n] * (1.0 + w * float(ci)) for n, w, ci in zip(names, widths, c)})
        return out

    def device_spec(self) -> DeviceSpec:
        """The ``[device]`` section, or its defaults for this problem's period and limits."""
        if self.device is not None:
            return self.device
        return parse_device(None, self.path, period_s=self.Ts_s, u_min_V=self.actuator.u_min_V,
                            u_max_V=self.actuator.u_max_V)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["linear"] = self.linear.as_dict()
        # keys of a model that has none keep the dict of a problem file without them
        for key in ("creep_params", "mode_params", "truth", "device", "design_variation"):
            if not d[key]:
                del d[key]
        if self.truth is not None:
            d["truth"] = self.truth.to_dict()
        return d


# -- loading and validation -----------------------------------------------------------------

def _err(path, key, msg):
    return ProblemError(msg, where=f"{path}: {key}")


def _take(section: dict, cls, path: str, prefix: str, free: set[str] = frozenset()):
    """Build dataclass ``cls`` from ``section``: unknown keys and wrong types are errors."""
    if not isinstance(section, dict):
        raise _err(path, prefix, f"[{prefix}] must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, val in section.items():
        if key not in fields or key in free:
            if "options" in fields:
                continue
            raise _err(path, f"{prefix}.{key}",
                       f"unknown key; allowed keys are {sorted(k for k in fields if k != 'options')}")
        f = fields[key]
        default = f.default if f.default is not dataclasses.MISSING else None
        kwargs[key] = _coerce(val, default, path, f"{prefix}.{key}")
    if "options" in fields:
        kwargs["options"] = {k: v for k, v in section.items() if k not in fields or k in free}
    return cls(**kwargs)


def _coerce(val, default, path, key):
    if isinstance(default, bool):
        if not isinstance(val, bool):
            raise _err(path, key, f"expected true or false, got {val!r}")
        return val
    if isinstance(default, int):
        if isinstance(val, bool) or not isinstance(val, int):
            raise _err(path, key, f"expected an integer, got {val!r}")
        return val
    if isinstance(default, float):
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise _err(path, key, f"expected a number, got {val!r}")
        if not math.isfinite(val):
            raise _err(path, key, f"expected a finite number, got {val!r}")
        return float(val)
    if isinstance(default, str):
        if not isinstance(val, str):
            raise _err(path, key, f"expected a string, got {val!r}")
        return val
    if isinstance(default, tuple):
        if not isinstance(val, list) or not all(isinstance(v, str) for v in val):
            raise _err(path, key, f"expected a list of strings, got {val!r}")
        return tuple(val)
    return val


def _number(section, key, path, prefix, positive=True, allow_zero=False):
    if key not in section:
        raise _err(path, f"{prefix}.{key}", "missing key")
    v = section[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _err(path, f"{prefix}.{key}", f"expected a finite number, got {v!r}")
    if positive and (v < 0 or (v == 0 and not allow_zero)):
        raise _err(path, f"{prefix}.{key}", f"must be {'>= 0' if allow_zero else '> 0'}, got {v!r}")
    return float(v)


def parse_problem(data: dict, path: str = "<problem>", sha256: str = "") -> Problem:
    """Validate a parsed TOML document; see :func:`load_problem`."""
    allowed = {"name", "description", "seed", "plant", "hysteresis", "creep", "mode", "truth",
               "reference", "control", "actuator", "sensor", "variation", "design_variation",
               "simulation", "identification", "flow", "device"}
    for key in data:
        if key not in allowed:
            raise _err(path, key, f"unknown top-level key; allowed: {sorted(allowed)}")
    for key in ("plant", "reference", "control"):
        if key not in data:
            raise _err(path, key, f"missing section [{key}]")
        if not isinstance(data[key], dict):
            raise _err(path, key, f"[{key}] must be a table")
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str) or not name or any(c in name for c in "/\\ "):
        raise _err(path, "name", "expected a non-empty string without spaces or slashes")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _err(path, "seed", f"expected a non-negative integer, got {seed!r}")

    description = data.get("description", "")
    if not isinstance(description, str):
        raise _err(path, "description", f"expected a string, got {description!r}")

    design = parse_stage(data["plant"], data.get("hysteresis"), data.get("creep"), path,
                         mode=data.get("mode"))
    lin, model, hparams = design.linear, design.hysteresis_model, design.hysteresis_params
    truth = parse_truth(data["truth"], design, path) if "truth" in data else None
    truth_names = (truth or design).plant().param_names

    ref = data["reference"]
    if not isinstance(ref.get("signal", "rectified_sine"), str):
        raise _err(path, "reference.signal", "expected a signal name")
    reference = ReferenceSpec(signal=ref.get("signal", "rectified_sine"),
                              duration_s=_number(ref, "duration_s", path, "reference"),
                              options={k: v for k, v in ref.items() if k not in ("signal", "duration_s")})
    for key, val in reference.options.items():  # exact types first, naming the key
        for i, v in enumerate(val if isinstance(val, list) else [val]):
            where = f"{path}: reference.{key}" + (f"[{i}]" if isinstance(val, list) else "")
            number(v, where, integer=key == "seed", error=ProblemError)
    try:
        from studio.signals import make_signal

        make_signal(reference.signal, np.linspace(0.0, reference.duration_s, 5), **reference.options)
    except StudioError as exc:  # the signal library reports what is wrong
        raise _err(path, "reference", exc.message) from None

    control = data["control"]
    for key in control:
        if key != "period_s":
            raise _err(path, f"control.{key}", "unknown key; allowed: ['period_s']")
    Ts = _number(control, "period_s", path, "control")
    if Ts > reference.duration_s / 10:
        raise _err(path, "control.period_s", "control period must be at most a tenth of the duration")

    actuator = _take(data.get("actuator", {}), ActuatorSpec, path, "actuator")
    if actuator.u_min_V >= actuator.u_max_V:
        raise _err(path, "actuator.u_min_V", "voltage limits reversed: need u_min_V < u_max_V")
    if actuator.dac_min_V >= actuator.dac_max_V:
        raise _err(path, "actuator.dac_min_V", "DAC range reversed: need dac_min_V < dac_max_V")
    if actuator.amplifier_gain <= 0:
        raise _err(path, "actuator.amplifier_gain", "must be > 0")
    if not 1 <= actuator.dac_bits <= 32:
        raise _err(path, "actuator.dac_bits", "must be between 1 and 32")

    sensor = _take(data.get("sensor", {}), SensorSpec, path, "sensor")
    if sensor.range_min_m >= sensor.range_max_m:
        raise _err(path, "sensor.range_min_m", "sensor range reversed: need range_min_m < range_max_m")
    if not 1 <= sensor.adc_bits <= 32:
        raise _err(path, "sensor.adc_bits", "must be between 1 and 32")
    if sensor.noise_rms_m < 0:
        raise _err(path, "sensor.noise_rms_m", "must be >= 0")
    if sensor.delay_samples < 0:
        raise _err(path, "sensor.delay_samples", "must be >= 0")

    variation = _variation(data.get("variation", {}), path, truth_names)
    design_variation = (_variation(data["design_variation"], path, design.plant().param_names,
                                   "design_variation")
                        if "design_variation" in data else None)

    simulation = _take(data.get("simulation", {}), SimulationSpec, path, "simulation")
    if simulation.integrator not in ("exp", "rk4"):
        raise _err(path, "simulation.integrator", "choose 'exp' or 'rk4'")
    if simulation.sign not in ("exact", "smooth"):
        raise _err(path, "simulation.sign", "choose 'exact' or 'smooth'")
    if simulation.substeps < 0 or simulation.sign_eps_m_per_s <= 0:
        raise _err(path, "simulation.substeps", "need substeps >= 0 and sign_eps_m_per_s > 0")
    if not simulation.tolerance_m > 0:
        raise _err(path, "simulation.tolerance_m", "must be > 0 m (RMS deviation allowed from "
                   "the converged reference)")
    if not 1 <= simulation.max_substeps <= 1024:
        raise _err(path, "simulation.max_substeps", "must be between 1 and 1024")

    ident = _take(data.get("identification", {}), IdentificationSpec, path, "identification")
    design_names = design.plant().param_names[4:]
    for p in ident.fit:
        if p not in PLANT_KEYS and p not in design_names:
            raise _err(path, "identification.fit",
                       f"unknown parameter {p!r}; choose from {list(PLANT_KEYS) + design_names}")

    problem = Problem(name=name, path=path, sha256=sha256, seed=seed,
                      description=description, linear=lin, hysteresis_model=model,
                      hysteresis_params=hparams, reference=reference, Ts_s=Ts,
                      actuator=actuator, sensor=sensor, variation=variation, simulation=simulation,
                      identification=ident, flow=_flow_section(data, path),
                      creep_params=design.creep_params, mode_params=design.mode_params,
                      truth=truth,
                      device=None if "device" not in data else parse_device(
                          data["device"], path, period_s=Ts, u_min_V=actuator.u_min_V,
                          u_max_V=actuator.u_max_V),
                      design_variation=design_variation)
    from studio.problem_checks import check_problem

    check_problem(problem)
    return problem


def _variation(section, path, names: list[str], prefix: str = "variation") -> VariationSpec:
    """``[variation]``: parameters of the truth (problem-file keys of ``[plant]`` or parameter
    names), one relative width for all or one per parameter; ``[design_variation]``, with
    ``prefix="design_variation"``, the same of the design model."""
    if not isinstance(section, dict):
        raise _err(path, prefix, f"[{prefix}] must be a table")
    rel = section.get("relative", VariationSpec.relative)
    rest = {k: v for k, v in section.items() if k != "relative"}
    variation = _take(rest, VariationSpec, path, prefix)
    allowed = list(PLANT_KEYS) + names[4:]
    for p in variation.parameters:
        if p not in PLANT_KEYS and p not in names:
            raise _err(path, f"{prefix}.parameters",
                       f"unknown parameter {p!r}; choose from {allowed}")
    if isinstance(rel, list):
        if len(rel) != len(variation.parameters) or any(
                isinstance(w, bool) or not isinstance(w, (int, float)) for w in rel):
            raise _err(path, f"{prefix}.relative", "expected a number, or one number per "
                       f"parameter ({len(variation.parameters)})")
        widths = [float(w) for w in rel]
        rel = tuple(widths)
    elif isinstance(rel, bool) or not isinstance(rel, (int, float)):
        raise _err(path, f"{prefix}.relative", f"expected a number, got {rel!r}")
    else:
        rel = float(rel)
        widths = [rel]
    if not all(math.isfinite(w) and 0 <= w < 1 for w in widths):
        raise _err(path, f"{prefix}.relative", "must be in [0, 1)")
    if variation.design not in ("corners", "grid", "montecarlo"):
        raise _err(path, f"{prefix}.design", "choose corners, grid or montecarlo")
    if variation.grid_points < 2 or variation.n_samples < 1:
        raise _err(path, f"{prefix}.grid_points", "need grid_points >= 2 and n_samples >= 1")
    return dataclasses.replace(variation, relative=rel)


def _flow_section(data, path) -> dict:
    flow = data.get("flow", {})
    if not isinstance(flow, dict):
        raise _err(path, "flow", "[flow] must be a table")
    return dict(flow)


def load_problem(path: str | Path) -> Problem:
    """Load and validate a problem file.

    Raises
    ------
    ProblemError
        One line naming the file and key: unknown/missing keys, wrong types, non-physical values.
    """
    path = Path(path)
    if not path.is_file():
        raise ProblemError("no such problem file; pass an existing .toml (e.g. problems/thesis.toml)",
                           where=str(path))
    raw = path.read_bytes()
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ProblemError(f"not valid TOML ({exc})", where=str(path)) from None
    return parse_problem(data, str(path), hashlib.sha256(raw).hexdigest())
