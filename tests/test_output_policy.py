"""The output policy of every command (module docstring of studio/outputs.py).

- A file that appears between the up-front check and the final write (a concurrent run) is
  never replaced without ``--force``: exit 2, the intruder intact, no temporary file left.
- ``--force`` on a directory replaces only what the studio wrote there (``.studio-files``); a
  user's file survives, and one the new output would overwrite is refused before anything moves.
- A misplaced or unwritable ``--out`` fails before the work, in one line.

The commands run in-process on problems/tiny.toml; the expensive work is monkeypatched where it
is not what is tested, so the module takes seconds.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

import studio.outputs as outputs
from studio.cli import main
from studio.errors import StudioError
from studio.outputs import LISTING, StagedDirectory, atomic_file, check_out_dir, check_out_file

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "problems" / "tiny.toml")


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(code, err, *needles):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert str(n) in lines[0], lines[0]


def temporaries(directory: Path) -> list[str]:
    """Temporary files and staged or aside directories left in ``directory``."""
    return sorted(p.name for p in directory.iterdir() if p.name.startswith("."))


def no_work(*args, **kwargs):
    raise AssertionError("the work ran although the output was refusable up front")


# -- a file that appears while the work runs -----------------------------------------------------

def _intrude_after(monkeypatch, module, name, path: Path, text="theirs\n"):
    """Make ``module.name`` (the work) create ``path`` when it returns, as a concurrent run
    that finished first would."""
    work = getattr(module, name)

    def work_then_intrude(*args, **kwargs):
        result = work(*args, **kwargs)
        path.write_text(text)
        return result

    monkeypatch.setattr(module, name, work_then_intrude)


def test_simulate_does_not_replace_a_file_that_appeared(capsys, tmp_path, monkeypatch):
    import studio.commands.simulate as simulate

    out = tmp_path / "x.csv"
    _intrude_after(monkeypatch, simulate, "run_simulation", out)
    code, _, err = run_cli(capsys, "simulate", "--problem", TINY, "--out", out)
    one_line_error(code, err, out, "--force")
    assert out.read_text() == "theirs\n"
    assert temporaries(tmp_path) == []
    # with --force the user asked for it: replaced
    code, _, err = run_cli(capsys, "simulate", "--problem", TINY, "--out", out, "--force")
    assert code == 0, err
    assert out.read_text().startswith("t_s,u_V,x_m\n") and temporaries(tmp_path) == []


def test_simulate_closed_loop_does_not_replace_a_file_that_appeared(capsys, tmp_path,
                                                                     monkeypatch):
    import studio.commands.simulate as simulate

    out = tmp_path / "cl.csv"
    _intrude_after(monkeypatch, simulate, "run_simulation", out)
    code, _, err = run_cli(capsys, "simulate", "--problem", TINY, "--controller", "ff",
                           "--out", out)
    one_line_error(code, err, out, "--force")
    assert out.read_text() == "theirs\n" and temporaries(tmp_path) == []


def test_datagen_does_not_replace_a_file_that_appeared(capsys, tmp_path, monkeypatch):
    import studio.commands.datagen as datagen

    out = tmp_path / "r.csv"
    _intrude_after(monkeypatch, datagen, "generate_record", out)
    code, _, err = run_cli(capsys, "datagen", "--problem", TINY, "--duration", "0.05",
                           "--out", out)
    one_line_error(code, err, out, "--force")
    assert out.read_text() == "theirs\n"
    assert temporaries(tmp_path) == []


def test_the_final_move_refuses_an_intruder_after_its_own_check(tmp_path, monkeypatch):
    """The window between atomic_file's check and its move: the link refuses."""
    out = tmp_path / "r.csv"
    check = outputs.check_out_file

    def check_then_intrude(path, force):
        result = check(path, force)
        out.write_text("theirs\n")
        return result

    monkeypatch.setattr(outputs, "check_out_file", check_then_intrude)
    with pytest.raises(StudioError, match="appeared while this run worked"):
        outputs.write_text(out, "mine\n")
    assert out.read_text() == "theirs\n" and temporaries(tmp_path) == []


