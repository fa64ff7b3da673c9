"""The line between design and evaluation: no design step reads ``[truth]``.

Every controller is designed twice, on problems that differ only in their truth (another gain,
hysteresis family, creep and a platform mode): every designed parameter, every structural choice
and the ILC law must come out bit for bit the same, while the truth's reported numbers differ
(the check can fail: the same designs evaluated on two different stages)."""

import copy
import tomllib

import numpy as np
import pytest

from studio.learning.ilc import run_ilc
from studio.problem import parse_problem
from studio.tune.optimal_ff import optimal_feedforward
from studio.tune.tuner import tune

TRUTHS = (
    {"gain_N_per_V": 1.1, "creep": {"model": "logarithmic", "gamma_per_decade": 0.004,
                                    "t0_s": 0.01, "decades": 3}},
    {"gain_N_per_V": 0.92, "stiffness_N_per_m": 1.05,
     "mode": {"frequency_Hz": None, "damping_ratio": 0.03}},
)


def _with_truth(path, truth, duration_s=None):
    with open(path, "rb") as fh:
        data = tomllib.load(fh)
    if duration_s is not None:
        data["reference"]["duration_s"] = duration_s
    t = copy.deepcopy(truth)
    for key in ("gain_N_per_V", "stiffness_N_per_m"):
        if key in t:
            t[key] *= data["plant"][key]
    if "mode" in t:   # a platform mode a decade above the actuator's resonance, up to Nyquist
        k, m = data["plant"]["stiffness_N_per_m"], data["plant"]["mass_kg"]
        f_res = np.sqrt(k / m) / (2 * np.pi)
        t["mode"]["frequency_Hz"] = float(min(10 * f_res, 0.3 / data["control"]["period_s"]))
    data["truth"] = t
    return parse_problem(data, path)


def _pair(path, duration_s=None):
    return [_with_truth(path, t, duration_s) for t in TRUTHS]


@pytest.fixture(scope="module")
def tiny_pair():
    return _pair("problems/tiny.toml")


@pytest.fixture(scope="module")
def scan_pair():
    return _pair("problems/scan.toml", duration_s=0.02)


def _same_design(a, b):
    assert a.params == b.params          # exact: floats compared bit for bit
    assert a.options == b.options
    assert a.design == b.design and a.design["n_scenarios"] >= 1


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ff", "ff-pid", "pid", "imc", "imc2dof", "fuzzy"])
def test_tuned_parameters_do_not_depend_on_the_truth(tiny_pair, name):
    a, b = (tune(p, name, max_iter=2, filter_order=2 if name.startswith("imc") else None)
            for p in tiny_pair)
    _same_design(a, b)
    # the reported numbers are the truth's: they differ between the two stages
    assert a.scenario_rms_m != b.scenario_rms_m


@pytest.mark.slow
def test_imc_order_is_chosen_on_the_design_model(tiny_pair):
    a, b = (tune(p, "imc", max_iter=1) for p in tiny_pair)
    _same_design(a, b)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["damped-pi", "rc"])
def test_scan_controllers_do_not_depend_on_the_truth(scan_pair, name):
    a, b = (tune(p, name, max_iter=2) if name != "rc" else tune(p, name)
            for p in scan_pair)
    _same_design(a, b)
    if name == "rc":
        assert a.extra["rc"]["stability"] == b.extra["rc"]["stability"]
    assert a.scenario_rms_m != b.scenario_rms_m


@pytest.mark.slow
def test_ilc_law_and_optimal_feedforward_do_not_depend_on_the_truth(scan_pair):
    runs = [run_ilc(p, "ff", trials=2) for p in scan_pair]
    da, db = (r.design.to_dict() for r in runs)
    assert da == db and da["certified_on"]["n_scenarios"] == len(
        scan_pair[0].design_view().scenarios())
    # the trials are the stage's: they differ
    assert not np.array_equal(runs[0].rms_m, runs[1].rms_m)
    ua, ub = (optimal_feedforward(p, scenarios=[{}], max_iter=3).u_cmd_V for p in scan_pair)
    np.testing.assert_array_equal(ua, ub)


def test_design_view_has_no_truth_and_the_design_uncertainty():
    with open("problems/thesis_truth.toml", "rb") as fh:
        data = tomllib.load(fh)
    p = parse_problem(data, "problems/thesis_truth.toml")
    v = p.design_view()
    assert p.has_truth and not v.has_truth
    assert v.truth_plant().param_names == p.plant().param_names
    # the Bouc-Wen strength is the truth's parameter: the design varies K and T only
    assert v.variation.parameters == ("stiffness_N_per_m", "gain_N_per_V")
    assert v.variation.relative == (0.02, 0.05)
    assert len(v.scenarios()) == 5 and len(p.scenarios()) == 9
    k = p.linear.K_N_per_m
    assert sorted({s["K_N_per_m"] for s in v.scenarios()[1:]}) == [k * 0.98, k * 1.02]
    # an explicit [design_variation] replaces it
    data["design_variation"] = {"parameters": ["mass_kg"], "relative": 0.1, "design": "corners"}
    q = parse_problem(data, "problems/thesis_truth.toml").design_view()
    assert [s for s in q.scenarios()[1:]] == [{"M_kg": p.linear.M_kg * f} for f in (0.9, 1.1)]
    data["design_variation"] = {"parameters": ["alpha_N_per_m"]}
    from studio.errors import ProblemError

    with pytest.raises(ProblemError, match="design_variation.parameters"):
        parse_problem(data, "problems/thesis_truth.toml")
