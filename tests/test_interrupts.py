"""The interrupt policy (studio/interrupts.py): a stop is never a failure, never outlives cleanup.

The command-line cases start ``studio`` in a session of its own and signal the whole process
group, as a terminal's Ctrl-C does (so a running C compiler gets the signal too), at seeded
random moments after the first JIT compile began (each case has a fresh, empty
``STUDIO_CACHE_DIR``, so compiles happen), and one at the moment a compiler runs.  The previous
output must come out byte for byte as it was, with nothing beside it and nothing left in the
process' temporary directory.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import casadi as ca
import pytest

from studio.interrupts import Interrupted, exit_code, signal_of_returncode
from studio.numerics import compile as jit

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "problems" / "tiny.toml"
_SCRIPT = Path(sys.executable).parent / "studio"
#: the installed command, else the same entry point through this interpreter
STUDIO = [str(_SCRIPT)] if _SCRIPT.is_file() else [
    sys.executable, "-c", "import sys; from studio.cli import main; sys.exit(main())"]
#: moments (s after the first compile began) of the random cases; seeded so a failure repeats
RNG = random.Random(20240611)


# -- helpers ------------------------------------------------------------------------------------

def _tree(path: Path) -> dict:
    """Relative path -> bytes (None for a directory) of everything under ``path``."""
    if path.is_file():
        return {".": path.read_bytes()}
    return {str(p.relative_to(path)): (None if p.is_dir() else p.read_bytes())
            for p in sorted(path.rglob("*"))}


def _previous_report(path: Path) -> None:
    """A previous output directory (what it holds does not matter, only that it survives)."""
    (path / "timeseries").mkdir(parents=True)
    (path / "REPORT.md").write_text("# previous report\n")
    (path / "results.json").write_text('{"best": "previous"}\n')
    (path / "timeseries" / "ff.parquet").write_bytes(os.urandom(512))


def _children(pid: int) -> dict[int, str]:
    """Process id -> command name of the direct children of ``pid`` (Linux /proc)."""
    kids = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
        except OSError:
            continue
        name, rest = stat[stat.index("(") + 1:stat.rindex(")")], stat[stat.rindex(")") + 2:]
        if int(rest.split()[1]) == pid:
            kids[int(d)] = name
    return kids


COMPILERS = {"gcc", "cc", "cc1", "clang"}


def _compiler_of(pid: int) -> int | None:
    return next((k for k, name in _children(pid).items() if name in COMPILERS), None)


def _wait_for(cond, proc, timeout_s: float = 60.0, poll_s: float = 0.005) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert proc.poll() is None, f"finished before the signal:\n{proc.communicate()[1]}"
        assert time.monotonic() < t_end, "the moment to signal never came"
        time.sleep(poll_s)


def _interrupt(args, tmp: Path, sig: int, at, cache: Path | None = None,
               compiler_only: bool = False) -> tuple[int, str, float]:
    """Run ``studio args``, signal its process group, return (exit code, stderr, latency s).

    Parameters
    ----------
    at : "compile" or float
        While a C compiler runs, or seconds after the first JIT compile began (the cache's
        ``jit`` directory appears; with a warm ``cache``: seconds after the start).
    cache : pathlib.Path, optional
        ``STUDIO_CACHE_DIR`` (default: a fresh one in ``tmp``).
    compiler_only : bool
        Signal the compiler alone (``at="compile"``), not the group: what a compile that
        fails because of a signal looks like to the studio.
    """
    fresh = cache is None
    cache = tmp / "cache" if fresh else cache
    tmpdir = tmp / "tmp"
    tmpdir.mkdir()
    env = dict(os.environ, STUDIO_CACHE_DIR=str(cache), TMPDIR=str(tmpdir),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t_start = time.monotonic()
    proc = subprocess.Popen(STUDIO + list(args), cwd=ROOT, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        if at == "compile":
            _wait_for(lambda: _compiler_of(proc.pid) is not None, proc)
        else:
            if fresh:
                _wait_for((cache / "jit").is_dir, proc)
                t_start = time.monotonic()
            _wait_for(lambda: time.monotonic() >= t_start + at, proc)
        assert proc.poll() is None, "finished before the signal"
        cc = _compiler_of(proc.pid) if compiler_only else None
        if compiler_only and cc is not None:
            for pid in [cc, *_children(cc)]:  # the driver and its cc1, as a terminal would
                os.kill(pid, sig)
        else:
            os.killpg(proc.pid, sig)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=120)
        latency = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    leftovers = sorted(p.name for p in tmpdir.iterdir())
    assert not leftovers, f"left in TMPDIR: {leftovers}"
    stale = sorted(p.name for p in (cache / "jit").glob(".*")) if (cache / "jit").is_dir() else []
    assert not stale, f"half-written libraries left in the JIT cache: {stale}"
    return proc.returncode, err, latency


def _check_stopped(rc, err, sig, out: Path, before: dict, command: str) -> None:
    assert rc == 128 + sig, f"exit {rc}, stderr:\n{err}"
    assert err.strip().splitlines()[-1] == f"studio {command}: interrupted; nothing was written"
    assert _tree(out) == before, "the previous output changed"
    beside = sorted(p.name for p in out.parent.iterdir())
    assert beside == [out.name], f"left beside the output: {beside}"


# -- the command line ---------------------------------------------------------------------------

RUN_MOMENTS = ["compile"] + [round(RNG.uniform(0.0, 6.0), 2) for _ in range(2)]
TUNE_MOMENTS = ["compile", round(RNG.uniform(0.0, 2.0), 2)]


@pytest.mark.parametrize("at", RUN_MOMENTS)
def test_ctrl_c_leaves_the_previous_report(tmp_path, at):
    out = tmp_path / "out" / "report"
    _previous_report(out)
    before = _tree(out)
    rc, err, _ = _interrupt(["run", str(TINY), "--out", str(out), "--force", "--no-cache"],
                            tmp_path, signal.SIGINT, at)
    _check_stopped(rc, err, signal.SIGINT, out, before, "run")


def test_a_compile_stopped_by_ctrl_c_stops_the_run(tmp_path):
    """The compiler alone gets the signal (it dies of it first): the studio must not take that
    for a failed compile, fall back to the interpreter and replace the report."""
    out = tmp_path / "out" / "report"
    _previous_report(out)
    before = _tree(out)
    rc, err, _ = _interrupt(["run", str(TINY), "--out", str(out), "--force", "--no-cache"],
                            tmp_path, signal.SIGINT, "compile", compiler_only=True)
    _check_stopped(rc, err, signal.SIGINT, out, before, "run")


@pytest.mark.parametrize("at", TUNE_MOMENTS)
def test_ctrl_c_leaves_the_previous_parameters(tmp_path, at):
    out = tmp_path / "out" / "ff-pid.json"
    out.parent.mkdir()
    out.write_text('{"previous": true}\n')
    before = _tree(out)
    rc, err, _ = _interrupt(["tune", "ff-pid", "-p", str(TINY), "--out", str(out), "--force"],
                            tmp_path, signal.SIGINT, at)
    _check_stopped(rc, err, signal.SIGINT, out, before, "tune")


def test_sigterm_cleans_up_and_exits_143(tmp_path):
    out = tmp_path / "out" / "report"
    _previous_report(out)
    before = _tree(out)
    rc, err, _ = _interrupt(["run", str(TINY), "--out", str(out), "--force", "--no-cache"],
                            tmp_path, signal.SIGTERM, round(RNG.uniform(0.0, 4.0), 2))
    _check_stopped(rc, err, signal.SIGTERM, out, before, "run")


def test_sigterm_during_tune_compile_exits_143(tmp_path):
    out = tmp_path / "out" / "ff-pid.json"
    out.parent.mkdir()
    out.write_text('{"previous": true}\n')
    before = _tree(out)
    rc, err, _ = _interrupt(["tune", "ff-pid", "-p", str(TINY), "--out", str(out), "--force"],
                            tmp_path, signal.SIGTERM, "compile")
    _check_stopped(rc, err, signal.SIGTERM, out, before, "tune")


def _long_problem(tmp_path: Path, duration_s: float) -> Path:
    path = tmp_path / f"long-{duration_s:g}.toml"
    path.write_text(TINY.read_text().replace("duration_s = 0.5", f"duration_s = {duration_s}", 1))
    return path


@pytest.mark.slow
def test_ctrl_c_is_seen_within_seconds_in_a_long_simulation(tmp_path):
    """A 40 s horizon of five scenarios: the closed loop and its reference replay were one
    CasADi call each (2 s and 8 s), during which Ctrl-C waited.  A short run first compiles
    the same functions, so that the signals fall in the evaluation, not in a compile."""
    cache = tmp_path / "cache"
    env = dict(os.environ, STUDIO_CACHE_DIR=str(cache),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.monotonic()
    subprocess.run(STUDIO + ["simulate", "-p", str(_long_problem(tmp_path, 1.5)), "--scenarios"],
                   cwd=ROOT, env=env, check=True, capture_output=True, timeout=300)
    print(f"warm-up {time.monotonic() - t0:.1f} s")
    problem = _long_problem(tmp_path, 40.0)
    # the signals fall at fractions of a measured whole run (the loop's call, then the replay's),
    # so that a faster or slower machine still signals during the work
    t0 = time.monotonic()
    subprocess.run(STUDIO + ["simulate", "-p", str(problem), "--scenarios"],
                   cwd=ROOT, env=env, check=True, capture_output=True, timeout=300)
    whole = time.monotonic() - t0
    print(f"whole run {whole:.1f} s")
    out = tmp_path / "out" / "long.csv"
    out.parent.mkdir()
    out.write_text("t_s,u_V,x_m\n")
    before = _tree(out)
    latencies = []
    for i, at in enumerate((0.4 * whole, 0.75 * whole)):
        t0 = time.monotonic()
        run_dir = tmp_path / f"run{i}"
        run_dir.mkdir()
        rc, err, latency = _interrupt(["simulate", "-p", str(problem), "--scenarios", "--out",
                                       str(out), "--force"], run_dir, signal.SIGINT, at, cache)
        _check_stopped(rc, err, signal.SIGINT, out, before, "simulate")
        latencies.append(latency)
        print(f"run {i}: {time.monotonic() - t0:.1f} s")
    print(f"exit {latencies} s after Ctrl-C")
    assert max(latencies) < 3.0, f"exit {latencies} s after Ctrl-C"


# -- the compile fallback -----------------------------------------------------------------------

def _fake_compiler(tmp_path: Path, body: str) -> str:
    cc = tmp_path / "fake-cc"
    cc.write_text("#!/bin/sh\n" + textwrap.dedent(body))
    cc.chmod(0o755)
    return str(cc)


def _fresh_function(tag: str) -> ca.Function:
    x = ca.SX.sym("x")
    return ca.Function(f"interrupt_probe_{tag}_{os.getpid()}", [x], [ca.sin(x) + len(tag)])


@pytest.mark.parametrize("sig, expected", [(signal.SIGINT, KeyboardInterrupt),
                                           (signal.SIGTERM, Interrupted)])
def test_a_compiler_killed_by_a_signal_is_a_stop_not_a_fallback(tmp_path, monkeypatch, sig,
                                                                 expected):
    monkeypatch.setenv("STUDIO_CACHE_DIR", str(tmp_path / "cache"))
    # the compiler receives the terminal's Ctrl-C and dies of it, as gcc does
    monkeypatch.setenv("CC", _fake_compiler(tmp_path, f"kill -{sig.name[3:]} $$\n"))
    with pytest.raises(expected):
        jit.compile_function(_fresh_function(sig.name), jit="auto")
    assert not list((tmp_path / "cache" / "jit").iterdir()), "temporary library left"


def test_a_compiler_that_exits_130_is_a_stop(tmp_path, monkeypatch):
    monkeypatch.setenv("STUDIO_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", _fake_compiler(tmp_path, "exit 130\n"))  # a wrapper that caught it
    with pytest.raises(KeyboardInterrupt):
        jit.compile_function(_fresh_function("exit130"), jit="auto")


def test_a_failed_compile_still_falls_back(tmp_path, monkeypatch):
    monkeypatch.setenv("STUDIO_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", _fake_compiler(tmp_path, "echo 'error: no' >&2; exit 1\n"))
    fn = _fresh_function("failed")
    assert jit.compile_function(fn, jit="auto") is fn
    with pytest.raises(jit.CompileError, match="error: no"):
        jit.compile_function(fn, jit=True)


def test_exit_codes_and_return_codes():
    assert exit_code(KeyboardInterrupt()) == 130
    assert exit_code(Interrupted(signal.SIGTERM)) == 143
    assert signal_of_returncode(-2) == signal.SIGINT
    assert signal_of_returncode(143) == signal.SIGTERM
    assert signal_of_returncode(1) is None
    # a sanitizer's abort is a result, unless only stop signals count
    assert signal_of_returncode(-6) == signal.SIGABRT
    assert signal_of_returncode(-6, only=(signal.SIGINT, signal.SIGTERM)) is None


def test_a_stop_swallowed_inside_a_call_comes_out_as_the_stop():
    """CasADi's bindings turn a KeyboardInterrupt raised while converting arguments into
    NotImplementedError; inside stops_noted it is the stop again."""
    from studio.interrupts import stops_noted

    with pytest.raises(KeyboardInterrupt):
        with stops_noted():
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)  # the handler runs here
            except KeyboardInterrupt:
                pass  # what the bindings do ...
            raise NotImplementedError("Wrong number or type of arguments")  # ... and say
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_sigterm_a_library_swallowed_still_stops_the_flow_and_caches_nothing(tmp_path):
    """A stop raised where a fallback catches it (CasADi turns it into its own error) is raised
    again after the stage, and the stage's half-made result is not cached."""
    from studio.flow.cache import StageCache
    from studio.flow.display import Display
    from studio.flow.runner import Runner
    from studio.interrupts import signals_as_exceptions

    cache = StageCache(tmp_path / "cache")

    def swallowing_stage(ctx):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)  # the handler runs here and raises Interrupted
        except BaseException:  # noqa: BLE001 - the library's fallback under test
            pass
        return {"value": 1.0}

    with pytest.raises(Interrupted) as info:
        with signals_as_exceptions():
            Runner(cache, Display(False, 1), tmp_path).run("stage", {"k": 1}, swallowing_stage)
    assert info.value.signum == signal.SIGTERM
    from studio.flow.cache import stage_key

    assert cache.get("stage", stage_key("stage", {"k": 1})) is None
    # outside the block nothing is pending any more
    from studio.interrupts import raise_if_stop_pending

    raise_if_stop_pending()