def test_bench_tune_passes_force_on(tmp_path, monkeypatch):
    """``bench tune`` used to write with force=True after its own check."""
    import studio.bench.tune as bench_tune
    import studio.tune.compare
    import studio.tune.tuner

    out = tmp_path / "tune.json"

    class Tuned:
        rms_m = worst_rms_m = 1e-9
        params = {}

    class Comp:
        results = {}

        def rows(self):
            out.write_text("theirs\n")  # a concurrent benchmark finished first
            return [{"controller": "ff", "rms_m": 1e-9, "worst_rms_m": 1e-9,
                     "better_nominal": True, "better_variation": True,
                     "ten_x_where_above_100nm": True}]

    monkeypatch.setattr(studio.tune.tuner, "tune", lambda *a, **k: Tuned())
    monkeypatch.setattr(studio.tune.compare, "compare", lambda *a, **k: Comp())
    with pytest.raises(StudioError, match="--force"):
        bench_tune.run_bench_tune(out, problem_path=TINY)
    assert out.read_text() == "theirs\n" and temporaries(tmp_path) == []


# -- directories: --force replaces only the studio's files --------------------------------------

def test_codegen_force_keeps_the_users_files(capsys, tmp_path):
    out = tmp_path / "c"
    code, _, err = run_cli(capsys, "codegen", "ff", "--problem", TINY, "--out", out)
    assert code == 0, err
    listed = (out / LISTING).read_text().splitlines()[1:]
    assert listed == ["codegen.json", "dsk6713_main.c", "ff.c", "ff.h", "main.c"]
    (out / "Makefile").write_text("all:\n")
    (out / "notes").mkdir()
    (out / "notes" / "todo.txt").write_text("mine")
    code, _, err = run_cli(capsys, "codegen", "ff", "--problem", TINY, "--out", out, "--force",
                           "--prefix", "pz")
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == [
        LISTING, "Makefile", "codegen.json", "dsk6713_main.c", "main.c", "notes", "pz.c", "pz.h"]
    assert (out / "Makefile").read_text() == "all:\n"
    assert (out / "notes" / "todo.txt").read_text() == "mine"
    assert "Makefile" not in (out / LISTING).read_text()
    assert temporaries(tmp_path) == []


def test_codegen_force_on_a_directory_from_before_the_listing(capsys, tmp_path):
    """No listing: codegen.json's files and build/ are the studio's, the rest the user's."""
    out = tmp_path / "c"
    out.mkdir()
    (out / "codegen.json").write_text(json.dumps({"files": ["old.h", "old.c"]}))
    for name in ("old.h", "old.c", "mine.c"):
        (out / name).write_text("/* x */\n")
    (out / "build").mkdir()
    (out / "build" / "old.o").write_bytes(b"\0")
    code, _, err = run_cli(capsys, "codegen", "ff", "--problem", TINY, "--out", out, "--force")
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == [
        LISTING, "codegen.json", "dsk6713_main.c", "ff.c", "ff.h", "main.c", "mine.c"]


def test_codegen_force_refuses_to_overwrite_a_users_file(capsys, tmp_path):
    out = tmp_path / "c"
    out.mkdir()
    (out / "ff.c").write_text("/* my own */\n")  # not the studio's: no listing, no codegen.json
    code, _, err = run_cli(capsys, "codegen", "ff", "--problem", TINY, "--out", out, "--force")
    one_line_error(code, err, out, "ff.c", "not the studio's")
    assert [p.name for p in out.iterdir()] == ["ff.c"]
    assert (out / "ff.c").read_text() == "/* my own */\n"
    assert temporaries(tmp_path) == []


def test_run_force_keeps_the_users_files_in_a_report(capsys, tmp_path, monkeypatch):
    """``studio run --force`` on a report from before the listing (the report layout is the
    studio's) and again on its own (the listing); the flow itself is replaced by a stub."""
    import studio.flow.run as flow_run

    def stages(problem, options, runner, staging):
        return {"best": "ff"}

    def report(problem, options, results, runner, staging, cache, t_start, t_report):
        (staging / "REPORT.md").write_text("new\n")
        (staging / "figures").mkdir()
        (staging / "figures" / "a.png").write_bytes(b"png")
        return {"stages": [], "total_wall_s": 0.0}

    monkeypatch.setattr(flow_run, "run_stages", stages)
    monkeypatch.setattr(flow_run, "write_report", report)
    out = tmp_path / "report"
    out.mkdir()
    (out / "manifest.json").write_text("{}")
    (out / "REPORT.md").write_text("old\n")
    (out / "timeseries").mkdir()
    (out / "timeseries" / "ff.parquet").write_bytes(b"old")
    (out / "my-notes.md").write_text("mine\n")
    argv = ("run", TINY, "--out", out, "--no-cache", "-q")
    code, _, err = run_cli(capsys, *argv)
    one_line_error(code, err, out, "--force")
    code, _, err = run_cli(capsys, *argv, "--force")
    assert code == 0, err
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == [
        LISTING, "REPORT.md", "figures", "figures/a.png", "my-notes.md"]
    assert (out / "REPORT.md").read_text() == "new\n"
    assert (out / "my-notes.md").read_text() == "mine\n"
    (out / "figures" / "mine.png").write_bytes(b"mine")  # listed dir, unlisted file: the user's
    code, _, err = run_cli(capsys, *argv, "--force")
    assert code == 0, err
    assert (out / "figures" / "mine.png").read_bytes() == b"mine"
    assert (out / "my-notes.md").read_text() == "mine\n"
    assert temporaries(tmp_path) == []


