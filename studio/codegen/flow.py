"""From a designed controller to verified C: export, checks, software in the loop, cost.

:func:`codegen` is what ``studio codegen`` runs.  It builds the controller for a problem
(:func:`studio.codegen.design.build`), exports its CasADi step function
``step(state, r, y, p) -> (u, state_next)`` with its parameter vector and initial state
(:func:`studio.codegen.export.export_controller`; voltage limits, period and input limit
(:func:`studio.codegen.design.input_limit`) from the problem) and,
with ``verify=True``, proves the C equal to what was simulated and tuned:

(a) the library's :func:`studio.codegen.verify.verify`: strict C89 builds with every host
    compiler, the double-literal scan of a float module, the open-loop C-versus-model comparison,
    the harness, ASan+UBSan with injected NaN/inf, and the Cortex-M4 single-precision cross build;
(b) software in the loop on the problem's benchmark: the Python plant and I/O chain of
    :mod:`studio.simulate` with the compiled C controller stepping each sample through
    :mod:`ctypes` (:class:`studio.codegen.sil.CController`), compared with the same loop running
    the Python controller (:func:`studio.codegen.sil_compare.sil_compare`, on the per-step loop
    of :mod:`studio.codegen.loop`, itself checked against :func:`studio.simulate.simulate`);
(c) instructions per step, counted with callgrind on the host build
    (:func:`studio.codegen.callgrind.instructions_per_step`) over recorded benchmark inputs.

A wave table (``controller_name="table"``, a file of :mod:`studio.controllers.table_file`) is
exported by :func:`codegen_table`: the table alone (base ``ff``) as a C array played by a sample
index (:mod:`studio.codegen.table_export`), with the same checks -- the comparison is against
the Python :class:`~studio.controllers.table.TableFeedForward` playing the table, and the
per-step loop is checked against :func:`studio.simulate.simulate` playing it.

The result, :class:`CodegenResult`, is written as ``codegen.json`` beside the sources; its paths
are named relative to the output directory (``ff.c``, ``build/...``), so the directory can be
moved or committed as it is.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from studio.codegen.callgrind import instructions_per_step, valgrind_available
from studio.codegen.design import build, controller_options, describe, input_limit
from studio.codegen.errors import CodegenError
from studio.codegen.export import PRECISIONS, export_controller
from studio.codegen.loop import check_loop, loop_check_ok, loop_time, make_loop
from studio.codegen.memory import module_memory
from studio.codegen.paths import moved, relative_paths
from studio.codegen.sil import CController
from studio.codegen.sil_compare import SilComparison, sil_compare
from studio.codegen.table_export import (TableCController, TableModel, compare_table, export_table,
                                         table_description)
from studio.codegen.verify import default_inputs, verify as verify_export
from studio.errors import StudioError
from studio.outputs import StagedDirectory, json_safe

__all__ = ["BUDGET_CYCLES", "CALLGRIND_STEPS", "CodegenResult", "TARGET_INSTRUCTIONS", "codegen",
           "codegen_table", "default_out_dir"]

#: Samples of recorded benchmark inputs the callgrind count runs over (1 s at 10 kHz: one full
#: period of the 1 Hz rectified sine, start-up and direction reversals included).
CALLGRIND_STEPS = 10_000
#: Cycle budget of one control step: a TMS320C6713 at 225 MHz running a 25 kHz loop.
C6713_CLOCK_HZ = 225e6
BUDGET_LOOP_HZ = 25e3
BUDGET_CYCLES = int(C6713_CLOCK_HZ / BUDGET_LOOP_HZ)
#: Target for the heaviest controller, in host instructions per step.
TARGET_INSTRUCTIONS = 2000


@dataclass
class CodegenResult:
    """What :func:`codegen` produced and measured.

    Attributes
    ----------
    controller : str
        Controller name.
    options, params : dict
        Structural options and parameter values (SI) exported.
    precision : str
        ``"float"`` or ``"double"``.
    problem : str
        Problem name.
    out_dir : pathlib.Path
        The output directory, as given.
    export : studio.codegen.export.ExportResult
        The export (absolute paths in ``out_dir``).
    compilers : list of str
        Tools that built the module (host compilers; the cross compiler when it ran).
    verify_result : studio.codegen.verify.VerifyResult or None
        The library's checks (with ``verify``; its paths, like the export's, in ``out_dir``).
    sil : studio.codegen.sil_compare.SilComparison or None
        Software in the loop (with ``verify``).
    loop_check : dict or None
        :func:`~studio.codegen.loop.check_loop` of the per-step loop against the simulation
        (with ``verify``).
    callgrind : studio.codegen.callgrind.CallgrindResult or None
        Instruction count (with ``verify``).
    skipped : list of str
        Checks not run, with the reason.
    wall_s : float
        Time of the whole flow, s.
    preview_samples : int
        Reference preview ``P`` of the controller: the step at sample k takes ``r(t_{k+P})``.
    learning : dict or None
        A table's learning law (``--learning``): its settings, memory and cost
        (:meth:`studio.codegen.table_learning.TableLearning.to_dict`), with ``verify`` the
        largest difference of the compiled update from the law (``max_abs_dtable_V``, 0:
        bitwise).
    memory : dict or None
        The module's memory for a controller with a long state (``rc``:
        :func:`studio.codegen.memory.module_memory`).
    """

    controller: str
    options: dict
    params: dict
    precision: str
    problem: str
    out_dir: Path
    export: object = field(repr=False)
    compilers: list = field(default_factory=list)
    verify_result: object = field(default=None, repr=False)
    sil: SilComparison | None = None
    loop_check: dict | None = None
    callgrind: object = None
    skipped: list = field(default_factory=list)
    wall_s: float = 0.0
    preview_samples: int = 0
    learning: dict | None = None
    memory: dict | None = None

    @property
    def files(self) -> list[Path]:
        """The generated sources: module header and source, host harness, DSK skeleton."""
        e = self.export
        return [e.header, e.source, e.harness, e.dsk_main]

    @property
    def max_abs_du_V(self) -> float | None:
        """Largest C-versus-model output difference in V, SIL and open-loop check together."""
        vals = []
        if self.sil is not None:
            vals.append(self.sil.max_abs_du_V)
        vr = self.verify_result
        if vr is not None and vr.comparison is not None:
            vals.append(vr.comparison.max_abs_du_V)
        return max(vals) if vals else None

    @property
    def instructions_per_step(self) -> int | None:
        """Host instructions per step (callgrind), or None."""
        return None if self.callgrind is None else self.callgrind.instructions_per_step

    @property
    def problems(self) -> list[str]:
        """One line per failed check (empty if all passed or nothing was checked)."""
        out = []
        if self.verify_result is not None:
            out += self.verify_result.problems
        if self.sil is not None:
            out += self.sil.problems
        out += list((self.learning or {}).get("problems", []))
        lc = self.loop_check
        if lc is not None and not loop_check_ok(lc):
            out.append(f"the per-step loop departs from studio.simulate by "
                       f"{lc['max_abs_dx_m']:.3g} m / {lc['max_abs_du_cmd_V']:.3g} V; the SIL "
                       "comparison cannot be trusted")
        return out

    @property
    def ok(self) -> bool:
        """True if no check failed."""
        return not self.problems

    def to_dict(self) -> dict:
        """Summary for JSON output, what ``codegen.json`` holds.

        Paths are named relative to the output directory: ``files`` are ``<prefix>.h``,
        ``<prefix>.c``, ``main.c`` and ``dsk6713_main.c``; a diagnostic names ``build/...``.
        """
        e = self.export
        vr = self.verify_result
        sil = self.sil
        d = {
            "controller": self.controller,
            "options": self.options,
            "params": self.params,
            "precision": self.precision,
            "problem": self.problem,
            "prefix": e.prefix,
            "files": [str(f) for f in self.files],
            "compilers": list(self.compilers),
            "n_state": e.n_state,
            "n_param": int(e.p.size),
            "preview_samples": self.preview_samples,
            "verified": vr is not None,
            "ok": self.ok,
            "problems": self.problems,
            "max_abs_du_V": self.max_abs_du_V,
            "open_loop_max_abs_du_V": (None if vr is None or vr.comparison is None
                                       else vr.comparison.max_abs_du_V),
            "sil_max_abs_du_V": None if sil is None else sil.max_abs_du_V,
            "sil_max_rel_du": None if sil is None else sil.max_rel_du,
            "sil_max_ulp": None if sil is None else sil.max_ulp,
            "closed_loop_max_abs_du_V": None if sil is None else sil.closed_loop_max_abs_du_V,
            "sil_rms_m": None if sil is None else sil.sil_rms_m,
            "python_rms_m": None if sil is None else sil.python_rms_m,
            "rms_rel_diff": None if sil is None else sil.rms_rel_diff,
            "sil_samples": None if sil is None else sil.n_samples,
            "loop_check": self.loop_check,
            "instructions_per_step": self.instructions_per_step,
            "budget_cycles": BUDGET_CYCLES,
            "sanitizer_ok": (None if vr is None or vr.sanitizer is None or vr.sanitizer.skipped
                             else vr.sanitizer.ok),
            "cross_ok": (None if vr is None or vr.cross is None or vr.cross.skipped
                         else bool(vr.cross.compile is not None and vr.cross.compile.ok
                                   and (e.precision != "float" or vr.cross.ok))),
            "skipped": list(self.skipped),
            "warnings": list(e.warnings),
            "wall_s": self.wall_s,
        }
        if self.learning is not None:
            d["learning"] = self.learning
        if self.memory is not None:
            d["memory"] = self.memory
        return relative_paths(d, e.out_dir)


def legacy_owned(directory: Path):
    """Which files of a module directory without a ``.studio-files`` listing the studio wrote:
    ``codegen.json``, the sources its ``files`` name and ``build/`` (None if it has no
    ``codegen.json``: then every file is the user's)."""
    try:
        files = set(json.loads((directory / "codegen.json").read_text(encoding="utf-8"))["files"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    files.add("codegen.json")
    return lambda rel: rel in files or rel == "build" or rel.startswith("build/")


def default_out_dir(problem, controller: str, precision: str) -> Path:
    """``build/codegen/<problem>/<controller>_<precision>`` (relative to the working directory)."""
    return Path("build") / "codegen" / problem.name / f"{controller}_{precision}"


def codegen(problem, controller_name: str, params=None, options: dict | None = None,
            precision: str = "float", out_dir=None, verify: bool = False, force: bool = False,
            prefix: str | None = None, *, filter_order: int | None = None,
            sil_horizon_s: float | None = None, check_loop_horizon_s: float | None = None,
            compilers: list[str] | None = None, callgrind_steps: int = CALLGRIND_STEPS,
            progress=None, any_problem: bool = False, table=None,
            base: str | None = None, learning=None) -> CodegenResult:
    """Export a controller designed for a problem to C and, optionally, verify it.

    Parameters
    ----------
    problem : studio.problem.Problem or str or os.PathLike
        The problem (or its TOML file): period, voltage limits, plant, I/O chain, benchmark.
    controller_name : str
        ``ff``, ``ff-pid``, ``pid``, ``imc``, ``imc2dof``, ``mimc`` or ``fuzzy``; ``table``
        exports a wave-table file (``table=``) with :func:`codegen_table`.
    params : dict or str or os.PathLike, optional
        Parameter overrides (names with units, e.g. ``{"lambda_s": 1e-3}``), or a parameters file
        written by ``studio tune --out`` (its options are used too; validated by
        :func:`studio.tune.params_file.load_params`).  Default: the controller's defaults for the
        problem.
    options : dict, optional
        Structural options of the controller (e.g. ``{"filter_order": 3}``).
    precision : {"float", "double"}
        Arithmetic of the module; the C6713's FPU is fastest in float.
    out_dir : str or os.PathLike, optional
        Output directory (default :func:`default_out_dir`).  Written as a temporary sibling and
        renamed into place when complete.  Holds the four generated sources, ``build/`` (the
        verification's binaries and callgrind output) and ``codegen.json`` (this result).
    verify : bool
        Run the checks (a)-(c) of the module docstring.
    force : bool
        Replace an existing non-empty ``out_dir`` (default: refuse, before any work).
    prefix : str, optional
        C symbol prefix (default the controller name with ``-`` as ``_``).
    filter_order : int, optional
        IMC filter order (see :func:`studio.codegen.design.controller_options`).
    sil_horizon_s : float, optional
        Simulated time of the SIL runs, s (default the whole benchmark).
    check_loop_horizon_s : float, optional
        Simulated time of :func:`~studio.codegen.loop.check_loop`, s (default ``sil_horizon_s``).
    compilers : list of str, optional
        Host compilers of the strict builds (default gcc and clang where present).
    callgrind_steps : int
        Recorded SIL samples (from the start) the instruction count runs over.
    progress : callable, optional
        ``progress(message)`` before each stage.
    any_problem : bool
        Accept a parameters file tuned for another problem (or an edited problem file).
    table : str or os.PathLike, optional
        With ``controller_name="table"``: the wave-table file (see :func:`codegen_table`).
    base : str, optional
        With ``controller_name="table"``: the feedback under the table (see
        :func:`codegen_table`).
    learning : str or os.PathLike, optional
        With ``controller_name="table"``: the ``studio tune ilc --out`` directory whose learning
        law is exported too (see :func:`codegen_table`).

    Returns
    -------
    CodegenResult
        Files, measurements and verdict; ``ok`` is False (with ``problems``) if a check failed --
        the files are written either way, for inspection.

    Raises
    ------
    StudioError
        Bad problem, controller, parameters, options, precision, prefix or output directory;
        :class:`~studio.codegen.errors.CodegenError` if the controller cannot be exported;
        :class:`~studio.codegen.errors.BuildError` if a tool needed by ``verify`` is missing.
    """
    t_start = time.perf_counter()
    say = progress or (lambda msg: None)
    if isinstance(problem, (str, os.PathLike)):
        from studio.problem import load_problem

        problem = load_problem(problem)
    if precision not in PRECISIONS:
        raise StudioError(f"precision {precision!r} unknown; use 'float' or 'double'")
    if controller_name == "table" or not (table is None and base is None and learning is None):
        if controller_name != "table":
            raise StudioError(f"--table, --base and --learning belong to 'studio codegen "
                              f"table', not to '{controller_name}'")
        if filter_order is not None or options:
            raise StudioError("codegen table: the table alone has no structural options "
                              "(--filter-order)")
        return codegen_table(problem, table, base=base, params=params, precision=precision,
                             out_dir=out_dir, verify=verify, force=force, prefix=prefix,
                             sil_horizon_s=sil_horizon_s, compilers=compilers,
                             callgrind_steps=callgrind_steps, progress=progress,
                             any_problem=any_problem, t_start=t_start, learning=learning)
    if isinstance(params, (str, os.PathLike)):
        from studio.tune.params_file import load_params

        doc = load_params(params, controller_name, problem, any_problem)
        params = doc["params"]
        options = {**doc["options"], **(options or {})}
    options = controller_options(controller_name, filter_order, options)
    out = Path(out_dir) if out_dir is not None else default_out_dir(problem, controller_name,
                                                                    precision)
    staged = StagedDirectory(out, force, what="a C module", allow_empty=True,  # before any work
                             legacy_owned=legacy_owned)

    say(f"building {controller_name}")
    controller = build(problem, controller_name, params, options)
    prefix = prefix or controller_name.replace("-", "_")
    with staged:
        tmp = staged.path.absolute()  # so that every recorded path is found by moved()
        say(f"exporting {controller_name} ({precision})")
        limit_m, limit_reason = input_limit(problem)
        try:
            export = export_controller(
                controller.function(), controller.param_vector(), controller.init(), prefix, tmp,
                precision, problem.actuator.u_min_V, problem.actuator.u_max_V,
                describe(problem, controller, options), Ts_s=problem.Ts_s,
                input_limit_m=limit_m, input_limit_reason=limit_reason)
        except CodegenError as exc:
            raise CodegenError(f"controller '{controller_name}' cannot be exported: {exc}") \
                from None
        res = CodegenResult(controller_name, options, dict(controller.params), precision,
                            problem.name, out, export, preview_samples=controller.preview_samples,
                            memory=module_memory(controller, precision))
        if verify:
            _verify(res, problem, controller, tmp, sil_horizon_s, check_loop_horizon_s,
                    compilers, callgrind_steps, say)
        else:
            res.compilers = []
        res.wall_s = time.perf_counter() - t_start
        res.export = moved(export, tmp, out.absolute())
        if res.verify_result is not None:
            res.verify_result = moved(res.verify_result, tmp, out.absolute())
        (tmp / "codegen.json").write_text(json.dumps(json_safe(res.to_dict()), indent=2) + "\n")
        staged.publish()
    return res


def _verify(res: CodegenResult, problem, controller, tmp: Path, sil_horizon_s, check_horizon_s,
            compilers, callgrind_steps, say) -> None:
    export = res.export
    build_dir = tmp / "build"
    # Open-loop inputs for the library's checks: its two-sine reference at half the problem's
    # reference span, so the lagging measurement gives errors of micrometres that drive the
    # output into both voltage limits (the closed-loop benchmark below never saturates).
    span = float(np.ptp(problem.reference_m())) or 1e-5
    r_ol, y_ol = default_inputs(n_steps=400, amplitude_m=0.5 * span, seed=problem.seed)
    say("compiling, comparing, sanitizers, cross build")
    vr = verify_export(export, r_ol, y_ol, build_dir, compilers=compilers)
    res.verify_result = vr
    res.skipped += list(vr.skipped)
    res.compilers = sorted({rec.compiler for rec in vr.compiles})
    if vr.cross is not None and vr.cross.compile is not None:
        res.compilers.append(vr.cross.compile.compiler)
    if vr.library is None:
        return  # the strict compile failed; vr.problems says why
    ctl = CController(vr.library, export.prefix, export.precision, export.n_state)
    t = loop_time(problem, sil_horizon_s)
    loop = make_loop(problem)
    say(f"software in the loop ({t.size} samples)")
    res.sil = sil_compare(problem, controller, export, ctl, t, loop=loop)
    say("per-step loop against studio.simulate")
    if check_horizon_s is None or loop_time(problem, check_horizon_s).size == t.size:
        # The Python run of the SIL comparison is the per-step loop to check.
        res.loop_check = check_loop(problem, controller, sil_horizon_s, trace=res.sil.python)
    else:
        res.loop_check = check_loop(problem, controller, check_horizon_s)
    if valgrind_available():
        say("callgrind")
        n = max(1, min(int(callgrind_steps), res.sil.n_samples))
        tr = res.sil.sil
        res.callgrind = instructions_per_step(export, tr.r_ctrl_m[:n], tr.y_m[:n], build_dir)
    else:
        res.skipped.append("callgrind: valgrind not found on PATH")


#: the feedback controllers a wave table can be exported under (the table alone, for now)
TABLE_CODEGEN_BASES = ("ff",)


def played_table(table_V, n: int) -> np.ndarray:
    """The voltage ``n`` steps of the table player command, V: the table, then its last sample
    held."""
    v = np.asarray(table_V, dtype=float)
    return v[np.minimum(np.arange(n), v.size - 1)]


def codegen_table(problem, table, *, base: str | None = None, params=None,
                  precision: str = "float", out_dir=None, verify: bool = False,
                  force: bool = False, prefix: str | None = None,
                  sil_horizon_s: float | None = None, compilers: list[str] | None = None,
                  callgrind_steps: int = CALLGRIND_STEPS, progress=None,
                  any_problem: bool = False, t_start: float | None = None,
                  learning=None) -> CodegenResult:
    """Export a wave table to C and, optionally, verify it (``studio codegen table``).

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem the table is played on (period, voltage limits, plant for the SIL run).
    table : str or os.PathLike
        The wave-table file (:func:`studio.controllers.table_file.load_table_file`: its period
        must be the problem's, its problem this one unless ``any_problem``).
    base : str, optional
        The feedback under the table; default the file's.  Only ``"ff"`` (the table alone) is
        exported; a table learned under feedback can be exported alone with ``base="ff"``
        (a warning says so).
    params : dict or str, optional
        The base's parameters; the table alone takes none (refused if given).
    precision, out_dir, verify, force, prefix, sil_horizon_s, compilers, callgrind_steps, \
progress, any_problem
        As for :func:`codegen`; the default prefix is ``table``.
    t_start : float, optional
        ``time.perf_counter()`` at the start of the flow (for ``wall_s``).
    learning : str or os.PathLike, optional
        A ``studio tune ilc --out`` directory: export its learning law too, ``<prefix>_learn``
        rewriting the table between trials (:mod:`studio.codegen.table_learning`); ``table``
        defaults to its ``table.json``.  ``verify`` then checks the compiled update bitwise.

    Returns
    -------
    CodegenResult
        ``controller`` ``"table"``; ``options`` the base, the table's source, file and length
        (and the learning directory); ``params`` empty; ``learning`` the law's summary.

    Raises
    ------
    StudioError
        No or a bad table file, a base other than ``ff``, parameters for ``ff``, a bad output
        directory or prefix, a bad or too large learning law.
    """
    from studio.controllers.registry import with_table_feedforward
    from studio.controllers.table_file import load_table_file
    from studio.simulate import control_context

    t_start = time.perf_counter() if t_start is None else t_start
    say = progress or (lambda msg: None)
    if table is None and learning is not None:
        table = Path(learning) / "table.json"
    if table is None:
        raise StudioError("codegen table needs the wave-table file: --table FILE (e.g. "
                          "DIR/table.json of 'studio tune ilc --out DIR')")
    if precision not in PRECISIONS:
        raise StudioError(f"precision {precision!r} unknown; use 'float' or 'double'")
    path = Path(table)
    doc = load_table_file(path, problem, any_problem)
    base = doc["base"] if base is None else base
    if base not in TABLE_CODEGEN_BASES:
        raise StudioError(f"codegen table: base '{base}' (a table under feedback) is not "
                          f"exported yet; export the table alone with --base ff",
                          where="--base" if base != doc["base"] else f"{path}: base")
    if params is not None:
        raise StudioError("codegen table: the table alone (base ff) takes no parameters; drop "
                          "--params", where="--params")
    n = int(doc["n_points"])
    options = {"base": base, "source": doc["source"], "n_points": n, "table": str(path)}
    lrn = None
    if learning is not None:
        from studio.codegen.table_learning import load_learning

        say("rebuilding the learning law")
        lrn = load_learning(problem, learning, doc, any_problem=any_problem, precision=precision)
        options["learning"] = str(learning)
    out = Path(out_dir) if out_dir is not None else default_out_dir(problem, "table", precision)
    staged = StagedDirectory(out, force, what="a C module", allow_empty=True,
                             legacy_owned=legacy_owned)
    ctx = control_context(problem)
    controller = with_table_feedforward(base, ctx)
    v = doc["table_V"]
    prefix = prefix or "table"
    with staged:
        tmp = staged.path.absolute()
        say(f"exporting the table ({n} samples, {precision})")
        try:
            export = export_table(v, prefix, tmp, precision, problem.actuator.u_min_V,
                                  problem.actuator.u_max_V,
                                  table_description(problem, doc, path, base), Ts_s=problem.Ts_s,
                                  learning=lrn)
        except CodegenError as exc:
            raise CodegenError(f"table {path} cannot be exported: {exc}") from None
        if doc["base"] != base:
            export = _with_warning(export, f"the table was made under base '{doc['base']}' and "
                                           f"is exported alone (base '{base}')")
        res = CodegenResult("table", options, {}, precision, problem.name, out, export,
                            learning=None if lrn is None else lrn.to_dict(precision))
        if verify:
            _verify_table(res, problem, controller, v, tmp, sil_horizon_s, compilers,
                          callgrind_steps, say, lrn)
        res.wall_s = time.perf_counter() - t_start
        res.export = moved(export, tmp, out.absolute())
        if res.verify_result is not None:
            res.verify_result = moved(res.verify_result, tmp, out.absolute())
        (tmp / "codegen.json").write_text(json.dumps(json_safe(res.to_dict()), indent=2) + "\n")
        staged.publish()
    return res


def _with_warning(export, warning: str):
    from dataclasses import replace

    return replace(export, warnings=export.warnings + (warning,))


def _verify_table(res: CodegenResult, problem, controller, table_V, tmp: Path, sil_horizon_s,
                  compilers, callgrind_steps, say, lrn=None) -> None:
    """The checks of :func:`_verify` for a wave table: its comparison is against the Python
    table controller (:class:`~studio.codegen.table_export.TableModel`), over more steps than
    the table (so the hold is checked too)."""
    export = res.export
    build_dir = tmp / "build"
    n = int(np.asarray(table_V).size)
    span = float(np.ptp(problem.reference_m())) or 1e-5
    r_ol, y_ol = default_inputs(n_steps=n + 50, amplitude_m=0.5 * span, seed=problem.seed)
    model = TableModel(controller, table_V, export.precision)

    def comparison(library, r_m, y_m):
        return compare_table(export, model, TableCController(library, export.prefix,
                                                       export.precision), r_m, y_m)

    say("compiling, comparing, sanitizers, cross build")
    vr = verify_export(export, r_ol, y_ol, build_dir, compilers=compilers, compare=comparison)
    res.verify_result = vr
    res.skipped += list(vr.skipped)
    res.compilers = sorted({rec.compiler for rec in vr.compiles})
    if vr.cross is not None and vr.cross.compile is not None:
        res.compilers.append(vr.cross.compile.compiler)
    if vr.library is None:
        return
    ctl = TableCController(vr.library, export.prefix, export.precision)
    t = loop_time(problem, sil_horizon_s)
    loop = make_loop(problem)
    say(f"software in the loop ({t.size} samples)")
    res.sil = sil_compare(problem, controller, export, ctl, t, loop=loop,
                          python=TableModel(controller, table_V, "double"),
                          twin=TableModel(controller, table_V, export.precision))
    say("per-step loop against studio.simulate")
    res.loop_check = check_loop(problem, controller, sil_horizon_s, trace=res.sil.python,
                                table_V=played_table(table_V, t.size))
    if valgrind_available():
        say("callgrind")
        k = max(1, min(int(callgrind_steps), res.sil.n_samples))
        tr = res.sil.sil
        res.callgrind = instructions_per_step(export, tr.r_ctrl_m[:k], tr.y_m[:k], build_dir)
    else:
        res.skipped.append("callgrind: valgrind not found on PATH")
    if lrn is not None:   # last: the update rewrites the table (of a copy of the library)
        from studio.codegen.table_learning import check_learn

        say("the compiled learning update against the law")
        worst, problems = check_learn(vr.library, export.prefix, export.precision, lrn,
                                      0.1 * problem.reference_m()[:n])
        res.learning.update(max_abs_dtable_V=worst, problems=problems)
