"""Messages of the command line: one line on a refusal, values not numpy reprs, warnings held.

A refused command prints exactly one line (no RuntimeWarning before it); a finished one prints
each distinct warning once, as one line, after its output.
"""

from __future__ import annotations

import warnings

import numpy as np

import studio.commands.simulate as simulate_command
from studio.cli import main
from studio.errors import StudioError


def test_numpy_reprs_are_shown_as_values():
    err = StudioError(f"got {np.float64(0.1995)!r}, {np.int64(3)!r} and {np.float32(2.5)!r}",
                      where="f.toml: k")
    assert str(err) == "f.toml: k: got 0.1995, 3 and 2.5"


def _fake_run(fail: bool):
    def run(args):
        for _ in range(3):  # the same warning three times
            warnings.warn("overflow encountered in square", RuntimeWarning)
        warnings.warn("a second one", UserWarning)
        if fail:
            raise StudioError("the fix is here", where="p.toml: plant.mass_kg")
        print("done")
        return 0
    return run


def test_a_refusal_is_one_line_even_after_warnings(monkeypatch, capsys):
    monkeypatch.setattr(simulate_command, "run", _fake_run(fail=True))
    assert main(["simulate"]) == 2
    err = capsys.readouterr().err
    assert err == "studio simulate: error: p.toml: plant.mass_kg: the fix is here\n"


def test_a_finished_command_prints_each_warning_once_after_its_output(monkeypatch, capsys):
    monkeypatch.setattr(simulate_command, "run", _fake_run(fail=False))
    assert main(["simulate"]) == 0
    out, err = capsys.readouterr()
    assert out == "done\n"
    assert err.splitlines() == [
        "studio simulate: warning: RuntimeWarning: overflow encountered in square",
        "studio simulate: warning: UserWarning: a second one"]