def test_staged_directory_does_not_replace_a_directory_that_appeared(tmp_path, monkeypatch):
    """Between publish's check and its rename another run publishes: nothing is replaced (an
    empty directory included, which a plain rename would replace)."""
    for intruder in ("empty", "full", "file"):
        target = tmp_path / intruder
        check = outputs.check_target

        def check_then_intrude(t, force, what="a report", allow_empty=False, target=target,
                               intruder=intruder):
            check(t, force, what, allow_empty)
            if intruder == "file":
                target.write_text("theirs")
            else:
                target.mkdir(exist_ok=True)
                if intruder == "full":
                    (target / "REPORT.md").write_text("theirs")

        with StagedDirectory(target) as st:
            (st.path / "REPORT.md").write_text("mine")
            monkeypatch.setattr(outputs, "check_target", check_then_intrude)
            with pytest.raises(StudioError, match="appeared here while this run worked"):
                st.publish()
            monkeypatch.setattr(outputs, "check_target", check)
        if intruder == "empty":
            assert list(target.iterdir()) == []
        elif intruder == "full":
            assert (target / "REPORT.md").read_text() == "theirs"
        else:
            assert target.read_text() == "theirs"
    assert temporaries(tmp_path) == []


def test_cache_entries_are_replaced_whole(tmp_path):
    target = tmp_path / "entry"
    target.mkdir()
    (target / "stale.json").write_text("{}")
    with StagedDirectory(target, force=True, keep_unlisted=False) as st:
        (st.path / "result.json").write_text("{}")
        st.publish()
    assert [p.name for p in target.iterdir()] == ["result.json"]


# -- misplaced or unwritable --out: refused before the work --------------------------------------

@pytest.fixture
def a_file(tmp_path) -> Path:
    f = tmp_path / "plain"
    f.write_text("a regular file\n")
    return f


def test_file_outputs_under_a_regular_file_fail_up_front(capsys, a_file, monkeypatch):
    import studio.commands.datagen as datagen
    import studio.commands.simulate as simulate

    monkeypatch.setattr(simulate, "run_simulation", no_work)
    monkeypatch.setattr(datagen, "generate_record", no_work)
    out = a_file / "x.csv"
    for argv in (("simulate", "--problem", TINY, "--out", out),
                 ("datagen", "--problem", TINY, "--out", out),
                 ("tune", "ff", "--problem", TINY, "--out", out)):
        code, _, err = run_cli(capsys, *argv)
        one_line_error(code, err, a_file, "not a directory")


def test_a_directory_as_a_file_output_fails_up_front(capsys, tmp_path, monkeypatch):
    import studio.commands.datagen as datagen
    import studio.commands.simulate as simulate

    monkeypatch.setattr(simulate, "run_simulation", no_work)
    monkeypatch.setattr(datagen, "generate_record", no_work)
    for argv in (("simulate", "--problem", TINY, "--out", tmp_path),
                 ("datagen", "--problem", TINY, "--out", tmp_path)):
        code, _, err = run_cli(capsys, *argv)
        one_line_error(code, err, tmp_path, "is a directory")


