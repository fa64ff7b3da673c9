"""The trial-to-trial guard of a learning loop: what a careful user on hardware does.

After every trial the guard compares each stage's measured error (``r - y`` from the loop's
relative delay on: what the sensor shows, never the true position) with the best it has seen.
When it has risen in two trials in a row to above :data:`GUARD_GROWTH` times that best (or at
once above :data:`GUARD_RUNAWAY` times it), the stage goes back to the
correction of its best trial, learns on from that trial's error, and its learning gain is
multiplied by :data:`GUARD_BACKOFF`.  A learning law certified on a model that misses the stage
may still diverge on it; the guard turns that into a slower, bounded learning instead of a run
that ends far above where it started.
"""

from __future__ import annotations

import numpy as np

__all__ = ["GUARD_GROWTH", "GUARD_RUNAWAY", "GUARD_BACKOFF", "TrialGuard"]

#: growth of the measured RMS over the best so far that backs a stage off when it comes after
#: a rise in the trial before (a sustained rise): the factor at which ``studio device learn``
#: stops (:data:`studio.device.deploy.STOP_RISE`).  A law certified by the contraction of the
#: table's correction need not lower the error every trial (a first norm-optimal step on a scan
#: from rest raises it by up to ~50 %, then falls to the floor: measured on scan.toml), so a
#: single rise is not a divergence; a diverging law rises trial after trial
GUARD_GROWTH = 1.5
#: growth over the best that backs a stage off at once (a runaway within one trial)
GUARD_RUNAWAY = 4.0
#: the factor on a stage's learning gain at each back-off
GUARD_BACKOFF = 0.5


class TrialGuard:
    """Per-stage best trial, and the gains the update uses.

    Parameters
    ----------
    n_stages : int
        Stages (scenarios) learning side by side.
    gain : float
        The learning law's gain, the start of every stage's.
    shift : int
        The loop's relative delay (samples): the error is measured from there on.
    enabled : bool
        False: watch nothing, every gain stays ``gain``.
    """

    def __init__(self, n_stages: int, gain: float, shift: int, enabled: bool = True):
        self.gains = np.full(int(n_stages), float(gain))
        self.shift = int(shift)
        self.enabled = bool(enabled)
        self.best_rms_m = np.full(int(n_stages), np.inf)
        self._best_dv = None
        self._best_e = None
        self._last_rms_m = np.full(int(n_stages), np.inf)
        self._rose = np.zeros(int(n_stages), bool)
        self.events: list = []

    def check(self, trial: int, e_m: np.ndarray, dv_V: np.ndarray, progress=None):
        """The error and correction to learn from after trial ``trial``.

        Parameters
        ----------
        trial : int
            The trial that produced ``e_m``.
        e_m : numpy.ndarray, (S, N)
            Its measured error ``r - y``, m.
        dv_V : numpy.ndarray, (S, N - shift)
            The correction it played, V.

        Returns
        -------
        (e_m, dv_V) : the same arrays, with a stage whose error grew replaced by its best
        trial's error and correction (copies; the inputs are not changed).
        """
        e, dv = np.array(e_m, float), np.array(dv_V, float)
        if not self.enabled:
            return e, dv
        meas = np.sqrt(np.mean(e[:, self.shift:] ** 2, axis=1))
        better = meas < self.best_rms_m
        if self._best_e is None:
            self._best_e, self._best_dv = e.copy(), dv.copy()
        self._best_e[better], self._best_dv[better] = e[better], dv[better]
        self.best_rms_m[better] = meas[better]
        rises = meas > self._last_rms_m
        back = ((rises & self._rose & (meas > GUARD_GROWTH * self.best_rms_m))
                | (meas > GUARD_RUNAWAY * self.best_rms_m))
        self._rose, self._last_rms_m = rises, meas
        for i in np.flatnonzero(back):
            self._rose[i], self._last_rms_m[i] = False, self.best_rms_m[i]
            e[i], dv[i] = self._best_e[i], self._best_dv[i]
            self.gains[i] *= GUARD_BACKOFF
            self.events.append({"trial": int(trial), "scenario": int(i),
                                "measured_rms_m": float(meas[i]),
                                "best_rms_m": float(self.best_rms_m[i]),
                                "gain": float(self.gains[i])})
            if progress:
                progress(f"ilc guard: scenario {i} measured {meas[i] * 1e9:.3f} nm after trial "
                         f"{trial} (best {self.best_rms_m[i] * 1e9:.3f} nm): back to its best "
                         f"table, gain {self.gains[i]:.3g}")
        return e, dv

    def to_dict(self) -> dict:
        return {"growth": GUARD_GROWTH, "runaway": GUARD_RUNAWAY, "backoff": GUARD_BACKOFF,
                "enabled": self.enabled,
                "events": list(self.events)}
