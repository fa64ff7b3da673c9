"""A step function's horizon as one C ``for`` loop, compiled once per structure, scenarios on threads.

:func:`studio.numerics.horizon.horizon` accumulates a step in CasADi's virtual machine: every
step of every scenario is a call through the VM (with a compiled step, a call of the shared
library), about a microsecond of dispatch around a step of a few hundred instructions.  Here the
step's generated C and a driver loop over the horizon go into one shared library (``-O2``, the
flags in the cache key, never fast-math), so a horizon is a single C call that runs at the speed
of a hand-written loop; scenarios (columns) are independent calls on a thread pool, and ctypes
releases the GIL for each, so they scale with the cores.

The numbers are those of :func:`~studio.numerics.horizon.horizon` with the same step: the same
generated instructions in the same order, IEEE double arithmetic, no contraction to fused
multiply-adds (``-ffp-contract=off``, which matters on targets where FMA is the default).

The call convention is that of ``map_scenarios(horizon(step, L), C)``, so a :class:`CLoop` is a
drop-in ``make(L)`` for :func:`~studio.numerics.horizon.run_segmented`: input 0 the initial
states ``(nw, C)``; a per-step input ``(rows, C L)`` (``C`` blocks of ``L`` columns) or
``(rows, L)`` shared; any other input ``(rows, C)`` or one column shared; outputs
``(rows, C L)``, output 0 the state after each step.
"""

from __future__ import annotations

import ctypes
import os
from concurrent.futures import ThreadPoolExecutor

import casadi as ca
import numpy as np

from studio.numerics.compile import build_library, generated_source, threads

__all__ = ["CLoop", "C_LOOP_FLAGS", "C_LOOP_SEGMENT_WORK", "loop_source", "sum_of_squares"]

#: the loop's compiler flags: a single step is small, so ``-O2`` costs well under a second;
#: without semantic interposition the compiler may inline the step into the loop of the shared
#: library, as it would in a program (measured 30 % faster on the thesis loop)
C_LOOP_FLAGS = ("-O2", "-ffp-contract=off", "-fno-semantic-interposition")

#: instructions per call of a segmented C-loop horizon (the ``work`` of
#: :func:`~studio.numerics.horizon.segment_steps`): measured 0.25 ns an instruction on the loop
#: step, so a call takes about 0.25 s and a stop is still seen within a second
C_LOOP_SEGMENT_WORK = 1_000_000_000

_LOADED: dict[str, ctypes.CDLL] = {}
_POOLS: dict[tuple, ThreadPoolExecutor] = {}


def _pool(n_threads: int) -> ThreadPoolExecutor:
    """A thread pool of ``n_threads`` workers, kept for the process (a horizon is evaluated in
    many segments; starting threads for each would cost more than small segments take).  Keyed
    by the process id too: a forked child inherits the pool object but not its threads."""
    key = (os.getpid(), n_threads)
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(max_workers=n_threads, thread_name_prefix="studio-c-loop")
    return _POOLS[key]


def _dense(step: ca.Function) -> ca.Function:
    """``step`` with dense inputs and outputs (the driver's pointer arithmetic assumes them)."""
    if all(step.sparsity_in(i).is_dense() for i in range(step.n_in())) and \
            all(step.sparsity_out(j).is_dense() for j in range(step.n_out())):
        return step
    ins = [ca.SX.sym(step.name_in(i), step.size1_in(i), step.size2_in(i))
           for i in range(step.n_in())]
    outs = [ca.densify(o) for o in step.call(ins)]
    return ca.Function(step.name(), ins, outs, step.name_in(), step.name_out())