def test_directory_outputs_under_a_regular_file_fail_up_front(capsys, tmp_path, a_file,
                                                              monkeypatch):
    import studio.codegen.flow as codegen_flow
    import studio.flow.run as flow_run

    monkeypatch.setattr(codegen_flow, "build", no_work)
    monkeypatch.setattr(flow_run, "run_stages", no_work)
    data = tmp_path / "r.csv"
    data.write_text("t_s,u_V,x_m\n0,0,0\n")
    for argv in (("codegen", "ff", "--problem", TINY, "--out", a_file / "c"),
                 ("codegen", "ff", "--problem", TINY, "--out", a_file / "deep" / "c"),
                 ("run", TINY, "--no-cache", "-q", "--out", a_file / "report"),
                 ("identify", "--problem", TINY, "--data", data, "--out", a_file / "id")):
        code, _, err = run_cli(capsys, *argv)
        one_line_error(code, err, a_file, "not a directory")
    code, _, err = run_cli(capsys, "codegen", "ff", "--problem", TINY, "--out", a_file)
    one_line_error(code, err, a_file, "not a directory")
    assert a_file.read_text() == "a regular file\n"


def test_missing_directory_of_a_file_output_fails_up_front(capsys, tmp_path, monkeypatch):
    import studio.commands.simulate as simulate

    monkeypatch.setattr(simulate, "run_simulation", no_work)
    code, _, err = run_cli(capsys, "simulate", "--problem", TINY, "--out",
                           tmp_path / "missing" / "x.csv")
    one_line_error(code, err, tmp_path / "missing", "does not exist")


def _unwritable_dir(tmp_path) -> Path:
    """A directory nobody can create files in: ``/sys`` refuses even root (sysfs); else a
    0o555 directory, which stops anyone but root."""
    sysfs = Path("/sys")
    if sysfs.is_dir():
        try:
            check_out_dir(sysfs)
        except StudioError:
            return sysfs
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if os.geteuid() == 0:
        pytest.skip("running as root without sysfs: permission bits do not stop writes, and no "
                    "read-only mount is available")
    return ro


def test_unwritable_out_fails_up_front(capsys, tmp_path, monkeypatch):
    import studio.codegen.flow as codegen_flow
    import studio.commands.datagen as datagen
    import studio.commands.simulate as simulate

    ro = _unwritable_dir(tmp_path)
    monkeypatch.setattr(simulate, "run_simulation", no_work)
    monkeypatch.setattr(datagen, "generate_record", no_work)
    monkeypatch.setattr(codegen_flow, "build", no_work)
    for argv in (("simulate", "--problem", TINY, "--out", ro / "x.csv"),
                 ("datagen", "--problem", TINY, "--out", ro / "x.csv"),
                 ("codegen", "ff", "--problem", TINY, "--out", ro / "studio-test-c")):
        code, _, err = run_cli(capsys, *argv)
        one_line_error(code, err, ro, "cannot write")
    with pytest.raises(StudioError, match="cannot write"):
        check_out_file(ro / "x.csv", force=False)


# -- temporary files on every exit path ----------------------------------------------------------

@pytest.mark.parametrize("fail", ["fsync", "move", "writer"])
def test_a_failing_write_leaves_no_temporary(tmp_path, monkeypatch, fail):
    out = tmp_path / "x.csv"

    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    if fail == "fsync":
        monkeypatch.setattr(outputs.os, "fsync", boom)
    elif fail == "move":  # both the no-clobber link and the fallback rename fail
        monkeypatch.setattr(outputs.os, "link", boom)
        monkeypatch.setattr(outputs.os, "replace", boom)
    with pytest.raises(OSError):
        with atomic_file(out) as tmp:
            tmp.write_text("half")
            if fail == "writer":
                boom()
    assert list(tmp_path.iterdir()) == []


def test_datagen_with_a_failing_write_leaves_nothing(capsys, tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(outputs.os, "fsync", boom)
    with pytest.raises(OSError):
        main(["datagen", "--problem", TINY, "--duration", "0.05", "--out",
              str(tmp_path / "r.csv")])
    capsys.readouterr()
    assert list(tmp_path.iterdir()) == []


def test_a_failing_publish_leaves_no_staged_directory(tmp_path):
    target = tmp_path / "c"
    target.mkdir()
    (target / "m.c").write_text("mine")  # the user's: the new output writes m.c too
    with pytest.raises(StudioError, match="m.c here is not the studio's"):
        with StagedDirectory(target, force=True, what="a C module") as st:
            (st.path / "m.c").write_text("generated")
            st.publish()
    assert (target / "m.c").read_text() == "mine"
    with pytest.raises(KeyboardInterrupt):
        with StagedDirectory(target, force=True) as st:
            (st.path / "x").write_text("half")
            raise KeyboardInterrupt
    assert temporaries(tmp_path) == [] and [p.name for p in target.iterdir()] == ["m.c"]
