"""RUN_DOC"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from studio.errors import StudioError
from studio.flow.display import Display
from studio.flow.options import FlowOptions
from studio.flow.report import TuneView, write_report
from studio.flow.runner import Runner, isatty, say_unfinished, signals_as_exceptions
from studio.interrupts import raise_if_stop_pending
from studio.flow import stages
from studio.flow.stages import (DSP_CONTROLLER, best_controller, derived_quantities,
                                problem_inputs, record_path)
from studio.outputs import json_safe

__all__ = ["FlowResult", "planned_stages", "default_out_dir", "run_flow"]


FORMAT = "piezo-studio/flow-results/1"

#: the stage of ``"ilc"`` in ``[flow] controllers`` (:mod:`studio.flow.learning`)
LEARN_STAGE = "learn:ilc"
OPTIMIZE_STAGE = "optimize:optimal-ff"


@dataclass
class FlowResult:
    """Outcome of :func:`run_flow`.

    Attributes
    ----------
    out_dir : pathlib.Path
        The published report directory.
    results : dict
        ``results.json``.
    manifest : dict
        ``manifest.json``.
    stages : list of dict
        Name, cache key, ``cached`` and wall time (s) of each stage.
    """

    out_dir: Path
    results: dict
    manifest: dict
    stages: list = field(default_factory=list)

    def summary(self) -> dict:
        """The ``--json`` object of ``studio run``."""
        rows = self.results.get("comparison", {}).get("rows", [])
        return {"problem": self.results["problem"]["name"], "out_dir": str(self.out_dir),
                "best": self.results.get("best"), "rows": rows,
                "hash": self.manifest["hash"]["results"], "stages": self.stages,
                "total_wall_s": self.manifest["total_wall_s"]}


def planned_stages(problem, options: FlowOptions) -> list[str]:
    """Names of the stages :func:`run_flow` runs, in order."""
    names = ["record", "identify-lsq", "identify-pso"]
    names += [f"tune:{c}" for c in options.tuned_controllers]
    names += [f"simulate:{c}" for c in options.tuned_controllers]
    if options.learns:
        names.append(LEARN_STAGE)
    if options.optimizes:
        names.append(OPTIMIZE_STAGE)
    names += ["codegen-best"]
    if DSP_CONTROLLER in options.tuned_controllers:
        names.append("codegen-dsp")
    return names + ["report"]


#: the files and directories of a report (see :mod:`studio.flow.report`)
_REPORT_FILES = ("REPORT.md", "report.html", "results.json", "manifest.json")
_REPORT_DIRS = ("figures", "timeseries", "identification", "c", "ilc", "optimal-ff")


def legacy_owned(directory: Path):
    """Which files of a report directory without a ``.studio-files`` listing the studio wrote:
    the report's documented layout (None if it has no ``manifest.json``: then every file is the
    user's)."""
    if not (directory / "manifest.json").is_file():
        return None
    return lambda rel: rel in _REPORT_FILES or rel in _REPORT_DIRS \
        or rel.split("/", 1)[0] in _REPORT_DIRS


def default_out_dir(problem) -> Path:
    """``results/<problem name>`` (relative to the working directory)."""
    return Path("results") / problem.name


