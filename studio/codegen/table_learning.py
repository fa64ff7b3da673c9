"""The ILC trial update as C: a wave table that keeps learning on the DSP between periods.

``studio codegen table --table FILE --learning DIR`` exports, beside the table player of
:mod:`studio.codegen.table_export`, the learning law of a ``studio tune ilc --out DIR`` run
(:func:`studio.learning.ilc.run_ilc`): after trial j, with the measured error ``e = r - y`` (m,
N samples) and the relative delay ``m = design.shift``,

    ``dv <- Q (dv + gain L e[m:])``,  ``table[k] = v_start[k] + dv[k]`` (k < N - m),
    ``table[k] = table[N - m - 1]`` (k >= N - m).

:func:`load_learning` rebuilds ``L`` and ``Q`` on the host exactly as ``run_ilc`` does: the
design model's lifted matrix along the first table with trial 0's noise seed
(:func:`studio.learning.ilc.design_jacobian`), then
:func:`studio.learning.ilc.learning_operators`.  The first table ``v_start`` and the learned
correction ``dv`` come from the wave-table file (``start_V``, ``dv_V``; an older file without
them is continued from the first table re-derived for ``start`` ``inverse`` or ``zero``, ``dv``
then being the table minus it, exact to the rounding of one subtraction).

The C keeps the two matrices of the formula, ``L`` and ``Q`` (``Q`` is left out when it is the
identity), rather than ``A = Q`` and ``B = gain Q L``: the memory and the multiply-adds are the
same, and the C then performs the very operations of ``run_ilc``'s update, in the order
``acc = 0; acc += L[i][k] e[m + k]`` for k = 0, 1, ... (so a sequential reference reproduces it
bit for bit, in double and, with every operand rounded to single precision, in float).

:class:`TableLearnerC` loads the compiled module with :mod:`ctypes`, adding ``learn`` and read
access to the table and to ``dv`` to :class:`~studio.codegen.table_export.TableCController`.
"""

from __future__ import annotations

import ctypes
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from studio.codegen.errors import BuildError, CodegenError
from studio.codegen.export import _array_body, _literal, _template
from studio.codegen.table_export import TableCController
from studio.errors import StudioError

__all__ = ["C6713_IRAM_BYTES", "DSK6713_SDRAM_BYTES", "MAX_LEARNING_SOURCE_BYTES",
           "TableLearnerC", "TableLearning", "check_learn", "check_learning_size", "load_learning",
           "reference_update"]

#: the TMS320C6713's internal RAM (L2 as SRAM), bytes
C6713_IRAM_BYTES = 256 * 1024
#: a DSK6713's external SDRAM, bytes: a module whose matrices exceed it is refused
DSK6713_SDRAM_BYTES = 16 * 1024 * 1024
#: the largest C source the matrices may take, bytes (estimated before writing; refused above)
MAX_LEARNING_SOURCE_BYTES = 64 * 1024 * 1024
#: upper bound of the characters one array element takes in the source (literal, ", ", layout)
_CHARS_PER_VALUE = {"float": 20, "double": 29}
_BYTES = {"float": 4, "double": 8}


