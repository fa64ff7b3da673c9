"""The stages of ``studio run``: record, identification, tuning, simulation, C export.

Each ``stage_*`` function takes the problem, its inputs and a :class:`~studio.flow.runner.StageContext`
and returns a JSON tree (its files go to ``ctx.files_dir``); the runner caches it by the hash of
its declared inputs.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from studio.controllers.registry import FILTER_ORDER
from studio.flow.options import FlowOptions
from studio.flow.runner import StageContext
from studio.outputs import json_safe, read_parquet, write_parquet


#: the controller the thesis ran on its DSP, and the trajectory it tracked there (SPEC section 7)
#: format tag and column description of the identification records a report holds
RECORD_FORMAT = "piezo-studio/record/1"
RECORD_COLUMNS = ("t_s: time (s); u_V (or u_N): input at the actuator (V or N); x_m: measured "
                  "position (m)")
DSP_CONTROLLER = "ff"


DSP_AMPLITUDE_M = 1e-4


DSP_ANGULAR_RAD_PER_S = math.pi / 4.0


def problem_inputs(problem, *sections) -> dict:
    """The parts of ``problem`` a stage depends on (not its name, path or description)."""
    d = problem.to_dict()
    # creep, mode, truth and the design-side uncertainty are in the dictionary only when the
    # problem has them
    keep = {"seed", "linear", "hysteresis_model", "hysteresis_params", "Ts_s", "actuator",
            "sensor", "simulation", "creep_params", "mode_params", "truth",
            "design_variation"} | set(sections)
    return {k: d[k] for k in sorted(keep) if k in d}


def record_path(problem) -> Path | None:
    rec = problem.identification.record
    if not rec:
        return None
    p = Path(rec)
    return p if p.is_absolute() else Path(problem.path).resolve().parent / p


def derived_quantities(problem) -> dict:
    """Quantities that follow from the problem (thesis Chapter 2 and SPEC sections 2 and 7).

    Returns
    -------
    dict
        ``wn_rad_per_s``, ``damping_ratio``, ``poles_rad_per_s`` (real parts, slow first),
        ``static_gain_m_per_V``, ``voltage_for_amplitude_V`` (static voltage for the reference's
        peak), ``dac_lsb_V`` (at the DAC) and ``dac_lsb_actuator_V`` (times the amplifier gain),
        ``adc_lsb_m``, ``reference_peak_m``, ``reference_amplitude_m``, ``n_samples`` and, for
        the hysteresis model's own derived quantities (Dahl: ``dahl_gdc_N``, ``dahl_spatial_period_m``).
    """
    lin = problem.linear
    poles = lin.poles_rad_per_s
    r = problem.reference_m()
    d = {
        "wn_rad_per_s": lin.wn_rad_per_s,
        "damping_ratio": lin.damping_ratio,
        "poles_rad_per_s": [float(np.real(p)) for p in poles],
        "poles_imag_rad_per_s": [float(np.imag(p)) for p in poles],
        "static_gain_m_per_V": lin.static_gain_m_per_V,
        "reference_peak_m": float(np.max(r)),
        "reference_amplitude_m": float(np.max(r) - np.min(r)),
        "voltage_for_amplitude_V": float(np.max(np.abs(r))) / lin.static_gain_m_per_V,
        "dac_lsb_V": problem.actuator.dac_lsb_V,
        "dac_lsb_actuator_V": problem.actuator.dac_lsb_V * problem.actuator.amplifier_gain,
        "adc_lsb_m": problem.sensor.adc_lsb_m,
        "n_samples": int(len(problem.time_s())),
        "n_scenarios": len(problem.scenarios()),
    }
    hyst = problem.hysteresis()
    if hyst is not None:
        d.update(hyst.derived())
    return d


def stage_record(problem, options: FlowOptions, ctx: StageContext) -> dict:
    """Stage 1: the identification records, written as ``train.parquet`` and
    ``validation.parquet`` (columns ``t_s``, the input ``u_V`` or ``u_N``, ``x_m``)."""
    from studio.identify.data import load_record, record_slice
    from studio.identify.synthetic import synthetic_record
    from studio.report.manifest import columns_hash

    path = record_path(problem)
    seeds = {}
    if path is not None:
        full = load_record(path)
        t_split = full.t_s[0] + (1.0 - options.validation_fraction) * full.duration_s
        train = record_slice(full, None, t_split)
        val = record_slice(full, t_split + 0.5 * full.Ts_s, None)
        source = {"kind": "measured", "file": str(path), "validation_fraction":
                  options.validation_fraction, "excitation": None}
    else:
        syn = synthetic_record(problem, seed=problem.seed)
        train, spec = syn.record, syn.spec
        ctx.report(1, 2, "record: validation")
        val = synthetic_record(problem, seed=problem.seed + 1).record
        seeds = {"train": problem.seed, "validation": problem.seed + 1}
        source = {"kind": "synthetic", "file": None, "excitation": spec}
    for name, rec in (("train", train), ("validation", val)):
        write_parquet(ctx.files_dir / f"{name}.parquet",
                      {"t_s": rec.t_s, rec.input_name: rec.u, "x_m": rec.x_m},
                      metadata={"format": RECORD_FORMAT, "problem": problem.name, "part": name,
                                "columns": RECORD_COLUMNS})
    summary = {}
    for name, rec in (("train", train), ("validation", val)):
        summary[name] = {"n": rec.n, "Ts_s": rec.Ts_s, "duration_s": rec.duration_s,
                         "u_min": float(np.min(rec.u)), "u_max": float(np.max(rec.u)),
                         "x_min_m": float(np.min(rec.x_m)), "x_max_m": float(np.max(rec.x_m)),
                         "input_name": rec.input_name,
                         "hash": columns_hash({"t_s": rec.t_s, rec.input_name: rec.u,
                                               "x_m": rec.x_m})}
    return {"source": source, "seeds": seeds, **summary}


def record_hold(record_info: dict) -> str:
    """How the flow's record holds its input between samples: a synthetic record holds the
    voltage the I/O chain applied over ``[t_k, t_k + Ts)`` (``"zoh"``, as the DAC does); a
    measured one is taken as smoothly sampled (``"foh"``, :class:`~studio.identify.data.Record`'s
    default)."""
    return "zoh" if record_info["source"]["kind"] == "synthetic" else "foh"


def load_records(staging: Path, hold: str = "foh"):
    """The training and validation records of :func:`stage_record` (identification.Record),
    their input held as ``hold`` says (:func:`record_hold`)."""
    from studio.identify.data import Record

    out = []
    for part in ("train", "validation"):
        cols = read_parquet(staging / "identification" / f"{part}.parquet")
        name = next(k for k in cols if k not in ("t_s", "x_m"))
        out.append(Record(t_s=cols["t_s"], u=cols[name], x_m=cols["x_m"], input_name=name,
                          input_unit=name.rpartition("_")[2], hold=hold))
    return tuple(out)


def search_box(problem, train) -> dict:
    """The swarm's box (:func:`studio.identify.swarm.swarm_bounds`: the thesis' bounds around the
    problem's values), name -> (lower, upper) in SI units."""
    from studio.identify.parameters import make_plant, resolve_fit
    from studio.identify.swarm import swarm_bounds

    plant = make_plant(problem, None, train)
    fit = resolve_fit(list(problem.identification.fit), plant.param_names, "identification.fit")
    start = dict(zip(plant.param_names, plant.param_vector()))
    lo, hi, _ = swarm_bounds(fit, start)
    return {n: (float(a), float(b)) for n, a, b in zip(fit, lo, hi)}


