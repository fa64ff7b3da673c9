"""The memory a repetitive controller's C module states (:mod:`studio.codegen.memory`), against
the arrays of the generated source."""

from __future__ import annotations

import re
from pathlib import Path

from studio.codegen.flow import codegen
from studio.problem import load_problem

ROOT = Path(__file__).resolve().parents[2]


def _array_length(source: str, pattern: str) -> int:
    m = re.search(pattern + r"\[(\d+)\]", source)
    assert m, pattern
    return int(m.group(1))


def test_the_stated_memory_is_that_of_the_generated_arrays(tmp_path):
    problem = load_problem(ROOT / "problems" / "tiny.toml")
    res = codegen(problem, "rc", options={"base": "imc", "lead_samples": 3, "q_sections": 2,
                                            "learning": "lead", "q_filter": "binomial",
                                            "inject": "measurement"},
                  precision="double", out_dir=tmp_path / "rc")
    mem = res.to_dict()["memory"]
    header = (tmp_path / "rc" / "rc.h").read_text()
    source = (tmp_path / "rc" / "rc.c").read_text()
    n_state = _array_length(header, r"double x")
    assert n_state == res.export.n_state == mem["state_floats"]
    assert _array_length(source, r"static const double rc_state0") == n_state
    assert _array_length(source, r"double x_next") == n_state
    # 500 samples per period at 2 kHz (4 Hz rectified sine); the delay line holds N + L - t1
    # samples (the last learning tap's t1 = 3 samples kept in the error buffer instead)
    assert mem["period_samples"] == 500 and mem["delay_line_floats"] == 500 + 2 - 3
    assert mem["c_state_bytes"] == mem["c_initial_state_bytes"] == 8 * n_state
    assert mem["c_total_bytes"] == 3 * 8 * n_state
    assert mem["state_bytes"] == 4 * n_state  # the controller's own report: floats
    assert res.options["base"] == "imc"


def test_other_controllers_state_no_memory(tmp_path):
    problem = load_problem(ROOT / "problems" / "tiny.toml")
    res = codegen(problem, "ff", out_dir=tmp_path / "ff")
    assert "memory" not in res.to_dict()
