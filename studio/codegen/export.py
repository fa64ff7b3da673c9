"""Generate the self-contained C module of a controller.

:func:`export_controller` takes the controller's CasADi step function
``step(state, r, y, p) -> (u, state_next)`` (see :mod:`studio.controllers.base`), fixes its
parameters ``p`` and initial state, and writes

- ``<prefix>.h`` / ``<prefix>.c``: ``<prefix>_init`` / ``<prefix>_step`` around the kernel that
  :class:`casadi.CodeGenerator` writes, parameters and initial state as ``static const`` arrays,
  the state in a caller-owned struct, output clamp and the handling of hostile inputs (below);
- ``main.c``: a host harness (``r y`` lines in, ``u`` lines out);
- ``dsk6713_main.c``: a TMS320C6713 DSK skeleton for Code Composer Studio.

The generated code is C89 without dynamic memory, recursion, VLAs or ``long long``.  In float
precision it contains no double arithmetic (see :mod:`studio.codegen.floatify`).

Hostile inputs
--------------
``<prefix>_step`` recovers from any input sequence.  Its rules (also in the generated header and
source; :class:`studio.codegen.sil.ModelController` follows the same ones):

- a step whose ``r_m`` or ``y_m`` is NaN, infinite or larger in magnitude than
  ``<PREFIX>_INPUT_LIMIT_M`` (``input_limit_m``, in the module's precision) is *rejected*: the
  state is left as it is and the last valid output is held, so the sample has no effect on any
  later step;
- a subnormal input is replaced by a zero of its sign (the C67x FPU reads it so);
- a step whose kernel output or next state is not finite is rejected the same way; after
  :data:`RESET_AFTER` such steps in a row the state is reset to ``state0`` (a finite state that
  overflows whatever the input, e.g. a huge sample stored in a reference history, cannot stick),
  with the output still held;
- ``n_rejected`` counts rejected steps, ``n_reset`` the resets.

An accepted step computes exactly what it computed before these checks existed.

The module is long because it is the one place that fills the C templates: every substitution
(parameters, state, limits, the hostile-input rules above) is made and documented here.
"""

from __future__ import annotations

import re
import string
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np

import studio
from studio.codegen.errors import CodegenError
from studio.codegen.floatify import (
    c_double_literal,
    c_float_literal,
    find_double_usage,
    floatify,
    math_declarations,
)
from studio.codegen.paths import relative_paths

PRECISIONS = ("float", "double")
INPUT_NAMES = ("state", "r", "y", "p")
OUTPUT_NAMES = ("u", "state_next")
_IDENT = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
#: Input limit in m when the caller gives none: a fixed physical bound.  No piezo stage travels a
#: metre, and 1 m is decades below the magnitudes at which the controllers' arithmetic (reference
#: derivatives over Ts^2, squares of positions) overflows single precision.
DEFAULT_INPUT_LIMIT_M = 1.0
DEFAULT_INPUT_LIMIT_REASON = ("A fixed physical bound: no piezo stage travels a metre, and the "
                              "controller's arithmetic\n * stays far from overflow below it.")
#: Non-finite kernel results in a row after which the generated step resets the state: one or two
#: may come from a single extreme (in-range) sample and leave the state usable, a third means the
#: state itself overflows; the recovery costs at most this many held periods.
RESET_AFTER = 3