def stage_identify_lsq(problem, options: FlowOptions, record_info: dict, staging: Path,
                       ctx: StageContext) -> dict:
    """Stage 2a: least-squares fit (exact CasADi Jacobians), by default from the centre of the
    swarm's box, so that both methods start from the same knowledge."""
    from studio.identify.lsq import LeastSquares

    train, val = load_records(staging, record_hold(record_info))
    box = search_box(problem, train)
    start = options.lsq_start
    if start == "box":
        # geometric centre for positive ranges (the parameters span decades), else the midpoint
        start = {n: math.sqrt(lo * hi) if lo > 0 else 0.5 * (lo + hi) for n, (lo, hi) in box.items()}
    measured = record_info["source"]["kind"] == "measured"
    frf = record_frf(problem, train, box)
    located = (frf.get("linear_start") or {}).get("params") or frf.get("mode_start")
    if located and isinstance(start, dict):
        # the linear part (and the mode) start where the record's FRF puts them (in the box)
        for n, v in located.items():
            lo, hi = box[n]
            start[n] = float(min(max(v, lo), hi))
    ctx.report(0, None, "identify-lsq: fitting")
    res = LeastSquares(start=start, max_iter=options.lsq_max_iter,
                       estimate_initial_state=measured).fit(problem, train, fit=list(box),
                                                            validation=val)
    d = res.to_dict()
    d.update({"box": box, "start_values": start, "frf": frf})
    if frf.get("f_Hz"):
        from studio.identify.frf import model_frf

        fitted = problem.with_design(res.params).design_stage()
        G = model_frf(fitted, np.asarray(frf["f_Hz"]), Ts_s=float(train.t_s[1] - train.t_s[0]),
                      hold=frf["hold"])
        frf["model_G_re"], frf["model_G_im"] = G.real.tolist(), G.imag.tolist()
    return d


