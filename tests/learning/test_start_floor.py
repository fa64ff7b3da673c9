"""What no table can do on scan_truth.toml's stage: the scan leaves rest at full speed, and the
sampled stage (actuator and platform mode in series) has a non-minimum-phase sampling zero, so
the first samples after the relative delay cannot be reached.  A norm-optimal learning law
designed on the truth itself (an oracle: the design model made the truth) converges to the
sensor's noise after the start and leaves the start's error, which sets the RMS from sample 2
on above 1 nm (the README's figures for results/scan_truth)."""

import tomllib

import numpy as np
import pytest

from studio.learning.ilc import ILCDesign, run_ilc
from studio.problem import parse_problem


@pytest.mark.slow
def test_the_oracle_reaches_the_noise_after_the_start_and_not_at_it():
    with open("problems/scan_truth.toml", "rb") as fh:
        data = tomllib.load(fh)
    t = data.pop("truth")
    for key in ("hysteresis", "creep", "mode"):
        data[key] = t[key]
    for key in ("gain_N_per_V", "damping_Ns_per_m"):
        data["plant"][key] = t[key]
    for key in ("variation", "design_variation", "flow"):
        data.pop(key)
    data["identification"]["fit"] = ["gain_N_per_V"]
    p = parse_problem(data, "problems/scan_truth.toml")
    assert not p.has_truth
    law = ILCDesign(gain=1.0, q_cutoff=None, q_cutoff_Hz=None, rho_rel=1e-6, shift=2)
    res = run_ilc(p, "ff", trials=5, design=law)
    e = res.last.r_m - res.last.x_m[0]
    noise = p.sensor.noise_rms_m
    rms = lambda a, b=None: float(np.sqrt(np.mean(e[a:b] ** 2)))   # noqa: E731
    assert rms(20) < 1.5 * noise                 # the sensor's floor after the start
    assert rms(2, 20) > 50 * noise               # the start cannot be reached
    assert 1e-9 < rms(2) < 5e-9                  # hence above 1 nm from sample 2 on
    # converged: the last two trials agree within the noise
    r = res.reachable_rms_m[:, 0]
    assert abs(r[-1] - r[-2]) < 0.1 * noise and r[-1] < 0.5 * r[0]
