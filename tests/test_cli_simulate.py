"""Tests of the ``studio simulate``, ``studio datagen`` and ``studio bench`` commands.

Each command runs in-process through :func:`studio.cli.main` on a shortened thesis problem
(written to a temporary directory), so the whole chain (argument parsing, validation, one-line
errors with exit code 2, atomic outputs) is exercised without minutes of simulation.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from studio.cli import main
from studio.identify.data import load_record
from studio.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
THESIS = ROOT / "problems" / "thesis.toml"


def _dump(data: dict) -> str:
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines = [f"{k} = {val(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += [f"[{k}]"] + [f"{kk} = {val(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def short_problem(tmp_path_factory):
    """The thesis problem with a 0.3 s horizon (3001 samples at 10 kHz)."""
    data = tomllib.loads(THESIS.read_text())
    data["name"] = "thesis_short"
    data["reference"]["duration_s"] = 0.3
    path = tmp_path_factory.mktemp("problems") / "thesis_short.toml"
    path.write_text(_dump(data))
    return path


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *words):
    assert code == 2
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], lines[0]


# -- simulate -------------------------------------------------------------------------------------

def test_simulate_json_metrics_and_csv(short_problem, tmp_path, capsys):
    out = tmp_path / "traj.csv"
    code, stdout, _ = run_cli(capsys, "simulate", "--problem", short_problem, "--out", out,
                              "--json")
    assert code == 0
    d = json.loads(stdout)
    assert d["problem"] == "thesis_short" and d["controller"] == "static-inverse"
    assert d["n_samples"] == 3001 and d["Ts_s"] == pytest.approx(1e-4)
    assert d["amplitude_m"] == pytest.approx(100e-6 * np.sin(0.3 * np.pi), rel=1e-6)
    # the static inverse leaves the slow pole's lag: tens of um of error on 100 um
    assert 1e-6 < d["rms_m"] < 100e-6 and d["pp_m"] > d["rms_m"]
    assert d["loop_area_Vm"] is None  # 0.3 s is shorter than the 1 s period
    assert 0 <= d["u_min_V"] and d["u_max_V"] <= 100.0
    rec = load_record(out)
    assert rec.n == 3001 and rec.t_s[0] == 0.0 and rec.x_m[0] == 0.0
    # row k: x(t_k) and the voltage held over [t_k, t_k + Ts); the delay makes u_0 = 0
    assert rec.u[0] == 0.0 and rec.u[1] == 0.0 and rec.x_m[1] == 0.0 and rec.x_m[3] > 0.0
    assert np.max(rec.x_m) == pytest.approx(d["x_max_m"])
    # refuses to overwrite without --force, before simulating
    code, _, err = run_cli(capsys, "simulate", "--problem", short_problem, "--out", out)
    assert_one_line_error(code, err, "--force", str(out))
    code, _, _ = run_cli(capsys, "simulate", "--problem", short_problem, "--out", out, "--force")
    assert code == 0


def test_simulate_voltage_replays_the_applied_voltage(short_problem, tmp_path, capsys):
    """The voltage a run applied, replayed with --voltage through the direct chain, gives back
    the same true position: the row-k convention holds across the two paths."""
    first = tmp_path / "first.csv"
    assert run_cli(capsys, "simulate", "--problem", short_problem, "--out", first)[0] == 0
    again = tmp_path / "again.csv"
    code, stdout, _ = run_cli(capsys, "simulate", "--problem", short_problem, "--voltage", first,
                              "--out", again, "--json")
    assert code == 0
    d = json.loads(stdout)
    assert d["voltage_file"] == str(first) and "rms_m" not in d
    a, b = load_record(first), load_record(again)
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_allclose(b.x_m, a.x_m, rtol=1e-12, atol=1e-18)


def test_simulate_voltage_uses_the_files_grid(short_problem, tmp_path, capsys):
    """A 1 kHz voltage on a 10 kHz problem is simulated at 1 kHz: a held 20 V step settles to
    the static gain times 20 V after 1 s (slow pole 10 rad/s)."""
    t = np.arange(1001) * 1e-3
    path = tmp_path / "v.csv"
    path.write_text("t_s,u_V\n" + "".join(f"{a!r},20.0\n" for a in t.tolist()))
    out = tmp_path / "x.csv"
    code, stdout, _ = run_cli(capsys, "simulate", "--problem", short_problem, "--voltage", path,
                              "--out", out, "--json")
    assert code == 0
    d = json.loads(stdout)
    assert d["n_samples"] == 1001 and d["Ts_s"] == pytest.approx(1e-3)
    # (load_record would refuse a constant input: a held step cannot identify a model)
    t_out, u_out, x_out = np.loadtxt(out, delimiter=",", skiprows=1).T
    np.testing.assert_array_equal(t_out, t)
    assert np.all(u_out == 20.0)
    prob = load_problem(short_problem)
    static = prob.linear.static_gain_m_per_V * 20.0
    assert x_out[0] == 0.0 and x_out[1] > 0.0  # direct chain: no delay
    # within the hysteretic force's share (~1 %) and e^-10 of the slow mode
    assert x_out[-1] == pytest.approx(static, rel=0.02)


@pytest.mark.parametrize("text, words", [
    ("t_s,u_X\n0,1\n0.001,2\n", ["missing column", "u_V"]),
    ("0,1\n0.001,2\n", ["header"]),
    ("t_s,u_V\n" + "".join(f"{k * 1e-3!r},1.0\n" for k in range(5)), ["fewer than"]),
    ("t_s,u_V\n" + "".join(f"{k * 1e-3!r},{'nan' if k == 7 else '1.0'}\n" for k in range(20)),
     ["line 9", "not finite"]),
    ("t_s,u_V\n" + "".join(f"{k * 1e-3!r},abc\n" if k == 3 else f"{k * 1e-3!r},1.0\n"
                           for k in range(20)), ["line 5", "non-numeric"]),
    ("t_s,u_V\n" + "".join(f"{(k if k < 10 else k + 1) * 1e-3!r},1.0\n" for k in range(20)),
     ["time step", "uniform"]),
    ("t_s,u_V\n" + "".join(f"{(k if k != 5 else 3) * 1e-3!r},1.0\n" for k in range(20)),
     ["not after"]),
    ("t_s,u_V\n" + "".join(f"{k * 1e-3!r},{150.0 if k == 4 else 1.0}\n" for k in range(20)),
     ["row 5", "above", "100"]),
    ("t_s,u_V\n" + "".join(f"{k * 1e-3!r},{-30.0 if k == 2 else 1.0}\n" for k in range(20)),
     ["row 3", "below", "-20"]),
])
def test_simulate_rejects_bad_voltage_files(short_problem, tmp_path, capsys, text, words):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    out = tmp_path / "never.csv"
    code, _, err = run_cli(capsys, "simulate", "--problem", short_problem, "--voltage", path,
                           "--out", out)
    assert_one_line_error(code, err, str(path), *words)
    assert not out.exists()


def test_simulate_bad_problem_and_missing_files(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(THESIS.read_text().replace("mass_kg = 0.1828", "mass_kg = -0.1828"))
    code, _, err = run_cli(capsys, "simulate", "--problem", bad)
    assert_one_line_error(code, err, "bad.toml", "plant.mass_kg")
    code, _, err = run_cli(capsys, "simulate", "--problem", tmp_path / "none.toml")
    assert_one_line_error(code, err, "none.toml")
    code, _, err = run_cli(capsys, "simulate", "--voltage", tmp_path / "none.csv")
    assert_one_line_error(code, err, "none.csv", "not found")
    code, _, err = run_cli(capsys, "simulate", "--out", tmp_path / "no_dir" / "x.csv")
    assert_one_line_error(code, err, "does not exist")


def test_run_simulation_takes_a_controller(short_problem):
    """The flow function accepts any controller (the hook for --controller)."""
    from studio.commands.simulate import run_simulation, simulation_summary
    from studio.controllers.open_loop import StaticInverse
    from studio.simulate import control_context

    prob = load_problem(short_problem)
    ctrl = StaticInverse(control_context(prob), {"K_N_per_m": prob.linear.K_N_per_m * 1.1})
    res = run_simulation(prob, ctrl, scenarios=prob.scenarios()[:3])
    assert res.x_m.shape == (3, 3001)
    s = simulation_summary(res, prob)
    assert len(s["scenarios"]) == 3 and s["controller"] == "static-inverse"
    base = run_simulation(prob)
    assert res.u_V[0].max() == pytest.approx(1.1 * base.u_V[0].max(), rel=1e-3)


# -- datagen ------------------------------------------------------------------------------------

@pytest.mark.parametrize("excitation", ["sine", "triangle", "chirp", "multisine", "staircase"])
def test_datagen_writes_a_loadable_record_within_limits(short_problem, tmp_path, capsys,
                                                        excitation):
    out = tmp_path / f"{excitation}.csv"
    code, stdout, _ = run_cli(capsys, "datagen", "--problem", short_problem, "--excitation",
                              excitation, "--duration", 0.2, "--out", out, "--json")
    assert code == 0
    info = json.loads(stdout)
    rec = load_record(out)
    prob = load_problem(short_problem)
    assert rec.n == 2001 and rec.Ts_s == pytest.approx(prob.Ts_s)
    assert info["excitation"]["signal"] == excitation
    # the offset: half the static voltage of the reference's peak (0.3 s of the 1 Hz rectified
    # sine reaches 100 um sin(0.3 pi) = 81 um)
    peak = 100e-6 * np.sin(0.3 * np.pi)
    offset = 0.5 * peak / prob.linear.static_gain_m_per_V
    assert info["excitation"]["u_offset_V"] == pytest.approx(offset)
    # the applied voltage: one sample late, on the DAC grid, within the actuator limits
    assert rec.u[0] == 0.0
    assert prob.actuator.u_min_V <= rec.u.min() and rec.u.max() <= prob.actuator.u_max_V
    assert abs(np.mean(rec.u[1:]) - offset) < 0.5 * offset
    lsb = 10 * prob.actuator.dac_lsb_V
    np.testing.assert_allclose(rec.u / lsb, np.round(rec.u / lsb), atol=1e-6)
    # the measured position: on the ADC grid, inside the sensor range
    adc = prob.sensor.adc_lsb_m
    np.testing.assert_allclose(rec.x_m / adc, np.round(rec.x_m / adc), atol=1e-6)
    assert rec.x_m.max() <= prob.sensor.range_max_m
    assert np.ptp(rec.x_m) > 10e-6  # the stage moved


def test_datagen_noise_and_seed(short_problem, tmp_path, capsys):
    """Same seed, same record; another seed, other noise (and other multisine phases); the
    measured record differs from the true position by the sensor's noise and quantisation."""
    from studio.commands.datagen import generate_record

    prob = load_problem(short_problem)
    a = generate_record(prob, "multisine", 0.2, seed=3)
    b = generate_record(prob, "multisine", 0.2, seed=3)
    c = generate_record(prob, "multisine", 0.2, seed=4)
    np.testing.assert_array_equal(a.record.x_m, b.record.x_m)
    assert not np.array_equal(a.record.u, c.record.u)
    e = a.record.x_m - a.x_true_m
    expect = np.sqrt(prob.sensor.noise_rms_m ** 2 + prob.sensor.adc_lsb_m ** 2 / 12)
    assert np.std(e) == pytest.approx(expect, rel=0.1)
    s = generate_record(prob, "sine", 0.2, amplitude_V=5.0, frequency_Hz=10.0)
    assert np.ptp(s.u_cmd_V) == pytest.approx(10.0, rel=1e-3)
    m = generate_record(prob, "multisine", 0.2, seed=3, offset_V=20.0, amplitude_V=4.0)
    assert np.mean(m.u_cmd_V) == pytest.approx(20.0, abs=0.5)
    assert np.std(m.u_cmd_V) == pytest.approx(4.0, rel=0.1)