@dataclass(frozen=True)
class ExportResult:
    """The files of an exported controller and what they were made from.

    Attributes
    ----------
    prefix : str
        C symbol prefix.
    precision : {"float", "double"}
        Arithmetic of the module.
    out_dir : pathlib.Path
        Directory holding the files.
    header, source, harness, dsk_main : pathlib.Path
        ``<prefix>.h``, ``<prefix>.c``, ``main.c`` and ``dsk6713_main.c``.
    fun : casadi.Function
        The SX function the kernel was generated from (the input, expanded to SX and with dense
        inputs and outputs); the comparisons evaluate this one.
    p : numpy.ndarray
        Parameter vector compiled into the module (SI units of the controller's parameters).
    state0 : numpy.ndarray
        Initial state compiled into the module.
    u_min_V, u_max_V : float
        Output limits in V.
    n_state : int
        Length of the state vector.
    n_instructions : int
        Instructions in the CasADi algorithm (a size measure, not a CPU count).
    description : str
        Free text written into the file headers.
    warnings : tuple of str
        Notes from the export (e.g. constants that underflow in single precision).
    Ts_s : float or None
        Control period in s, if given (used by the DSK skeleton's timer).
    input_limit_m : float
        Largest accepted ``|r_m|``, ``|y_m|`` in m (see the module docstring).
    reset_after : int
        Non-finite kernel results in a row that reset the state (:data:`RESET_AFTER`).
    """

    prefix: str
    precision: str
    out_dir: Path
    header: Path
    source: Path
    harness: Path
    dsk_main: Path
    fun: ca.Function = field(repr=False, compare=False)
    p: np.ndarray = field(repr=False, compare=False)
    state0: np.ndarray = field(repr=False, compare=False)
    u_min_V: float = 0.0
    u_max_V: float = 0.0
    n_state: int = 0
    n_instructions: int = 0
    description: str = ""
    warnings: tuple[str, ...] = ()
    Ts_s: float | None = None
    input_limit_m: float = DEFAULT_INPUT_LIMIT_M
    reset_after: int = RESET_AFTER

    @property
    def real_type(self) -> str:
        """The C type of the module's values: ``"float"`` or ``"double"``."""
        return self.precision

    @property
    def module_files(self) -> tuple[Path, Path]:
        """``(<prefix>.h, <prefix>.c)``: the files the DSP project needs."""
        return (self.header, self.source)

    def to_dict(self) -> dict:
        """Summary for reports: the files named relative to ``out_dir``, arrays as lists."""
        return {
            "prefix": self.prefix,
            "precision": self.precision,
            "files": relative_paths([str(f) for f in (self.header, self.source, self.harness,
                                                      self.dsk_main)], self.out_dir),
            "function": self.fun.name(),
            "n_state": self.n_state,
            "n_param": int(self.p.size),
            "n_instructions": self.n_instructions,
            "u_min_V": self.u_min_V,
            "u_max_V": self.u_max_V,
            "Ts_s": self.Ts_s,
            "input_limit_m": self.input_limit_m,
            "reset_after": self.reset_after,
            "description": self.description,
            "warnings": list(self.warnings),
        }


def _template(name: str) -> string.Template:
    text = resources.files("studio.codegen").joinpath("templates", name).read_text()
    return string.Template(text)


def _comment_lines(text: str, width: int = 92) -> str:
    """``text`` wrapped as the continuation lines `` * ...`` of a C block comment."""
    import textwrap

    lines = textwrap.wrap(" ".join(text.split()).replace("*/", "* /"), width)
    return "\n".join(f" * {ln}" for ln in lines)


def _literal(value: float, precision: str) -> str:
    lit = c_float_literal(value) if precision == "float" else c_double_literal(value)
    return f"({lit})" if lit.startswith("-") else lit


def _array_body(values: np.ndarray, precision: str, length: int, per_line: int = 4) -> str:
    vals = [float(v) for v in values] + [0.0] * (length - len(values))
    lits = [_literal(v, precision) for v in vals]
    rows = [", ".join(lits[i : i + per_line]) for i in range(0, len(lits), per_line)]
    return ",\n".join("    " + r for r in rows)


