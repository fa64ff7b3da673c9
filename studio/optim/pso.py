"""Global-best particle swarm optimisation with the settings of the thesis (Chapter 2).

The update is the thesis' eq. (23)-(24), for particle ``i`` at iteration ``k``:

    ``v <- chi * (w_k * v + c1 * r1 * (p_i - x) + c2 * r2 * (p_g - x))``,   ``x <- x + v``

with ``r1, r2 ~ U[0, 1)`` drawn per particle and per coordinate, ``p_i`` the particle's best
position and ``p_g`` the swarm's best.  The whole swarm is evaluated in one ``cost_batch`` call per
iteration (synchronous update), which is what lets a mapped CasADi model simulate ten parameter
sets at once.

Constriction factor
-------------------
Clerc and Kennedy's factor is ``chi = 2 kappa / |2 - phi - sqrt(phi^2 - 4 phi)|`` with
``phi = c1 + c2``.  The thesis uses ``c1 = c2 = 2``, i.e. ``phi = 4``, where the formula gives
``chi = 1`` exactly (for ``phi <= 4`` the square root is imaginary and the modulus is 2, so
``chi = kappa = 1`` again).  With the thesis' settings the constriction is therefore inactive and the
method is Shi and Eberhart's inertia-weight PSO: what keeps the swarm from diverging is the
decreasing inertia (0.9 -> 0.4) together with the velocity clamp, as in their original setting.
The default ``constriction="clerc"`` reproduces that; pass e.g. ``c1=c2=2.05`` to get the classic
``chi ~= 0.7298``, or a number to impose ``chi`` directly.

Stopping rules
--------------
The thesis stops at 2000 iterations, at a change of the global best below 1e-6 between
neighbouring iterations, or after 500 iterations without change.  Taken literally, the second rule
fires at the first iteration in which no particle improves (the best is piecewise constant in a
swarm), so the two tolerance rules are merged into one robust test: stop when the global best has
not improved by more than ``tol`` over ``stall_iterations`` consecutive iterations, measured against
its value at the last improvement larger than ``tol`` (so a slow creep of sub-tolerance steps
cannot hide in per-iteration comparisons).  ``tol`` is relative by default because an RMS fit error
in m is ~1e-7, where an absolute 1e-6 would stop at once; ``tol_mode="absolute"`` gives the literal
reading.  The status then tells which of the thesis' two situations occurred:

- :data:`~studio.optim.base.STATUS_CONVERGED`: the best still moved, by less than ``tol``
  (the "global error gradient below 1e-6");
- :data:`~studio.optim.base.STATUS_STALLED`: the best did not change at all
  ("500 iterations without change": a plateau or a stuck swarm, not evidence of a minimum);
- :data:`~studio.optim.base.STATUS_MAX_ITER`: ``max_iter`` or ``max_evaluations`` reached first;
- :data:`~studio.optim.base.STATUS_FAILED`: no finite cost was ever returned.

References
----------
Y. Shi, R. Eberhart, "A modified particle swarm optimizer", IEEE ICEC 1998.
M. Clerc, J. Kennedy, "The particle swarm - explosion, stability, and convergence in a
multidimensional complex space", IEEE Trans. Evol. Comput. 6(1), 2002.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import final

import numpy as np

from studio.errors import StudioError
from studio.progress import bar as progress_bar
from studio.optim.base import (
    STATUS_CONVERGED,
    STATUS_FAILED,
    STATUS_MAX_ITER,
    STATUS_STALLED,
    CostBatch,
    OptimResult,
    Optimizer,
    check_bounds,
    check_start,
    evaluate_batch,
)

__all__ = ["ParticleSwarm", "inertia_schedule", "constriction_factor"]

_INITS = ("random", "sobol")
_TOL_MODES = ("relative", "absolute")


def inertia_schedule(iteration: int, w_start: float = 0.9, w_end: float = 0.4,
                     n_iter: int = 500) -> float:
    """Inertia weight decreasing linearly from ``w_start`` to ``w_end``, then held.

    Parameters
    ----------
    iteration : int
        Zero-based iteration index (0 is the first velocity update).
    w_start, w_end : float
        Inertia at iteration 0 and from iteration ``n_iter`` on (dimensionless).
    n_iter : int
        Number of iterations of the linear ramp (the thesis' 500 "epochs").

    Returns
    -------
    float
        ``w_start + (w_end - w_start) * min(iteration, n_iter) / n_iter``.

    Examples
    --------
    >>> inertia_schedule(250, 0.9, 0.4, 500)
    0.65
    """
    if iteration < 0:
        raise StudioError(f"iteration must be >= 0, got {iteration}", "inertia_schedule")
    if n_iter < 1:
        raise StudioError(f"n_iter must be >= 1, got {n_iter}", "inertia_schedule")
    frac = min(iteration, n_iter) / n_iter
    return float(w_start + (w_end - w_start) * frac)


def constriction_factor(c1: float, c2: float, kappa: float = 1.0) -> float:
    """Clerc-Kennedy constriction factor ``chi`` for acceleration constants ``c1``, ``c2``.

    Parameters
    ----------
    c1, c2 : float
        Cognitive and social acceleration constants (dimensionless, >= 0).
    kappa : float, optional
        Convergence-speed parameter in (0, 1]; 1 is the usual choice.

    Returns
    -------
    float
        ``2 kappa / |2 - phi - sqrt(phi^2 - 4 phi)|`` with ``phi = c1 + c2``.  For ``phi <= 4``
        the modulus of the complex denominator is 2, so ``chi = kappa``; the formula is therefore
        continuous at the thesis' ``phi = 4``, where ``chi = 1``.

    Examples
    --------
    >>> round(constriction_factor(2.05, 2.05), 4)
    0.7298
    """
    phi = float(c1) + float(c2)
    if phi <= 4.0:
        return float(kappa)
    return float(2.0 * kappa / abs(2.0 - phi - math.sqrt(phi * phi - 4.0 * phi)))


def _sobol_points(n: int, lower: np.ndarray, upper: np.ndarray,
                  rng: np.random.Generator) -> np.ndarray:
    from scipy.stats import qmc

    try:
        sampler = qmc.Sobol(d=lower.size, scramble=True, rng=rng)
    except TypeError:  # scipy < 1.15 names the argument ``seed``
        sampler = qmc.Sobol(d=lower.size, scramble=True, seed=rng)
    # Drawing a power of two avoids scipy's balance warning; the first n points of the sequence
    # are still a valid low-discrepancy prefix (Sobol sequences are extensible).
    m = max(0, math.ceil(math.log2(n)))
    unit = sampler.random_base2(m)[:n]
    return lower + unit * (upper - lower)


@final
class ParticleSwarm(Optimizer):
    """Global-best PSO on a box, evaluating the whole swarm per ``cost_batch`` call.

    Defaults are the thesis' settings (10 particles, inertia 0.9 -> 0.4 over 500 iterations,
    ``c1 = c2 = 2``, at most 2000 iterations, tolerance 1e-6, 500 iterations without change).
    ``__init__`` only stores the arguments; everything is validated in :meth:`minimize`.

    Parameters
    ----------
    n_particles : int
        Swarm size (>= 2).
    w_start, w_end : float
        Inertia weight at the first iteration and after the ramp (dimensionless).
    w_iterations : int
        Length of the linear inertia ramp in iterations; see :func:`inertia_schedule`.
    c1, c2 : float
        Cognitive and social acceleration constants (dimensionless).
    constriction : {"clerc"} or float
        ``"clerc"``: :func:`constriction_factor` of ``c1, c2`` (1.0 for the thesis' values);
        a float in (0, 1]: that ``chi``.
    max_iter : int
        Maximum number of iterations (velocity updates); the initial swarm is iteration 0.
    tol : float
        Smallest improvement of the global best that counts as progress (units of the cost if
        ``tol_mode="absolute"``, fraction of the best cost if ``"relative"``).
    tol_mode : {"relative", "absolute"}
        How ``tol`` is applied; see the module notes on the stopping rules.
    stall_iterations : int or None
        Stop after this many consecutive iterations without progress; None disables the rule.
    init : {"random", "sobol"}
        Initial positions: uniform random, or a scrambled Sobol sequence (scrambled with ``seed``).
    v_max_fraction : float or None
        Velocity clamp per coordinate as a fraction of ``upper - lower``; None disables it.
        The thesis does not give one; 0.2 is the usual choice for inertia-weight PSO, which
        needs a clamp to stay bounded in its early, high-inertia iterations.
    max_evaluations : int or None
        Budget of evaluated points; a whole swarm is never split, so the run stops before the
        iteration that would exceed it.
    seed : int, numpy.random.Generator or None
        Seed of the generator created in :meth:`minimize`; the same integer gives bit-identical
        results.
    progress : bool
        Show a progress bar on stderr (:func:`studio.progress.bar`: only on a terminal, not
        under ``$CI``).
    callback : callable or None
        ``callback(iteration, best_f)`` called after each iteration (``iteration`` from 1).

    Notes
    -----
    Bounds are honoured at every evaluation: a position leaving the box is clipped onto it and the
    velocity component that pushed it out is reversed and halved (the SPSO 2011 confinement).  Initial velocities are drawn as ``U(lower - x, upper - x)`` (as in
    SPSO 2011), so the first step stays inside the box.  Non-finite costs count as ``+inf``.

    Examples
    --------
    >>> import numpy as np
    >>> res = ParticleSwarm(seed=1).minimize(lambda X: np.sum(X**2, axis=1), [-1, -1], [1, 1])
    >>> bool(res.f < 1e-12)
    True
    """

    def __init__(
        self,
        n_particles: int = 10,
        w_start: float = 0.9,
        w_end: float = 0.4,
        w_iterations: int = 500,
        c1: float = 2.0,
        c2: float = 2.0,
        constriction: str | float = "clerc",
        max_iter: int = 2000,
        tol: float = 1e-6,
        tol_mode: str = "relative",
        stall_iterations: int | None = 500,
        init: str = "random",
        v_max_fraction: float | None = 0.2,
        max_evaluations: int | None = None,
        seed=None,
        progress: bool = False,
        callback: Callable[[int, float], object] | None = None,
    ):
        self.n_particles = n_particles
        self.w_start = w_start
        self.w_end = w_end
        self.w_iterations = w_iterations
        self.c1 = c1
        self.c2 = c2
        self.constriction = constriction
        self.max_iter = max_iter
        self.tol = tol
        self.tol_mode = tol_mode
        self.stall_iterations = stall_iterations
        self.init = init
        self.v_max_fraction = v_max_fraction
        self.max_evaluations = max_evaluations
        self.seed = seed
        self.progress = progress
        self.callback = callback

    # -- validation ---------------------------------------------------------------------------

    def _check_settings(self) -> float:
        """Validate the stored settings and return ``chi``."""
        where = "ParticleSwarm"

        def need(ok: bool, msg: str, name: str):
            if not ok:
                raise StudioError(msg, f"{where}.{name}")

        def is_int(v) -> bool:
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

        need(is_int(self.n_particles) and self.n_particles >= 2,
             f"n_particles must be an integer >= 2, got {self.n_particles!r}", "n_particles")
        for name in ("w_start", "w_end", "c1", "c2", "tol"):
            v = getattr(self, name)
            need(isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v >= 0,
                 f"{name} must be a finite number >= 0, got {v!r}", name)
        need(is_int(self.w_iterations) and self.w_iterations >= 1,
             f"w_iterations must be an integer >= 1, got {self.w_iterations!r}", "w_iterations")
        need(is_int(self.max_iter) and self.max_iter >= 0,
             f"max_iter must be an integer >= 0, got {self.max_iter!r}", "max_iter")
        need(self.tol_mode in _TOL_MODES,
             f"tol_mode must be one of {_TOL_MODES}, got {self.tol_mode!r}", "tol_mode")
        need(self.stall_iterations is None
             or (is_int(self.stall_iterations) and self.stall_iterations >= 1),
             f"stall_iterations must be an integer >= 1 or None, got {self.stall_iterations!r}",
             "stall_iterations")
        need(self.init in _INITS, f"init must be one of {_INITS}, got {self.init!r}", "init")
        need(self.v_max_fraction is None
             or (isinstance(self.v_max_fraction, (int, float, np.floating))
                 and math.isfinite(self.v_max_fraction) and self.v_max_fraction > 0),
             f"v_max_fraction must be a number > 0 or None, got {self.v_max_fraction!r}",
             "v_max_fraction")
        need(self.max_evaluations is None
             or (is_int(self.max_evaluations) and self.max_evaluations >= self.n_particles),
             f"max_evaluations must be None or an integer >= n_particles ({self.n_particles}), "
             f"got {self.max_evaluations!r}", "max_evaluations")
        need(self.callback is None or callable(self.callback),
             "callback must be callable(iteration, best_f) or None", "callback")
        if isinstance(self.constriction, str):
            need(self.constriction == "clerc",
                 f"constriction must be 'clerc' or a number in (0, 1], got {self.constriction!r}",
                 "constriction")
            return constriction_factor(self.c1, self.c2)
        chi = self.constriction
        need(isinstance(chi, (int, float, np.floating)) and 0 < chi <= 1,
             f"constriction must be 'clerc' or a number in (0, 1], got {chi!r}", "constriction")
        return float(chi)

    # -- algorithm ----------------------------------------------------------------------------

    def minimize(self, cost_batch: CostBatch, lower, upper, x0=None) -> OptimResult:
        """Minimise ``cost_batch`` over ``lower <= x <= upper``.

        Parameters
        ----------
        cost_batch : callable
            ``cost_batch(X) -> f``, ``X`` of shape ``(n_particles, dim)``, ``f`` of shape
            ``(n_particles,)`` (``(1, n)`` and ``(n, 1)`` are accepted); units of the cost.
        lower, upper : array_like, shape (dim,)
            Finite bounds in the units of the variables, ``lower < upper``.
        x0 : array_like, shape (dim,) or (m, dim), optional
            Point(s) inside the bounds that replace the first ``m <= n_particles`` particles of
            the initial swarm (e.g. a previous estimate).

        Returns
        -------
        OptimResult
            ``history`` has one row per iteration, starting with the initial swarm.

        Raises
        ------
        StudioError
            On invalid settings, bounds or ``x0``, or if ``cost_batch`` returns the wrong shape.
        """
        t0 = time.perf_counter()
        chi = self._check_settings()
        lo, hi = check_bounds(lower, upper)
        n, dim = int(self.n_particles), lo.size
        rng = np.random.default_rng(self.seed)
        span = hi - lo
        v_max = None if self.v_max_fraction is None else float(self.v_max_fraction) * span

        if self.init == "sobol":
            X = _sobol_points(n, lo, hi, rng)
        else:
            X = lo + rng.random((n, dim)) * span
        if x0 is not None:
            X0 = check_start(x0, lo, hi, max_points=n)
            X[: X0.shape[0]] = X0
        V = rng.uniform(lo - X, hi - X)
        if v_max is not None:
            np.clip(V, -v_max, v_max, out=V)

        f = evaluate_batch(cost_batch, X)
        evaluations = n
        P, pbest_f = X.copy(), f.copy()
        i_best = int(np.argmin(pbest_f))
        g, gbest_f = P[i_best].copy(), float(pbest_f[i_best])
        history = [(evaluations, gbest_f)]

        # Reference for the tolerance rule: the best value at the last improvement > tol.
        f_ref = gbest_f
        since_progress = 0
        moved_since_ref = False
        status, message = STATUS_MAX_ITER, f"reached max_iter = {self.max_iter} iterations"
        iteration = 0

        with progress_bar("PSO", self.max_iter, enabled=self.progress) as bar:
            while iteration < self.max_iter:
                if self.max_evaluations is not None and evaluations + n > self.max_evaluations:
                    message = (f"evaluation budget max_evaluations = {self.max_evaluations} "
                               f"would be exceeded by the next swarm")
                    break
                w = inertia_schedule(iteration, self.w_start, self.w_end, self.w_iterations)
                r1 = rng.random((n, dim))
                r2 = rng.random((n, dim))
                V = chi * (w * V + self.c1 * r1 * (P - X) + self.c2 * r2 * (g - X))
                if v_max is not None:
                    np.clip(V, -v_max, v_max, out=V)
                X_new = X + V
                out = (X_new < lo) | (X_new > hi)
                X = np.clip(X_new, lo, hi)
                # Zeroing the outward velocity would freeze a swarm that collapses onto a wall
                # (every term of the update is then 0 on that coordinate); bouncing back at half
                # speed keeps probing the interior.
                V[out] *= -0.5

                f = evaluate_batch(cost_batch, X)
                evaluations += n
                iteration += 1
                better = f < pbest_f
                P[better] = X[better]
                pbest_f[better] = f[better]
                i_best = int(np.argmin(pbest_f))
                prev_best = gbest_f
                if pbest_f[i_best] < gbest_f:
                    g, gbest_f = P[i_best].copy(), float(pbest_f[i_best])
                history.append((evaluations, gbest_f))

                if self.callback is not None:
                    self.callback(iteration, gbest_f)
                bar.advance(1, note=f"PSO best {gbest_f:.4e}")

                if not math.isfinite(f_ref):
                    significant = math.isfinite(gbest_f)
                else:
                    threshold = self.tol * abs(f_ref) if self.tol_mode == "relative" else self.tol
                    significant = gbest_f < f_ref - threshold
                if significant:
                    f_ref, since_progress, moved_since_ref = gbest_f, 0, False
                else:
                    since_progress += 1
                    moved_since_ref |= gbest_f < prev_best
                if self.stall_iterations is not None and since_progress >= self.stall_iterations:
                    if moved_since_ref:
                        status = STATUS_CONVERGED
                        message = (f"global best improved by less than tol = {self.tol:g} "
                                   f"({self.tol_mode}) over {since_progress} iterations")
                    else:
                        status = STATUS_STALLED
                        message = f"global best unchanged for {since_progress} iterations"
                    break

        if not math.isfinite(gbest_f):
            status = STATUS_FAILED
            message = f"no finite cost in {evaluations} evaluations; check the model and bounds"
        return OptimResult(
            x=g,
            f=gbest_f,
            evaluations=evaluations,
            iterations=iteration,
            converged=status == STATUS_CONVERGED,
            status=status,
            message=message,
            wall_s=time.perf_counter() - t0,
            history=np.asarray(history, dtype=float),
        )
