"""``studio device identify|play|learn`` end to end: PIPython's GCSDevice over TCP to the
studio's GCS simulator of the problem's stage.

The checks are independent of the code under test: identification against the problem's own
parameter values; learning against the studio's simulated ILC trials (``run_ilc``, which the
device path does not call for its trials); every written trace against the voltage it records,
re-simulated open loop through the studio's plant; limits against the simulator's own refusal.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pipython")

from studio.cli import main  # noqa: E402
from studio.device.deploy import learn_on_device, play_on_device  # noqa: E402
from studio.device.server import DeviceServer  # noqa: E402
from studio.device.session import (DeviceError, DeviceSession, connect,  # noqa: E402
                                   disconnect)
from studio.device.simulator import SimulatedController  # noqa: E402
from studio.errors import StudioError  # noqa: E402
from studio.learning.ilc import inverse_table, run_ilc  # noqa: E402
from studio.outputs import read_csv  # noqa: E402
from studio.problem import load_problem  # noqa: E402
from studio.simulate import control_context  # noqa: E402

SCAN = "problems/scan.toml"


@pytest.fixture(scope="module")
def scan():
    return load_problem(SCAN)


class _Sim:
    """A simulator on loopback and a session on it, closed on exit."""

    def __init__(self, problem, **kw):
        self.controller = SimulatedController(problem, **kw)
        self.server = DeviceServer(self.controller)

    def __enter__(self):
        self.server.start()
        self.dev = connect(sim=self.server)
        return self

    def session(self, problem, progress=None):
        import dataclasses

        # the simulated stage is computed, slower than real time on a loaded machine
        spec = dataclasses.replace(problem.device_spec(), timeout_s=600.0)
        return DeviceSession(self.dev, spec, problem.Ts_s, progress)

    def __exit__(self, *exc):
        try:
            disconnect(self.dev)
        finally:
            self.server.close()


def _state(dev, spec):
    return dev.qWGO(spec.wave_generator)[spec.wave_generator], dev.qSVA(spec.axis)[spec.axis]


def test_play_records_what_the_stage_did(scan):
    """The trace's positions are the stage's response to the voltage it records: replaying
    that voltage open loop through the truth plant (rk4, 16 sub-steps) gives the recorded
    positions up to the sensor (0.3 nm noise, 0.31 nm ADC step)."""
    from studio.simulate import replay

    table = inverse_table(scan, control_context(scan))
    with _Sim(scan, realtime=False) as sim:
        trace = play_on_device(scan, sim.session(scan), table, cycles=1)
    n = table.size
    assert trace.u_V.shape == (n,) and trace.y_m.shape == (n,)
    # the applied voltage is the table, one sample of computation delay late (24-bit DAC)
    assert trace.u_V[0] == 0.0
    assert np.max(np.abs(trace.u_V[1:] - table[:-1])) < 1e-5
    plant = scan.truth_plant()
    x = replay(plant, scan.Ts_s, trace.u_V, plant.param_vector(), 16, "rk4")[0]
    resid = trace.y_m - x
    assert float(np.sqrt(np.mean(resid ** 2))) < 0.5e-9
    assert float(np.max(np.abs(resid))) < 2.5e-9
    rms = float(np.sqrt(np.mean((trace.r_m - trace.y_m) ** 2)))
    assert abs(rms - trace.rms_m) < 1e-15
    assert 1e-9 < trace.rms_m < 30e-9   # the inverse feedforward on the nominal stage: ~12 nm


def test_table_too_long_for_the_device_fails_with_its_error(scan):
    table = inverse_table(scan, control_context(scan))
    with _Sim(scan, realtime=False, max_table_points=1000) as sim:
        session = sim.session(scan)
        with pytest.raises(DeviceError, match="error 67"):
            play_on_device(scan, session, table, cycles=1)
        spec = scan.device_spec()
        running, volts = _state(sim.dev, spec)
        assert running == 0 and volts == spec.safe_voltage_V


def test_table_beyond_the_device_section_fails_before_anything_moves(scan):
    import dataclasses

    small = dataclasses.replace(scan, device=dataclasses.replace(scan.device_spec(),
                                                                 max_table_points=1000))
    table = inverse_table(scan, control_context(scan))
    with _Sim(scan, realtime=False) as sim:
        before = len(sim.controller.commands)
        with pytest.raises(StudioError, match="max_table_points"):
            play_on_device(small, sim.session(small), table, cycles=1)
        sent = sim.controller.commands[before:]
        assert not any(c.startswith(("WAV", "WGO", "SVA")) for c in sent), sent


def test_interrupt_leaves_the_stage_safe(scan):
    """Ctrl-C while the table plays: the generator is stopped and the output set safe."""
    table = inverse_table(scan, control_context(scan))
    spec = scan.device_spec()
    with _Sim(scan, realtime=True) as sim:
        session = sim.session(scan)

        def interrupted(duration_s):
            assert sim.dev.qWGO(spec.wave_generator)[spec.wave_generator] == 1   # it plays
            raise KeyboardInterrupt

        session._wait = interrupted
        with pytest.raises(KeyboardInterrupt):
            play_on_device(scan, session, table + 1.0, cycles=1)
        running, volts = _state(sim.dev, spec)
        assert running == 0 and volts == spec.safe_voltage_V
        log = [c for c in sim.controller.commands if not c.startswith("ERR?")]
        start = log.index(f"WGO {spec.wave_generator} 1")
        assert f"WGO {spec.wave_generator} 0" in log[start:]
        assert any(c.startswith(f"SVA {spec.axis}") for c in log[start:])


TRIALS = 10


@pytest.fixture(scope="module")
def ilc_ref(scan):
    """The studio's simulated ILC run on the nominal and every variation scenario."""
    return run_ilc(scan, "ff", trials=TRIALS)