@dataclass(frozen=True)
class TableLearning:
    """The learning law of an ILC run, ready to export.

    Attributes
    ----------
    gain : float
        Learning gain (dimensionless).
    shift : int
        Relative delay ``m`` in samples.
    q_cutoff : float or None
        Q-filter cutoff as a fraction of the Nyquist frequency (None: ``Q`` is the identity).
    rho_rel : float
        Regularisation of ``L`` relative to ``||J||_2^2``.
    L : numpy.ndarray, shape (N - m, N - m)
        Learning filter, V/m.
    Q : numpy.ndarray, shape (N - m, N - m), or None
        Q filter (dimensionless); None when it is the identity (not stored in the C).
    start_V : numpy.ndarray, shape (N,)
        The first table, V.
    dv_V : numpy.ndarray, shape (N - m,)
        The learned correction of the file's table, V.
    directory : str
        The ``studio tune ilc --out`` directory it came from.
    dv_derived : bool
        True if ``dv_V`` was derived as the table minus a re-derived first table (a file
        without ``start_V``/``dv_V``).
    """

    gain: float
    shift: int
    q_cutoff: float | None
    rho_rel: float
    L: np.ndarray
    Q: np.ndarray | None
    start_V: np.ndarray
    dv_V: np.ndarray
    directory: str = ""
    dv_derived: bool = False

    @property
    def n_points(self) -> int:
        """Samples of the table, N."""
        return int(self.start_V.size)

    @property
    def n_learn(self) -> int:
        """Samples of the learned correction, N - m."""
        return int(self.dv_V.size)

    @property
    def macs_per_update(self) -> int:
        """Multiply-adds of one ``learn`` ((N - m)^2 for ``L e``, as many again for ``Q``)."""
        return self.n_learn ** 2 * (1 if self.Q is None else 2)

    def memory_bytes(self, precision: str) -> dict:
        """Static data of the learning, bytes: ``matrices`` (L, Q), ``vectors`` (dv, v_start and,
        with Q, a work vector) and their ``total`` (the table itself, N values, not counted)."""
        b = _BYTES[precision]
        nl = self.n_learn
        mats = nl * nl * (1 if self.Q is None else 2) * b
        vecs = nl * (2 if self.Q is None else 3) * b
        return {"matrices": mats, "vectors": vecs, "total": mats + vecs}

    def substitutions(self, prefix: str, precision: str) -> dict:
        """The template substitutions of the module with this law (see
        :data:`studio.codegen.table_export.PLAYER_ONLY` for the keys).

        Raises
        ------
        CodegenError
            A matrix or vector that is not finite (in float: that overflows single precision).
        """
        return _substitutions(self, prefix, precision)

    def to_dict(self, precision: str) -> dict:
        """Summary for ``codegen.json``: the law, its size and cost."""
        return {"directory": self.directory, "gain": self.gain, "shift": self.shift,
                "q_cutoff": self.q_cutoff, "rho_rel": self.rho_rel, "n_learn": self.n_learn,
                "q_stored": self.Q is not None, "memory_bytes": self.memory_bytes(precision),
                "macs_per_update": self.macs_per_update, "dv_derived": self.dv_derived,
                "fits_internal_ram": self.memory_bytes(precision)["total"] <= C6713_IRAM_BYTES}


def check_learning_size(n_points: int, n_learn: int, with_q: bool, precision: str) -> None:
    """Refuse, as one line, a learning law too large to export.

    Parameters
    ----------
    n_points, n_learn : int
        Samples of the table (N) and of the correction (N - m).
    with_q : bool
        Whether the Q matrix is stored.
    precision : {"float", "double"}

    Raises
    ------
    CodegenError
        N above :data:`studio.learning.ilc.MAX_ILC_SAMPLES`, matrices above the DSK6713's SDRAM
        (:data:`DSK6713_SDRAM_BYTES`) or a source above :data:`MAX_LEARNING_SOURCE_BYTES`.
    """
    from studio.learning.ilc import MAX_ILC_SAMPLES

    if n_points > MAX_ILC_SAMPLES:
        raise CodegenError(f"the learning of a {n_points}-sample table is not exported: N is above "
                           f"MAX_ILC_SAMPLES = {MAX_ILC_SAMPLES} (dense (N-m)^2 matrices); "
                           "shorten [reference] duration_s")
    values = n_learn * n_learn * (2 if with_q else 1)
    mem = values * _BYTES[precision]
    if mem > DSK6713_SDRAM_BYTES:
        raise CodegenError(f"the learning matrices of {n_learn} samples take {mem} bytes in "
                           f"{precision}, above the DSK6713's {DSK6713_SDRAM_BYTES} bytes of "
                           "SDRAM; shorten [reference] duration_s" +
                           (" or export in float" if precision == "double" else ""))
    src = values * _CHARS_PER_VALUE[precision]
    if src > MAX_LEARNING_SOURCE_BYTES:
        raise CodegenError(f"the learning matrices of {n_learn} samples would take about {src} "
                           f"bytes of C source, above the limit of {MAX_LEARNING_SOURCE_BYTES}; "
                           "shorten [reference] duration_s")


