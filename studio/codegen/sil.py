"""Software in the loop: the compiled C controller, and its model twin, callable from Python.

:class:`CController` loads the shared library of an exported module with :mod:`ctypes` and runs
``<prefix>_init`` / ``<prefix>_step`` exactly as the DSP would, so the closed loop can be
simulated with the Python plant and the C controller.  :class:`ModelController` runs the same
step logic (the hostile-input rules of :mod:`studio.codegen.export`: input limit, subnormal
inputs as zero, rejection of non-finite results, state reset, clamp) on the exported CasADi
function -- in double with CasADi, in float with
:class:`studio.codegen.float32_eval.Float32Evaluator` -- and is the reference the C is compared
against.  Both have the same interface: ``init()``, ``step(r_m, y_m) -> u_V``, ``state``,
``n_rejected``, ``n_reset``.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from studio.codegen.buffer import BufferedFunction
from studio.codegen.build import build_directory, build_shared_library
from studio.codegen.errors import BuildError
from studio.codegen.export import ExportResult
from studio.codegen.float32_eval import Float32Evaluator


class CController:
    """The compiled controller, loaded from its shared library.

    Parameters
    ----------
    library : pathlib.Path
        Shared library from :func:`studio.codegen.build.build_shared_library`.
    prefix : str
        The module's symbol prefix.
    precision : {"float", "double"}
        The module's arithmetic.
    n_state : int
        Length of the state vector.

    Examples
    --------
    >>> ctl = CController.from_export(export, build_dir)  # doctest: +SKIP
    >>> ctl.init()
    >>> u_V = ctl.step(1e-6, 0.0)
    """

    def __init__(self, library: Path, prefix: str, precision: str, n_state: int):
        self.library = Path(library)
        self.prefix = prefix
        self.precision = precision
        self.n_state = int(n_state)
        real = ctypes.c_float if precision == "float" else ctypes.c_double
        self._real = real

        class State(ctypes.Structure):
            _fields_ = [
                ("x", real * max(self.n_state, 1)),
                ("u_hold_V", real),
                ("n_rejected", ctypes.c_ulong),
                ("n_reset", ctypes.c_ulong),
                ("n_failed_in_row", ctypes.c_uint),
            ]

        self._lib = ctypes.CDLL(str(self.library))
        try:
            self._init = getattr(self._lib, f"{prefix}_init")
            self._step = getattr(self._lib, f"{prefix}_step")
            sizeof = getattr(self._lib, f"{prefix}_sil_sizeof_state")
        except AttributeError as err:
            raise BuildError(f"{self.library.name} lacks the symbols of prefix '{prefix}': {err}")
        self._init.argtypes = [ctypes.POINTER(State)]
        self._init.restype = None
        self._step.argtypes = [ctypes.POINTER(State), real, real]
        self._step.restype = real
        sizeof.restype = ctypes.c_size_t
        if sizeof() != ctypes.sizeof(State):
            raise BuildError(
                f"{self.library.name}: {prefix}_state has {sizeof()} bytes in C but "
                f"{ctypes.sizeof(State)} in the ctypes view; precision or state size mismatch"
            )
        self._state = State()
        self._ptr = ctypes.pointer(self._state)
        self.init()

    @classmethod
    def from_export(
        cls, export: ExportResult, build_dir: Path | None = None, compiler: str = "gcc"
    ) -> "CController":
        """Build the shared library of an export and load it.

        Parameters
        ----------
        export : ExportResult
            The exported module.
        build_dir : pathlib.Path, optional
            Where to build (default ``<out_dir>/build``).
        compiler : str, optional
            ``"gcc"`` or ``"clang"``.

        Returns
        -------
        CController
            Initialised controller.
        """
        lib = build_shared_library(export, build_directory(export, build_dir), compiler)
        return cls(lib, export.prefix, export.precision, export.n_state)

    def init(self) -> None:
        """Reset to the exported initial state (``<prefix>_init``)."""
        self._init(self._ptr)

    def step(self, r_m: float, y_m: float) -> float:
        """One control period (``<prefix>_step``).

        Parameters
        ----------
        r_m : float
            Reference in m (rounded to float for a float module, as the C call does).
        y_m : float
            Measured position in m.

        Returns
        -------
        float
            Actuator voltage in V.
        """
        return float(self._step(self._ptr, float(r_m), float(y_m)))

    def run(self, r_m, y_m) -> np.ndarray:
        """Step through sequences, from the current state.

        Parameters
        ----------
        r_m, y_m : array_like
            Reference and measurement in m, one per step.

        Returns
        -------
        numpy.ndarray
            Voltages in V.
        """
        return np.array([self.step(r, y) for r, y in zip(np.ravel(r_m), np.ravel(y_m))])

    @property
    def state(self) -> np.ndarray:
        """Current state vector (copy)."""
        return np.array(self._state.x[: self.n_state], dtype=float)

    @property
    def u_hold_V(self) -> float:
        """Last valid output in V (what a rejected step returns)."""
        return float(self._state.u_hold_V)

    @property
    def n_rejected(self) -> int:
        """Steps rejected since ``init`` for an out-of-range or non-finite input or result."""
        return int(self._state.n_rejected)

    @property
    def n_reset(self) -> int:
        """State resets since ``init`` (after ``reset_after`` rejected results in a row)."""
        return int(self._state.n_reset)


class ModelController:
    """The exported function with the C module's step logic, evaluated in Python.

    Parameters
    ----------
    export : ExportResult
        The exported module (function, ``p``, initial state, limits, precision).
    precision : {"float", "double"}, optional
        Arithmetic; default the export's.  ``"double"`` evaluates with CasADi, ``"float"`` with
        :class:`~studio.codegen.float32_eval.Float32Evaluator`.
    """

    def __init__(self, export: ExportResult, precision: str | None = None):
        self.precision = precision or export.precision
        self.n_state = export.n_state
        fun = export.fun
        if self.precision == "float":
            f32 = np.float32
            ev = Float32Evaluator(fun)
            p = export.p.astype(np.float32)
            self._cast = f32
            self._x0 = export.state0.astype(np.float32)
            self._u_min, self._u_max = f32(export.u_min_V), f32(export.u_max_V)
            self._limit, self._tiny = f32(export.input_limit_m), np.finfo(f32).tiny

            def evaluate(x, r, y):
                u, xn = ev(x, r, y, p)
                return u[0], xn
        else:
            self._cast = float
            self._x0 = export.state0.astype(float)
            self._u_min, self._u_max = export.u_min_V, export.u_max_V
            self._limit, self._tiny = float(export.input_limit_m), np.finfo(float).tiny
            # CasADi's own evaluation, without per-step conversions (see studio.codegen.buffer)
            ev = BufferedFunction(fun)
            x_in, r_in, y_in = ev.arg("state"), ev.arg("r"), ev.arg("y")
            ev.arg("p")[:] = export.p
            u_out, xn_out = ev.out("u"), ev.out("state_next")

            def evaluate(x, r, y):
                x_in[:] = x
                r_in[0] = r
                y_in[0] = y
                ev()
                return float(u_out[0]), xn_out.copy()

        self._evaluate = evaluate
        self._reset_after = int(export.reset_after)
        self._u_safe = self._cast(min(max(0.0, export.u_min_V), export.u_max_V))
        self.init()

    def init(self) -> None:
        """Reset to the exported initial state."""
        self._x = self._x0.copy()
        self._u_hold = self._u_safe
        self._n_rejected = 0
        self._n_reset = 0
        self._n_failed_in_row = 0

    def step(self, r_m: float, y_m: float) -> float:
        """One control period with the C module's rules.

        Parameters
        ----------
        r_m, y_m : float
            Reference and measured position in m.

        Returns
        -------
        float
            Voltage in V: the clamped output, or the held one for a rejected step.
        """
        with np.errstate(all="ignore"):  # a huge double becomes inf in float, as in C
            r, y = self._cast(r_m), self._cast(y_m)
        if not (abs(r) <= self._limit and abs(y) <= self._limit):  # False for NaN
            self._n_rejected += 1
            return float(self._u_hold)
        # subnormal inputs as zeros of their sign
        r = r * 0 if -self._tiny < r < self._tiny else r
        y = y * 0 if -self._tiny < y < self._tiny else y
        with np.errstate(all="ignore"):
            u, xn = self._evaluate(self._x, r, y)
        if not (np.isfinite(u) and np.all(np.isfinite(xn))):
            self._n_rejected += 1
            self._n_failed_in_row += 1
            if self._n_failed_in_row >= self._reset_after:
                self._x = self._x0.copy()
                self._n_failed_in_row = 0
                self._n_reset += 1
            return float(self._u_hold)
        self._n_failed_in_row = 0
        self._x = xn
        u = self._u_max if u > self._u_max else (self._u_min if u < self._u_min else u)
        self._u_hold = u
        return float(u)

    def run(self, r_m, y_m) -> np.ndarray:
        """Step through sequences (see :meth:`CController.run`)."""
        return np.array([self.step(r, y) for r, y in zip(np.ravel(r_m), np.ravel(y_m))])

    @property
    def state(self) -> np.ndarray:
        """Current state vector (copy, as float64)."""
        return np.array(self._x[: self.n_state], dtype=float)

    @property
    def n_rejected(self) -> int:
        """Steps rejected since ``init``."""
        return self._n_rejected

    @property
    def n_reset(self) -> int:
        """State resets since ``init``."""
        return self._n_reset
