"""The learning update under the actuator's voltage range: constrained norm-optimal ILC.

The unconstrained norm-optimal update of :mod:`studio.learning.ilc` is ``d* = L e`` with
``L = H^{-1} J^T``, ``H = J^T J + rho I``: the minimiser of the predicted next error
``||e - J d||^2 + rho ||d||^2``.  When the table ``v + d*`` leaves the voltage range, clipping it
afterwards is not the minimiser over the feasible tables (the learning then keeps asking for the
voltage the actuator cannot give, and the samples around a clipped corner never learn to
anticipate it).  The constrained step solves the same quadratic over the box
``lo - v <= d <= hi - v`` instead (Amann, Owens and Rogers' norm-optimal ILC with input
constraints), so the fixed point of the iteration is the error's least-squares optimum within the
range, which is what each scenario's own optimal feedforward computes knowing that scenario.

The box QP is solved by a primal-dual active-set method (Hintermueller, Ito and Kunisch, SIAM J.
Optim. 13(3), 2002) on ``H^{-1}``, which the learning has anyway up to one factorisation: with
the active set ``A``, ``d = d* - H^{-1}[:, A] lambda_A`` and ``(H^{-1})_AA lambda_A = d*_A -
d_A``, an ``|A| x |A|`` solve, ``|A|`` being the few samples at a clipped corner.  Written here
because the dense QP solvers (cvxpy's) take minutes on the 6000-sample trials where the range
binds, against milliseconds for this; it is checked against cvxpy in the tests.
"""

from __future__ import annotations

import numpy as np

from studio.errors import DesignError

__all__ = ["normal_inverse", "box_step", "MAX_ACTIVE_SET_ITERATIONS"]

#: iterations of the active-set method before the step is refused (it typically needs 2-5)
MAX_ACTIVE_SET_ITERATIONS = 100
C_SCALE = 1e3


def normal_inverse(J: np.ndarray, rho_rel: float) -> np.ndarray:
    """``H^{-1} = (J^T J + rho I)^{-1}`` with ``rho = rho_rel ||J||_2^2`` (V^2/m^2 inverse), the
    same regularisation as :func:`studio.learning.ilc.learning_filter`.

    Parameters
    ----------
    J : numpy.ndarray, shape (n, n)
        The shifted lifted matrix, m/V.
    rho_rel : float
        Regularisation relative to ``||J||_2^2``.

    Returns
    -------
    numpy.ndarray, shape (n, n)
    """
    from scipy.linalg import cho_factor, cho_solve

    s = np.linalg.norm(J, 2)
    H = J.T @ J + rho_rel * s * s * np.eye(J.shape[1])
    return cho_solve(cho_factor(H), np.eye(J.shape[1]))


def box_step(Hinv: np.ndarray, d_free: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             max_iter: int = MAX_ACTIVE_SET_ITERATIONS) -> tuple[np.ndarray, int]:
    """The minimiser of ``0.5 d^T H d - g^T d`` over ``lo <= d <= hi``, given ``H^{-1}`` and the
    unconstrained minimiser ``d_free = H^{-1} g``.

    Parameters
    ----------
    Hinv : numpy.ndarray, shape (n, n)
        ``H^{-1}`` (symmetric positive definite).
    d_free : numpy.ndarray, shape (n,)
        The unconstrained step, V.
    lo, hi : numpy.ndarray, shape (n,)
        Bounds of the step, V (``lo <= 0 <= hi`` when the current table is feasible).

    Returns
    -------
    d : numpy.ndarray, shape (n,)
        The constrained step, V (``d_free`` itself when it is feasible).
    active : int
        Samples at a bound.

    Raises
    ------
    DesignError
        The active set did not settle within ``max_iter`` iterations, or ``lo > hi`` somewhere.
    """
    d_free = np.asarray(d_free, float)
    lo, hi = np.broadcast_to(lo, d_free.shape), np.broadcast_to(hi, d_free.shape)
    if np.any(lo > hi):
        raise DesignError("ilc: the voltage range of the constrained update is empty")
    upper, lower = d_free > hi, d_free < lo
    if not (upper.any() or lower.any()):
        return d_free.copy(), 0
    # the multipliers have the units of H d: c makes the complementarity test unit-consistent
    c = C_SCALE / float(np.median(np.diag(Hinv)))
    for _ in range(int(max_iter)):
        A = np.flatnonzero(upper | lower)
        lam = np.zeros_like(d_free)
        if A.size:
            target = np.where(upper[A], hi[A], lo[A])
            lam_A = np.linalg.solve(Hinv[np.ix_(A, A)], d_free[A] - target)
            d = d_free - Hinv[:, A] @ lam_A
            d[A] = target
            lam[A] = lam_A
        else:
            d = d_free.copy()
        new_upper = lam + c * (d - hi) > 0
        new_lower = lam + c * (d - lo) < 0
        if np.array_equal(new_upper, upper) and np.array_equal(new_lower, lower):
            return d, int(A.size)
        upper, lower = new_upper, new_lower
    raise DesignError(f"ilc: the constrained learning step did not settle within {max_iter} "
                      "active-set iterations; widen [actuator] u_min_V/u_max_V or lower the "
                      "learning gain")