def _read_run(directory: Path) -> dict:
    path = directory / "scenarios.json"
    if not path.is_file():
        raise StudioError("no scenarios.json: --learning takes a directory written by 'studio "
                          "tune ilc ... --out DIR'", where=str(directory))
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise StudioError(f"cannot read it as JSON ({exc}); write it again with 'studio tune ilc "
                          "--out DIR'", where=str(path)) from None
    if not isinstance(doc, dict) or doc.get("controller") != "ilc":
        raise StudioError("not the trials of 'studio tune ilc' (controller is not 'ilc')",
                          where=f"{path}: controller")
    return doc


def load_learning(problem, directory, table_doc: dict, *, any_problem: bool = False,
                  precision: str = "float") -> TableLearning:
    """The learning law of a ``studio tune ilc --out`` directory, for the table of ``table_doc``.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem the table is played on (its horizon is the trial).
    directory : str or os.PathLike
        The ``studio tune ilc --out`` directory: its ``scenarios.json`` gives the design, the
        base and trial 0's seed.
    table_doc : dict
        The wave-table file as :func:`studio.controllers.table_file.load_table_file` read it
        (its ``table_V`` and, if present, ``start_V`` and ``dv_V``).
    any_problem : bool
        Accept a run made for another problem (or an edited problem file).
    precision : {"float", "double"}
        The module's precision (for the size check, made before the matrices are computed).

    Returns
    -------
    TableLearning

    Raises
    ------
    StudioError
        A missing or malformed run, a run under feedback (base other than ``ff``), a run for
        another problem, a table that is not the run's first table plus its correction, or a law
        too large to export (:func:`check_learning_size`).
    """
    from studio.controllers.registry import with_table_feedforward
    from studio.learning.ilc import (ILCDesign, design_jacobian, inverse_table,
                                     learning_operators)
    from studio.simulate import control_context

    directory = Path(directory)
    doc = _read_run(directory)
    where = str(directory / "scenarios.json")
    try:
        design = ILCDesign.from_dict(doc.get("design") or {})
    except ValueError as exc:
        raise StudioError(f"{exc}; write it again with 'studio tune ilc --out DIR'",
                          where=where) from None
    if doc.get("base") != "ff":
        raise StudioError(f"the law was learned under base '{doc.get('base')}' (feedback): it "
                          "is not the law of the table alone, the only one exported; learn with "
                          "--base ff", where=f"{where}: base")
    if not any_problem and (doc.get("problem") != problem.name
                            or (problem.sha256 and doc.get("problem_sha256") != problem.sha256)):
        raise StudioError(f"learned for problem {doc.get('problem')!r} (sha256 "
                          f"{str(doc.get('problem_sha256'))[:16]}), not for {problem.name!r} as it "
                          "is now; learn again, or pass --any-problem", where=f"{where}: problem")
    seeds = doc.get("seeds")
    if not (isinstance(seeds, list) and seeds and isinstance(seeds[0], int)
            and not isinstance(seeds[0], bool)):
        raise StudioError("expected the list of trial seeds (integers)", where=f"{where}: seeds")
    n, m = int(table_doc["n_points"]), design.shift
    if n != len(problem.time_s()):
        raise StudioError(f"the table holds {n} samples but a trial of problem {problem.name!r} "
                          f"{len(problem.time_s())}; the learning needs the table of a whole "
                          "trial", where="--table")
    if not 0 <= m < n:
        raise StudioError(f"shift {m} leaves nothing to learn in {n} samples",
                          where=f"{where}: design")
    check_learning_size(n, n - m, design.q_cutoff is not None, precision)
    v = np.asarray(table_doc["table_V"], dtype=float)
    ctx = control_context(problem)
    derived = "start_V" not in table_doc
    if derived:
        start = doc.get("start")
        if start == "inverse":
            v0 = inverse_table(problem, ctx)
        elif start == "zero":
            v0 = np.zeros(n)
        else:
            raise StudioError(f"the table file holds no start_V/dv_V and the first table "
                              f"(start {start!r}) cannot be re-derived; learn again with "
                              "'studio tune ilc --out DIR' (it records them)", where="--table")
        dv = v[:n - m] - v0[:n - m]
    else:
        v0, dv = np.asarray(table_doc["start_V"], float), np.asarray(table_doc["dv_V"], float)
        if dv.size != n - m:
            raise StudioError(f"dv_V holds {dv.size} samples but the law's shift {m} learns "
                              f"{n - m}; the table and the run do not belong together",
                              where="--table")
        if not (np.array_equal(v[:n - m], v0[:n - m] + dv)
                and np.array_equal(v[n - m:], np.full(m, v[n - m - 1]))):
            raise StudioError("table_V is not start_V + dv_V with the last sample held: the "
                              "file was edited; write it again", where="--table")
    host = with_table_feedforward("ff", ctx)
    L, Q = learning_operators(design_jacobian(problem, host, v0, seeds[0]), design)
    return TableLearning(gain=design.gain, shift=m, q_cutoff=design.q_cutoff,
                         rho_rel=design.rho_rel, L=L, Q=None if design.q_cutoff is None else Q,
                         start_V=v0.copy(), dv_V=dv.copy(), directory=str(directory),
                         dv_derived=derived)