def record_frf(problem, train, box: dict) -> dict:
    """The training record's FRF at its excitation's lines (:mod:`studio.identify.frf`) and,
    when the design model has a structural mode whose parameters are fitted, the mode the FRF
    shows against the design model's linear part without it (the fit's start).  A record the
    FRF cannot be taken of (no multisine, too short) gives ``{"available": False, "reason"}``."""
    from studio.errors import StudioError
    from studio.identify.frf import fit_linear_frf, frf_at_lines, locate_mode

    try:
        frf = frf_at_lines(train)
    except StudioError as exc:
        return {"available": False, "reason": str(exc)[:300]}
    out = {"available": True, "f_Hz": frf.f_Hz.tolist(), "G_re": frf.G_m_per_V.real.tolist(),
           "G_im": frf.G_m_per_V.imag.tolist(), "std_m_per_V": frf.std_m_per_V.tolist(),
           "n_periods": int(frf.n_periods)}
    design = problem.design_stage()
    names = ("mode_frequency_Hz", "mode_damping_ratio")
    if design.mode_params and all(n in box for n in names):
        found = locate_mode(frf, design)
        out["mode_start"] = ({n: float(found[n]) for n in names} if found else None)
        # a lightly damped stage: the time-domain fit is multimodal in its resonances, so its
        # linear part starts from a fit to the FRF (the mode from where the FRF shows it)
        lin = fit_linear_frf(design, frf, box, start=out["mode_start"])
        if lin:
            out["linear_start"] = lin
    out["hold"] = frf.hold
    return out


def stage_identify_pso(problem, options: FlowOptions, record_info: dict, staging: Path,
                       ctx: StageContext) -> dict:
    """Stage 2b: the thesis' particle swarm on the fit RMS (eq. 25) in the same box."""
    from studio.identify.swarm import SwarmFit

    train, val = load_records(staging, record_hold(record_info))
    box = search_box(problem, train)
    measured = record_info["source"]["kind"] == "measured"
    ctx.report(0, None, f"identify-pso: {options.pso_particles} particles, at most "
                        f"{options.pso_max_iter} iterations")
    # progress=False: the flow's own display is the one live display on the terminal.
    res = SwarmFit(n_particles=options.pso_particles, max_iter=options.pso_max_iter,
                   stall_iterations=options.pso_stall_iterations, init=options.pso_init,
                   seed=problem.seed, bounds=box, estimate_initial_state=measured,
                   progress=False).fit(problem, train, fit=list(box), validation=val)
    d = res.to_dict()
    d.update({"box": box, "seed": problem.seed, "n_particles": options.pso_particles})
    return d