@pytest.mark.slow
def test_learn_on_the_simulator_matches_the_simulated_trials(scan, ilc_ref):
    """Learn on the simulator within 10 % of tune ilc's RMS for the same number of trials
    (the same law and the same noise seeds: in fact much closer)."""
    trials, ref = TRIALS, ilc_ref
    with _Sim(scan, realtime=False) as sim:
        got = learn_on_device(scan, sim.session(scan), trials=trials, design=ref.design)
    assert len(got.rms_m) == trials + 1, got.stopped
    sim_rms = ref.rms_m[-1, 0]
    dev_rms = got.rms_m[-1]
    assert abs(dev_rms - sim_rms) <= 0.10 * sim_rms, (dev_rms, sim_rms)
    # it learned: far below the starting table
    assert dev_rms < 0.5 * got.rms_m[0]


def test_cli_play_and_learn_write_rederivable_runs(tmp_path, scan):
    out = tmp_path / "play"
    assert main(["device", "play", "--problem", SCAN, "--sim", "--feedforward", "inverse",
                 "--cycles", "2", "--out", str(out), "--json"]) == 0
    doc = json.loads((out / "device.json").read_text())
    cols = read_csv(out / "0.csv")
    assert list(cols) == ["t_s", "r_m", "x_m", "y_m", "u_V"]
    assert cols["t_s"].size == 2 * scan.time_s().size
    rms = float(np.sqrt(np.mean((cols["r_m"] - cols["y_m"]) ** 2)))
    assert rms == pytest.approx(doc["runs"][0]["rms_m"], rel=1e-12)
    # an existing run is not overwritten
    assert main(["device", "play", "--problem", SCAN, "--sim", "--feedforward", "inverse",
                 "--out", str(out)]) == 2


def test_identify_on_the_simulator_recovers_the_stage(tmp_path, scan, capsys):
    """The recorded excitation identifies the problem's own M, D, K, T (held voltage); the
    record is what the recorder saw: its voltage replays to its positions."""
    rec = tmp_path / "rec.csv"
    # 70 ms: 1751 samples, a fraction of a second to simulate
    assert main(["device", "identify", "--problem", SCAN, "--sim", "--duration-s", "0.07",
                 "--out", str(rec), "--json"]) == 0
    capsys.readouterr()
    cols = read_csv(rec)
    assert list(cols) == ["t_s", "u_V", "x_m"] and cols["t_s"].size == 1751
    assert main(["identify", "--problem", SCAN, "--data", str(rec), "--hold", "zoh",
                 "--json"]) == 0
    got = json.loads(capsys.readouterr().out)["params"]
    truth = {"M_kg": 24.46e-3, "D_Ns_per_m": 118.07, "K_N_per_m": 5.7e7, "T_N_per_V": 9.95}
    for name, value in truth.items():
        assert got[name] == pytest.approx(value, rel=5e-3), name
    # the same record read as a linearly interpolated voltage misses the mass by per cents
    assert main(["identify", "--problem", SCAN, "--data", str(rec), "--json"]) == 0
    foh = json.loads(capsys.readouterr().out)["params"]
    assert abs(foh["M_kg"] / truth["M_kg"] - 1) > 0.03


