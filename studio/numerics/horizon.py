"""A step function over a horizon, over scenarios: ``mapaccum``, compiled chunks, ``map``.

A step function ``step(w, *inputs) -> (w_next, *outputs)`` takes the state as its first input
and returns the next state as its first output.  Its other inputs are either *per-step*
sequences (a reference, noise, an input sample: one column per step) or *parameters* held over
the horizon.  :func:`horizon` accumulates it over ``n`` steps; :func:`chunked_horizon` does the
same from a compiled chunk of ``L`` unrolled steps (:func:`unrolled`, :func:`compiled_horizon`)
or of ``L`` accumulated steps (:func:`accumulated`, for a step too large to inline ``L`` times);
:func:`oversampled` makes one step of several sub-intervals with the input given at their
boundaries; :func:`map_scenarios` maps any of them over scenarios on the machine's threads.

Evaluated from Python, a horizon is :func:`run_segmented`: calls of at most
:func:`segment_steps` steps, each starting from the state the previous one ended in.  CasADi
does not return to Python before a call has finished, and Python acts on Ctrl-C only between
calls, so a whole horizon in one call (minutes on a long record) would hold a stop that long.
The segments give the same numbers (the same step, on the same state, in the same order).

Why the wrapper around ``mapaccum``: ``mapaccum`` maps every non-accumulated input column-wise
over the horizon and broadcasts a single column.  A parameter input therefore has to be fixed to
one column, or mapping the horizon over scenarios (``map``) would cycle the scenarios' parameter
columns along the horizon instead of handing each scenario its own column (every multi-scenario
result was wrong before this wrapper).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from studio.interrupts import stops_noted
from studio.numerics.compile import compile_function, threads

__all__ = ["horizon", "unrolled", "accumulated", "oversampled", "chunked_horizon",
           "compiled_horizon", "map_scenarios", "SEGMENT_WORK", "segment_steps", "run_segmented",
           "chunk_steps", "CHUNK_INSTRUCTIONS"]

#: SX instructions of the step times columns (scenarios) evaluated in one call of
#: :func:`run_segmented`: measured 10 ns an instruction interpreted and 4 ns compiled on the
#: loop step, so a call takes about 0.5 s (0.2 s compiled) and a stop is seen within a second.
#: A count, not a timer, so that the segments (and the numbers) are the same on every machine.
SEGMENT_WORK = 50_000_000


def _inputs(step: ca.Function, n: int, per_step) -> list:
    ins = [ca.MX.sym(step.name_in(i), step.size1_in(i), n if i in per_step else 1)
           for i in range(step.n_in())]
    ins[0] = ca.MX.sym(step.name_in(0), step.size1_in(0))
    return ins


def _names(step: ca.Function):
    return ([step.name_in(i) for i in range(step.n_in())],
            [step.name_out(i) for i in range(step.n_out())])


def horizon(step: ca.Function, n_samples: int, per_step=(1, 2, 3), name: str = "loop"):
    """``step`` accumulated over ``n_samples`` steps, its parameter inputs held constant.

    Parameters
    ----------
    step : casadi.Function
        ``step(w, ...) -> (w_next, ...)``.
    n_samples : int
        Steps.
    per_step : sequence of int
        Indices of the inputs that hold one column per step; the others are parameters.
    name : str
        Name of the returned function.

    Returns
    -------
    casadi.Function
        Same input and output names as ``step``: the state input is ``w0``'s column, per-step
        inputs are ``n_samples`` wide, every output holds one column per step (the state after
        each step).
    """
    acc = step.mapaccum(name, n_samples)
    ins = _inputs(step, n_samples, per_step)
    names_in, names_out = _names(step)
    return ca.Function(name, ins, acc.call(ins), names_in, names_out)


def unrolled(step: ca.Function, n_steps: int, per_step=(1, 2, 3), name: str = "chunk"):
    """``step`` unrolled over ``n_steps`` in one SX function.

    ``chunk(w0, seq..., par...) -> (w_L, W, *outputs)``: the last state, then every output of
    ``step`` with one column per step.  Unrolling keeps the expression graph of ``step``
    unchanged (so results are identical to the accumulated step) while one compiled call replaces
    ``n_steps`` interpreted ones: the interpreter's per-call overhead, not arithmetic, dominates
    a loop step of a few hundred operations.
    """
    ins = [ca.SX.sym(step.name_in(i), step.size1_in(i), n_steps if i in per_step else 1)
           for i in range(step.n_in())]
    ins[0] = ca.SX.sym(step.name_in(0), step.size1_in(0))
    wk = ins[0]
    cols = [[] for _ in range(step.n_out())]
    for k in range(n_steps):
        res = step.call([wk] + [x[:, k] if i in per_step else x
                                for i, x in enumerate(ins) if i > 0])
        wk = res[0]
        for j, r in enumerate(res):
            cols[j].append(r)
    names_in, names_out = _names(step)
    outs = [wk] + [ca.horzcat(*c) for c in cols]
    return ca.Function(name, ins, outs, names_in, [f"{names_out[0]}_last"] + names_out)


def accumulated(step: ca.Function, n_steps: int, per_step=(1, 2, 3), name: str = "chunk"):
    """The chunk of :func:`unrolled` (same inputs and outputs) built with ``mapaccum``.

    ``chunk(w0, seq..., par...) -> (w_L, W, *outputs)``, for :func:`chunked_horizon`.  The step
    is called ``n_steps`` times instead of inlined, so the generated code holds it once: a sample
    of the Bouc-Wen benchmark is ten plant steps with sensitivities, about 16 000 operations, and
    a chunk of 1024 inlined samples would be some 16 million lines of C.  The numbers are those
    of :func:`unrolled` (same operations in the same order).
    """
    acc = horizon(step, n_steps, per_step, name=f"{name}_acc")
    ins = _inputs(step, n_steps, per_step)
    outs = acc.call(ins)
    names_in, names_out = _names(step)
    return ca.Function(name, ins, [outs[0][:, n_steps - 1]] + outs, names_in,
                       [f"{names_out[0]}_last"] + names_out)


def oversampled(step: ca.Function, factor: int, name: str = "sample"):
    """One step of ``factor`` sub-intervals, the input given at the sub-interval boundaries.

    Parameters
    ----------
    step : casadi.Function
        ``step(w, u0, u1, *params) -> w_next``: one sub-interval with a scalar input going
        linearly from ``u0`` to ``u1`` (the plant's ``step``); only its first output is used.
    factor : int
        Sub-intervals per step, ``>= 1``.
    name : str
        Name of the returned function.

    Returns
    -------
    casadi.Function
        ``sample(w, U, *params) -> w_next`` with ``U`` the ``factor + 1`` input values at the
        boundaries (a column, so that a horizon takes one column per step: the input is
        piecewise linear on a grid ``factor`` times finer than the steps).

    Notes
    -----
    The sub-steps are calls of ``step``, as in :func:`accumulated`, so the generated code holds
    ``step`` once whatever ``factor``.
    """
    L = int(factor)
    if L < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    w = ca.MX.sym(step.name_in(0), step.size1_in(0))
    U = ca.MX.sym("U", L + 1)
    rest = [ca.MX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(3, step.n_in())]
    wk = w
    for j in range(L):
        wk = step.call([wk, U[j], U[j + 1]] + rest)[0]
    names_in, names_out = _names(step)
    return ca.Function(name, [w, U] + rest, [wk], [names_in[0], "U"] + names_in[3:],
                       [names_out[0]])


def chunked_horizon(chunk: ca.Function, step: ca.Function, n_samples: int, per_step=(1, 2, 3),
                    name: str = "loop"):
    """The function of :func:`horizon` (same inputs and outputs) built from a ``chunk`` of ``L``
    steps (:func:`unrolled`, possibly compiled): ``ceil(N / L)`` chunks accumulated, the per-step
    inputs padded with their last column up to whole chunks and the outputs cut back to ``N``
    (the padding comes after the horizon, so it cannot change it)."""
    L = chunk.size2_in(per_step[0])
    n_chunks = -(-n_samples // L)
    pad = n_chunks * L - n_samples
    acc = chunk.mapaccum(f"{name}_chunks", n_chunks, [0], [0])
    ins = _inputs(step, n_samples, per_step)
    padded = list(ins)
    if pad:
        for i in per_step:
            padded[i] = ca.horzcat(ins[i], ca.repmat(ins[i][:, n_samples - 1], 1, pad))
    res = acc(*padded)
    names_in, names_out = _names(step)
    return ca.Function(name, ins, [r[:, :n_samples] for r in res[1:]], names_in, names_out)


def compiled_horizon(step: ca.Function, n_samples: int, chunk_steps: int = 25,
                     per_step=(1, 2, 3), flags=("-O2",), name: str = "loop"):
    """:func:`horizon` from a compiled chunk of ``min(chunk_steps, n_samples)`` unrolled steps.

    Raises
    ------
    studio.numerics.compile.CompileError
        No C compiler, or it failed.
    """
    L = max(1, min(int(chunk_steps), int(n_samples)))
    chunk = compile_function(unrolled(step, L, per_step, f"{name}_chunk"), jit=True, flags=flags)
    return chunked_horizon(chunk, step, n_samples, per_step, name)


#: instructions of a compiled horizon chunk at most (:func:`chunk_steps`): 25 steps of a loop
#: of about a thousand instructions, the thesis' and the fast scan's at their usual sub-steps
CHUNK_INSTRUCTIONS = 25_000


def chunk_steps(step_instructions: int, max_steps: int, whole: int) -> int:
    """Steps per compiled chunk of a horizon of ``whole`` steps: at most ``max_steps`` and at
    most :data:`CHUNK_INSTRUCTIONS` instructions, so that a step of many sub-steps does not make
    a chunk the compiler needs minutes for (its time grows faster than the code: measured 9.5 s
    for a 21 000-instruction chunk, over 7 min for 16 times that).  Chunking groups the same
    steps: any chunk length gives the same numbers."""
    per_step = max(1, int(step_instructions))
    L = min(int(max_steps), max(1, CHUNK_INSTRUCTIONS // per_step))
    return max(1, min(L, int(whole)))


def map_scenarios(fn: ca.Function, n_scenarios: int, n_threads: int | None = None):
    """``fn`` mapped over ``n_scenarios`` columns, in parallel threads (see
    :func:`studio.numerics.compile.threads`); ``fn`` itself for one scenario."""
    if n_scenarios == 1:
        return fn
    t = min(threads(n_threads), n_scenarios)
    return fn.map(n_scenarios, "thread", t) if t > 1 else fn.map(n_scenarios)


def segment_steps(n_steps: int, work_per_step: int, align: int = 1,
                  work: int | None = None) -> int:
    """Steps per call of :func:`run_segmented` for about ``work`` instructions a call.

    Parameters
    ----------
    n_steps : int
        Steps of the horizon.
    work_per_step : int
        SX instructions of one step (``step.n_instructions()`` of the uncompiled step) times the
        columns evaluated side by side (scenarios, particles).
    align : int
        The segment is a multiple of this (the steps of a compiled chunk, so that the chunks of
        a segmented horizon are those of the whole one).
    work : int, optional
        Instructions per call (default :data:`SEGMENT_WORK`, read at each call so that a test
        can make segments short).

    Returns
    -------
    int
        Between ``align`` and ``n_steps`` (``n_steps``: one call).
    """
    align = max(1, int(align))
    work = SEGMENT_WORK if work is None else work
    per = max(1, int(work) // max(1, int(work_per_step)))
    per = max(align, per // align * align)
    return min(int(n_steps), per)


def run_segmented(make, n_steps: int, seg_steps: int, args, per_step=(1, 2, 3),
                  n_cols: int = 1, last_state: bool = False) -> list:
    """Evaluate a horizon function over ``n_steps`` in calls of at most ``seg_steps`` steps.

    Parameters
    ----------
    make : callable
        ``make(L)`` returns the horizon function over ``L`` steps (:func:`horizon`, perhaps
        mapped over ``n_cols`` scenarios by :func:`map_scenarios`); it is called with
        ``seg_steps`` and with the length of the last segment, and should cache what it builds.
    n_steps : int
        Steps of the whole horizon.
    seg_steps : int
        Steps per call (:func:`segment_steps`).
    args : sequence
        The inputs of the whole horizon, input 0 the initial state ``(nw, n_cols)``; a per-step
        input holds ``n_cols`` blocks of ``n_steps`` columns side by side (the layout of a
        mapped horizon), or one block that every column shares; the others are passed to every
        call unchanged.
    per_step : sequence of int
        Indices of the per-step inputs.
    n_cols : int
        Columns (scenarios) of the mapped function.
    last_state : bool
        ``make``'s functions return as output 0 only the state after their last step,
        ``(nw, n_cols)`` (:meth:`studio.numerics.c_loop.CLoop.make` with ``states="last"``);
        so does this function then.

    Returns
    -------
    list of numpy.ndarray
        The outputs of the whole horizon, each ``(rows, n_cols * n_steps)`` in the same layout;
        output 0 must be the state after each step (it starts the next call), or the last one.
    """
    # a Ctrl-C between two calls must not come out of CasADi as a wrong-argument error
    with stops_noted():
        return _segments(make, int(n_steps), int(seg_steps), args, per_step, int(n_cols),
                         bool(last_state))


def _segments(make, n: int, seg_steps: int, args, per_step, C: int, last: bool) -> list:
    """The loop of :func:`run_segmented`."""
    if seg_steps >= n:
        return [np.asarray(o) for o in make(n)(*args)]
    seq = {i: np.asarray(args[i], float) for i in per_step}
    # a per-step input is C blocks of n columns, or one block shared by every column
    seq = {i: a.reshape(a.shape[0], C if a.shape[1] == C * n else 1, n) for i, a in seq.items()}
    state = np.asarray(args[0], float).reshape(-1, C)
    parts = []
    for k0 in range(0, n, int(seg_steps)):
        k1 = min(n, k0 + int(seg_steps))
        call = list(args)
        call[0] = state
        for i, a in seq.items():
            call[i] = a[:, :, k0:k1].reshape(a.shape[0], -1)
        outs = [np.asarray(o).reshape(-1, C, 1 if last and not j else k1 - k0)
                for j, o in enumerate(make(k1 - k0)(*call))]
        state = outs[0][:, :, -1]
        parts.append(outs)
    joined = [np.concatenate([p[j] for p in parts], axis=2).reshape(parts[0][j].shape[0], -1)
              for j in range(len(parts[0]))]
    if last:
        joined[0] = state
    return joined
