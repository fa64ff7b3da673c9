"""End to end: ``studio run`` on ``problems/tiny.toml``.

Two runs with separate caches must give identical numeric-result hashes; a third, on the first
cache, must take every stage from the cache and give the same hash again; a run stopped by an
exception in a stage, or by SIGTERM, must leave the previous report byte for byte as it was;
the report holds its series as zstd Parquet (nominal and worst scenario of every controller) and
names no file of the machine that made it; ``studio run --check`` agrees with an unchanged report
and names what was changed in a tampered one; and ``report.html`` must render in headless
Chromium with every figure decoded and no console error.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from studio.flow.check import check_report
from studio.flow.options import FlowOptions
from studio.flow.run import run_flow
from studio.outputs import parquet_metadata, read_parquet, write_parquet
from studio.problem import load_problem

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "problems" / "tiny.toml"
CHROMIUM = "/usr/bin/chromium"

pytestmark = pytest.mark.slow


def snapshot(directory: Path) -> dict:
    """Relative path -> sha256 of every file under ``directory``."""
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file()}


def leftovers(parent: Path, name: str) -> list[str]:
    """Temporary or aside directories of a report that a run failed to clean up."""
    return sorted(p.name for p in parent.iterdir()
                  if p.name.startswith(f".{name}.tmp-") or p.name.startswith(f".{name}.old-"))


@pytest.fixture(scope="module")
def tiny():
    return load_problem(TINY)


@pytest.fixture(scope="module")
def runs(tiny, tmp_path_factory):
    base = tmp_path_factory.mktemp("flow")
    a = run_flow(tiny, base / "a" / "tiny", cache_dir=base / "cache_a", progress=False)
    b = run_flow(tiny, base / "b" / "tiny", cache_dir=base / "cache_b", progress=False)
    return {"base": base, "a": a, "b": b}


def test_two_runs_give_identical_hashes(runs):
    ha, hb = runs["a"].manifest["hash"], runs["b"].manifest["hash"]
    assert not any(s["cached"] for s in runs["b"].stages)
    assert ha["sections"] == hb["sections"]
    assert ha["timeseries"] == hb["timeseries"]
    assert ha["results"] == hb["results"]


def test_unchanged_stages_come_from_the_cache(runs, tiny):
    base = runs["base"]
    c = run_flow(tiny, base / "a" / "tiny", force=True, cache_dir=base / "cache_a",
                 progress=False)
    stages = {s["name"]: s["cached"] for s in c.stages}
    assert stages.pop("report") is False
    assert all(stages.values()), stages
    assert c.manifest["hash"]["results"] == runs["a"].manifest["hash"]["results"]
    assert leftovers(base / "a", "tiny") == []


def test_report_contents(runs, tiny):
    out = runs["a"].out_dir
    for name in ("REPORT.md", "report.html", "results.json", "manifest.json",
                 "identification/train.parquet", "identification/validation.parquet",
                 "identification/validation_fit.parquet"):
        assert (out / name).is_file(), name
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*.csv")) == []
    manifest = json.loads((out / "manifest.json").read_text())
    for pkg in ("casadi", "numpy", "scipy", "control", "cvxpy", "matplotlib", "python"):
        assert manifest["versions"][pkg], pkg
    assert "git_commit" in manifest and manifest["platform"]["machine"]
    assert manifest["problem"]["sha256"] == tiny.sha256
    assert manifest["seeds"]["problem"] == tiny.seed
    assert manifest["total_wall_s"] > 0
    assert all(s["wall_s"] >= 0 for s in manifest["stages"])
    assert len(manifest["hash"]["results"]) == 64

    results = json.loads((out / "results.json").read_text())
    opts = FlowOptions.from_problem(tiny)
    assert list(results["controllers"]) == list(opts.controllers)
    assert results["best"] in opts.controllers
    assert set(results["codegen"]) == {"best", "dsp"}
    for name, c in results["controllers"].items():
        assert c["timeseries"] == {"nominal": f"timeseries/{name}.parquet",
                                   "worst": f"timeseries/{name}_worst.parquet"}
        nominal = read_parquet(out / c["timeseries"]["nominal"])
        assert list(nominal) == ["t_s", "r_m", "x_m", "y_m", "u_V"]
        assert len(nominal["t_s"]) == len(tiny.time_s())
        # the numbers of the report can be re-derived from its outputs
        e = nominal["r_m"] - nominal["x_m"]
        assert np.sqrt(np.mean(e ** 2)) == pytest.approx(c["metrics"]["rms_m"], rel=1e-12)
        assert c["tune"]["rms_m"] == pytest.approx(c["metrics"]["rms_m"], rel=1e-9)
        # the worst scenario is the one of the largest RMS error over the tuning's scenarios
        w = c["worst_scenario"]
        rms = c["tune"]["scenario_rms_m"]
        assert w["index"] == int(np.argmax(rms)) and w["index"] > 0
        assert w["overrides"] == tiny.scenarios()[w["index"]]
        worst = read_parquet(out / c["timeseries"]["worst"])
        assert list(worst) == list(nominal)
        assert np.array_equal(worst["t_s"], nominal["t_s"])
        assert not np.array_equal(worst["x_m"], nominal["x_m"])
        e = worst["r_m"] - worst["x_m"]
        assert np.sqrt(np.mean(e ** 2)) == pytest.approx(rms[w["index"]], rel=1e-9)
        assert w["metrics"]["rms_m"] == pytest.approx(c["tune"]["worst_rms_m"], rel=1e-9)
        for label, index in (("nominal", 0), ("worst", w["index"])):
            meta = parquet_metadata(out / c["timeseries"][label])
            assert meta["controller"] == name and meta["scenario"] == label
            assert json.loads(meta["scenario_index"]) == index
            assert json.loads(meta["scenario_overrides"]) == tiny.scenarios()[index]
        for fig in ("loop", "tracking", "error"):
            assert (out / "figures" / f"{name}_{fig}.png").stat().st_size > 1000
    # every series of the report is hashed in the manifest, under its file name
    series = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.parquet"))
    assert sorted(manifest["hash"]["timeseries"]) == series
    assert len(series) == 2 * len(opts.controllers) + 3
    for row in results["comparison"]["rows"]:
        assert row["thesis_rms_m"] is not None
    for purpose in ("best", "dsp"):
        cg = results["codegen"][purpose]
        assert (out / cg["dir"] / f"{cg['prefix']}.c").is_file()
        assert cg["ok"], cg["problems"]
    md = (out / "REPORT.md").read_text()
    for heading in ("## Problem", "## Identification", "## Controllers",
                    "## Comparison with the thesis", "## C code for the DSP", "Table 2",
                    "Table 3"):
        assert heading in md
    html = (out / "report.html").read_text()
    assert "data:image" not in html  # each figure is committed once, as its PNG
    for fig in sorted((out / "figures").glob("*.png")):
        assert f"figures/{fig.name}" in md
        assert f'src="figures/{fig.name}"' in html
    assert html.count("<img ") == len(list((out / "figures").glob("*.png")))


def test_report_names_no_file_of_this_machine(runs):
    out = runs["a"].out_dir
    manifest = json.loads((out / "manifest.json").read_text())
    home, root = str(Path.home()), str(ROOT)
    assert manifest["problem"]["path"] == "problems/tiny.toml"
    exe = Path(os.path.abspath(sys.executable))
    if exe.is_relative_to(ROOT):  # the project's virtual environment
        assert manifest["platform"]["executable"] == exe.relative_to(ROOT).as_posix()
    elif exe.is_relative_to(home):
        assert manifest["platform"]["executable"] == f"~/{exe.relative_to(home).as_posix()}"
    # the caches of this test live in a temporary directory: named as they are
    cache = Path(os.path.abspath(runs["base"] / "cache_a"))
    assert manifest["cache_dir"] == (f"~/{cache.relative_to(home).as_posix()}"
                                     if cache.is_relative_to(home) else cache.as_posix())
    for name in ("REPORT.md", "report.html", "results.json"):
        text = (out / name).read_text()
        assert root not in text, name
        assert str(runs["base"]) not in text, name
        if home not in ("/", root):
            assert f"{home}/" not in text, name


def report_size_bytes(directory: Path) -> int:
    return sum(p.stat().st_size for p in directory.rglob("*") if p.is_file())


def test_report_is_small(runs):
    # the tiny report was 3.4 MB with CSV series and figures embedded in the HTML a second time
    out = runs["a"].out_dir
    assert report_size_bytes(out) < 2_500_000
    assert (out / "report.html").stat().st_size < 100_000


@pytest.fixture
def report_copy(runs, tmp_path):
    """A copy of the first run's report, to check or to tamper with."""
    dest = tmp_path / "tiny"
    shutil.copytree(runs["a"].out_dir, dest)
    return dest