def stage_tune(problem, name: str, options: FlowOptions, ctx: StageContext) -> dict:
    """Stage 3: robust tuning of one controller over the problem's scenarios (``rc``: its own
    grid search on the base ``options.rc_base``, :func:`studio.tune.repetitive.tune_repetitive`)."""
    from studio.tune.tuner import tune

    ctx.report(0, None, f"tune {name}: optimising")
    # A loop without feedback has |L| = 0 and the margin search takes log(0): expected, not news.
    with np.errstate(divide="ignore", invalid="ignore"):
        from studio.tune.compare import design_for

        design = design_for(problem, name)
        if options.filter_order is not None and name in FILTER_ORDER:
            design = {"filter_order": options.filter_order}
        if name == "rc":
            design = {"base": options.rc_base}
        res = tune(problem, name, objective=options.tune_objective,
                   optimizer=options.tune_optimizer, max_iter=options.tune_max_iter,
                   horizon_s=options.tune_horizon_s, jit=options.jit, **design)
    return res.to_dict()


#: format tag (file metadata ``format``) of the time series :func:`stage_simulate` writes
TIMESERIES_FORMAT = "piezo-studio/timeseries/1"

#: what the columns of a time series hold (file metadata ``columns``)
TIMESERIES_COLUMNS = ("t_s: time (s); r_m: reference (m); x_m: true position (m); y_m: measured "
                      "position (m); u_V: voltage at the actuator (V), held over [t_k, t_k + Ts)")


def write_series(path: Path, sim, row: int, problem, name: str, label: str, index: int,
                 overrides: dict) -> None:
    """Write one scenario of a simulation as a report's time series (zstd Parquet, columns
    ``t_s,r_m,x_m,y_m,u_V`` in s, m and V; :data:`TIMESERIES_COLUMNS`).

    Parameters
    ----------
    path : pathlib.Path
        The file.
    sim : studio.simulate.SimResult
        The simulation.
    row : int
        Which of its scenarios (row of ``x_m``, ``y_m``, ``u_V``).
    problem : studio.problem.Problem
        The problem (its name goes into the metadata).
    name : str
        The controller, as the file's metadata names it.
    label : {"nominal", "worst"}
        The scenario's role.
    index : int
        The scenario's index in ``problem.scenarios()``.
    overrides : dict
        Its plant-parameter overrides (SI units).
    """
    write_parquet(path, {"t_s": sim.t_s, "r_m": sim.r_m, "x_m": sim.x_m[row],
                         "y_m": sim.y_m[row], "u_V": sim.u_V[row]},
                  metadata={"format": TIMESERIES_FORMAT, "problem": problem.name,
                            "controller": name, "scenario": label, "scenario_index": index,
                            "scenario_overrides": overrides, "columns": TIMESERIES_COLUMNS})


def worst_scenario(tuned: dict) -> int:
    """Index (in ``problem.scenarios()``) of the scenario with the largest full-horizon RMS
    tracking error of a tuning result, the one its ``worst_rms_m`` reports.

    A missing or non-finite RMS (a run that diverged) counts as the largest; of equal values the
    first wins; 0 (the nominal case) when it is itself the worst or there is no variation.
    """
    rms = [math.inf if v is None or not math.isfinite(v) else float(v)
           for v in tuned.get("scenario_rms_m") or [0.0]]
    return int(np.argmax(rms))