def _substitutions(lrn: TableLearning, prefix: str, precision: str) -> dict:
    from studio.codegen.export import _comment_lines

    with np.errstate(over="ignore"):
        for name, a in (("L", lrn.L), ("Q", lrn.Q), ("dv_V", lrn.dv_V),
                        ("start_V", lrn.start_V)):
            if a is not None and (not np.all(np.isfinite(a)) or (
                    precision == "float" and not np.all(np.isfinite(a.astype(np.float32))))):
                raise CodegenError(f"the learning's {name} is not finite in {precision}; "
                                   + ("export in double" if precision == "float"
                                      else "learn again"))
    P = prefix.upper()
    nl, n = lrn.n_learn, lrn.n_points
    q_text = ("no Q filter (the identity)" if lrn.Q is None
              else f"Q a zero-phase Butterworth low-pass at {lrn.q_cutoff:g} of Nyquist")
    run = f"'{Path(lrn.directory).name}'" if lrn.directory else "an ILC run"
    doc = " ".join([
        f"Learning (the iterative learning law of {run}): the table is rewritten between",
        f"trials.  After the last sample of a trial and before {prefix}_reset(), call",
        f"{prefix}_learn(e_m) with the error e_m[k] = r_k - y_k (m) measured at each of the",
        f"trial's {n} samples.  It updates the learned correction dv <- Q (dv + gain L e[m:])",
        f"(gain {lrn.gain:g}, m = {P}_SHIFT = {lrn.shift} samples of relative delay, {q_text})",
        f"and rewrites table[k] = v_start[k] + dv[k] for k < {P}_N_LEARN = {nl}, table[k] =",
        f"table[{nl - 1}] after; it returns 0, or 1 and changes nothing if any e_m[k] is not",
        "finite.  Every dot product is summed in index order from zero, as the studio checks it",
        "bit for bit; a compiler allowed to reassociate floating-point sums (cl6x",
        "--fp_reassoc=on) agrees to their rounding only.", _memory_text(lrn, precision)])
    data_note = ("The module allocates nothing.  The table and the learning's vectors are\n"
                 f" * module data, written only by {prefix}_learn(): never call it while a step "
                 "runs (a control\n * interrupt) nor from two threads.  The players' state "
                 "structs are the caller's.")
    subs = {"prefix": prefix, "PREFIX": P, "real": precision, "n_points": str(n),
            "n_learn": str(nl), "shift": str(lrn.shift),
            "gain_lit": _literal(lrn.gain, precision),
            "bytes": str(lrn.memory_bytes(precision)["total"]),
            "macs": str(lrn.macs_per_update),
            "real_max": "3.40282347e+38f" if precision == "float" else "1.7976931348623157e+308",
            "zero": _literal(0.0, precision),
            "dv_values": _array_body(lrn.dv_V, precision, nl),
            "start_values": _array_body(lrn.start_V[:nl], precision, nl),
            "L_values": _array_body(lrn.L.ravel(), precision, nl * nl),
            "n_matrix": str(nl * nl)}
    if lrn.Q is None:
        subs.update(work=f"{prefix}_dv_V", q_data="", q_loop="")
    else:
        subs.update(work=f"{prefix}_work_V",
                    q_data=_template("table_learning_q.c.in").substitute(
                        subs, Q_values=_array_body(lrn.Q.ravel(), precision, nl * nl)),
                    q_loop=_template("table_learning_qloop.c.in").substitute(subs))
    return {"table_const": "", "data_note": data_note,
            "learning_doc": "\n *\n" + _comment_lines(doc),
            "learning_decls": "\n\n" + _template("table_learning.h.in").substitute(subs).rstrip(),
            "learning_data": "\n\n" + _template("table_learning.c.in").substitute(subs).rstrip()}