def test_check_agrees_with_an_unchanged_report(runs, report_copy, capsys):
    from studio.cli import main

    res = check_report(report_copy, cache_dir=runs["base"] / "cache_a", progress=False)
    assert res.ok, res.summary()
    names = [i.name for i in res.items]
    assert names[0] == "results.json" and "results.json:controllers" in names
    assert "timeseries/ff_worst.parquet" in names
    assert all(i.rerun == i.recorded == i.in_dir for i in res.items)
    assert not res.problem_changed and res.absent == []
    code = main(["run", "--check", str(report_copy), "--cache-dir", str(runs["base"] / "cache_a"),
                 "--quiet"])
    line = capsys.readouterr().out.strip()
    assert code == 0 and "all" in line and "agree" in line and "\n" not in line


def test_check_names_what_was_tampered_with(runs, report_copy, capsys):
    from studio.cli import main

    # one sample of one series changed by a nanometre ...
    path = report_copy / "timeseries" / "ff_worst.parquet"
    cols, meta = read_parquet(path), parquet_metadata(path)
    cols["x_m"][100] += 1e-9
    write_parquet(path, cols, meta, force=True)
    # ... and a recorded hash that no run gives
    manifest = json.loads((report_copy / "manifest.json").read_text())
    manifest["hash"]["sections"]["best"] = "0" * 64
    (report_copy / "manifest.json").write_text(json.dumps(manifest))
    # ... and a series the report no longer holds (not committed): checked by the re-run only
    (report_copy / "timeseries" / "ff.parquet").unlink()

    res = check_report(report_copy, cache_dir=runs["base"] / "cache_a", progress=False)
    assert not res.ok
    bad = {i.name: i.problems for i in res.differing}
    assert bad == {"timeseries/ff_worst.parquet": ["file in DIR differs"],
                   "results.json:best": ["re-run differs", "file in DIR differs"]}
    assert res.absent == ["timeseries/ff.parquet"]
    code = main(["run", "--check", str(report_copy), "--cache-dir", str(runs["base"] / "cache_a"),
                 "--quiet"])
    line = capsys.readouterr().out.strip()
    assert code == 1 and "\n" not in line
    assert "2 of" in line and "timeseries/ff_worst.parquet" in line and "results.json:best" in line