def stage_simulate(problem, name: str, tuned: dict, ctx: StageContext) -> dict:
    """Stage 4: full-horizon responses of a tuned controller, nominal and in its worst scenario
    (:func:`worst_scenario`), their metrics, S and T.

    The responses are written losslessly at full rate as ``<name>.parquet`` and
    ``<name>_worst.parquet`` (:func:`studio.outputs.write_parquet`; columns
    ``t_s,r_m,x_m,y_m,u_V``); each file's metadata names the controller, the scenario (``nominal``
    or ``worst``), its index and its plant-parameter overrides, as ``worst_scenario`` does in the
    result.
    """
    from studio.controllers.analysis import loop_analysis
    from studio.controllers.registry import NO_LOOP_ANALYSIS, build_controller
    from studio.errors import StudioError
    from studio.metrics import tracking_metrics
    from studio.simulate import simulate

    ctrl = build_controller(problem, name, tuned["params"], **tuned["options"])
    index = worst_scenario(tuned)
    overrides = problem.scenarios()[index]
    period = problem.reference_period_s()
    runs = {}
    # a series is compressed on a second thread while the next run simulates (zstd releases
    # the GIL): the same files, written before the stage ends
    with ThreadPoolExecutor(max_workers=1) as writer:
        pending = []
        for step, (label, i, scen, stem) in enumerate((("nominal", 0, {}, name),
                                                       ("worst", index, overrides,
                                                        f"{name}_worst"))):
            ctx.report(step, 3, f"simulate {name}: {label} (scenario {i})")
            sim = runs["nominal"] if label == "worst" and index == 0 else simulate(
                problem, ctrl, scenarios=[scen], quantize="exact")
            runs[label] = sim
            pending.append(writer.submit(write_series, ctx.files_dir / f"{stem}.parquet", sim, 0,
                                         problem, name, label, i, scen))
        for done in pending:
            done.result()
    t = runs["nominal"].t_s
    if period is not None and period > t[-1] - t[0]:
        period = None

    def metrics_of(sim):
        return tracking_metrics(sim.t_s, sim.r_m, sim.x_m[0], sim.u_V[0],
                                period_s=period).to_dict()

    metrics = metrics_of(runs["nominal"])
    try:
        worst_metrics = metrics_of(runs["worst"])
    except StudioError as exc:  # a diverged worst case (NaN): the file shows it, say so here
        worst_metrics = {"available": False, "reason": str(exc)[:300]}
    # on a truth that differs from the design model: what the design promised, for comparison
    design_metrics = None
    if problem.has_truth:
        try:
            design_metrics = metrics_of(simulate(problem, ctrl, plant=problem.plant(),
                                                 quantize="exact"))
        except StudioError as exc:
            design_metrics = {"available": False, "reason": str(exc)[:300]}
    ctx.report(2, 3, f"simulate {name}: loop analysis")
    try:
        if name in NO_LOOP_ANALYSIS:
            la = {"available": False, "reason": NO_LOOP_ANALYSIS[name]}
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                la = loop_analysis(ctrl, n_freq=300).to_dict()
            la["available"] = True
    except Exception as exc:  # a controller the linearisation cannot handle: say so, go on
        la = {"available": False, "reason": str(exc).splitlines()[0][:300] if str(exc) else
              type(exc).__name__}
    sim = runs["nominal"]
    return {"controller": name, "metrics": metrics, "analysis": la,
            "u_cmd_max_V": float(np.max(sim.u_cmd_V[0])),
            "u_cmd_min_V": float(np.min(sim.u_cmd_V[0])),
            "timeseries": {"nominal": f"timeseries/{name}.parquet",
                           "worst": f"timeseries/{name}_worst.parquet"},
            "worst_scenario": {"index": index, "overrides": overrides, "metrics": worst_metrics},
            "accuracy": {label: runs[label].accuracy for label in ("nominal", "worst")},
            **({"design_model_metrics": design_metrics} if design_metrics is not None else {})}