@pytest.mark.slow
def test_cli_learn_writes_a_table_that_plays_and_exports(tmp_path, scan, ilc_ref, capsys):
    """learn --design DIR reuses a tune ilc law; its table.json plays back on the device at
    the RMS it learned and exports to C."""
    from studio.controllers.table_file import load_table_file

    law = tmp_path / "ilc"
    law.mkdir()
    (law / "scenarios.json").write_text(json.dumps({"design": ilc_ref.design.to_dict()}))
    out = tmp_path / "learn"
    assert main(["device", "learn", "--problem", SCAN, "--sim", "--design", str(law),
                 "--trials", "3", "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["rms_m_per_trial"]) == 4
    for i, rms in enumerate(doc["rms_m_per_trial"]):   # every trial re-derivable from its file
        cols = read_csv(out / f"{i}.csv")
        assert float(np.sqrt(np.mean((cols["r_m"] - cols["y_m"]) ** 2))) == pytest.approx(
            rms, rel=1e-12)
    assert doc["rms_m_per_trial"][-1] < 0.5 * doc["rms_m_per_trial"][0]
    table = load_table_file(out / "table.json", scan)
    best = doc["best_trial"]
    played = read_csv(out / f"{best}.csv")["u_V"]
    assert np.max(np.abs(played[1:] - table["table_V"][:-1])) < 1e-5   # what that trial played
    again = tmp_path / "again"
    assert main(["device", "play", "--problem", SCAN, "--sim", "--table", str(out / "table.json"),
                 "--out", str(again), "--json"]) == 0
    replay = json.loads(capsys.readouterr().out)["rms_m"]
    assert replay == pytest.approx(doc["best_rms_m"], rel=0.1)
    assert main(["codegen", "table", "--problem", SCAN, "--table", str(out / "table.json"),
                 "--out", str(tmp_path / "c"), "--json"]) == 0


def test_cli_play_over_tcp_to_a_served_simulator(tmp_path, capsys):
    """``studio device-sim`` in its own process, ``studio device play --tcp`` against it."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(root)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    proc = subprocess.Popen([sys.executable, "-m", "studio.cli", "device-sim", "--problem",
                             SCAN, "--port", "0", "--scenario", "3"],
                            stderr=subprocess.PIPE, text=True, cwd=root, env=env)
    try:
        port = int(proc.stderr.readline().rsplit(":", 1)[1])
        out = tmp_path / "tcp"
        assert main(["device", "play", "--problem", SCAN, "--tcp", f"127.0.0.1:{port}",
                     "--feedforward", "inverse", "--out", str(out), "--json"]) == 0
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    doc = json.loads((out / "device.json").read_text())
    assert "scenario 3" in doc["device"]
    capsys.readouterr()
    # a refused connection is one line, exit 3
    assert main(["device", "play", "--problem", SCAN, "--tcp", f"127.0.0.1:{port}",
                 "--feedforward", "inverse", "--out", str(tmp_path / "none")]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot connect" in err[0], err


@pytest.mark.parametrize("argv, code, words", [
    (["play", "--usb", "0123456789", "--feedforward", "inverse"], 3, "USB controller"),
    (["play", "--usb", "01:zz", "--feedforward", "inverse"], 2, "product id"),
    (["play", "--feedforward", "inverse"], 2, "exactly one of"),
    (["play", "--sim", "--sim-scenario", "99", "--feedforward", "inverse"], 2, "scenarios"),
    (["play", "--sim", "--table", "missing.json"], 2, "missing.json"),
    (["learn", "--sim", "--design", "nowhere"], 2, "scenarios.json"),
])
def test_cli_refusals_are_one_line_and_write_nothing(tmp_path, capsys, monkeypatch, argv,
                                                      code, words):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    assert main(["device", argv[0], "--problem", str(_root() / SCAN), *argv[1:],
                 "--out", str(out)]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not out.exists()


def test_device_section_is_checked_when_the_problem_is_read(tmp_path):
    from studio.errors import ProblemError

    text = (_root() / SCAN).read_text()
    for extra, key in (("servo_cycle_s = 3e-5", "device.servo_cycle_s"),
                       ("max_table_points = 0", "device.max_table_points"),
                       ("safe_voltage_V = 500.0", "device.safe_voltage_V"),
                       ("wave_tabel = 1", "device.wave_tabel")):
        f = tmp_path / "p.toml"
        f.write_text(text + f"\n[device]\n{extra}\n")
        with pytest.raises(ProblemError, match=key):
            load_problem(f)
    f.write_text(text + "\n[device]\nservo_cycle_s = 2e-5\nmax_table_points = 4096\n")
    spec = load_problem(f).device_spec()
    assert spec.rate(4e-5) == 2 and spec.max_table_points == 4096


def _root():
    from pathlib import Path

    return Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_learn_stopped_by_a_device_error_keeps_the_trials_played(tmp_path, scan, ilc_ref,
                                                                  capsys, monkeypatch):
    law = tmp_path / "ilc"
    law.mkdir()
    (law / "scenarios.json").write_text(json.dumps({"design": ilc_ref.design.to_dict()}))
    real_play, calls = DeviceSession.play, []

    def failing_play(self, table_V, cycles=1):
        calls.append(1)
        if len(calls) == 3:
            raise DeviceError("the controller answered error 555: simulated failure")
        return real_play(self, table_V, cycles)

    monkeypatch.setattr(DeviceSession, "play", failing_play)
    out = tmp_path / "learn"
    assert main(["device", "learn", "--problem", SCAN, "--sim", "--design", str(law),
                 "--trials", "5", "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert "error 555" in err and "2 trial(s) written" in err
    doc = json.loads((out / "device.json").read_text())
    assert len(doc["rms_m_per_trial"]) == 2 and doc["stopped"].startswith("interrupted")
    assert (out / "1.csv").is_file() and (out / "table.json").is_file()
