"""``[flow]`` settings of the controllers beyond the thesis' (:mod:`studio.flow.options`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from studio.errors import StudioError
from studio.flow.options import CONTROLLERS, FlowOptions
from studio.problem import load_problem

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "problems" / "tiny.toml"


def _problem(tmp_path: Path, flow: str, reference: str | None = None):
    text = TINY.read_text().replace("[flow]\n", "[flow]\n" + flow, 1)
    if reference is not None:
        old = 'signal = "rectified_sine"\namplitude_m = 30e-6\nfrequency_Hz = 4.0\n'
        assert old in text
        text = text.replace(old, reference, 1)
    path = tmp_path / "p.toml"
    path.write_text(text)
    return load_problem(path)


def test_the_default_controllers_stay_the_thesis_six():
    assert CONTROLLERS == ("ff", "ff-pid", "imc", "imc2dof", "mimc", "fuzzy")
    assert FlowOptions().controllers == CONTROLLERS


def test_rc_and_damped_pi_are_accepted(tmp_path):
    opts = FlowOptions.from_problem(_problem(tmp_path, 'controllers = ["ff", "damped-pi", "rc"]\n'
                                                       'rc_base = "imc"\n'))
    assert opts.tuned_controllers == ("ff", "damped-pi", "rc") and opts.rc_base == "imc"


@pytest.mark.parametrize("flow, reference, fragment", [
    ('controllers = ["rc"]\n', 'signal = "staircase"\nlevels_m = [0.0, 1e-5]\n'
     'step_duration_s = 0.1\n', "flow.controllers: ['rc'] repeat the reference's period"),
    ('controllers = ["rc"]\nrc_base = "ff"\n', None, "rc_base: 'ff' cannot carry"),
    ('controllers = ["rc"]\ntune_objective = "mean"\n', None, "tune_objective: ['rc']"),
    ('controllers = ["lqr"]\n', None, "choose from ['ff', 'ff-pid', 'imc', 'imc2dof', 'mimc', "
                                      "'fuzzy', 'pid', 'damped-pi', 'rc'], 'ilc' or 'optimal-ff'"),
])
def test_refusals_are_one_line(tmp_path, flow, reference, fragment):
    with pytest.raises(StudioError) as exc:
        FlowOptions.from_problem(_problem(tmp_path, flow, reference))
    assert fragment in str(exc.value) and "\n" not in str(exc.value)