@pytest.mark.parametrize("extra, words", [
    (["--excitation", "sine", "--duration", "0.2", "--amplitude-V", "500"],
     ["--amplitude-V", "actuator limits"]),
    (["--excitation", "sine", "--duration", "0.2", "--amplitude-V", "-1"], ["--amplitude-V"]),
    (["--excitation", "sine", "--duration", "0.0001"], ["--duration"]),
    (["--excitation", "chirp", "--duration", "0.2", "--frequency-Hz", "6000"], ["Nyquist"]),
    (["--offset-V", "-30"], ["--offset-V", "actuator limits"]),
])
def test_datagen_rejects_bad_options(short_problem, tmp_path, capsys, extra, words):
    out = tmp_path / "r.csv"
    code, _, err = run_cli(capsys, "datagen", "--problem", short_problem, "--out", out, *extra)
    assert_one_line_error(code, err, *words)
    assert not out.exists()


def test_datagen_refuses_to_overwrite(short_problem, tmp_path, capsys):
    out = tmp_path / "r.csv"
    out.write_text("keep me\n")
    code, _, err = run_cli(capsys, "datagen", "--problem", short_problem, "--excitation", "sine",
                           "--duration", "0.1", "--out", out)
    assert_one_line_error(code, err, "--force")
    assert out.read_text() == "keep me\n"
    code, _, err = run_cli(capsys, "datagen", "--problem", short_problem, "--excitation",
                           "noise", "--duration", "0.1", "--out", out)  # argparse refuses it
    assert_one_line_error(code, err, "--excitation", "invalid choice")