def test_failure_in_a_stage_keeps_the_previous_report(runs, tiny, monkeypatch, capsys,
                                                       tmp_path):
    import studio.flow.stages as flow

    out = runs["a"].out_dir
    before = snapshot(out)
    # A copy of the first run's cache without the IMC's tuning, so that stage really runs.
    cache = tmp_path / "cache"
    shutil.copytree(runs["base"] / "cache_a", cache)
    shutil.rmtree(cache / "tune_imc")
    real = flow.stage_tune

    def failing(problem, name, options, ctx):
        if name == "imc":
            raise RuntimeError("injected failure")
        return real(problem, name, options, ctx)

    monkeypatch.setattr(flow, "stage_tune", failing)
    with pytest.raises(RuntimeError, match="injected"):
        run_flow(tiny, out, force=True, cache_dir=cache, progress=False)
    err = capsys.readouterr().err
    assert "during stage tune:imc" in err and "not finished" in err and "codegen-best" in err
    assert snapshot(out) == before
    assert leftovers(out.parent, out.name) == []


def test_failure_while_writing_the_report_keeps_the_previous_one(runs, tiny, monkeypatch,
                                                                 capsys):
    import studio.report.html as html

    out = runs["a"].out_dir
    before = snapshot(out)

    def failing(doc):
        raise OSError("disk full (injected)")

    monkeypatch.setattr(html, "render_html", failing)
    with pytest.raises(OSError, match="injected"):
        run_flow(tiny, out, force=True, cache_dir=runs["base"] / "cache_a", progress=False)
    assert "during stage report" in capsys.readouterr().err
    assert snapshot(out) == before
    assert leftovers(out.parent, out.name) == []


def test_sigterm_keeps_the_previous_report(runs):
    out = runs["a"].out_dir
    before = snapshot(out)
    cache = Path(tempfile.mkdtemp(prefix="studio-sigterm-cache-"))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "studio.cli", "run", str(TINY), "--out", str(out), "--force",
         "--quiet", "--cache-dir", str(cache)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        # The staging directory appears when the flow starts; the uncached run then takes tens
        # of seconds, so the signal lands inside a stage.
        deadline = time.monotonic() + 60
        while not leftovers(out.parent, out.name):
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the run never started its staging directory: {proc.stderr.read()}")
            time.sleep(0.05)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        shutil.rmtree(cache, ignore_errors=True)
    assert proc.returncode == 143, err  # 128 + SIGTERM
    assert "SIGTERM" in err and "not finished" in err
    assert "interrupted; nothing was written" in err
    assert snapshot(out) == before
    assert leftovers(out.parent, out.name) == []


@pytest.mark.skipif(not os.path.exists(CHROMIUM),
                    reason="headless Chromium not installed (apt-get install -y chromium)")
def test_html_renders_every_figure_in_chromium(runs, tmp_path):
    html = runs["a"].out_dir / "report.html"
    n_img = html.read_text().count("<img ")
    assert n_img >= 20
    assert n_img == html.read_text().count('src="figures/')  # linked files, not inline data
    profile = tmp_path / "profile"
    proc = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
         "--dump-dom", html.as_uri()],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = proc.stdout
    start = dom[:dom.index(">", dom.index("<html")) + 1]
    assert 'data-figures="ok"' in start, start
    assert f'data-figures-count="{n_img}"' in start
    assert 'data-errors="0"' in start
    console = [ln for ln in proc.stderr.splitlines() if ":CONSOLE" in ln]
    assert console == []
