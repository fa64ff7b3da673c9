"""Prove an exported module equal to its model: strict builds, step-by-step comparison, checks.

:func:`compare_open_loop` feeds the same input sequence ``(r_k, y_k)`` to the compiled C
controller and to its model (:class:`studio.codegen.sil.ModelController`) and reports the
largest output difference.  Open loop is the sharp test: with ``y`` given, nothing feeds a
difference back, so any disagreement is the code's.  Criteria:

- double: the C must match CasADi's own evaluation to ``1e-12`` relative (the sequence's
  infinity norm; in practice they are bit-identical, as both run the same IEEE operations);
- float: the C must match the float32 evaluator to a few ulp of the output scale (only libm's
  single-precision transcendental functions may differ, by an ulp or so).

:func:`verify` runs the whole list: strict C89 compiles with every host compiler at ``-O0`` and
``-O2``, the double-literal scan of a float module, the shared library, the comparison, the
harness against the library, ASan+UBSan, and the Cortex-M4 single-precision cross build.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from studio.codegen.build import (
    OPT_LEVELS,
    CompileRecord,
    CrossResult,
    SanitizerResult,
    build_directory,
    build_harness,
    build_shared_library,
    compile_module,
    cross_compile,
    find_host_compilers,
    pair_inputs,
    run_compiler,
    run_harness,
    sanitizer_check,
    strict_command,
    write_inputs,
)
from studio.codegen.errors import BuildError
from studio.codegen.export import ExportResult
from studio.codegen.floatify import DoubleUse, find_double_usage
from studio.codegen.paths import relative_paths
from studio.codegen.sil import CController, ModelController

#: Relative agreement required of a double module with CasADi (infinity norm of the sequence).
DOUBLE_REL_TOL = 1e-12
#: Agreement required of a float module with the float32 evaluator, in ulp of the output scale.
#: The evaluator and the C perform the same IEEE operations; only libm's float transcendental
#: functions (tanhf, expf, ...) may differ from numpy's by about one ulp per call.
FLOAT_ULP_TOL = 4.0


@dataclass(frozen=True)
class Comparison:
    """Step-by-step comparison of the compiled controller with its model.

    Attributes
    ----------
    precision : str
        ``"float"`` or ``"double"``.
    n_steps : int
        Steps compared.
    u_c_V, u_ref_V : numpy.ndarray
        Outputs in V of the C and of the model.
    max_abs_du_V : float
        ``max_k |u_c - u_ref|`` in V.
    max_rel_du : float
        ``max_abs_du_V / max_k |u_ref|``.
    max_ulp : float
        ``max_abs_du_V`` in units of the float32 spacing at ``max_k |u_ref|`` (float only; nan for
        double).
    max_abs_dx : float
        Largest difference of the final state vectors.
    n_rejected_c, n_rejected_ref : int
        Rejected (non-finite) steps counted by each.
    passed : bool
        Within :data:`DOUBLE_REL_TOL` or :data:`FLOAT_ULP_TOL` (or the given tolerance), with the
        same rejections.
    """

    precision: str
    n_steps: int
    u_c_V: np.ndarray = field(repr=False)
    u_ref_V: np.ndarray = field(repr=False)
    max_abs_du_V: float
    max_rel_du: float
    max_ulp: float
    max_abs_dx: float
    n_rejected_c: int
    n_rejected_ref: int
    passed: bool

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in (
            "precision", "n_steps", "max_abs_du_V", "max_rel_du", "max_ulp", "max_abs_dx",
            "n_rejected_c", "n_rejected_ref", "passed")}


@dataclass(frozen=True)
class Agreement:
    """How closely a module's outputs follow its model's (see :func:`output_agreement`).

    Attributes
    ----------
    max_abs_du_V : float
        ``max_k |u_k - u_ref_k|`` in V.
    max_rel_du : float
        ``max_abs_du_V / max_k |u_ref_k|`` (0 if both are 0, inf if only the scale is).
    max_ulp : float
        ``max_abs_du_V`` in float32 spacings at ``max_k |u_ref_k|`` (float; nan for double).
    within_tol : bool
        ``max_ulp`` (float) or ``max_rel_du`` (double) within its tolerance.
    """

    max_abs_du_V: float
    max_rel_du: float
    max_ulp: float
    within_tol: bool


def output_agreement(u_V, u_ref_V, precision: str, rel_tol: float = DOUBLE_REL_TOL,
                     ulp_tol: float = FLOAT_ULP_TOL) -> Agreement:
    """Compare a module's output sequence with its model's, by the criteria of its precision.

    Parameters
    ----------
    u_V, u_ref_V : numpy.ndarray
        Outputs in V of the C and of the model, one per step.
    precision : {"float", "double"}
        The module's arithmetic: a float module is judged in ulp of the output scale, a double
        one relative to it.
    rel_tol, ulp_tol : float, optional
        Pass thresholds of ``max_rel_du`` (double) and ``max_ulp`` (float).

    Returns
    -------
    Agreement
        The largest difference, relative and in ulp, and the verdict.
    """
    du = np.abs(u_V - u_ref_V)
    max_du = float(du.max()) if du.size else 0.0
    scale = float(np.max(np.abs(u_ref_V))) if u_ref_V.size else 0.0
    rel = max_du / scale if scale > 0 else (0.0 if max_du == 0 else np.inf)
    if precision == "float":
        spacing = float(np.spacing(np.float32(scale))) if scale > 0 else float(
            np.finfo(np.float32).smallest_subnormal)
        ulp = max_du / spacing
        passed = ulp <= ulp_tol
    else:
        ulp = float("nan")
        passed = rel <= rel_tol
    return Agreement(max_du, float(rel), float(ulp), bool(passed))


def default_inputs(n_steps: int = 400, amplitude_m: float = 1e-5, seed: int = 0):
    """A deterministic input sequence for the comparisons.

    Parameters
    ----------
    n_steps : int, optional
        Number of samples.
    amplitude_m : float, optional
        Reference amplitude in m.
    seed : int, optional
        Seed of the measurement noise.

    Returns
    -------
    r_m, y_m : numpy.ndarray
        A reference made of two sines, and a lagging, attenuated measurement of it with noise of
        ``1e-3 * amplitude_m`` -- a tracking error that changes sign, so saturation, ``fabs`` and
        the like are exercised on both sides.
    """
    rng = np.random.default_rng(seed)
    k = np.arange(n_steps)
    r = amplitude_m * (np.sin(2 * np.pi * k / 97.0) + 0.3 * np.sin(2 * np.pi * k / 23.0))
    lagged = np.concatenate([[0.0, 0.0], r[:-2]])[:n_steps]
    y = 0.9 * lagged + 1e-3 * amplitude_m * rng.standard_normal(n_steps)
    return r, y


def with_faults(r_m, y_m, every: int = 37):
    """Copy of an input sequence with NaN and infinities injected.

    Parameters
    ----------
    r_m, y_m : array_like
        Inputs in m.
    every : int, optional
        Spacing in samples of the injected faults.

    Returns
    -------
    r_m, y_m : numpy.ndarray
        NaN, +inf and -inf placed alternately in ``r`` and ``y``.
    """
    r = np.array(r_m, dtype=float)
    y = np.array(y_m, dtype=float)
    bad = [np.nan, np.inf, -np.inf]
    for j, k in enumerate(range(every // 2, r.size, every)):
        (r if j % 2 == 0 else y)[k] = bad[j % 3]
    return r, y


def compare_open_loop(
    export: ExportResult,
    r_m,
    y_m,
    controller: CController | None = None,
    build_dir: Path | None = None,
    rel_tol: float = DOUBLE_REL_TOL,
    ulp_tol: float = FLOAT_ULP_TOL,
) -> Comparison:
    """Run the compiled C and its model side by side on an input sequence.

    Parameters
    ----------
    export : ExportResult
        The exported module.
    r_m, y_m : array_like
        Reference and measurement in m, one per step (NaN/inf allowed).
    controller : CController, optional
        An already loaded C controller (it is re-initialised); default: build and load one.
    build_dir : pathlib.Path, optional
        Where to build the shared library (default ``<out_dir>/build``).
    rel_tol : float, optional
        Pass threshold of ``max_rel_du`` for a double module.
    ulp_tol : float, optional
        Pass threshold of ``max_ulp`` for a float module.

    Returns
    -------
    Comparison
        Differences and the verdict.  The reference is CasADi's double evaluation for a double
        module and the float32 evaluator for a float module.
    """
    r_m, y_m = pair_inputs(r_m, y_m)
    ctl = controller or CController.from_export(export, build_dir)
    ctl.init()
    ref = ModelController(export)
    u_c = ctl.run(r_m, y_m)
    u_ref = ref.run(r_m, y_m)
    agree = output_agreement(u_c, u_ref, export.precision, rel_tol, ulp_tol)
    dx = float(np.max(np.abs(ctl.state - ref.state))) if export.n_state else 0.0
    passed = bool(agree.within_tol and ctl.n_rejected == ref.n_rejected
                  and ctl.n_reset == ref.n_reset and np.isfinite(agree.max_abs_du_V))
    return Comparison(export.precision, int(r_m.size), u_c, u_ref, agree.max_abs_du_V,
                      agree.max_rel_du, agree.max_ulp, dx, ctl.n_rejected, ref.n_rejected, passed)


@dataclass(frozen=True)
class VerifyResult:
    """Everything :func:`verify` checked.

    Attributes
    ----------
    export : ExportResult
        What was verified.
    compiles : tuple of CompileRecord
        Strict compiles of the module and the harness.
    double_uses : tuple of DoubleUse
        Double precision found in a float module's sources (must be empty).
    library : pathlib.Path or None
        The shared library.
    comparison : Comparison or None
        C against model.
    harness_max_abs_du_V : float
        Largest difference in V between the harness's printed outputs and the library's (the
        harness prints digits that read back exactly, so 0).
    sanitizer : SanitizerResult or None
        ASan+UBSan run, None if not requested.
    cross : CrossResult or None
        Cortex-M4 build, None if not requested.
    skipped : tuple of str
        Checks not run, with the reason.
    """

    export: ExportResult
    compiles: tuple[CompileRecord, ...]
    double_uses: tuple[DoubleUse, ...]
    library: Path | None
    comparison: Comparison | None
    harness_max_abs_du_V: float
    sanitizer: SanitizerResult | None
    cross: CrossResult | None
    skipped: tuple[str, ...]

    @property
    def problems(self) -> list[str]:
        """One line per failed check (empty when everything passed)."""
        out = []
        for rec in self.compiles:
            if not rec.ok:
                first = next((ln for ln in rec.stderr.splitlines() if ln.strip()), "")
                src = next((Path(a).name for a in rec.command if a.endswith(".c")), "?")
                opt = next((a for a in rec.command if a.startswith("-O")), "")
                out.append(f"compile of {src} failed ({rec.compiler} {opt}): {first}")
        out += [f"{self.export.source.name}: {u}" for u in self.double_uses]
        c = self.comparison
        if c is not None and not c.passed:
            out.append(
                f"C and model disagree: max |du| = {c.max_abs_du_V:.3g} V (rel {c.max_rel_du:.3g},"
                f" {c.max_ulp:.3g} ulp), rejected {c.n_rejected_c} vs {c.n_rejected_ref}"
            )
        if self.harness_max_abs_du_V != 0.0:
            out.append(f"harness output differs from the library by {self.harness_max_abs_du_V} V")
        if self.sanitizer is not None and not self.sanitizer.skipped and not self.sanitizer.ok:
            out.append(f"sanitizer run failed: {self.sanitizer.reason}")
        if self.cross is not None and not self.cross.skipped:
            if self.cross.compile is not None and not self.cross.compile.ok:
                out.append(f"cross build failed: {self.cross.compile.stderr.strip()[:200]}")
            elif self.export.precision == "float" and not self.cross.ok:
                out.append("float module uses double on Cortex-M4: "
                           f"{list(self.cross.double_helpers + self.cross.double_math)}"
                           + (f", software float {list(self.cross.soft_float)}"
                              if self.cross.soft_float else ""))
        return out

    @property
    def ok(self) -> bool:
        """True if no check failed (skipped checks do not fail)."""
        return not self.problems

    def raise_for_problems(self) -> None:
        """Raise :class:`BuildError` with the first problem, if any."""
        if self.problems:
            raise BuildError(f"{self.export.source}: {self.problems[0]}")

    def to_dict(self) -> dict:
        """Summary for JSON output; paths named relative to the module's directory (``ff.c``,
        ``build/libff_float_<hash>.so``, ``-I .`` in the compiler commands)."""
        return relative_paths({
            "export": self.export.to_dict(),
            "ok": self.ok,
            "problems": self.problems,
            "compiles": [c.to_dict() for c in self.compiles],
            "double_uses": [str(u) for u in self.double_uses],
            "library": None if self.library is None else str(self.library),
            "comparison": None if self.comparison is None else self.comparison.to_dict(),
            "harness_max_abs_du_V": self.harness_max_abs_du_V,
            "sanitizer": None if self.sanitizer is None else self.sanitizer.to_dict(),
            "cross": None if self.cross is None else self.cross.to_dict(),
            "skipped": list(self.skipped),
        }, self.export.out_dir)


def verify(
    export: ExportResult,
    r_m=None,
    y_m=None,
    build_dir: Path | None = None,
    *,
    compilers: list[str] | None = None,
    sanitize: bool = True,
    cross: bool = True,
    rel_tol: float = DOUBLE_REL_TOL,
    ulp_tol: float = FLOAT_ULP_TOL,
    compare=None,
) -> VerifyResult:
    """Compile, compare and check an exported module.

    Parameters
    ----------
    export : ExportResult
        The exported module.
    r_m, y_m : array_like, optional
        Input sequence in m for the comparison and the sanitizer run; default
        :func:`default_inputs` (the sanitizer run adds :func:`with_faults`).
    build_dir : pathlib.Path, optional
        Build directory (default ``<out_dir>/build``).
    compilers : list of str, optional
        Host compilers for the strict builds (default: gcc and clang where present).
    sanitize : bool, optional
        Run the ASan+UBSan harness.
    cross : bool, optional
        Run the Cortex-M4 cross build (skipped if no cross compiler).
    rel_tol, ulp_tol : float, optional
        Comparison thresholds (see :func:`compare_open_loop`).
    compare : callable, optional
        ``compare(library, r_m, y_m) -> Comparison``: the C-versus-model comparison of a
        module that is no CasADi kernel (a wave table,
        :func:`studio.codegen.table_export.compare_table`); default :func:`compare_open_loop`.

    Returns
    -------
    VerifyResult
        All records; ``.ok`` and ``.problems`` summarise, ``.raise_for_problems()`` raises.

    Raises
    ------
    BuildError
        If gcc is missing (nothing can be checked then).
    """
    build_dir = build_directory(export, build_dir)
    if r_m is None or y_m is None:
        r_m, y_m = default_inputs()
    r_m, y_m = pair_inputs(r_m, y_m)
    found = find_host_compilers()
    if "gcc" not in found:
        raise BuildError("gcc not found on PATH; it is needed to build and compare the module")
    requested = list(compilers) if compilers else ["gcc", "clang"]
    skipped = [f"{c}: not found on PATH" for c in requested if c not in found]
    compilers = [c for c in requested if c in found]

    records: list[CompileRecord] = []
    for cc in compilers:
        for opt in OPT_LEVELS:
            records.append(compile_module(export, build_dir, cc, opt))
        harness_obj = build_dir / f"main_{cc}.o"
        records.append(run_compiler(
            strict_command([cc], ["-O2"], export, [export.harness], harness_obj), cc))

    uses: list[DoubleUse] = []
    if export.precision == "float":
        for path in export.module_files:
            uses += find_double_usage(path.read_text())

    library = None
    comparison = None
    harness_du = 0.0
    if all(r.ok for r in records):
        library = build_shared_library(export, build_dir, "gcc")
        if compare is None:
            ctl = CController(library, export.prefix, export.precision, export.n_state)
            comparison = compare_open_loop(export, r_m, y_m, ctl, rel_tol=rel_tol,
                                           ulp_tol=ulp_tol)
        else:
            comparison = compare(library, r_m, y_m)
        exe = build_harness(export, build_dir, "gcc")
        inputs = write_inputs(build_dir / f"{export.prefix}_inputs.txt", r_m, y_m)
        run = run_harness(exe, inputs)
        u_lib = comparison.u_c_V
        u_txt = run.u_V
        if export.precision == "float":
            # The harness prints 9 digits, which read back exactly as a float, not as a double.
            u_lib, u_txt = u_lib.astype(np.float32), u_txt.astype(np.float32)
        if u_txt.shape != u_lib.shape:
            harness_du = float("inf")
        else:
            harness_du = float(np.max(np.abs(u_txt - u_lib), initial=0.0))
    else:
        skipped.append("comparison: the strict compile failed")

    san = None
    if sanitize:
        rs, ys = with_faults(r_m, y_m)
        san = sanitizer_check(export, rs, ys, build_dir, "gcc")
        if san.skipped:
            skipped.append(f"sanitizers: {san.reason}")
    xres = None
    if cross:
        xres = cross_compile(export, build_dir)
        if xres.skipped:
            skipped.append(f"cross build: {xres.reason}")
    return VerifyResult(export, tuple(records), tuple(uses), library, comparison, harness_du,
                        san, xres, tuple(skipped))
