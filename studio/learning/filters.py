"""The learning law's filters: the zero-phase Q filter in the lifted domain, the norm-optimal
learning filter and the contraction factor the certificate bounds."""

from __future__ import annotations

import numpy as np

__all__ = ["q_filter_matrix", "learning_filter"]


def q_filter_matrix(n: int, cutoff: float | None) -> np.ndarray:
    """The lifted zero-phase low-pass ``Q`` (n x n) at ``cutoff`` times the Nyquist frequency;
    the identity for None.

    The squared magnitude of a second-order Butterworth applied in the orthonormal DCT-II basis:
    ``Q = C^T diag(|H(w_k)|^2) C``, ``w_k = pi k / n``.  That is the forward-backward filter on
    the signal's even extension (no lag, no loss below the cutoff, the ends mirrored), and ``Q``
    is symmetric with ``||Q||_2 = max |H|^2 <= 1``: a robustness filter must not amplify
    anything, or the contraction ``||Q (I - gamma L J)||_2`` the design requires could never go
    below 1.  (``scipy.signal.filtfilt``'s odd-extension padding has a norm up to 1.15 at these
    cutoffs; running the filter from rest attenuates the first samples, where a scan from rest
    needs its correction.)
    """
    if cutoff is None:
        return np.eye(n)
    from scipy.fft import dct, idct
    from scipy.signal import butter, freqz

    b, a = butter(2, cutoff)
    _, h = freqz(b, a, worN=np.pi * np.arange(n) / n)
    gain = np.abs(h) ** 2
    return idct(gain[:, None] * dct(np.eye(n), norm="ortho", axis=0), norm="ortho", axis=0)


def learning_filter(J: np.ndarray, rho_rel: float) -> np.ndarray:
    """Norm-optimal ``L = (J^T J + rho I)^{-1} J^T``, ``rho = rho_rel ||J||_2^2``."""
    s = np.linalg.norm(J, 2)
    return np.linalg.solve(J.T @ J + rho_rel * s * s * np.eye(J.shape[1]), J.T)


def _contraction(Q: np.ndarray, gain: float, L: np.ndarray, J: np.ndarray) -> float:
    """``||Q (I - gain L J)||_2`` by Lanczos (scipy ``svds``) on the operator, never formed."""
    from scipy.sparse.linalg import LinearOperator, svds

    n = Q.shape[0]
    op = LinearOperator((n, n), dtype=float,
                        matvec=lambda x: Q @ (x - gain * (L @ (J @ x))),
                        rmatvec=lambda x: (lambda z: z - gain * (J.T @ (L.T @ z)))(Q.T @ x))
    return float(svds(op, k=1, return_singular_vectors=False, random_state=0, tol=1e-6)[0])