# -- bench ----------------------------------------------------------------------------------------

def test_bench_sim_small(short_problem, tmp_path, capsys):
    out = tmp_path / "sim.json"
    argv = ["bench", "sim", "--problem", short_problem, "--duration", 0.05, "--scenarios", 3,
            "--pc-duration", 0.01, "--pc-tight-duration", 0.005, "--no-jit", "--out", out]
    code, stdout, _ = run_cli(capsys, *argv, "--json")
    assert code == 0
    d = json.loads(stdout)
    assert json.loads(out.read_text())["studio"]["n_samples"] == 501
    st = d["studio"]
    assert st["n_scenarios"] == 3 and not st["jit"] and st["batch_nominal_matches_single"]
    for k in ("single_s", "batch_s", "build_s"):
        assert st[k] > 0
    pc = d["python_control"]
    assert pc["default"]["horizon_s"] == pytest.approx(0.01)
    # the same plant and voltage: tight python-control agrees to ~1e-15 m
    assert pc["tight"]["agreement_rms_m"] < 1e-12
    assert pc["default"]["agreement_rms_m"] < 1e-8  # RK45 at rtol 1e-3
    assert d["ratios"]["single_speedup_vs_pc_tight"] > 1
    assert set(d["targets"]) >= {"met", "single_at_least_20x_faster_than_pc"}
    code, _, err = run_cli(capsys, *argv)
    assert_one_line_error(code, err, "--force")


