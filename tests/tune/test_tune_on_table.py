"""Tuning a feedback controller with the nominal optimal-feedforward table as its set-point path
(``tune(..., feedforward="optimal")``, ``studio tune X --feedforward optimal``), re-derived by an
independent simulation of the same table."""

import json

import numpy as np
import pytest

from studio.controllers.registry import with_table_feedforward
from studio.problem import load_problem
from studio.simulate import control_context, simulate
from studio.tune.optimal_ff import optimal_feedforward
from studio.tune.tuner import tune

TINY = "problems/tiny.toml"


@pytest.fixture(scope="module")
def tiny():
    return load_problem(TINY)


@pytest.fixture(scope="module")
def table(tiny):
    """The nominal optimal voltage of the design model (V), computed once."""
    return optimal_feedforward(tiny, scenarios=[{}]).u_cmd_V


def _worst_rms(problem, name, params, options, table_V):
    host = with_table_feedforward(name, control_context(problem), params, **options)
    res = simulate(problem, host, scenarios=problem.scenarios(), table_V=table_V)
    return float(np.max(np.sqrt(np.mean((res.x_m - res.r_m) ** 2, axis=1))))


def test_tuned_on_the_table_re_derives_and_beats_the_defaults(tiny, table):
    res = tune(tiny, "imc2dof", filter_order=2, max_iter=3, feedforward="optimal",
               table_V=table)
    assert res.feedforward == "optimal" and res.summary()["feedforward"] == "optimal"
    assert res.tuned == ["lambda_s"] and res.options == {"filter_order": 2}
    # the file's parameters: the named controller's (ff_* at their defaults, unused)
    assert any(k.startswith("ff_") for k in res.params)
    got = _worst_rms(tiny, "imc2dof", res.params, res.options, table)
    assert got == pytest.approx(res.worst_rms_m, rel=1e-9)
    default = _worst_rms(tiny, "imc2dof", None, res.options, table)
    assert res.worst_rms_m <= default


def test_feedforward_option_is_checked(tiny, table):
    from studio.errors import DesignError

    with pytest.raises(DesignError, match="no feedback to tune"):
        tune(tiny, "mimc", filter_order=2, feedforward="optimal", table_V=table)
    with pytest.raises(DesignError, match="needs feedforward='optimal'"):
        tune(tiny, "pid", table_V=table)
    with pytest.raises(DesignError, match="feedforward must be"):
        tune(tiny, "pid", feedforward="learned")


def test_cli_tune_on_the_table_then_simulate_its_file(tmp_path, capsys):
    from studio.cli import main

    out = tmp_path / "ffpid.json"
    assert main(["tune", "ff-pid", "--problem", TINY, "--max-iter", "2", "--feedforward",
                 "optimal", "--out", str(out), "--json"]) == 0
    reported = json.loads(capsys.readouterr().out)
    doc = json.loads(out.read_text())
    assert reported["feedforward"] == "optimal" and doc["result"]["feedforward"] == "optimal"
    assert main(["simulate", "--problem", TINY, "--controller", "ff-pid", "--params", str(out),
                 "--feedforward", "optimal", "--scenarios", "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert sim["controller"] == "ff-pid-table"
    assert sim["rms_m"] == pytest.approx(reported["rms_m"], rel=1e-9)
    worst = max(s["rms_m"] for s in sim["scenarios"])
    assert worst == pytest.approx(reported["worst_rms_m"], rel=1e-9)
    # without the table the file is refused, in one line naming the key and the fix
    assert main(["simulate", "--problem", TINY, "--controller", "ff-pid", "--params",
                 str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "result.feedforward" in err[0] and "--feedforward optimal" in err[0]
    # a controller without a feedback under the table is still refused
    assert main(["tune", "mimc", "--problem", TINY, "--feedforward", "optimal"]) == 2
    assert "no feedback to tune on a voltage table" in capsys.readouterr().err


def test_params_file_feedforward_rules(tmp_path, tiny):
    from studio.errors import StudioError
    from studio.tune.params_file import FORMAT, load_params

    base = {"format": FORMAT, "controller": "imc", "options": {"filter_order": 2},
            "params": {"lambda_s": 1e-3}, "problem": tiny.name, "problem_sha256": tiny.sha256}
    path = tmp_path / "p.json"
    for ff, ok_inverse in ((None, True), ("inverse", True), ("optimal", False)):
        doc = dict(base, result={} if ff is None else {"feedforward": ff})
        path.write_text(json.dumps(doc))
        assert load_params(path, "imc", tiny, feedforward="optimal")["params"] == base["params"]
        if ok_inverse:
            load_params(path, "imc", tiny)
        else:
            with pytest.raises(StudioError, match="optimal feedforward table"):
                load_params(path, "imc", tiny)
    path.write_text(json.dumps(dict(base, result={"feedforward": "learned"})))
    with pytest.raises(StudioError, match="unknown set-point path"):
        load_params(path, "imc", tiny, feedforward="optimal")