def _memory_text(lrn: TableLearning, precision: str) -> str:
    mem = lrn.memory_bytes(precision)
    kib = mem["total"] / 1024
    if mem["total"] <= C6713_IRAM_BYTES:
        where = (f"{100 * mem['total'] / C6713_IRAM_BYTES:.1f} % of the C6713's 256 KB internal "
                 "RAM: it fits there, beside the table, the code and the stack if they leave "
                 "room")
    else:
        share = 100 * mem["total"] / DSK6713_SDRAM_BYTES
        where = (f"above the C6713's 256 KB internal RAM, {share:.1f} % of a DSK6713's 16 MB "
                 "SDRAM: link the matrices into SDRAM (a far data section)")
    q = (f", Q {lrn.n_learn} x {lrn.n_learn} as many" if lrn.Q is not None
         else " (Q is the identity and is not stored)")
    return (f"Memory: L {lrn.n_learn} x {lrn.n_learn} {precision}s, "
            f"{lrn.n_learn ** 2 * _BYTES[precision]} bytes{q}; with the vectors "
            f"{mem['total']} bytes ({kib:.1f} KiB), {where}.  Cost: {lrn.macs_per_update} "
            f"multiply-adds per update (plus {lrn.n_learn} multiplications by the gain and "
            f"{lrn.n_points} finiteness tests), once per trial.")


def reference_update(lrn: TableLearning, dv_V, e_m, precision: str) -> tuple:
    """The update of the C ``learn`` computed in numpy with its operations in its order (each
    dot product summed from zero in index order; in float every operand and operation in single
    precision): ``(dv_next, table_next)``, V, float64.  The C reproduces it bit for bit."""
    dt = np.float32 if precision == "float" else np.float64
    nl, m = lrn.n_learn, lrn.shift
    e = np.asarray(e_m, dtype=float).astype(dt)

    def matvec(M, x):
        M, acc = M.astype(dt), np.zeros(nl, dt)
        for k in range(nl):
            acc = acc + M[:, k] * x[k]
        return acc

    dv = np.asarray(dv_V, dtype=float).astype(dt) + dt(lrn.gain) * matvec(lrn.L, e[m:])
    if lrn.Q is not None:
        dv = matvec(lrn.Q, dv)
    table = np.empty(lrn.n_points, dt)
    table[:nl] = lrn.start_V[:nl].astype(dt) + dv
    table[nl:] = table[nl - 1]
    return dv.astype(float), table.astype(float)