def test_bench_sim_jit_matches_interpreter(short_problem, tmp_path, capsys):
    out = tmp_path / "sim.json"
    code, stdout, _ = run_cli(capsys, "bench", "sim", "--problem", short_problem, "--duration",
                              0.03, "--scenarios", 2, "--pc-duration", 0.005,
                              "--pc-tight-duration", 0.002, "--out", out, "--json")
    assert code == 0
    st = json.loads(stdout)["studio"]
    assert st["jit"], st["jit_error"]
    assert st["vm_max_abs_diff_m"] == 0.0  # the compiled loop computes the same numbers
    d = json.loads(stdout)
    # the hand-written C loop over the same generated step computes the studio's outputs
    assert d["hand_c_loop"]["outputs_equal_studio"] is True
    assert d["ratios"]["speed_vs_hand_c_loop"] > 0


def test_bench_delegates_fail_in_one_line_when_missing(tmp_path, capsys, monkeypatch):
    from studio.commands import bench

    monkeypatch.setitem(bench.DELEGATES, "tune", ("studio.tune.no_such_bench", "run_bench_tune"))
    code, _, err = run_cli(capsys, "bench", "tune", "--out", tmp_path / "t.json")
    assert_one_line_error(code, err, "bench tune", "not available")
    monkeypatch.setitem(bench.DELEGATES, "codegen", ("studio.commands.bench", "no_function"))
    code, _, err = run_cli(capsys, "bench", "codegen", "--out", tmp_path / "c.json")
    assert_one_line_error(code, err, "bench codegen", "no_function")
    code, _, err = run_cli(capsys, "bench")
    assert_one_line_error(code, err, "choose a benchmark")


