"""Turn CasADi's generated C into single-precision C, and check that no double is left.

CasADi's code generator writes its constants as double literals (``1.0000000000000001e-01``,
``2.``) and calls the double functions of ``<math.h>`` (``sqrt``, ``tanh``) whatever
``casadi_real`` is.  On the TMS320C6713 a double operation costs several times a float one, and on
a single-precision FPU (Cortex-M4) it becomes a software call, so the float build rewrites both:

- every floating literal becomes the nearest float, written so it reads back exactly
  (``0.1f``), rounded once from CasADi's double value -- the same value
  :mod:`studio.codegen.float32_eval` uses;
- every math call becomes its C99 single-precision twin (``sqrtf``, ``tanhf``, ``powf`` ...).

C89's ``<math.h>`` declares only the double functions; :func:`math_declarations` writes the
prototypes of the others, which every runtime we target provides (glibc, newlib, TI's C6000 RTS).

:func:`find_double_usage` is the automated check that goes with the compiler's
``-Wdouble-promotion -Wfloat-conversion``: it scans a source, comments and strings removed, for
double literals, double math calls, the ``double`` keyword and uncast ``HUGE_VAL``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

#: Math functions CasADi may call, with their number of arguments.
MATH_FUNCTIONS: dict[str, int] = {
    "sqrt": 1, "fabs": 1, "exp": 1, "log": 1, "log10": 1, "sin": 1, "cos": 1, "tan": 1,
    "asin": 1, "acos": 1, "atan": 1, "sinh": 1, "cosh": 1, "tanh": 1, "floor": 1, "ceil": 1,
    "erf": 1, "erfc": 1, "log1p": 1, "expm1": 1, "asinh": 1, "acosh": 1, "atanh": 1,
    "cbrt": 1, "round": 1, "trunc": 1, "exp2": 1, "log2": 1,
    "pow": 2, "atan2": 2, "fmod": 2, "hypot": 2, "copysign": 2, "remainder": 2,
    "fmax": 2, "fmin": 2,
}

#: The double functions that C89's ``<math.h>`` declares (ISO/IEC 9899:1990, 7.5).
C89_MATH: frozenset[str] = frozenset(
    "acos asin atan atan2 ceil cos cosh exp fabs floor fmod log log10 pow sin sinh sqrt tan "
    "tanh".split()
)

_NAMES = "|".join(sorted(MATH_FUNCTIONS, key=len, reverse=True))
# A call of a double math function: the name not preceded by an identifier character.
_DOUBLE_CALL = re.compile(rf"(?<![\w.])({_NAMES})\s*\(")
_FLOAT_CALL = re.compile(rf"(?<![\w.])({_NAMES})f\s*\(")
# A C floating constant (decimal; CasADi writes no hex floats), with its optional suffix.
_FLOAT_LITERAL = re.compile(
    r"(?<![\w.])"
    r"((?:\d+\.\d*|\.\d+)(?:[eE][+-]?\d+)?|\d+[eE][+-]?\d+)"
    r"([fFlL]?)(?![\w.])"
)
_HUGE_VAL = re.compile(r"(\(\s*float\s*\)\s*)?\bHUGE_VAL\b")


@dataclass(frozen=True)
class FloatifyResult:
    """Single-precision source and what the rewrite noticed.

    Attributes
    ----------
    source : str
        The rewritten C source.
    warnings : tuple of str
        Constants that overflow to infinity or underflow to zero in single precision.
    n_literals, n_calls : int
        How many literals and math calls were rewritten.
    """

    source: str
    warnings: tuple[str, ...]
    n_literals: int
    n_calls: int


@dataclass(frozen=True)
class DoubleUse:
    """One place where a source still computes in double.

    Attributes
    ----------
    line : int
        1-based line number.
    kind : str
        ``"literal"``, ``"call"``, ``"keyword"`` or ``"HUGE_VAL"``.
    text : str
        The offending token.
    """

    line: int
    kind: str
    text: str

    def __str__(self) -> str:
        return f"line {self.line}: double {self.kind} '{self.text}'"


def strip_comments_and_strings(source: str) -> str:
    """Blank out C comments, string and character literals, keeping line numbers.

    Parameters
    ----------
    source : str
        C source text.

    Returns
    -------
    str
        The same text with comment and literal characters replaced by spaces (newlines kept), so
        that a scan does not trip over a number in a comment.
    """
    out = []
    i, n = 0, len(source)
    while i < n:
        c = source[i]
        if source.startswith("/*", i):
            j = source.find("*/", i + 2)
            j = n if j < 0 else j + 2
            out.append(re.sub(r"[^\n]", " ", source[i:j]))
            i = j
        elif source.startswith("//", i):
            j = source.find("\n", i)
            j = n if j < 0 else j
            out.append(" " * (j - i))
            i = j
        elif c in "\"'":
            j = i + 1
            while j < n and source[j] != c:
                j += 2 if source[j] == "\\" else 1
            j = min(j + 1, n)
            out.append(c + re.sub(r"[^\n]", " ", source[i + 1 : j - 1]) + c)
            i = j
        else:
            out.append(c)
            i += 1
    return "".join(out)


def c_float_literal(value: float) -> str:
    """The shortest C float literal that reads back as ``np.float32(value)``.

    Parameters
    ----------
    value : float
        A finite value (any unit) whose float32 rounding is finite.

    Returns
    -------
    str
        E.g. ``"0.1f"``, ``"-20.0f"``, ``"1e-05f"``; negative values carry their sign, so wrap
        the literal in parentheses where an operator could precede it.
    """
    with np.errstate(over="ignore"):
        v32 = np.float32(value)
    if not np.isfinite(v32):
        raise ValueError(f"{value!r} is not finite in single precision")
    text = str(v32)  # numpy prints the shortest string that round-trips in float32
    if "." not in text and "e" not in text:
        text += ".0"
    return text + "f"


def c_double_literal(value: float) -> str:
    """The shortest C double literal that reads back as ``value``.

    Parameters
    ----------
    value : float
        A finite value (any unit).

    Returns
    -------
    str
        E.g. ``"0.1"``, ``"-20.0"``, ``"1e-05"``.
    """
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{value!r} is not finite")
    return repr(value)


def floatify(source: str) -> FloatifyResult:
    """Rewrite CasADi-generated C for single precision.

    Parameters
    ----------
    source : str
        C source generated with ``casadi_real`` set to ``float``.

    Returns
    -------
    FloatifyResult
        The source with float literals and single-precision math calls.

    Notes
    -----
    Comments and string literals are left untouched.  Each literal is parsed as the double CasADi
    meant and rounded once to float32; reading the 17-digit decimal directly as a float could, in
    rare cases, round differently from the float32 evaluator's ``np.float32(constant)``.
    """
    mask = strip_comments_and_strings(source)
    warnings: list[str] = []
    edits: list[tuple[int, int, str]] = []
    n_literals = 0
    for m in _FLOAT_LITERAL.finditer(mask):
        digits, suffix = m.group(1), m.group(2)
        if suffix in ("f", "F"):
            continue
        value = float(digits)
        with np.errstate(over="ignore"):  # overflow is reported below, not warned about
            v32 = np.float32(value)
        if not np.isfinite(v32):
            warnings.append(f"constant {digits} overflows single precision; written as infinity")
            replacement = "((float)HUGE_VAL)"
        else:
            if value != 0.0 and v32 == 0.0:
                warnings.append(f"constant {digits} underflows to 0 in single precision")
            replacement = c_float_literal(value)
        edits.append((m.start(), m.end(), replacement))
        n_literals += 1
    n_calls = 0
    for m in _DOUBLE_CALL.finditer(mask):
        edits.append((m.start(1), m.end(1), m.group(1) + "f"))
        n_calls += 1
    out = source
    for start, end, text in sorted(edits, reverse=True):
        out = out[:start] + text + out[end:]
    return FloatifyResult(out, tuple(dict.fromkeys(warnings)), n_literals, n_calls)


def find_double_usage(source: str) -> list[DoubleUse]:
    """Find every remaining use of double precision in a single-precision C source.

    Parameters
    ----------
    source : str
        C source (or header) of a float build.

    Returns
    -------
    list of DoubleUse
        Double literals (no ``f`` suffix), calls of the double math functions, the ``double``
        keyword and ``HUGE_VAL`` not cast to ``float``.  Empty for a clean float build.
    """
    mask = strip_comments_and_strings(source)
    found: list[DoubleUse] = []

    def line_of(pos: int) -> int:
        return mask.count("\n", 0, pos) + 1

    for m in _FLOAT_LITERAL.finditer(mask):
        if m.group(2) not in ("f", "F"):
            found.append(DoubleUse(line_of(m.start()), "literal", m.group(0)))
    for m in _DOUBLE_CALL.finditer(mask):
        found.append(DoubleUse(line_of(m.start()), "call", m.group(1)))
    for m in re.finditer(r"\b(double|long\s+double)\b", mask):
        found.append(DoubleUse(line_of(m.start()), "keyword", m.group(1)))
    for m in _HUGE_VAL.finditer(mask):
        if not m.group(1):
            found.append(DoubleUse(line_of(m.start()), "HUGE_VAL", "HUGE_VAL"))
    return sorted(found, key=lambda d: d.line)


def math_functions_used(source: str, precision: str) -> list[str]:
    """Names of the ``<math.h>`` functions a source calls.

    Parameters
    ----------
    source : str
        C source.
    precision : {"float", "double"}
        Which family to look for (``sqrtf`` or ``sqrt``).

    Returns
    -------
    list of str
        Sorted function names as called (``"sqrtf"``, ...).
    """
    mask = strip_comments_and_strings(source)
    if precision == "float":
        return sorted({m.group(1) + "f" for m in _FLOAT_CALL.finditer(mask)})
    return sorted({m.group(1) for m in _DOUBLE_CALL.finditer(mask)})


def math_declarations(source: str, precision: str, guard_macro: str) -> str:
    """Prototypes for the math functions a source calls that C89's ``<math.h>`` lacks.

    Parameters
    ----------
    source : str
        C source that will include ``<math.h>``.
    precision : {"float", "double"}
        ``"float"`` declares the used ``...f`` functions, ``"double"`` the used C99 ones.
    guard_macro : str
        A macro that, when defined, skips the prototypes (for a runtime whose ``<math.h>``
        already declares them in a way that clashes, e.g. as macros).

    Returns
    -------
    str
        A preprocessor-guarded block of ``extern`` prototypes, or ``""`` when none is needed.
    """
    real = "float" if precision == "float" else "double"
    names = [
        n for n in math_functions_used(source, precision)
        if precision == "float" or n not in C89_MATH
    ]
    if not names:
        return ""
    lines = [
        "/* C89's <math.h> declares only the double functions of C89; these are C99 but present in",
        "   every runtime targeted (glibc, newlib, TI C6000 RTS).  Define " + guard_macro,
        "   if the runtime's <math.h> already provides them. */",
        f"#if !defined({guard_macro}) && "
        "(!defined(__STDC_VERSION__) || __STDC_VERSION__ < 199901L)",
    ]
    for n in names:
        base = n[:-1] if precision == "float" else n
        args = ", ".join([real] * MATH_FUNCTIONS[base])
        lines.append(f"extern {real} {n}({args});")
    lines.append("#endif")
    return "\n".join(lines) + "\n"
