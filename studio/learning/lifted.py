"""Lifted (trial-domain) models of a closed loop with a voltage table.

Over one trial of ``N`` samples the loop maps its table ``v`` (V, the command of each sample,
:mod:`studio.controllers.table`) to the true positions ``x`` (m).  Linearised along a trajectory
that map is the lifted matrix ``J = dx/dv`` (N x N, lower triangular: a command acts only on later
samples).  It is the exact Jacobian of the simulated loop, computed here by propagating the
per-step Jacobians ``A_k = dw_{k+1}/dw_k``, ``B_k = dw_{k+1}/dv_k`` and ``C_k = dx_k/dw_k`` for all
columns at once (``n_w x N`` products per step), which is some hundred times faster than CasADi's
generic Jacobian of the accumulated horizon (measured 17 s against 0.1 s for the 1251-sample scan).

The quantisers are replaced by their additive-noise model for the derivative (``quantize="dither"``
in :class:`studio.simulate.ClosedLoop`), the rounding itself having zero derivative.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from studio.simulate import ClosedLoop

__all__ = ["lifted_jacobian", "relative_delay", "rms_from_sample_m", "causal_floor_rms_m",
           "lifted_design_bytes", "physical_memory_bytes", "DESIGN_MATRICES", "MEMORY_SHARE"]


def _step_jacobians(loop: ClosedLoop) -> ca.Function:
    """``jac(w, r, noise, dither, p_plant, p_ctrl) -> (A, B, C)`` of one loop step."""
    step = loop.step_function()
    ins = [ca.SX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(step.n_in())]
    w_next, out = step.call(ins)
    w, r = ins[0], ins[1]
    A = ca.jacobian(w_next, w)
    B = ca.jacobian(w_next, r)[:, 1]
    C = ca.jacobian(out[0], w)
    return ca.Function("lifted_step_jac", ins, [A, B, C])


def lifted_jacobian(loop: ClosedLoop, w_m: np.ndarray, r_in: np.ndarray, noise_m: np.ndarray,
                    dither: np.ndarray, p_plant: np.ndarray, p_ctrl: np.ndarray) -> np.ndarray:
    """The lifted matrix ``J[i, j] = dx_i / dv_j`` of ``loop`` along one trajectory.

    Parameters
    ----------
    loop : ClosedLoop
        Built with ``quantize="dither"`` around a controller with ``n_reference = 2``.
    w_m : numpy.ndarray, shape (n_w, N)
        The loop state at every sample (:meth:`ClosedLoop.run`'s first output, one scenario).
    r_in : numpy.ndarray, shape (2, N)
        The controller's reference rows (reference, table voltage in V).
    noise_m : numpy.ndarray, shape (N,)
    dither : numpy.ndarray, shape (2, N)
    p_plant, p_ctrl : numpy.ndarray
        The scenario's plant parameters and the controller's.

    Returns
    -------
    numpy.ndarray, shape (N, N)
        m per V.
    """
    n = r_in.shape[1]
    jac = _step_jacobians(loop).map(n)
    A, B, C = jac(w_m, r_in, np.asarray(noise_m)[None, :], dither,
                  np.repeat(np.asarray(p_plant, float)[:, None], n, axis=1),
                  np.repeat(np.asarray(p_ctrl, float)[:, None], n, axis=1))
    nw = w_m.shape[0]
    A = np.array(A).reshape(nw, n, nw).transpose(1, 0, 2)   # A[k] (nw x nw)
    B = np.array(B).reshape(nw, n)                            # column k: B_k
    C = np.array(C).reshape(n, nw)                            # row k: C_k
    J = np.zeros((n, n))
    phi = np.zeros((nw, n))   # dw_k / dv_j for every j (columns)
    for k in range(n):
        J[k] = C[k] @ phi
        phi = A[k] @ phi
        phi[:, k] += B[:, k]
    return J


def relative_delay(J: np.ndarray, rtol: float = 1e-9) -> int:
    """Samples between a command and its first effect on the position: the number of zero
    sub-diagonals of ``J`` (2 for one sample of computation delay and the zero-order hold).

    Raises
    ------
    ValueError
        ``J`` has an infinite or NaN entry (the linearised loop diverged: every comparison with
        NaN is false, which would report no effect at all), or is zero (the table has no
        effect).
    """
    if not np.all(np.isfinite(J)):
        raise ValueError("the lifted matrix is not finite: the linearised loop diverges")
    scale = np.max(np.abs(J))
    if scale == 0:
        raise ValueError("the table has no effect on the position")
    n = J.shape[0]
    for m in range(n):
        if np.max(np.abs(np.diagonal(J, -m))) > rtol * scale:
            return m
    return n


def rms_from_sample_m(r_m, x_m, first: int) -> np.ndarray:
    """RMS of ``x - r`` over samples ``first`` to ``N - 1`` (m), per row of ``x_m`` ((S, N) m)."""
    e = np.atleast_2d(np.asarray(x_m, float))[:, int(first):] - np.asarray(r_m, float)[int(first):]
    return np.sqrt(np.mean(e ** 2, axis=1))


def causal_floor_rms_m(r_m, shift: int) -> float:
    """The whole-horizon RMS (m) that no input can go below: the samples ``0 .. shift - 1``
    before the first command acts keep ``x = 0``, so they contribute ``r`` itself."""
    r = np.asarray(r_m, float)
    return float(np.sqrt(np.sum(r[:int(shift)] ** 2) / r.size))


#: dense N x N matrices the design holds at once besides one per scenario (the design model's,
#: the learning filter, H^-1 of a constrained step, the Q filters, temporaries of the solves)
DESIGN_MATRICES = 10
#: the share of the machine's physical memory the lifted design may take
MEMORY_SHARE = 0.6


def lifted_design_bytes(n_samples: int, n_scenarios: int) -> int:
    """Memory the lifted design of a trial of ``n_samples`` over ``n_scenarios`` takes, bytes."""
    return 8 * int(n_samples) ** 2 * (int(n_scenarios) + DESIGN_MATRICES)


def physical_memory_bytes() -> int | None:
    """The machine's physical memory, bytes (None where the OS does not say)."""
    import os

    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None