def dsp_reference(n: int, Ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The thesis' DSP trajectory ``xd = 1e-4 sin(pi t / 4)`` (m) at ``n`` samples from t = 0."""
    t = np.arange(n) * Ts_s
    return t, DSP_AMPLITUDE_M * np.sin(DSP_ANGULAR_RAD_PER_S * t)


def dsp_problem(problem):
    """``problem`` with the thesis' DSP trajectory as its reference: ``1e-4 sin(pi t / 4)`` over
    one period (8 s), the stage and I/O chain unchanged."""
    from studio.problem import ReferenceSpec

    f_Hz = DSP_ANGULAR_RAD_PER_S / (2.0 * math.pi)
    ref = ReferenceSpec(signal="sine", duration_s=1.0 / f_Hz,
                        options={"amplitude_m": DSP_AMPLITUDE_M, "frequency_Hz": f_Hz})
    return dataclasses.replace(problem, name=f"{problem.name}_dsp", reference=ref)


#: what a report keeps of a codegen output directory (not the binaries of build/)
_CODEGEN_KEEP = (".c", ".h", ".json")


def stage_codegen(problem, name: str, tuned: dict, purpose: str, options: FlowOptions,
                  ctx: StageContext) -> dict:
    """Stage 5: export the tuned controller as C and verify it (:func:`studio.codegen.flow.codegen`:
    strict builds, C against model, sanitizers, cross build, software in the loop, instructions
    per step).

    ``purpose`` ``"best"`` verifies on the problem's own benchmark; ``"dsp"`` on
    :func:`dsp_problem` (the thesis' DSP trajectory).
    """
    from studio.codegen.flow import codegen

    target = dsp_problem(problem) if purpose == "dsp" else problem
    horizon = options.codegen_sil_horizon_s
    if horizon is not None:
        horizon = min(horizon, target.reference.duration_s)
    prefix = name.replace("-", "_")
    work = Path(tempfile.mkdtemp(prefix="studio-codegen-"))
    try:
        ctx.report(0, None, f"codegen {name}: export and verify")
        res = codegen(target, name, params=dict(tuned["params"]), options=dict(tuned["options"]),
                      precision=options.codegen_precision, out_dir=work / prefix, verify=True,
                      force=True, prefix=prefix, sil_horizon_s=horizon,
                      callgrind_steps=options.codegen_steps)
        d = res.to_dict()
        if res.verify_result is not None:
            d["verify"] = res.verify_result.to_dict()
        if res.sil is not None:
            d["sil"] = res.sil.to_dict()
        if res.callgrind is not None:
            d["callgrind"] = res.callgrind.to_dict()
        dest = ctx.files_dir / prefix
        dest.mkdir(parents=True)
        for f in sorted((work / prefix).iterdir()):
            if f.is_file() and f.suffix in _CODEGEN_KEEP:
                shutil.copy2(f, dest / f.name)
        # the result names its files relative to the module directory (``build/`` holds the
        # verification's binaries, not kept in the report)
        d = json_safe(d, nonfinite="keep")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    d.update({"purpose": purpose, "verified_on": target.name,
              "reference": {"signal": target.reference.signal,
                            "duration_s": target.reference.duration_s,
                            "options": dict(target.reference.options)},
              "sil_horizon_s": horizon, "dir": f"c/{purpose}/{prefix}"})
    return d


def best_controller(tuned: dict) -> str:
    """The controller with the lowest worst-case RMS error among those whose saturation stays
    within the tuner's limit (all of them if none does)."""
    ok = {n: r for n, r in tuned.items() if r.get("constraints", {}).get("saturation_ok", True)}
    pool = ok or tuned
    return min(pool, key=lambda n: (pool[n]["worst_rms_m"], n))


def validation_fits(problem, results: dict, validation: dict) -> dict:
    """Columns of ``identification/validation_fit.parquet``: the validation record and the
    outputs (m) of the LSQ and PSO models simulated on its input
    (:func:`studio.identify.output_error.predict`), from rest, or for a measured record from the
    initial state each method estimated on it.
    """
    from types import SimpleNamespace

    from studio.identify.data import Record
    from studio.identify.output_error import predict

    ident = results["identification"]
    name = ident["record"]["validation"]["input_name"]
    rec = Record(t_s=validation["t_s"], u=validation[name], x_m=validation["x_m"],
                 input_name=name, input_unit=name.rpartition("_")[2],
                 hold=record_hold(ident["record"]))
    cols = {"t_s": rec.t_s, name: rec.u, "x_m": rec.x_m}
    for method in ("lsq", "pso"):
        est = ident[method]
        # the fields of an IdentResult that predict reads, from its cached to_dict()
        view = SimpleNamespace(model=est["model"], params=est["params"],
                               extra={"substeps": est.get("substeps")})
        cols[f"x_{method}_m"] = predict(problem, rec, view,
                                        initial_state=est.get("validation_initial_state"))
    return cols
