"""A wave table as a C module: export, its compiled player and its Python model.

:func:`export_table` writes the table of a wave-table file (:mod:`studio.controllers.table_file`)
as ``<prefix>.h``/``<prefix>.c``: the table as ``static const float <prefix>_table_V[N]`` (or
``double``), a sample index in the caller-owned ``<prefix>_state`` and

- ``<prefix>_init(s)`` / ``<prefix>_reset(s)``: the index back to the first sample (what runs
  before the scan and between trials or periods);
- ``<prefix>_step(s, r_m, y_m)``: the voltage of the current sample, clamped to the output
  limits, then the index advanced; after the last sample every step holds it.

The step has the signature of the other exported controllers (:mod:`studio.codegen.export`), so
the host harness ``main.c``, the DSK skeleton, the sanitizer run, the cross build and the
instruction count are theirs.  ``r_m`` and ``y_m`` are unused: the table alone (base ``ff``) is
the whole command.  Nothing a caller passes can make the step read outside the table or return a
non-finite value (the table is checked finite at export), so the hostile-input rules of the
other modules have nothing to reject here.

:class:`TableCController` loads the compiled module with :mod:`ctypes`; :class:`TableModel` is
the Python :class:`studio.controllers.table.TableFeedForward` (its CasADi step, as simulated)
driven with the same table and index logic.  :func:`compare_table` runs both side by side:
bit-identical in double, and in float equal to the model's output rounded to single precision
(the clamp limits are single-precision numbers, and rounding is monotonic, so clamping the
rounded table is rounding the clamped one).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

import studio
from studio.codegen.buffer import BufferedFunction
from studio.codegen.errors import BuildError, CodegenError
from studio.codegen.export import (PRECISIONS, ExportResult, _IDENT, _array_body, _literal,
                                   _template)
from studio.codegen.floatify import find_double_usage
from studio.codegen.verify import Comparison, output_agreement

__all__ = ["PLAYER_ONLY", "TableCController", "TableModel", "compare_table", "export_table",
           "table_description"]

#: the template substitutions of the plain player (no learning law: a constant table); a
#: :class:`studio.codegen.table_learning.TableLearning` gives the same keys for its module
PLAYER_ONLY = {"table_const": "const ",
               "data_note": "The module keeps no global mutable data, allocates nothing and is "
                            "re-entrant\n * for distinct state structs.",
               "learning_doc": "", "learning_decls": "", "learning_data": ""}


def _table_values(table_V) -> np.ndarray:
    v = np.asarray(table_V, dtype=float)
    if v.ndim != 1 or v.size == 0:
        raise CodegenError(f"a wave table is one non-empty row of samples, got shape {v.shape}")
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        raise CodegenError(f"table_V[{bad[0]}] = {v[bad[0]]} is not finite")
    return v


def export_table(table_V, prefix: str, out_dir, precision: str, u_min_V: float, u_max_V: float,
                 description: str = "", *, Ts_s: float | None = None,
                 learning=None) -> ExportResult:
    """Write the C module of a wave table, its host harness and its DSK skeleton.

    Parameters
    ----------
    table_V : array_like, shape (N,)
        The command of every sample, V (finite; clamped to the limits by the step).
    prefix : str
        C identifier prefixing every symbol and naming the files.
    out_dir : str or os.PathLike
        Directory to write into (created if needed).
    precision : {"float", "double"}
        Type of the table and of the step's arithmetic.
    u_min_V, u_max_V : float
        Output limits in V.
    description : str, optional
        Text for the file headers.
    Ts_s : float, optional
        Control period in s the table is played at (header and DSK timer).
    learning : studio.codegen.table_learning.TableLearning, optional
        A learning law to export with the table: the table becomes mutable and
        ``<prefix>_learn`` rewrites it between trials (its ``start_V`` and ``dv_V`` must be of
        the table's length and ``N - m``).

    Returns
    -------
    ExportResult
        ``p`` is the table (float64, V), ``n_state`` 0, ``fun`` None (the module is no CasADi
        kernel).

    Raises
    ------
    CodegenError
        A bad prefix, precision, limits or period, or an empty or non-finite table, or a value
        that overflows single precision in a float module; a learning law for another table.
    """
    if not isinstance(prefix, str) or not _IDENT.match(prefix):
        raise CodegenError(f"prefix {prefix!r} is not a C identifier; use letters, digits and "
                           "'_', starting with a letter")
    if precision not in PRECISIONS:
        raise CodegenError(f"precision {precision!r} unknown; use 'float' or 'double'")
    u_min_V, u_max_V = float(u_min_V), float(u_max_V)
    if not (np.isfinite(u_min_V) and np.isfinite(u_max_V) and u_min_V < u_max_V):
        raise CodegenError(f"voltage limits [{u_min_V}, {u_max_V}] V must be finite with "
                           "u_min_V < u_max_V")
    if Ts_s is not None and not (np.isfinite(Ts_s) and Ts_s > 0):
        raise CodegenError(f"Ts_s={Ts_s} must be a positive period in s")
    v = _table_values(table_V)
    warnings = []
    if precision == "float":
        with np.errstate(over="ignore"):
            big = np.flatnonzero(~np.isfinite(v.astype(np.float32)))
        if big.size:
            raise CodegenError(f"table_V[{big[0]}] = {v[big[0]]} overflows single precision; "
                               "export in double")
        for name, lim in (("u_min_V", u_min_V), ("u_max_V", u_max_V)):
            if float(np.float32(lim)) != lim:
                warnings.append(f"{name} = {lim:g} V is not a single-precision number; the "
                                "float module clamps to its rounding")
    if learning is not None and learning.n_points != v.size:
        raise CodegenError(f"the learning law is for a table of {learning.n_points} samples, "
                           f"not {v.size}")
    outside = int(np.count_nonzero((v < u_min_V) | (v > u_max_V)))
    if outside:
        warnings.append(f"{outside} of {v.size} table samples lie outside [{u_min_V:g}, "
                        f"{u_max_V:g}] V and are clamped")
    lines = [ln.rstrip().replace("*/", "* /") for ln in description.strip().splitlines()]
    desc_block = (" *\n" + "".join(f" * {ln}\n" if ln else " *\n" for ln in lines)) if lines else ""
    title = lines[0] if lines else f"wave table of {v.size} samples exported to C"
    subs = {
        "prefix": prefix,
        "PREFIX": prefix.upper(),
        "title": title,
        "description_block": desc_block,
        "studio_version": studio.__version__,
        "precision": precision,
        "real": precision,
        "n_points": str(v.size),
        "u_min_lit": _literal(u_min_V, precision),
        "u_max_lit": _literal(u_max_V, precision),
        "ts_define": (f"/* Control period in s the table is played at. */\n"
                      f"#define {prefix.upper()}_TS_S {_literal(Ts_s, precision)}\n"
                      if Ts_s is not None else ""),
        "float_note": ("\n * Single precision throughout: the table holds float literals and the "
                       "step does no double\n * operation." if precision == "float" else ""),
        "table_values": _array_body(v, precision, v.size),
        "print_digits": "9" if precision == "float" else "17",
        "real_cast": "(float)" if precision == "float" else "",
        "sample_rate_Hz": f"{1.0 / Ts_s:.0f}UL" if Ts_s is not None else "10000UL",
        "ts_comment": (f"1/Ts of the table (Ts = {Ts_s:g} s)" if Ts_s is not None
                       else "placeholder (no period given at export), set 1/Ts of the table"),
    }
    subs.update(PLAYER_ONLY if learning is None else learning.substitutions(prefix, precision))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    texts = {
        f"{prefix}.h": _template("table_module.h.in").substitute(subs),
        f"{prefix}.c": _template("table_module.c.in").substitute(subs),
        "main.c": _template("main.c.in").substitute(subs),
        "dsk6713_main.c": _template("dsk6713_main.c.in").substitute(subs),
    }
    if precision == "float":
        for name in (f"{prefix}.h", f"{prefix}.c"):
            uses = find_double_usage(texts[name])
            if uses:
                raise CodegenError(f"{name}: double arithmetic left in the float module "
                                   f"({uses[0]}); please report this with the table")
    for name, text in texts.items():
        (out_dir / name).write_text(text)
    return ExportResult(
        prefix=prefix, precision=precision, out_dir=out_dir, header=out_dir / f"{prefix}.h",
        source=out_dir / f"{prefix}.c", harness=out_dir / "main.c",
        dsk_main=out_dir / "dsk6713_main.c", fun=None, p=v.copy(), state0=np.zeros(0),
        u_min_V=u_min_V, u_max_V=u_max_V, n_state=0, n_instructions=0,
        description=description, warnings=tuple(dict.fromkeys(warnings)),
        Ts_s=None if Ts_s is None else float(Ts_s))


def table_description(problem, doc: dict, path: Path, base: str) -> str:
    """Header text of an exported table: where it came from and how to play it.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem it is exported for (delay, voltage limits in V).
    doc : dict
        The wave-table file as read (:func:`studio.controllers.table_file.load_table_file`).
    path : pathlib.Path
        The file.
    base : str
        The feedback it is exported under.

    Returns
    -------
    str
    """
    import textwrap

    delay = problem.sensor.delay_samples
    n = doc["n_points"]
    paras = [f"Wave table for problem '{problem.name}' from {path.name}",
             f"Source: {doc['source']}, learned or optimised with base '{doc['base']}'; exported "
             f"as base '{base}' (the table alone, no feedback).  {n} samples played at "
             f"Ts = {doc['period_s']:g} s ({n * doc['period_s']:g} s).",
             f"Call the step once per period from the first sample of the scan: it returns the "
             f"command v_k of sample k, clamped to [{problem.actuator.u_min_V:g}, "
             f"{problem.actuator.u_max_V:g}] V.  The table was made for a computation delay of "
             f"{delay} sample(s): v_k acts from t_(k+{delay}).  r_m and y_m are not used."]
    if doc.get("problem") != problem.name or doc.get("problem_sha256") != problem.sha256:
        paras.append(f"Made for problem '{doc.get('problem')}' (sha256 "
                     f"{str(doc.get('problem_sha256'))[:16]}), exported for this one.")
    lines: list[str] = []
    for para in paras:
        lines += textwrap.wrap(para, width=92) + [""]
    return "\n".join(lines).rstrip()


class TableCController:
    """The compiled table player, loaded from its shared library.

    Parameters
    ----------
    library : pathlib.Path
        Shared library from :func:`studio.codegen.build.build_shared_library`.
    prefix : str
        The module's symbol prefix.
    precision : {"float", "double"}
        The module's arithmetic.

    Notes
    -----
    The interface of :class:`studio.codegen.sil.CController`: ``init()``, ``step(r_m, y_m)``,
    ``run(r_m, y_m)``, ``state``, ``n_rejected`` and ``n_reset`` (both always 0: nothing is
    rejected), plus ``reset()``, ``index`` and ``n_held``.
    """

    n_state = 0

    def __init__(self, library: Path, prefix: str, precision: str):
        self.library = Path(library)
        self.prefix = prefix
        self.precision = precision
        real = ctypes.c_float if precision == "float" else ctypes.c_double

        class State(ctypes.Structure):
            _fields_ = [("index", ctypes.c_ulong), ("n_held", ctypes.c_ulong)]

        lib = ctypes.CDLL(str(self.library))
        try:
            self._init = getattr(lib, f"{prefix}_init")
            self._reset = getattr(lib, f"{prefix}_reset")
            self._step = getattr(lib, f"{prefix}_step")
            sizeof = getattr(lib, f"{prefix}_sil_sizeof_state")
        except AttributeError as err:
            raise BuildError(f"{self.library.name} lacks the table symbols of prefix "
                             f"'{prefix}': {err}") from None
        for fn in (self._init, self._reset):
            fn.argtypes = [ctypes.POINTER(State)]
            fn.restype = None
        self._step.argtypes = [ctypes.POINTER(State), real, real]
        self._step.restype = real
        sizeof.restype = ctypes.c_size_t
        if sizeof() != ctypes.sizeof(State):
            raise BuildError(f"{self.library.name}: {prefix}_state has {sizeof()} bytes in C but "
                             f"{ctypes.sizeof(State)} in the ctypes view of a table player")
        self._lib = lib
        self._state = State()
        self._ptr = ctypes.pointer(self._state)
        self.init()

    def init(self) -> None:
        """``<prefix>_init``: the first sample next, counters cleared."""
        self._init(self._ptr)

    def reset(self) -> None:
        """``<prefix>_reset``: back to the first sample."""
        self._reset(self._ptr)

    def step(self, r_m: float, y_m: float) -> float:
        """``<prefix>_step``: the voltage of the current sample, V (``r_m``, ``y_m`` in m,
        unused)."""
        return float(self._step(self._ptr, float(r_m), float(y_m)))

    def run(self, r_m, y_m) -> np.ndarray:
        """Step through sequences from the current index; voltages in V."""
        return np.array([self.step(r, y) for r, y in zip(np.ravel(r_m), np.ravel(y_m))])

    @property
    def index(self) -> int:
        """The sample the next step plays (N once the table has been played)."""
        return int(self._state.index)

    @property
    def n_held(self) -> int:
        """Steps since init or reset that held the last sample."""
        return int(self._state.n_held)

    @property
    def state(self) -> np.ndarray:
        return np.zeros(0)

    n_rejected = 0
    n_reset = 0


class TableModel:
    """The Python :class:`~studio.controllers.table.TableFeedForward` playing a table, sample by
    sample, with the C module's index logic.

    Step k evaluates the controller's CasADi step (as the simulation does) with the reference
    input ``[r_k, v_min(k, N-1)]``: the table voltage of sample k, the last one after the table.

    Parameters
    ----------
    controller : studio.controllers.table.TableFeedForward
        The table controller (its context gives the limits).
    table_V : array_like, shape (N,)
        The table, V.
    precision : {"double", "float"}
        ``"float"`` plays the table rounded to single precision, as the float module stores it,
        and rounds the output (exact: the clamp of rounded values is a rounded value).
    """

    n_state = 0
    n_rejected = 0
    n_reset = 0

    def __init__(self, controller, table_V, precision: str = "double"):
        if controller.n_reference != 2:
            raise CodegenError(f"controller '{controller.name}' takes no voltage table")
        v = _table_values(table_V)
        self.precision = precision
        if precision == "float":
            v = v.astype(np.float32).astype(float)
        self.table_V = v
        self._ev = ev = BufferedFunction(controller.function())
        self._r, self._y = ev.arg("r"), ev.arg("y")
        self._x = ev.arg("state")
        ev.arg("p")[:] = controller.param_vector()
        self._x0 = np.asarray(controller.init(), dtype=float).ravel()
        self._u, self._xn = ev.out("u"), ev.out("state_next")
        self.init()

    def init(self) -> None:
        """The first sample next."""
        self.index = 0
        self.n_held = 0
        self._x[:] = self._x0

    reset = init

    def step(self, r_m: float, y_m: float) -> float:
        """One period: the controller's voltage (V) with the current sample as its table."""
        n = self.table_V.size
        if self.index < n:
            v = self.table_V[self.index]
            self.index += 1
        else:
            v = self.table_V[n - 1]
            self.n_held += 1
        self._r[0] = r_m
        self._r[1] = v
        self._y[0] = y_m
        self._ev()
        self._x[:] = self._xn
        u = float(self._u[0])
        return float(np.float32(u)) if self.precision == "float" else u

    def run(self, r_m, y_m) -> np.ndarray:
        """Step through sequences from the current index; voltages in V."""
        return np.array([self.step(r, y) for r, y in zip(np.ravel(r_m), np.ravel(y_m))])

    @property
    def state(self) -> np.ndarray:
        return np.zeros(0)


def compare_table(export: ExportResult, model: TableModel, c_controller: TableCController,
                  r_m, y_m) -> Comparison:
    """The compiled table against its Python model on one input sequence, from the first sample.

    Parameters
    ----------
    export : ExportResult
        The exported table.
    model : TableModel
        The Python model in the module's precision.
    c_controller : TableCController
        The loaded module (re-initialised here).
    r_m, y_m : array_like
        Inputs in m (unused by both; their length is the number of steps: make it exceed the
        table to check the hold).

    Returns
    -------
    Comparison
        Passed only if every output is equal (bitwise; in float to the model's rounding) and
        both end at the same index.
    """
    c_controller.init()
    model.init()
    u_c = c_controller.run(r_m, y_m)
    u_ref = model.run(r_m, y_m)
    agree = output_agreement(u_c, u_ref, export.precision)
    equal = bool(np.array_equal(u_c, u_ref))
    d_index = float(abs(c_controller.index - model.index) + abs(c_controller.n_held
                                                                 - model.n_held))
    return Comparison(export.precision, int(u_c.size), u_c, u_ref, agree.max_abs_du_V,
                      agree.max_rel_du, agree.max_ulp, d_index, 0, 0,
                      bool(equal and d_index == 0))