def prepare_function(fun: ca.Function) -> ca.Function:
    """Check a controller step function and bring it to the form the kernel is generated from.

    Parameters
    ----------
    fun : casadi.Function
        ``step(state, r, y, p) -> (u, state_next)`` with those input and output names; ``r``,
        ``y`` and ``u`` scalar, ``state_next`` the size of ``state``.

    Returns
    -------
    casadi.Function
        An SX function (MX is expanded) with dense inputs and outputs, so every output entry is
        written by the generated code.

    Raises
    ------
    CodegenError
        If the signature does not match or the function cannot be expanded to SX.
    """
    if tuple(fun.name_in()) != INPUT_NAMES or tuple(fun.name_out()) != OUTPUT_NAMES:
        raise CodegenError(
            f"function '{fun.name()}' has inputs {fun.name_in()} and outputs {fun.name_out()}; "
            f"the export needs inputs {list(INPUT_NAMES)} and outputs {list(OUTPUT_NAMES)} "
            "(see studio.controllers.base)"
        )
    for name in ("r", "y"):
        if fun.numel_in(name) != 1:
            raise CodegenError(f"input '{name}' of '{fun.name()}' must be scalar")
    if fun.numel_out("u") != 1:
        raise CodegenError(f"output 'u' of '{fun.name()}' must be scalar")
    if fun.numel_out("state_next") != fun.numel_in("state"):
        raise CodegenError(
            f"output 'state_next' of '{fun.name()}' has {fun.numel_out('state_next')} entries "
            f"but input 'state' has {fun.numel_in('state')}"
        )
    if not fun.is_a("SXFunction"):
        try:
            fun = fun.expand()
        except RuntimeError as err:
            raise CodegenError(
                f"function '{fun.name()}' cannot be expanded to SX for export: "
                f"{str(err).splitlines()[0]}"
            ) from None
    if fun.has_free():
        raise CodegenError(f"function '{fun.name()}' has free symbols; make them inputs")
    for k in range(fun.n_instructions()):
        if fun.instruction_id(k) == ca.OP_CALL:
            raise CodegenError(
                f"function '{fun.name()}' calls other functions; build it with inlined calls"
            )
    dense = all(fun.sparsity_in(i).is_dense() for i in range(fun.n_in())) and all(
        fun.sparsity_out(i).is_dense() for i in range(fun.n_out())
    )
    if not dense or any(fun.size2_in(i) != 1 for i in range(fun.n_in())):
        syms = [ca.SX.sym(n, fun.numel_in(n)) for n in INPUT_NAMES]
        outs = fun.call({n: ca.reshape(s, fun.size_in(n)) for n, s in zip(INPUT_NAMES, syms)})
        fun = ca.Function(
            fun.name(),
            syms,
            [ca.vec(ca.densify(outs[n])) for n in OUTPUT_NAMES],
            list(INPUT_NAMES),
            list(OUTPUT_NAMES),
        )
    return fun


def _matching_brace(text: str, open_pos: int) -> int:
    depth = 0
    for i in range(open_pos, len(text)):
        if text[i] == "{":
            depth += 1
        elif text[i] == "}":
            depth -= 1
            if depth == 0:
                return i
    raise CodegenError("unbalanced braces in the CasADi-generated kernel")


def _collapse_c99_branches(text: str) -> str:
    # CasADi's helpers carry "#if __STDC_VERSION__ < 199901L / #else" branches.  Pick one branch
    # now so the module computes the same thing whatever standard the DSP compiler is set to:
    # the pre-C99 branch when it is plain arithmetic (fabs, fmin, fmax: exact, no library call),
    # else the C99 library call (hypot, log1p, expm1: as accurate as CasADi's own evaluation).
    pattern = re.compile(
        r"(?:/\* Pre-c99 compatibility \*/\n)?#if __STDC_VERSION__ < 199901L\n(.*?)#else\n(.*?)"
        r"#endif\n",
        re.S,
    )

    def pick(m: re.Match) -> str:
        pre, c99 = m.group(1), m.group(2)
        return pre if re.search(r"\w\s*\(", pre) is None else c99

    return pattern.sub(pick, text)


