"""``studio run`` goes on when one controller cannot be designed: that one is marked "not
designed" with its reason in results.json and the report, and the rest is published.

A tuner refusal is provoked for ``ff-pid`` (the tuner's own DesignError, raised where the real
one would be); ``ilc`` on that base is then refused in turn, naming it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from studio.errors import DesignError, StudioError
from studio.flow.run import run_flow
from studio.problem import load_problem

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "problems" / "tiny.toml"

pytestmark = pytest.mark.slow


def _problem(tmp_path: Path, controllers: str):
    text = TINY.read_text().replace("duration_s = 0.5\n", "duration_s = 0.25\n", 1)
    text = text.replace("[flow]\n", f"[flow]\ncontrollers = {controllers}\nilc_base = "
                        "\"ff-pid\"\nilc_trials = 1\n", 1)
    path = tmp_path / "tiny_refusals.toml"
    path.write_text(text)
    return load_problem(path)


def _refuse(names):
    import studio.tune.tuner as tuner

    real = tuner.tune

    def tune(problem, name, **kw):
        if name in names:
            raise DesignError(f"tuning {name}: no stable design found (provoked)")
        return real(problem, name, **kw)
    return tune


def test_a_refused_controller_is_reported_and_the_rest_published(tmp_path, monkeypatch):
    import studio.tune.tuner as tuner

    monkeypatch.setattr(tuner, "tune", _refuse({"ff-pid"}))
    p = _problem(tmp_path, '["ff", "ff-pid", "ilc"]')
    res = run_flow(p, tmp_path / "report", cache_dir=False, progress=False)
    doc = json.loads((tmp_path / "report" / "results.json").read_text())
    assert set(doc["controllers"]) == {"ff"} and doc["best"] == "ff"
    refused = doc["not_designed"]
    assert refused["ff-pid"] == {"stage": "tune:ff-pid",
                                 "reason": "tuning ff-pid: no stable design found (provoked)"}
    assert refused["ilc"]["reason"] == "its base ff-pid was not designed"
    assert "ilc" not in doc
    report = (tmp_path / "report" / "REPORT.md").read_text()
    assert "## Not designed" in report and "no stable design found (provoked)" in report
    assert [r["controller"] for r in doc["comparison"]["rows"]] == ["ff"]
    names = [s["name"] for s in res.stages]
    assert "tune:ff-pid" in names and "simulate:ff-pid" not in names
    assert next(s for s in res.stages if s["name"] == "tune:ff-pid")["refused"]


def test_nothing_designed_is_one_error_and_nothing_published(tmp_path, monkeypatch):
    import studio.tune.tuner as tuner

    monkeypatch.setattr(tuner, "tune", _refuse({"ff", "ff-pid"}))
    p = _problem(tmp_path, '["ff", "ff-pid"]')
    with pytest.raises(StudioError, match="no controller could be designed: ff: tuning ff"):
        run_flow(p, tmp_path / "report", cache_dir=False, progress=False)
    assert not (tmp_path / "report").exists()
