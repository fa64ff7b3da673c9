"""The options of a repetitive controller, read off the object (:mod:`studio.controllers.rc_options`)
and rebuilt by the registry (``build_controller(problem, "rc", params, **options)``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from studio.controllers.domains import Integer
from studio.controllers.rc_options import recorded_options, same_step
from studio.controllers.registry import build_controller, check_rc_period
from studio.controllers.repetitive import RepetitiveController, default_base
from studio.errors import DesignError
from studio.problem import load_problem
from studio.simulate import control_context

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scan():
    return load_problem(ROOT / "problems" / "scan.toml")


@pytest.fixture(scope="module")
def tuned_like(scan):
    """A controller as ``tune_rc`` builds it: the constructor called directly, the base an
    object, no ``options`` attribute."""
    ctx = control_context(scan)
    rc = RepetitiveController(ctx, {"rc_gain": 1.2}, period_s=scan.reference_period_s(),
                              lead_samples=5, q_sections=3, base=default_base(ctx))
    assert not hasattr(rc, "options")
    return rc


def test_the_options_are_read_off_the_object_and_are_json(tuned_like):
    opts = recorded_options(tuned_like)
    assert opts["lead_samples"] == 5 and opts["q_sections"] == 3
    assert opts["period_s"] == 0.01 and opts["base"] == "ff-pid"
    assert json.loads(json.dumps(opts)) == opts


def test_the_tuners_entries_win_and_unknown_keys_are_ignored(tuned_like):
    opts = recorded_options(tuned_like, {"lead_samples": np.int64(5), "q_sections": 3,
                                         "a_new_summary": [1, 2], "controller": tuned_like})
    assert type(opts["lead_samples"]) is int and "a_new_summary" not in opts


def test_a_declared_option_the_class_adds_is_recorded(tuned_like):
    class Extended(RepetitiveController):
        option_domains = {**RepetitiveController.option_domains, "q_window": Integer(0, 4)}

    ext = Extended.__new__(Extended)
    ext.__dict__.update(tuned_like.__dict__)
    ext.q_window = 2
    assert recorded_options(ext)["q_window"] == 2


def test_the_recorded_options_rebuild_the_same_step(scan, tuned_like):
    opts = recorded_options(tuned_like)
    rebuilt = build_controller(scan, "rc", tuned_like.params, **opts)
    assert same_step(rebuilt, tuned_like)
    assert rebuilt.options == opts  # names, not the base object


def test_a_structural_difference_is_caught(scan, tuned_like):
    opts = dict(recorded_options(tuned_like), lead_samples=4)
    other = build_controller(scan, "rc", tuned_like.params, **opts)
    assert not same_step(other, tuned_like)


def test_the_default_build_records_its_period(scan):
    rc = build_controller(scan, "rc")
    assert rc.options == {"period_s": 0.01}


def test_a_recorded_period_must_be_the_reference_period(scan):
    check_rc_period(0.01, scan)
    with pytest.raises(DesignError, match="re-tune it for this problem"):
        check_rc_period(0.02, scan)
    with pytest.raises(DesignError, match="must be a number"):
        check_rc_period("0.01", scan)