def check_learn(library, prefix: str, precision: str, lrn: TableLearning, e_m, trials: int = 3):
    """Run the compiled ``learn`` ``trials`` times on errors ``e_m`` (scaled by 1, 1/2, 1/4...)
    against :func:`reference_update`, then with a NaN (which must be refused and change
    nothing).  The library is loaded as a copy beside it, so that the rewritten table is not the
    one a player already loaded from ``library`` plays.  Returns ``(max |d table| in V,
    problems)``; bitwise agreement is 0."""
    import shutil

    library = Path(library)
    copy = library.with_name(f"learn_{library.name}")   # its own module data, not the player's
    shutil.copyfile(library, copy)
    c = TableLearnerC(copy, prefix, precision, lrn.n_points, lrn.n_learn)
    dv = c.dv_V
    worst, problems = 0.0, []
    e = np.asarray(e_m, dtype=float)
    for j in range(int(trials)):
        if c.learn(e / 2 ** j) != 0:
            problems.append(f"{prefix}_learn refused finite errors (trial {j})")
            break
        dv, table = reference_update(lrn, dv, e / 2 ** j, precision)
        worst = max(worst, float(np.max(np.abs(c.table_V - table))),
                    float(np.max(np.abs(c.dv_V - dv))))
    if worst != 0.0:
        problems.append(f"{prefix}_learn departs from the learning law by {worst:.3g} V")
    before, bad = c.table_V, e.copy()
    bad[bad.size // 2] = np.nan
    if c.learn(bad) == 0 or not np.array_equal(c.table_V, before):
        problems.append(f"{prefix}_learn accepted a NaN error or changed the table on it")
    return worst, problems


class TableLearnerC(TableCController):
    """The compiled table player with its learning: :class:`TableCController` plus ``learn``.

    Parameters
    ----------
    library : pathlib.Path
        Shared library of a module exported with a learning law.
    prefix : str
    precision : {"float", "double"}
    n_points, n_learn : int
        Samples of the table (N) and of the learned correction (N - m).
    """

    def __init__(self, library: Path, prefix: str, precision: str, n_points: int, n_learn: int):
        super().__init__(library, prefix, precision)
        real = ctypes.c_float if precision == "float" else ctypes.c_double
        self._real, self.n_points, self.n_learn = real, int(n_points), int(n_learn)
        try:
            self._learn = getattr(self._lib, f"{prefix}_learn")
            self._table = getattr(self._lib, f"{prefix}_learned_table_V")
            self._dv = getattr(self._lib, f"{prefix}_learned_dv_V")
        except AttributeError as err:
            raise BuildError(f"{self.library.name} lacks the learning symbols of prefix "
                             f"'{prefix}': {err}") from None
        self._learn.argtypes = [ctypes.POINTER(real)]
        self._learn.restype = ctypes.c_int
        for fn in (self._table, self._dv):
            fn.argtypes = []
            fn.restype = ctypes.POINTER(real)
        self._dtype = np.float32 if precision == "float" else np.float64

    def learn(self, e_m) -> int:
        """``<prefix>_learn`` with the trial's error ``e_m`` (N samples, m); its return code."""
        e = np.ascontiguousarray(np.asarray(e_m, dtype=float).ravel(), dtype=self._dtype)
        if e.size != self.n_points:
            raise ValueError(f"learn takes {self.n_points} errors, got {e.size}")
        return int(self._learn(e.ctypes.data_as(ctypes.POINTER(self._real))))

    @property
    def table_V(self) -> np.ndarray:
        """A copy of the module's current table, V (float64)."""
        return np.ctypeslib.as_array(self._table(), (self.n_points,)).astype(float)

    @property
    def dv_V(self) -> np.ndarray:
        """A copy of the module's learned correction, V (float64)."""
        return np.ctypeslib.as_array(self._dv(), (self.n_learn,)).astype(float)