#: CasADi's SX code uses a real work variable directly as a truth value in ``if_else`` (``(a?b:0)``)
#: and the logical operations (``(a&&b)``, ``(a||b)``, ``(!a)``); clang's -Wfloat-conversion
#: rejects a floating-point value in a boolean context.  ``a!=0`` is the same test (NaN counts as
#: true in both, as in the float32 evaluator).
_TRUTH_TESTS = (
    (re.compile(r"\((a\d+)\?"), r"(\1!=0?"),
    (re.compile(r"\((a\d+)&&(a\d+)\)"), r"(\1!=0&&\2!=0)"),
    (re.compile(r"\((a\d+)\|\|(a\d+)\)"), r"(\1!=0||\2!=0)"),
    (re.compile(r"\(!(a\d+)\)"), r"(\1==0)"),
)


def _explicit_truth_tests(body: str) -> str:
    """Rewrite CasADi's implicit truth tests of reals as comparisons with zero."""
    for pattern, repl in _TRUTH_TESTS:
        body = pattern.sub(repl, body)
    return body


def generate_kernel(fun: ca.Function, prefix: str, precision: str) -> tuple[str, tuple[str, ...]]:
    """C text of the CasADi kernel, cleaned for embedding in the module.

    Parameters
    ----------
    fun : casadi.Function
        The prepared SX function (see :func:`prepare_function`).
    prefix : str
        Symbol prefix; CasADi's internal symbols become ``<prefix>_kernel_...``.
    precision : {"float", "double"}
        ``casadi_real`` type; float also runs :func:`studio.codegen.floatify.floatify`.

    Returns
    -------
    kernel : str
        Preamble (macros, static helpers) and the static function ``casadi_f0``.
    warnings : tuple of str
        Notes from the single-precision rewrite.
    """
    real = precision
    opts = {
        "casadi_real": real,
        "casadi_int": "int",  # no long long in C89
        "with_header": False,
        "with_export": False,
        "verbose": False,
        # C89 has neither INFINITY nor NAN.
        "infinity": "((float)HUGE_VAL)" if precision == "float" else "HUGE_VAL",
        "nan": "(casadi_inf-casadi_inf)",
    }
    cg = ca.CodeGenerator(f"{prefix}_kernel", opts)
    cg.add(fun)
    text = cg.dump()

    start = text.find("static int casadi_f0(")
    wrapper = re.search(
        rf"^(?:CASADI_SYMBOL_EXPORT\s+)?int\s+{re.escape(fun.name())}\s*\(", text, re.M
    )
    if start < 0 or wrapper is None or wrapper.start() < start:
        raise CodegenError(
            f"unexpected layout of CasADi {ca.__version__}'s generated code; cannot find the "
            "kernel function"
        )
    preamble, body = text[:start], text[start : wrapper.start()].rstrip() + "\n"

    # Drop what only the dynamic-library interface needs: version and size queries, sparsity
    # patterns (unused statics would trip -Wunused under -Werror).
    preamble = re.sub(
        r"/\* Configuration this file was compiled with \*/\n.*?_casadi_real_size\(void\)[^\n]*\n",
        "",
        preamble,
        flags=re.S,
    )
    preamble = re.sub(r"static const casadi_int casadi_s\d+\[\d+\] = \{[^}]*\};\n", "", preamble)
    preamble = re.sub(r"#define casadi_s\d+ CASADI_PREFIX\(s\d+\)\n", "", preamble)
    # One fixed prefix: a project-wide -DCASADI_CODEGEN_PREFIX must not rename this module's
    # internals (two exported modules in one program would then collide).
    preamble = re.sub(
        r"#ifdef CASADI_CODEGEN_PREFIX\n.*?#else\n\s*(#define CASADI_PREFIX\(ID\)[^\n]*\n)#endif\n",
        r"\1",
        preamble,
        flags=re.S,
    )
    for macro in ("casadi_real", "casadi_int"):
        preamble = re.sub(
            rf"#ifndef {macro}\n#define {macro} ([^\n]+)\n#endif\n",
            rf"#undef {macro}\n#define {macro} \1\n",
            preamble,
        )
    # CasADi's helpers (casadi_fmax, casadi_sq, ...) are external by default; here they are
    # internal to the module.
    preamble = re.sub(r"^((?:const )?(?:casadi_real|casadi_int|void|int)\s*\*?\s*casadi_\w+\()",
                      r"static \1", preamble, flags=re.M)
    preamble = _collapse_c99_branches(preamble)
    preamble = re.sub(r"\n{3,}", "\n\n", preamble)

    # The kernel of an SX function works on local scalars; the work-vector arguments exist only
    # for CasADi's calling convention and are passed as null.
    brace = body.index("{")
    close = _matching_brace(body, brace)
    inner = body[brace + 1 : close]
    if re.search(r"\b(iw|w|mem)\b", inner):
        raise CodegenError(
            f"the kernel of '{fun.name()}' uses CasADi work vectors; only SX functions without "
            "calls are supported"
        )
    body = (
        body[: brace + 1]
        + "\n  /* Work vectors are unused by an SX kernel. */\n"
        + "  (void)iw; (void)w; (void)mem;\n  {"
        + inner
        + "  }\n}\n"
        + body[close + 1 :]
    )
    body = _explicit_truth_tests(body)
    kernel = preamble.rstrip() + "\n\n" + body
    warnings: tuple[str, ...] = ()
    if precision == "float":
        result = floatify(kernel)
        kernel, warnings = result.source, result.warnings
    return kernel, warnings