def run_flow(problem, out_dir=None, options: FlowOptions | None = None, *, force: bool = False,
             cache_dir=None, progress: bool | None = None) -> FlowResult:
    """Run the design flow of ``problem`` and publish its report in ``out_dir``.

    Parameters
    ----------
    problem : studio.problem.Problem
        The loaded problem.
    out_dir : str or os.PathLike, optional
        Report directory (default :func:`default_out_dir`).
    options : FlowOptions, optional
        Default :meth:`FlowOptions.from_problem`.
    force : bool
        Replace an existing report (without it, an existing report is a one-line error before any
        work is done).
    cache_dir : str, os.PathLike or False, optional
        Stage cache (default :func:`studio.flow.cache.default_cache_dir`; False: no cache).
    progress : bool, optional
        Show the progress display on stderr (default: when stderr is a terminal).

    Returns
    -------
    FlowResult

    Raises
    ------
    StudioError
        An existing report without ``force``, or a stage's one-line error.  On any exception
        (and on SIGINT, SIGTERM, SIGHUP) the previous report is left as it was, and stderr names
        the stage that was running and those not run.
    """
    from studio.flow.cache import StageCache, default_cache_dir
    from studio.outputs import StagedDirectory

    t_start = time.perf_counter()
    options = options or FlowOptions.from_problem(problem)
    options.check()
    target = Path(out_dir) if out_dir is not None else default_out_dir(problem)
    if cache_dir is False:
        cache = None
    else:
        cache = StageCache(Path(cache_dir) if cache_dir else default_cache_dir())
    if progress is None:
        progress = isatty(sys.stderr)
    plan = planned_stages(problem, options)
    staged = StagedDirectory(target, force=force, legacy_owned=legacy_owned)
    runner = None
    try:
        with signals_as_exceptions(), staged, Display(progress, len(plan)) as display:
            runner = Runner(cache, display, staged.path)
            results = run_stages(problem, options, runner, staged.path)
            runner.current = "report"
            display.start("report", None)
            t_report = time.perf_counter()
            manifest = write_report(problem, options, results, runner, staged.path, cache,
                                     t_start, t_report)
            raise_if_stop_pending()  # a stop a library swallowed: nothing is published
            staged.publish()
            display.finish("report", False, time.perf_counter() - t_report)
    except BaseException as exc:
        say_unfinished(exc, plan, runner, target)
        raise
    return FlowResult(out_dir=target, results=results, manifest=manifest,
                      stages=manifest["stages"])


def run_stages(problem, options: FlowOptions, runner: Runner, staging: Path) -> dict:
    rec_inputs = {"problem": problem_inputs(problem, "identification", "reference"),
                  "record_sha256": None, "validation_fraction": options.validation_fraction}
    path = record_path(problem)
    if path is not None:
        from studio.report.manifest import file_sha256

        if not path.is_file():
            raise StudioError("the record named by [identification] record does not exist",
                              where=f"{problem.path}: identification.record")
        rec_inputs["record_sha256"] = file_sha256(path)
    record, rec_key = runner.run("record", rec_inputs,
                                 lambda ctx: stages.stage_record(problem, options, ctx),
                                 files_to="identification", total=2)
    ident_opts = {k: getattr(options, k) for k in ("lsq_max_iter", "lsq_start", "pso_particles",
                                                   "pso_max_iter", "pso_stall_iterations",
                                                   "pso_init")}
    ident_inputs = {"record": rec_key, "problem": rec_inputs["problem"], "options": ident_opts}
    lsq, _ = runner.run("identify-lsq", ident_inputs,
                        lambda ctx: stages.stage_identify_lsq(problem, options, record, staging,
                                                              ctx))
    pso, _ = runner.run("identify-pso", ident_inputs,
                        lambda ctx: stages.stage_identify_pso(problem, options, record, staging,
                                                              ctx))

    # the model the controllers are designed on: the problem's, or the one least squares found
    # on the record of the truth (identify-then-design)
    design = problem.with_design(lsq["params"]) if options.design_model == "identified" \
        else problem
    tune_problem = problem_inputs(design, "reference", "variation")
    tune_opts = {k: getattr(options, k) for k in ("filter_order", "tune_optimizer",
                                                  "tune_objective", "tune_max_iter",
                                                  "tune_horizon_s", "jit")}
    # a controller that cannot be designed is marked so, with the reason, and the flow goes on
    tuned, keys, refused = {}, {}, {}
    for name in options.tuned_controllers:
        res, keys[name], why = runner.run_design(
            f"tune:{name}", tune_inputs(tune_problem, name, tune_opts, options),
            lambda ctx, name=name: stages.stage_tune(design, name, options, ctx))
        if why is None:
            tuned[name] = res
        else:
            refused[name] = why
    simulated = {}
    for name in tuned:
        simulated[name], _ = runner.run(
            f"simulate:{name}", {"problem": tune_problem, "tune": keys[name]},
            lambda ctx, name=name: stages.stage_simulate(design, name, tuned[name], ctx),
            files_to="timeseries", total=2)
    learned = None
    if options.learns:
        if options.ilc_base != "ff" and options.ilc_base in refused:
            refused["ilc"] = {"stage": LEARN_STAGE,
                              "reason": f"its base {options.ilc_base} was not designed"}
        else:
            learned, refusal = run_learning(design, options, runner, tune_problem, tuned, keys)
            if refusal is not None:
                refused["ilc"] = refusal
    optimal = None
    if options.optimizes:
        from studio.flow.optimal import stage_optimal_ff

        # "." : the stage writes timeseries/ and optimal-ff/ itself
        optimal, _, refusal = runner.run_design(
            OPTIMIZE_STAGE, {"problem": tune_problem},
            lambda ctx: stage_optimal_ff(design, options, ctx), files_to=".", total=2)
        if refusal is not None:
            refused["optimal-ff"] = refusal
    if not tuned:
        raise StudioError("no controller could be designed: " + "; ".join(
            f"{n}: {r['reason']}" for n, r in refused.items()), where=problem.path)

    best = best_controller(tuned)
    cg_opts = {k: getattr(options, k) for k in ("codegen_precision", "codegen_steps",
                                                "codegen_sil_horizon_s")}
    codegen = {}
    jobs = [("best", best)]
    if DSP_CONTROLLER in tuned:
        jobs.append(("dsp", DSP_CONTROLLER))
    for purpose, name in jobs:
        codegen[purpose], _ = runner.run(
            f"codegen-{purpose}", {"problem": tune_problem, "tune": keys[name],
                                   "purpose": purpose, "options": cg_opts},
            lambda ctx, purpose=purpose, name=name: stages.stage_codegen(
                design, name, tuned[name], purpose, options, ctx),
            files_to=f"c/{purpose}", total=3)

    from studio.tune.compare import Comparison
    from studio.tune.result import design_record

    comp = Comparison(amplitude_m=derived_quantities(problem)["reference_amplitude_m"],
                      results={n: TuneView(d) for n, d in tuned.items()})
    true_params = problem.truth_params()
    models = {"design": {"kind": options.design_model, "params": design.plant_params(),
                         "description": design.design_stage().describe()},
              "truth": {"given": problem.has_truth, "params": true_params,
                        "description": problem.truth_stage().describe()}}
    return {
        "format": FORMAT,
        "problem": {"name": problem.name, "description": problem.description,
                    "sha256": problem.sha256, "seed": problem.seed,
                    "spec": json_safe(problem_inputs(problem, "identification", "reference",
                                                      "variation"), nonfinite="keep"),
                    "derived": derived_quantities(problem),
                    "scenarios": problem.scenarios(), "models": models,
                    "design_uncertainty": design_record(design.design_view())},
        "identification": {"record": record, "reference_params": true_params,
                           "reference_kind": ("true values (synthetic record)"
                                              if record["source"]["kind"] == "synthetic"
                                              else "the problem's values"),
                           "lsq": lsq, "pso": pso},
        "controllers": {n: {"tune": tuned[n], **simulated[n]} for n in tuned},
        **({"not_designed": refused} if refused else {}),
        "comparison": {"amplitude_m": comp.amplitude_m,
                       "rows": json_safe(comp.rows(), nonfinite="keep")},
        "best": best,
        "codegen": codegen,
        **({"ilc": learned} if learned is not None else {}),
        **({"optimal_ff": optimal} if optimal is not None else {}),
    }