def test_bench_delegate_gets_its_options(tmp_path, capsys, monkeypatch):
    """Options are passed by name to what the delegate accepts, or as one mapping."""
    import sys
    import types

    from studio.commands import bench

    calls = {}
    mod = types.ModuleType("studio_fake_bench")

    def by_name(out_path, force=False, problem_path=None, verbose=False):
        calls["by_name"] = dict(out_path=out_path, force=force, problem_path=problem_path)
        return {"value": 1.5}

    def by_mapping(args_or_options=None):
        calls["mapping"] = dict(args_or_options)
        return {"ok": True}

    mod.by_name, mod.by_mapping = by_name, by_mapping
    monkeypatch.setitem(sys.modules, "studio_fake_bench", mod)
    monkeypatch.setitem(bench.DELEGATES, "tune", ("studio_fake_bench", "by_name"))
    monkeypatch.setitem(bench.DELEGATES, "identify", ("studio_fake_bench", "by_mapping"))
    code, stdout, _ = run_cli(capsys, "bench", "tune", "--out", tmp_path / "t.json", "--problem",
                              "p.toml", "--json")
    assert code == 0 and json.loads(stdout) == {"value": 1.5}
    assert calls["by_name"] == {"out_path": str(tmp_path / "t.json"), "force": False,
                                "problem_path": "p.toml"}
    code, _, _ = run_cli(capsys, "bench", "identify", "--out", tmp_path / "i.json", "--seed", 3,
                         "--max-iter", 7)
    assert code == 0
    assert calls["mapping"]["seed"] == 3 and calls["mapping"]["max_iter"] == 7


# -- closed loop from the command line -------------------------------------------------------

