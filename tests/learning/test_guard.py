"""The trial-to-trial guard (studio/learning/guard.py): a sustained rise of the measured error
backs a stage off to its best trial, a single rise does not; on a stage whose gain the model
misses by 3x, the certified law diverges and the guard keeps it bounded."""

import tomllib

import numpy as np
import pytest

from studio.learning.guard import GUARD_BACKOFF, GUARD_GROWTH, TrialGuard
from studio.learning.ilc import run_ilc
from studio.problem import parse_problem


def _errors(rms_per_trial, n=50, shift=2):
    """One stage's errors whose RMS from ``shift`` on is each value (a constant error)."""
    return [np.full((1, n), r) for r in rms_per_trial]


def test_a_single_rise_is_kept_a_sustained_one_backs_off_to_the_best():
    g = TrialGuard(1, 0.8, shift=2)
    seq = [1.0, 1.4, 0.5, 0.9, 1.2]    # a rise after a fall, then two rises past 1.5 x 0.5
    outs, gains = [], []
    for j, e in enumerate(_errors(seq)):
        dv = np.full((1, 48), float(j))
        outs.append(g.check(j, e, dv))
        gains.append(float(g.gains[0]))
    # trial 1 rose once (1.4 < 1.5 x 1.0 and no rise before): untouched
    assert outs[1][0][0, 0] == 1.4 and gains[:4] == [0.8] * 4
    # trial 3 rose once: untouched; trial 4 rose again and stands above 1.5 x 0.5
    assert outs[3][0][0, 0] == 0.9
    e4, dv4 = outs[4]
    assert 1.2 > GUARD_GROWTH * 0.5
    assert e4[0, 0] == 0.5 and np.all(dv4 == 2.0)   # trial 2's error and correction
    assert g.gains[0] == pytest.approx(0.8 * GUARD_BACKOFF)
    assert [ev["trial"] for ev in g.events] == [4]
    assert g.events[0]["best_rms_m"] == 0.5


def test_disabled_guard_passes_everything_through():
    g = TrialGuard(1, 0.8, shift=2, enabled=False)
    for j, e in enumerate(_errors([1.0, 2.0, 4.0, 16.0])):
        out, _ = g.check(j, e, np.zeros((1, 48)))
        assert out[0, 0] == e[0, 0]
    assert g.events == [] and g.gains[0] == 0.8


def _misfit_stage():
    """scan.toml over 10 ms on a stage with a lightly damped platform mode at 6 kHz that the
    design model lacks: the norm-optimal law certified on the model (no Q filter) diverges on it
    (measured: 56 nm, 0.54 um, 5.8 um, 61 um ... without the guard)."""
    with open("problems/scan.toml", "rb") as fh:
        data = tomllib.load(fh)
    data["reference"]["duration_s"] = 0.01
    data.pop("variation")
    data["truth"] = {"mode": {"frequency_Hz": 6000.0, "damping_ratio": 0.02}}
    return parse_problem(data, "problems/scan.toml")


@pytest.mark.slow
def test_guard_bounds_a_law_that_diverges_on_the_stage():
    p = _misfit_stage()
    free = run_ilc(p, "ff", trials=5, guard=False)
    kept = run_ilc(p, "ff", trials=5)
    assert max(free.design.contraction) < 1        # certified on the design model
    assert kept.design.to_dict() == free.design.to_dict()
    # without the guard the error grows trial after trial on the stage
    free_rms = free.reachable_rms_m[:, 0]
    assert np.all(np.diff(free_rms) > 0) and free_rms[-1] > 100 * free_rms[0]
    # with it: backed off to the best table every time it ran away, never far above the start
    kept_rms = kept.reachable_rms_m[:, 0]
    events = kept.guard["events"]
    assert events and events[0]["trial"] == 1
    assert events[0]["gain"] == pytest.approx(free.design.gain * GUARD_BACKOFF)
    assert kept_rms.max() < 20 * kept_rms[0] and kept_rms[-1] < free_rms[-1] / 100