def loop_source(step: ca.Function, per_step=(1, 2, 3), entry: str = "studio_loop") -> bytes:
    """C source of ``step`` (CasADi's code generator) and of the driver ``entry``.

    ``int entry(long long n, int all_states, const double *w0, const double *const *in,
    double *const *out, const long long *ld)`` runs ``n`` steps from the state ``w0``:
    ``in[i]`` (``i >= 1``) points at input ``i``'s first column (a per-step input advances by
    its rows each step); ``out[j]`` at the first element of output ``j`` in a row-major array
    whose rows are ``ld[j]`` apart (the layout numpy hands back, so no transpose is needed);
    ``out[0]`` receives the state after each step (``all_states``), or only the state after the
    last step (otherwise: the states in between stay in two local buffers).  Returns 0, -1 if the
    work arrays could not be allocated, or the step's non-zero return code.

    Parameters
    ----------
    step : casadi.Function
        ``step(w, *inputs) -> (w_next, *outputs)`` with column-vector inputs and outputs.
    per_step : sequence of int
        Indices of the per-step inputs.
    entry : str
        Name of the driver function.

    Returns
    -------
    bytes
    """
    step = _dense(step)
    for i in range(step.n_in()):
        if step.size2_in(i) != 1:
            raise ValueError(f"{step.name()}: input {step.name_in(i)} must be a column vector")
    for j in range(step.n_out()):
        if step.size2_out(j) != 1:
            raise ValueError(f"{step.name()}: output {step.name_out(j)} must be a column vector")
    name = step.name()
    src = generated_source(step).decode()
    nw = step.size1_in(0)
    rows = [step.size1_out(j) for j in range(step.n_out())]
    offs = [2 * nw + sum(rows[1:j]) for j in range(step.n_out())]
    args = "\n".join(
        f"    arg[{i}] = in[{i}]" + (f" + k * {step.size1_in(i)}" if i in per_step else "") + ";"
        for i in range(1, step.n_in()))
    ress = "\n".join(f"    res[{j}] = local + {offs[j]};" for j in range(1, step.n_out()))
    scatter = "\n".join(f"    for (i = 0; i < {rows[j]}; ++i) out[{j}][i * ld[{j}] + k] = "
                        f"local[{offs[j]} + i];" for j in range(1, step.n_out()) if rows[j])
    driver = f"""
/* the horizon: {name} accumulated over n steps (the studio's loop driver) */
#include <stdlib.h>
int {entry}(long long n, int all_states, const double *w0, const double *const *in,
           double *const *out, const long long *ld) {{
  const casadi_real *arg[{max(step.sz_arg(), 1)}];
  casadi_real *res[{max(step.sz_res(), 1)}];
  casadi_int *iw = (casadi_int *)malloc(sizeof(casadi_int) * {step.sz_iw() + 1});
  casadi_real *w = (casadi_real *)malloc(sizeof(casadi_real) * {step.sz_w() + 1});
  double *local = (double *)malloc(sizeof(double) * {2 * nw + sum(rows[1:]) + 1});
  const double *state = w0;
  double *next;
  long long k, i;
  int flag = 0;
  if (!iw || !w || !local) {{ free(iw); free(w); free(local); return -1; }}
  for (k = 0; k < n; ++k) {{
    next = local + (k % 2) * {nw};
    arg[0] = state;
{args}
    res[0] = next;
{ress}
    flag = {name}(arg, res, iw, w, 0);
    if (flag) break;
{scatter}
    if (all_states)
      for (i = 0; i < {nw}; ++i) out[0][i * ld[0] + k] = next[i];
    state = next;
  }}
  if (!all_states && !flag)
    for (i = 0; i < {nw}; ++i) out[0][i * ld[0]] = state[i];
  free(iw);
  free(w);
  free(local);
  return flag;
}}
"""
    return (src + driver).encode()


