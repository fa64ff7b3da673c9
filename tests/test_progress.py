"""The progress bar: drawn only where someone watches, and never changing a result."""

import io

import pytest

import studio.progress as progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_no_bar_without_a_terminal_or_under_ci(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    assert progress.wanted(True, _Tty()) is True
    assert progress.wanted(False, _Tty()) is False
    assert progress.wanted(True, io.StringIO()) is False
    monkeypatch.setenv("CI", "true")
    assert progress.wanted(True, _Tty()) is False


def test_a_bar_not_drawn_is_a_no_op(capsys):
    with progress.bar("work", 3) as bar:  # stderr is captured: not a terminal
        bar.advance()
        bar.advance(2, note="done")
        bar.note("x")
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("total", [None, 4])
def test_a_drawn_bar_counts_and_goes_away(monkeypatch, total):
    monkeypatch.setattr(progress, "wanted", lambda requested=True, stream=None: requested)
    with progress.bar("work", total) as bar:
        for _ in range(4):
            bar.advance(note="step")
        task = bar._progress.tasks[0]
        assert task.completed == 4 and task.total == total and task.description == "step"