def export_controller(
    fun: ca.Function,
    p: np.ndarray,
    state0: np.ndarray,
    prefix: str,
    out_dir: Path,
    precision: str,
    u_min_V: float,
    u_max_V: float,
    description: str = "",
    *,
    Ts_s: float | None = None,
    input_limit_m: float | None = None,
    input_limit_reason: str | None = None,
) -> ExportResult:
    """Write the C module of a controller, its host harness and its DSK skeleton.

    Parameters
    ----------
    fun : casadi.Function
        The controller step function ``step(state, r, y, p) -> (u, state_next)``
        (:meth:`studio.controllers.base.Controller.function`); r, y in m, u in V.
    p : numpy.ndarray
        Parameter vector fixed into the module, length ``fun.numel_in("p")`` (the controller's
        SI units).
    state0 : numpy.ndarray
        Initial state, length ``fun.numel_in("state")``.
    prefix : str
        C identifier prefixing every symbol (``<prefix>_init``, ``<prefix>_step``,
        ``<prefix>_state``) and naming the files; lower case recommended.
    out_dir : pathlib.Path
        Directory to write into (created if needed).
    precision : {"float", "double"}
        Arithmetic of the module.  ``"float"`` contains no double operation at all.
    u_min_V, u_max_V : float
        Output limits in V that ``<prefix>_step`` clamps to.
    description : str, optional
        Text for the file headers (what the controller is, where it came from).
    Ts_s : float, optional
        Control period in s, written to the header and used by the DSK skeleton's timer.
    input_limit_m : float, optional
        Largest ``|r_m|`` and ``|y_m|`` in m the step accepts (rounded to the precision); beyond
        it a sample is rejected like a NaN.  Default :data:`DEFAULT_INPUT_LIMIT_M`;
        :func:`studio.codegen.design.input_limit` derives one from a problem's sensor range.
    input_limit_reason : str, optional
        Why that limit, one or two sentences for the header (default: the fixed bound's reason).

    Returns
    -------
    ExportResult
        Paths and the data the module was made from.

    Raises
    ------
    CodegenError
        For a bad prefix, precision, limits, signature or non-finite values.

    Examples
    --------
    >>> res = export_controller(ctrl.function(), ctrl.param_vector(), ctrl.init(),  # doctest: +SKIP
    ...                         "pid", Path("build/c"), "float", -20.0, 100.0)
    """
    if not isinstance(prefix, str) or not _IDENT.match(prefix):
        raise CodegenError(
            f"prefix {prefix!r} is not a C identifier; use letters, digits and '_', starting "
            "with a letter"
        )
    if prefix.lower().startswith("casadi"):
        raise CodegenError(f"prefix {prefix!r} would clash with CasADi's symbols; choose another")
    if precision not in PRECISIONS:
        raise CodegenError(f"precision {precision!r} unknown; use 'float' or 'double'")
    u_min_V, u_max_V = float(u_min_V), float(u_max_V)
    if not (np.isfinite(u_min_V) and np.isfinite(u_max_V) and u_min_V < u_max_V):
        raise CodegenError(
            f"voltage limits [{u_min_V}, {u_max_V}] V must be finite with u_min_V < u_max_V"
        )
    if Ts_s is not None and not (np.isfinite(Ts_s) and Ts_s > 0):
        raise CodegenError(f"Ts_s={Ts_s} must be a positive period in s")
    if input_limit_m is None:
        input_limit_m = DEFAULT_INPUT_LIMIT_M
        input_limit_reason = input_limit_reason or DEFAULT_INPUT_LIMIT_REASON
    input_limit_reason = input_limit_reason or "Set at export (input_limit_m)."
    input_limit_m = float(input_limit_m)
    real_max = float(np.finfo(np.float32 if precision == "float" else np.float64).max)
    if not (np.isfinite(input_limit_m) and 0 < input_limit_m <= real_max):
        raise CodegenError(f"input_limit_m={input_limit_m} must be a positive bound in m, at most "
                           f"{real_max:g} in {precision}")

    fun = prepare_function(fun)
    n_state = fun.numel_in("state")
    n_param = fun.numel_in("p")
    p = np.asarray(p, dtype=float).ravel()
    state0 = np.asarray(state0, dtype=float).ravel()
    if p.size != n_param:
        raise CodegenError(f"p has {p.size} entries but '{fun.name()}' takes {n_param}")
    if state0.size != n_state:
        raise CodegenError(
            f"state0 has {state0.size} entries but '{fun.name()}' has a state of {n_state}"
        )
    for name, arr in (("p", p), ("state0", state0)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise CodegenError(f"{name}[{bad[0]}] = {arr[bad[0]]} is not finite")
        if precision == "float":
            with np.errstate(over="ignore"):  # reported as an error just below
                big = np.flatnonzero(~np.isfinite(arr.astype(np.float32)))
            if big.size:
                raise CodegenError(
                    f"{name}[{big[0]}] = {arr[big[0]]} overflows single precision; "
                    "rescale the controller or export in double"
                )

    kernel, warnings = generate_kernel(fun, prefix, precision)
    warnings = list(warnings)
    if precision == "float":
        for name, arr in (("p", p), ("state0", state0)):
            tiny = np.flatnonzero((arr != 0) & (arr.astype(np.float32) == 0))
            if tiny.size:
                warnings.append(f"{name}[{tiny[0]}] = {arr[tiny[0]]} underflows to 0 in float")
    guard = f"{prefix.upper()}_HAVE_C99_MATH"
    decls = math_declarations(kernel, precision, guard)

    # Zero volts is the stage at rest; if the limits exclude it the nearest limit is used.
    u_safe = min(max(0.0, u_min_V), u_max_V)
    u_safe_desc = "0 V" if u_safe == 0.0 else f"{u_safe:g} V (the limit nearest 0 V)"
    first_line = description.strip().splitlines()[0] if description.strip() else ""
    title = first_line or f"controller '{fun.name()}' exported to C"
    lines = [ln.rstrip().replace("*/", "* /") for ln in description.strip().splitlines()]
    desc_block = (" *\n" + "".join(f" * {ln}\n" if ln else " *\n" for ln in lines)) if lines else ""
    state_len = max(n_state, 1)
    real = precision
    subs = {
        "prefix": prefix,
        "PREFIX": prefix.upper(),
        "title": title.replace("*/", "* /"),
        "description_block": desc_block,
        "studio_version": studio.__version__,
        "casadi_version": ca.__version__,
        "fun_name": fun.name(),
        "precision": precision,
        "real": real,
        "n_state": str(n_state),
        "n_param": str(n_param),
        "state_len": str(state_len),
        "param_len": str(max(n_param, 1)),
        "u_min_lit": _literal(u_min_V, precision),
        "u_max_lit": _literal(u_max_V, precision),
        "u_safe_lit": _literal(u_safe, precision),
        "u_safe_desc": u_safe_desc,
        "ts_define": (
            f"/* Control period in s the controller was designed for. */\n"
            f"#define {prefix.upper()}_TS_S {_literal(Ts_s, precision)}\n"
            if Ts_s is not None
            else ""
        ),
        "float_note": (
            "\n * Single precision throughout: float literals and the C99 float math functions,\n"
            " * no double operation (checked with -Wdouble-promotion -Wfloat-conversion)."
            if precision == "float"
            else ""
        ),
        "math_decls": decls,
        "kernel": kernel.rstrip() + "\n",
        "p_values": _array_body(p, precision, max(n_param, 1)),
        "state0_values": _array_body(state0, precision, state_len),
        "REAL_MAX": "FLT_MAX" if precision == "float" else "DBL_MAX",
        "REAL_MIN": "FLT_MIN" if precision == "float" else "DBL_MIN",
        "input_limit_lit": _literal(input_limit_m, precision),
        "input_limit_reason": _comment_lines(input_limit_reason),
        "reset_after": str(RESET_AFTER),
        "sz_arg": str(fun.sz_arg()),
        "sz_res": str(fun.sz_res()),
        "i_state": str(fun.index_in("state")),
        "i_r": str(fun.index_in("r")),
        "i_y": str(fun.index_in("y")),
        "i_p": str(fun.index_in("p")),
        "i_u": str(fun.index_out("u")),
        "i_state_next": str(fun.index_out("state_next")),
        "print_digits": "9" if precision == "float" else "17",
        "real_cast": "(float)" if precision == "float" else "",
        "sample_rate_Hz": f"{1.0 / Ts_s:.0f}UL" if Ts_s is not None else "10000UL",
        "ts_comment": (
            f"1/Ts of the design (Ts = {Ts_s:g} s)" if Ts_s is not None
            else "placeholder (no period given at export), set 1/Ts of the design"
        ),
    }

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {
        f"{prefix}.h": "module.h.in",
        f"{prefix}.c": "module.c.in",
        "main.c": "main.c.in",
        "dsk6713_main.c": "dsk6713_main.c.in",
    }
    texts = {name: _template(tmpl).substitute(subs) for name, tmpl in files.items()}
    if precision == "float":
        for name in (f"{prefix}.h", f"{prefix}.c"):
            uses = find_double_usage(texts[name])
            if uses:
                raise CodegenError(
                    f"{name}: double arithmetic left in the float module ({uses[0]}); "
                    "please report this with the controller"
                )
    for name, text in texts.items():
        (out_dir / name).write_text(text)

    return ExportResult(
        prefix=prefix,
        precision=precision,
        out_dir=out_dir,
        header=out_dir / f"{prefix}.h",
        source=out_dir / f"{prefix}.c",
        harness=out_dir / "main.c",
        dsk_main=out_dir / "dsk6713_main.c",
        fun=fun,
        p=p.copy(),
        state0=state0.copy(),
        u_min_V=u_min_V,
        u_max_V=u_max_V,
        n_state=n_state,
        n_instructions=fun.n_instructions(),
        description=description,
        warnings=tuple(dict.fromkeys(warnings)),
        Ts_s=None if Ts_s is None else float(Ts_s),
        input_limit_m=input_limit_m,
        reset_after=RESET_AFTER,
    )