class CLoop:
    """``step``'s horizon as a compiled C loop (see the module docstring).

    Parameters
    ----------
    step : casadi.Function
        ``step(w, *inputs) -> (w_next, *outputs)``, column-vector inputs and outputs.
    per_step : sequence of int
        Indices of the per-step inputs.
    flags : sequence of str
        Compiler flags.
    n_threads : int, optional
        Threads for the columns (default :func:`studio.numerics.compile.threads`).

    Raises
    ------
    studio.numerics.compile.CompileError
        No C compiler, or it failed.
    """

    def __init__(self, step: ca.Function, per_step=(1, 2, 3), flags=C_LOOP_FLAGS,
                 n_threads: int | None = None):
        self.step = _dense(step)
        self.per_step = tuple(int(i) for i in per_step)
        self.n_threads = n_threads
        self.rows_in = [self.step.size1_in(i) for i in range(self.step.n_in())]
        self.rows_out = [self.step.size1_out(j) for j in range(self.step.n_out())]
        src = loop_source(self.step, self.per_step)
        lib = str(build_library(f"{self.step.name()}_loop", src, flags))
        if lib not in _LOADED:
            _LOADED[lib] = ctypes.CDLL(lib)
        fn = _LOADED[lib].studio_loop
        fn.argtypes = [ctypes.c_longlong, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p,
                       ctypes.c_void_p, ctypes.c_void_p]
        fn.restype = ctypes.c_int
        self._fn = fn

    def make(self, n_cols: int, states: str = "all"):
        """``make(L)`` for :func:`~studio.numerics.horizon.run_segmented` over ``n_cols``
        columns (``states="last"``: with its ``last_state=True``)."""
        return lambda L: (lambda *args: self(*args, n_steps=L, n_cols=n_cols, states=states))

    def __call__(self, *args, n_steps: int, n_cols: int = 1, states: str = "all"
                 ) -> list[np.ndarray]:
        """The outputs of ``n_steps`` steps for ``n_cols`` columns (the module's layout).

        ``states="all"``: output 0 is the state after each step, ``(nw, C n)``; ``"last"``:
        only the state after the last step, ``(nw, C)`` (the states in between never reach
        memory, which matters for many long columns).
        """
        if states not in ("all", "last"):
            raise ValueError("states must be 'all' or 'last'")
        n, C = int(n_steps), int(n_cols)
        keep = states == "all"
        if len(args) != len(self.rows_in):
            raise ValueError(f"{self.step.name()} loop: {len(self.rows_in)} inputs, got "
                             f"{len(args)}")
        cols = []  # per input: (C-order array of rows-long records, record stride per column)
        for i, a in enumerate(args):
            rows = self.rows_in[i]
            a = np.asarray(a, float)
            if a.ndim == 1:
                a = a[:, None]
            if a.shape[0] != rows and not (rows == 0 or a.size == 0):
                raise ValueError(f"{self.step.name()} loop: input {self.step.name_in(i)} has "
                                 f"{a.shape[0]} rows, expected {rows}")
            flat = np.ascontiguousarray(a.T) if a.size else np.zeros((1, max(rows, 1)))
            width = n if i in self.per_step and i > 0 else 1
            if a.size and a.shape[1] == C * width:
                stride = width
            elif a.size and a.shape[1] == width:
                stride = 0  # shared by every column
            elif a.size:
                raise ValueError(f"{self.step.name()} loop: input {self.step.name_in(i)} has "
                                 f"{a.shape[1]} columns, expected {C * width} or {width}")
            else:
                stride = 0
            cols.append((flat, stride * max(rows, 0)))
        # row-major outputs, (rows, C n) (output 0 (nw, C) without the states in between):
        # column c starts at element c n (c) of each row
        row_len = [C * n if keep or j else C for j in range(len(self.rows_out))]
        per_col = [n if keep or j else 1 for j in range(len(self.rows_out))]
        outs = [np.empty((max(r, 0), m)) for r, m in zip(self.rows_out, row_len)]
        ld = (ctypes.c_longlong * len(outs))(*row_len)
        ptr = ctypes.c_void_p * len(self.rows_in)
        optr = ctypes.c_void_p * len(self.rows_out)
        calls = []
        for c in range(C):
            ins = ptr(*[flat.ctypes.data + 8 * c * step for flat, step in cols])
            res = optr(*[o.ctypes.data + 8 * c * m for o, m in zip(outs, per_col)])
            calls.append((ins, res))
        fn = self._fn

        def run(call):
            ins, res = call
            # in[0] is the column's initial state
            return fn(n, int(keep), ins[0], ctypes.cast(ins, ctypes.c_void_p),
                      ctypes.cast(res, ctypes.c_void_p), ld)

        t = min(threads(self.n_threads), C)
        if t > 1:
            # one task per thread over a contiguous share of the columns, not one per column:
            # a segmented horizon of many columns would otherwise pay a task per column per
            # segment (the task count growing with the square of the columns)
            shares = [calls[i * C // t:(i + 1) * C // t] for i in range(t)]
            flags = [f for part in _pool(t).map(lambda share: [run(c) for c in share], shares)
                     for f in part]
        else:
            flags = [run(call) for call in calls]
        bad = [f for f in flags if f]
        if bad:
            raise RuntimeError(f"{self.step.name()} loop failed (code {bad[0]})")
        return outs


_SUMSQ_SOURCE = b"""
/* sum of squares of each row, accumulated in order from 0 as CasADi's casadi_dot does */
void studio_sumsq(long long rows, long long n, const double *e, double *out) {
  long long i, k;
  for (i = 0; i < rows; ++i) {
    const double *x = e + i * n;
    double r = 0;
    for (k = 0; k < n; ++k) r += x[k] * x[k];
    out[i] = r;
  }
}
"""


def sum_of_squares(e: np.ndarray) -> np.ndarray:
    """Sum of squares of each row of ``e``, ``(rows, n)``, accumulated in order from the first
    element, as CasADi's ``sumsqr`` (``casadi_dot``) does: the same number to the bit, which
    numpy's pairwise summation is not.

    Raises
    ------
    studio.numerics.compile.CompileError
        No C compiler, or it failed.
    """
    lib = str(build_library("studio_sumsq", _SUMSQ_SOURCE, C_LOOP_FLAGS))
    if lib not in _LOADED:
        _LOADED[lib] = ctypes.CDLL(lib)
    fn = _LOADED[lib].studio_sumsq
    fn.argtypes = [ctypes.c_longlong, ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p]
    fn.restype = None
    e = np.ascontiguousarray(e, dtype=float)
    if e.ndim != 2:
        raise ValueError("sum_of_squares needs a 2-D array")
    out = np.empty(e.shape[0])
    fn(e.shape[0], e.shape[1], e.ctypes.data, out.ctypes.data)
    return out
