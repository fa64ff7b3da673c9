"""An independent single-precision evaluator of a CasADi SX function.

The float C build is checked against this oracle, not against CasADi's own (double) evaluation:
the evaluator walks the function's algorithm (``Function.n_instructions``, ``instruction_id``,
``instruction_input``, ``instruction_output``, ``instruction_constant``) and performs every
operation in numpy float32, in the order the generated C performs it, so a correct float build
agrees with it to the last few ulp (the only differences left are the libm implementations of the
transcendental functions).

Operations follow the C that CasADi generates for a C89 target, which is what the exported module
compiles: ``fabs``, ``fmin`` and ``fmax`` are the ternaries ``x>0 ? x : -x``, ``x<y ? x : y``,
``x>y ? x : y`` (they differ from C99's ``fmin``/``fmax`` only for NaN operands), comparisons
yield 0 or 1, and ``if_else_zero(c, x)`` is ``c ? x : 0``.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from studio.codegen.errors import CodegenError

_F = np.float32
_ZERO = _F(0.0)
_ONE = _F(1.0)


def _erf(x):
    from scipy.special import erf  # scipy's float32 loop: correctly rounded in practice

    return _F(erf(_F(x)))


def _sign(x):
    return _F(-1.0) if x < 0 else (_ONE if x > 0 else x)


def _remainder(x, y):
    # IEEE remainder is exact, so computing it in double and rounding loses nothing.
    try:
        return _F(math.remainder(float(x), float(y)))
    except ValueError:
        return _F(np.nan)


_UNARY = {
    ca.OP_NEG: lambda x: -x,
    ca.OP_SQ: lambda x: x * x,
    ca.OP_TWICE: lambda x: x + x,
    ca.OP_INV: lambda x: _ONE / x,
    ca.OP_SQRT: np.sqrt,
    ca.OP_EXP: np.exp,
    ca.OP_LOG: np.log,
    ca.OP_SIN: np.sin,
    ca.OP_COS: np.cos,
    ca.OP_TAN: np.tan,
    ca.OP_ASIN: np.arcsin,
    ca.OP_ACOS: np.arccos,
    ca.OP_ATAN: np.arctan,
    ca.OP_SINH: np.sinh,
    ca.OP_COSH: np.cosh,
    ca.OP_TANH: np.tanh,
    ca.OP_ASINH: np.arcsinh,
    ca.OP_ACOSH: np.arccosh,
    ca.OP_ATANH: np.arctanh,
    ca.OP_LOG1P: np.log1p,
    ca.OP_EXPM1: np.expm1,
    ca.OP_FLOOR: np.floor,
    ca.OP_CEIL: np.ceil,
    ca.OP_ERF: _erf,
    ca.OP_FABS: lambda x: x if x > 0 else -x,
    ca.OP_SIGN: _sign,
    ca.OP_NOT: lambda x: _F(x == 0),
    ca.OP_ASSIGN: lambda x: x,
}

_BINARY = {
    ca.OP_ADD: lambda x, y: x + y,
    ca.OP_SUB: lambda x, y: x - y,
    ca.OP_MUL: lambda x, y: x * y,
    ca.OP_DIV: lambda x, y: x / y,
    ca.OP_POW: np.power,
    ca.OP_CONSTPOW: np.power,
    ca.OP_FMIN: lambda x, y: x if x < y else y,
    ca.OP_FMAX: lambda x, y: x if x > y else y,
    ca.OP_FMOD: np.fmod,
    ca.OP_REMAINDER: _remainder,
    ca.OP_ATAN2: np.arctan2,
    ca.OP_HYPOT: np.hypot,
    ca.OP_COPYSIGN: np.copysign,
    ca.OP_LT: lambda x, y: _F(x < y),
    ca.OP_LE: lambda x, y: _F(x <= y),
    ca.OP_EQ: lambda x, y: _F(x == y),
    ca.OP_NE: lambda x, y: _F(x != y),
    # C's && and || treat NaN as true, as does "x != 0".
    ca.OP_AND: lambda x, y: _F(x != 0 and y != 0),
    ca.OP_OR: lambda x, y: _F(x != 0 or y != 0),
    ca.OP_IF_ELSE_ZERO: lambda c, x: x if c != 0 else _ZERO,
}


#: operations written out as Python expressions on float32 scalars in the compiled program (the
#: same expression as the table's lambda, so the same result); the others call the table's entry
_INLINE = {
    ca.OP_NEG: "-{0}", ca.OP_SQ: "{0} * {0}", ca.OP_TWICE: "{0} + {0}", ca.OP_INV: "ONE / {0}",
    ca.OP_FABS: "({0} if {0} > 0 else -{0})", ca.OP_NOT: "F({0} == 0)", ca.OP_ASSIGN: "{0}",
    ca.OP_ADD: "{0} + {1}", ca.OP_SUB: "{0} - {1}", ca.OP_MUL: "{0} * {1}", ca.OP_DIV: "{0} / {1}",
    ca.OP_FMIN: "({0} if {0} < {1} else {1})", ca.OP_FMAX: "({0} if {0} > {1} else {1})",
    ca.OP_LT: "F({0} < {1})", ca.OP_LE: "F({0} <= {1})", ca.OP_EQ: "F({0} == {1})",
    ca.OP_NE: "F({0} != {1})", ca.OP_AND: "F({0} != 0 and {1} != 0)",
    ca.OP_OR: "F({0} != 0 or {1} != 0)", ca.OP_IF_ELSE_ZERO: "({1} if {0} != 0 else ZERO)",
}


def _compile_program(prog, name: str):
    """The program as one Python function ``run(ins, outs)`` of straight-line statements.

    Interpreting the instruction list costs a dispatch per operation, several times the float32
    operation itself; the straight-line function performs the same operations on the same
    float32 scalars in the same order (so the same results) without it.
    """
    env = {"F": _F, "ZERO": _ZERO, "ONE": _ONE}
    lines = ["def run(ins, outs):"]
    for k, (op, f, o, a) in enumerate(prog):
        if op == ca.OP_CONST:
            env[f"c{k}"] = a
            lines.append(f"    w{o} = c{k}")
        elif op == ca.OP_INPUT:
            lines.append(f"    w{o[0]} = ins[{f[0]}][{f[1]}]")
        elif op == ca.OP_OUTPUT:
            lines.append(f"    outs[{o[0]}][{o[1]}] = w{f[0]}")
        else:
            args = [f"w{i}" for i in ((a,) if op in _UNARY else a)]
            if op in _INLINE:
                lines.append(f"    w{o} = " + _INLINE[op].format(*args))
            else:  # a library function: its result converted as the interpreter does
                env[f"f{k}"] = f
                lines.append(f"    v = f{k}({', '.join(args)})")
                lines.append(f"    w{o} = v if type(v) is F else F(v)")
    lines.append("    return outs")
    code = compile("\n".join(lines) + "\n", f"<float32 program of {name}>", "exec")
    exec(code, env)  # noqa: S102 - the program's own generated statements, no user input
    return env["run"]


def _op_names() -> dict[int, str]:
    return {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}


class Float32Evaluator:
    """Evaluate a CasADi SX function in IEEE single precision.

    Parameters
    ----------
    fun : casadi.Function
        An SX function (an MX function is expanded first).  Inputs and outputs may have any
        sparsity; values are exchanged as dense column-major vectors of the nonzeros.

    Examples
    --------
    >>> import casadi as ca
    >>> x = ca.SX.sym("x")
    >>> f = ca.Function("f", [x], [ca.sqrt(x) + 0.1])
    >>> Float32Evaluator(f)(2.0)[0]
    array([1.5142136], dtype=float32)
    """

    def __init__(self, fun: ca.Function):
        if not fun.is_a("SXFunction"):
            try:
                fun = fun.expand()
            except RuntimeError as err:
                raise CodegenError(
                    f"cannot expand function '{fun.name()}' to SX for float32 evaluation: {err}"
                ) from None
        if fun.has_free():
            raise CodegenError(f"function '{fun.name()}' has free symbols; make them inputs")
        self.fun = fun
        self._nnz_in = [fun.nnz_in(i) for i in range(fun.n_in())]
        self._nnz_out = [fun.nnz_out(i) for i in range(fun.n_out())]
        names = _op_names()
        prog = []
        for k in range(fun.n_instructions()):
            op = fun.instruction_id(k)
            i = fun.instruction_input(k)
            o = fun.instruction_output(k)
            if op == ca.OP_CONST:
                prog.append((op, None, o[0], _F(fun.instruction_constant(k))))
            elif op in (ca.OP_INPUT, ca.OP_OUTPUT):
                prog.append((op, i, o, None))
            elif op in _UNARY:
                prog.append((op, _UNARY[op], o[0], i[0]))
            elif op in _BINARY:
                prog.append((op, _BINARY[op], o[0], (i[0], i[1])))
            else:
                raise CodegenError(
                    f"operation {names.get(op, op)} in '{fun.name()}' is not supported by the "
                    "float32 evaluator"
                )
        self._prog = prog
        self._sz_w = fun.sz_w()
        self._run = _compile_program(prog, fun.name())

    def __call__(self, *args) -> list[np.ndarray]:
        """Evaluate the function.

        Parameters
        ----------
        *args : array_like
            One value per function input (scalars or arrays with the input's nonzeros); each is
            rounded to float32 first, as a float C caller would.

        Returns
        -------
        list of numpy.ndarray
            One float32 vector of nonzeros per function output.
        """
        if len(args) != len(self._nnz_in):
            raise CodegenError(
                f"'{self.fun.name()}' takes {len(self._nnz_in)} inputs, got {len(args)}"
            )
        ins = []
        for k, (a, n) in enumerate(zip(args, self._nnz_in)):
            v = np.asarray(a, dtype=np.float64).ravel(order="F").astype(np.float32)
            if v.size != n:
                raise CodegenError(
                    f"input {k} ('{self.fun.name_in(k)}') needs {n} values, got {v.size}"
                )
            ins.append(v)
        outs = [np.zeros(n, dtype=np.float32) for n in self._nnz_out]
        # Overflow, NaN and division by zero follow IEEE silently, as they do in the C build.
        with np.errstate(all="ignore"):
            self._run(ins, outs)
        return outs


def evaluate_float32(fun: ca.Function, *args) -> list[np.ndarray]:
    """Evaluate ``fun`` once in single precision (see :class:`Float32Evaluator`).

    Parameters
    ----------
    fun : casadi.Function
        The SX (or expandable MX) function.
    *args : array_like
        One value per input.

    Returns
    -------
    list of numpy.ndarray
        One float32 vector per output.
    """
    return Float32Evaluator(fun)(*args)