def test_simulate_controller_writes_closed_loop_columns(tmp_path, capsys):
    """--controller with a tuned-parameters file: the CSV holds t,r,x,y,u and its RMS equals the
    one printed, recomputed here from the columns."""
    import json

    import numpy as np

    from studio.cli import main
    from studio.tune.params_file import FORMAT

    from studio.problem import load_problem

    problem = str(Path(__file__).resolve().parents[1] / "problems" / "tiny.toml")
    params = tmp_path / "imc.json"
    params.write_text(json.dumps({"format": FORMAT, "controller": "imc",
                                  "options": {"filter_order": 2}, "params": {"lambda_s": 5e-4},
                                  "problem": "tiny",
                                  "problem_sha256": load_problem(problem).sha256}))
    out = tmp_path / "loop.csv"
    rc = main(["simulate", "--problem", problem, "--controller", "imc", "--params", str(params),
               "--out", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    with open(out) as fh:
        assert fh.readline().strip() == "t_s,r_m,x_m,y_m,u_V"
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    rms = np.sqrt(np.mean((data[:, 1] - data[:, 2]) ** 2))
    assert summary["rms_m"] == pytest.approx(rms, rel=1e-12)
    assert data[0, 2] == 0.0  # row 0: the initial state


@pytest.mark.parametrize("argv, needle", [
    (["--controller", "imc", "--filter-order", "1"], "filter_order"),
    (["--controller", "nope"], "unknown controller"),
    (["--params", "x.json"], "need --controller"),
])
def test_simulate_controller_errors_are_one_line(argv, needle, capsys):
    from studio.cli import main

    problem = str(Path(__file__).resolve().parents[1] / "problems" / "tiny.toml")
    assert main(["simulate", "--problem", problem, *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err


def test_scenarios_out_dir_re_derives_every_corner(tmp_path):
    """``--controller --scenarios --out DIR``: one CSV per scenario; each corner's applied voltage
    replayed open loop on its own plant gives its x, and x - r its RMS in scenarios.json."""
    import json

    from studio.controllers.open_loop import OpenLoopVoltage
    from studio.outputs import read_csv
    from studio.problem import load_problem
    from studio.simulate import IOChain, control_context, simulate

    out = tmp_path / "runs"
    assert main(["simulate", "--problem", "problems/scan.toml", "--controller", "ff",
                 "--scenarios", "--out", str(out)]) == 0
    doc = json.loads((out / "scenarios.json").read_text())
    problem = load_problem("problems/scan.toml")
    assert [s["overrides"] for s in doc["scenarios"]] == problem.scenarios()
    io = IOChain.direct()
    for rec in doc["scenarios"][::4]:
        rows = read_csv(out / rec["file"])
        e = rows["x_m"] - rows["r_m"]
        assert np.sqrt(np.mean(e ** 2)) == pytest.approx(rec["rms_m"], rel=1e-12)
        rep = simulate(problem, OpenLoopVoltage(control_context(problem, io)), io=io,
                       r_ctrl=rows["u_V"], scenarios=[rec["overrides"]])
        d = rep.x_m[0] - rows["x_m"]
        assert np.sqrt(np.mean(d ** 2)) < 2 * problem.simulation.tolerance_m
    assert doc["worst_rms_m"] == max(s["rms_m"] for s in doc["scenarios"])
    before = (out / "0.csv").read_bytes()
    assert main(["simulate", "--problem", "problems/scan.toml", "--controller", "ff",
                 "--scenarios", "--out", str(out)]) == 2
    assert (out / "0.csv").read_bytes() == before


def test_feedforward_optimal_plays_the_optimal_voltage(tmp_path, capsys):
    """``--feedforward optimal`` on ff (the table alone) gives the RMS the optimiser predicted for
    its voltage (an open loop: only the DAC's 8 uV steps differ); mimc has no set-point path."""
    from studio.tune.optimal_ff import optimal_feedforward

    text = open("problems/scan.toml", encoding="utf-8").read().replace(
        "duration_s = 0.05\n", "duration_s = 0.01\n")
    prob = tmp_path / "short.toml"
    prob.write_text(text, encoding="utf-8")
    assert main(["simulate", "--problem", str(prob), "--controller", "ff", "--feedforward",
                 "optimal", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)["rms_m"]
    opt = optimal_feedforward(load_problem(prob), scenarios=[{}])
    assert got == pytest.approx(float(np.ravel(opt.rms_m)[0]), rel=0.01)
    inverse = main(["simulate", "--problem", str(prob), "--controller", "ff", "--json"])
    assert inverse == 0
    assert json.loads(capsys.readouterr().out)["rms_m"] > 2 * got
    assert main(["simulate", "--problem", str(prob), "--controller", "mimc", "--feedforward",
                 "optimal"]) == 2
    assert "no set-point path" in capsys.readouterr().err