def tune_inputs(tune_problem: dict, name: str, tune_opts: dict, options: FlowOptions) -> dict:
    """The inputs that key the tuning stage of controller ``name``: the design problem, the
    tuning settings and, for ``rc``, its base (``rc_base``)."""
    inputs = {"problem": tune_problem, "controller": name, "options": tune_opts}
    if name == "rc":
        inputs["rc_base"] = options.rc_base
    return inputs


def run_learning(design, options: FlowOptions, runner: Runner, tune_problem: dict, tuned: dict,
                 keys: dict) -> dict:
    """Stage ``learn:ilc`` (:func:`studio.flow.learning.stage_learn_ilc`) through the cache:
    ``(result, None)``, or ``(None, refusal)`` when no learning law could be designed.

    Keyed by the design problem's inputs, the trial count, the base and (for a feedback base)
    the key of its tuning stage; its files land in the report's ``timeseries/`` and ``ilc/``.
    """
    from studio.flow.learning import stage_learn_ilc

    base = options.ilc_base
    base_tuned = tuned.get(base) if base != "ff" else None
    inputs = {"problem": tune_problem, "base": base, "trials": options.ilc_trials,
              "base_tune": keys.get(base) if base_tuned is not None else None}
    # "." : the stage writes timeseries/ and ilc/ itself
    learned, _, refusal = runner.run_design(
        LEARN_STAGE, inputs, lambda ctx: stage_learn_ilc(design, options, base_tuned, ctx),
        files_to=".", total=options.ilc_trials + 1)
    return learned, refusal
