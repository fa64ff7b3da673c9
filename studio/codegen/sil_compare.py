"""Software in the loop: the compiled controller against the Python one, on the benchmark.

:func:`sil_compare` runs the per-step loop of :mod:`studio.codegen.loop` twice over the same
grid, noise and plant: with the controller's CasADi function in double, as simulated and tuned,
and with the compiled module (:class:`studio.codegen.sil.CController`) driving the plant while
its model (:class:`studio.codegen.sil.ModelController`) follows in lockstep.  The verdict is a
:class:`SilComparison`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from studio.codegen.loop import LoopTrace, PythonController, make_loop, run_loop
from studio.codegen.sil import ModelController
from studio.codegen.verify import DOUBLE_REL_TOL, FLOAT_ULP_TOL, output_agreement
from studio.controllers.base import Controller

__all__ = ["RMS_REL_TOL", "SilComparison", "sil_compare"]

#: Relative closed-loop RMS agreement required between the C and the Python loop.
RMS_REL_TOL = 0.01


@dataclass(frozen=True)
class SilComparison:
    """The compiled controller in the closed loop against the Python controller.

    Attributes
    ----------
    precision : str
        The module's arithmetic.
    n_samples : int
        Samples simulated.
    max_abs_du_V : float
        Largest ``|u_C - u_model|`` in V, the model (:class:`~studio.codegen.sil.ModelController`:
        CasADi in double, the float32 evaluator in float) fed the C loop's own ``(r, y)`` at
        every step.  Fed identical inputs, no feedback can hide or amplify a difference, so this
        is the code's own error.
    max_rel_du : float
        ``max_abs_du_V / max |u_model|``.
    max_ulp : float
        ``max_abs_du_V`` in float32 spacings at ``max |u_model|`` (float; nan for double).
    closed_loop_max_abs_du_V : float
        Largest difference in V between the voltages the C loop and the Python loop commanded
        (each with its own trajectory).  0 in double; in float it includes single-precision
        arithmetic and the DAC steps it flips.
    sil_rms_m, python_rms_m : float
        Tracking RMS of the C loop and of the Python (double) loop, m.
    rms_rel_diff : float
        ``|sil_rms_m - python_rms_m| / python_rms_m``.
    n_rejected : int
        Steps the C rejected for a non-finite input or result (must be 0).
    passed : bool
        Within :data:`studio.codegen.verify.DOUBLE_REL_TOL` relative (double) or
        :data:`studio.codegen.verify.FLOAT_ULP_TOL` ulp (float), RMS within
        :data:`RMS_REL_TOL`, nothing rejected.
    wall_s : float
        Time of both runs, s.
    """

    precision: str
    n_samples: int
    max_abs_du_V: float
    max_rel_du: float
    max_ulp: float
    closed_loop_max_abs_du_V: float
    sil_rms_m: float
    python_rms_m: float
    rms_rel_diff: float
    n_rejected: int
    passed: bool
    wall_s: float
    sil: LoopTrace = field(repr=False, compare=False, default=None)
    python: LoopTrace = field(repr=False, compare=False, default=None)

    @property
    def problems(self) -> list[str]:
        """One line per failed criterion."""
        out = []
        if self.precision == "float":
            if not self.max_ulp <= FLOAT_ULP_TOL:
                out.append(f"SIL: C and float32 model differ by {self.max_ulp:.3g} ulp "
                           f"(max |du| {self.max_abs_du_V:.3g} V; limit {FLOAT_ULP_TOL:g} ulp)")
        elif not self.max_rel_du <= DOUBLE_REL_TOL:
            out.append(f"SIL: C and CasADi differ by {self.max_rel_du:.3g} relative "
                       f"(max |du| {self.max_abs_du_V:.3g} V; limit {DOUBLE_REL_TOL:g})")
        if not self.rms_rel_diff <= RMS_REL_TOL:
            why = ""
            if self.precision == "float" and self.max_ulp <= FLOAT_ULP_TOL:
                # The C is its float32 model: what differs is single precision itself (errors of
                # about one DAC step, which move a quantisation-limited RMS by about 1 %).
                why = (f"; the C equals its float32 model to {self.max_ulp:.3g} ulp, so this is "
                       "the effect of single precision, not a code error (try --precision "
                       "double)")
            out.append(f"SIL: tracking RMS {self.sil_rms_m:.4g} m with the C controller vs "
                       f"{self.python_rms_m:.4g} m in Python ({100 * self.rms_rel_diff:.2f} % "
                       f"apart; limit {100 * RMS_REL_TOL:g} %){why}")
        if self.n_rejected:
            out.append(f"SIL: the C rejected {self.n_rejected} steps as non-finite")
        return out

    def to_dict(self) -> dict:
        """Summary for JSON output (the numbers and the verdict, not the traces)."""
        keys = ("precision", "n_samples", "max_abs_du_V", "max_rel_du", "max_ulp",
                "closed_loop_max_abs_du_V", "sil_rms_m", "python_rms_m", "rms_rel_diff",
                "n_rejected", "passed", "wall_s")
        return {k: getattr(self, k) for k in keys}


def sil_compare(problem, controller: Controller, export, c_controller, t_s=None,
                loop=None, *, python=None, twin=None) -> SilComparison:
    """Software in the loop: the compiled controller against the Python one on the benchmark.

    Two runs of :func:`~studio.codegen.loop.run_loop` over the same grid, noise and plant:

    - the Python loop: the controller's CasADi function in double, as simulated and tuned;
    - the C loop: the compiled module (:class:`~studio.codegen.sil.CController`) drives the
      plant, while its model (:class:`~studio.codegen.sil.ModelController` in the module's
      precision) is fed the same ``(r, y)`` in lockstep.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem.
    controller : studio.controllers.base.Controller
        The controller that was exported.
    export : studio.codegen.export.ExportResult
        Its export.
    c_controller : studio.codegen.sil.CController
        The loaded module (re-initialised here).
    t_s : numpy.ndarray, optional
        Time grid, s (default the problem's benchmark).
    loop : studio.simulate.ClosedLoop, optional
        A loop from :func:`~studio.codegen.loop.make_loop` to reuse.
    python : object, optional
        The Python controller of the double loop (``init()``, ``step(r_m, y_m)``, already
        initialised); default :class:`~studio.codegen.loop.PythonController` of ``controller``.
        A wave table passes its :class:`~studio.codegen.table_export.TableModel`.
    twin : object, optional
        The model fed the C loop's inputs in lockstep; default
        :class:`~studio.codegen.sil.ModelController` of ``export``.

    Returns
    -------
    SilComparison
        Differences, RMS values and the verdict (criteria in its docstring).
    """
    t0 = time.perf_counter()
    loop = loop or make_loop(problem)
    py = run_loop(problem, controller, python or PythonController(controller), t_s, loop=loop)
    c_controller.init()
    twin = twin or ModelController(export)
    sil = run_loop(problem, controller, c_controller.step, t_s, twin=twin, loop=loop)
    agree = output_agreement(sil.u_cmd_V, sil.u_twin_V, export.precision)
    rms_rel = abs(sil.rms_m - py.rms_m) / py.rms_m if py.rms_m > 0 else abs(sil.rms_m)
    n_rej = int(c_controller.n_rejected)
    ok = bool(agree.within_tol and rms_rel <= RMS_REL_TOL and n_rej == 0
              and np.isfinite(agree.max_abs_du_V))
    return SilComparison(
        precision=export.precision, n_samples=int(sil.t_s.size),
        max_abs_du_V=agree.max_abs_du_V, max_rel_du=agree.max_rel_du, max_ulp=agree.max_ulp,
        closed_loop_max_abs_du_V=float(np.max(np.abs(sil.u_cmd_V - py.u_cmd_V))),
        sil_rms_m=sil.rms_m, python_rms_m=py.rms_m, rms_rel_diff=float(rms_rel),
        n_rejected=n_rej, passed=ok, wall_s=time.perf_counter() - t0, sil=sil, python=py)