def _swallow_a_sigterm():
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1.0)  # the handler runs here and raises Interrupted
    except BaseException:  # noqa: BLE001 - the library's fallback under test
        pass


def test_a_swallowed_sigterm_keeps_a_file_from_being_published(tmp_path):
    """Outside the flow (a single command): the file made while the stop was swallowed is not
    moved into place, and no temporary file is left."""
    from studio.interrupts import signals_as_exceptions
    from studio.outputs import atomic_file

    out = tmp_path / "params.json"
    with pytest.raises(Interrupted):
        with signals_as_exceptions():
            with atomic_file(out) as tmp:
                tmp.write_text("{}")
                _swallow_a_sigterm()
    assert list(tmp_path.iterdir()) == []


def test_a_swallowed_sigterm_ends_a_command_with_143(monkeypatch, capsys):
    """A command that prints only (no file) and whose stop was swallowed exits 143, not 0."""
    import studio.cli as cli

    parser = cli.build_parser()
    args = parser.parse_args(["cache", "info"])
    monkeypatch.setattr(args, "func", lambda a: _swallow_a_sigterm() or 0)
    monkeypatch.setattr(parser, "parse_args", lambda argv: args)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    assert cli.main(["cache", "info"]) == 143
    assert "interrupted; nothing was written" in capsys.readouterr().err
