"""The device simulator: its GCS protocol over raw sockets and through PI's own client
(PIPython's GCSDevice over PISocket), its errors, its limits, and that a run is the studio's
simulation of an ILC trial, number for number."""

import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from studio.device.server import DeviceServer
from studio.device.simulator import SimulatedController, split_commands
from studio.problem import load_problem

pipython = pytest.importorskip("pipython")
from pipython import GCSDevice, GCSError, pitools  # noqa: E402
from pipython.pidevice.interfaces.pisocket import PISocket  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SCAN = ROOT / "problems" / "scan.toml"


@pytest.fixture(scope="module")
def problem():
    return load_problem(SCAN)


@pytest.fixture(scope="module")
def table_V(problem):
    """The inverse-model table of the scan, as PIPython sends it (12 significant digits)."""
    from studio.learning.ilc import inverse_table
    from studio.simulate import control_context

    return [float(f"{v:.12g}") for v in inverse_table(problem, control_context(problem))]


def trial(problem, table_V, scenario, seed):
    """The studio's ILC trial of ``table_V`` (the reference the simulator must reproduce)."""
    from studio.controllers.registry import with_table_feedforward
    from studio.learning.ilc import _Trials
    from studio.simulate import control_context

    host = with_table_feedforward("ff", control_context(problem), None)
    scen = problem.scenarios()[scenario]
    return _Trials(problem, host, [scen]).run(np.asarray(table_V)[None], seed)


def upload(ctrl, table_V, per_command=64):
    for i in range(0, len(table_V), per_command):
        bunch = table_V[i:i + per_command]
        mode = "&" if i else "X"
        ctrl.handle(f"WAV 1 {mode} PNT {i + 1} {len(bunch)} " + " ".join(map(repr, bunch)))
    assert ctrl.handle("ERR?") == "0\n"


def configure(ctrl, cycles=1):
    for cmd in ("WSL 1 1", f"WGC 1 {cycles}", "WTR 1 1 0", "RTR 1", "DRC 1 A 2 2 1 7"):
        assert ctrl.handle(cmd) is None
    assert ctrl.handle("ERR?") == "0\n"


def error(ctrl, line):
    """The error code a command leaves (its answer must be an empty line if it is a query)."""
    answer = ctrl.handle(line)
    assert answer in (None, "\n")
    return int(ctrl.handle("ERR?"))


@contextmanager
def connect(server):
    """PI's client connected to ``server``, closed on exit.

    Through GCSDevice's own exit, which unregisters the device from PIPython's class-wide
    connection callbacks (a device left registered is called, and queries its closed socket,
    when a later PISocket connects); the socket is closed once (the destructor closes again).
    """
    gateway = PISocket(*server.address)
    real_close = gateway.close

    def close_once():
        if gateway.connected:
            real_close()

    gateway.close = close_once
    with GCSDevice(gateway=gateway) as dev:
        yield dev


def start(ctrl):
    """Start a run on the controller alone and wait for its end: the error it leaves."""
    code = error(ctrl, "WGO 1 1")
    assert ctrl.wait(60.0)
    return code or int(ctrl.handle("ERR?"))


def wait_idle(dev, timeout_s=60.0):
    end = time.monotonic() + timeout_s
    while dev.qWGO(1)[1]:
        assert time.monotonic() < end, "the run never ended"
        time.sleep(0.01)


def read_record(dev, tables, first, n):
    dev.qDRR(tables, first, n)
    while dev.bufstate is not True:
        time.sleep(0.01)
    return [np.asarray(c) for c in dev.bufdata]


class RawClient:
    """A plain socket to the server: send text, read until a GCS end of answer."""

    def __init__(self, address):
        self.sock = socket.create_connection(address, timeout=10)

    def ask(self, text: str) -> str:
        self.sock.sendall(text.encode())
        buf = ""
        while not (len(buf) >= 1 and buf.endswith("\n") and not buf.endswith(" \n")):
            buf += self.sock.recv(65536).decode()
        return buf

    def close(self):
        self.sock.close()


# -- protocol over a raw socket ----------------------------------------------------------------

def test_split_commands_takes_lines_and_single_characters():
    cmds, rest = split_commands("ERR?\r\n\x18POS? A\nWAV 1 X")
    assert cmds == ["ERR?", "\x18", "POS? A"] and rest == "WAV 1 X"


def test_unknown_command_sets_error_2_and_err_resets_it(problem):
    with DeviceServer(SimulatedController(problem, realtime=False)) as srv:
        c = RawClient(srv.address)
        c.sock.sendall(b"FOO 1 2\n")
        assert c.ask("ERR?\n") == "2\n"
        assert c.ask("ERR?\n") == "0\n"
        assert c.ask("FOO?\n") == "\n"  # an unknown query answers an empty line
        assert c.ask("ERR?\n") == "2\n"
        c.close()


def test_multi_line_answers_end_lines_with_space_lf_but_the_last(problem):
    with DeviceServer(SimulatedController(problem, realtime=False)) as srv:
        c = RawClient(srv.address)
        drc = c.ask("DRC?\n")
        assert drc == "1=A 2 \n2=1 7 \n3=A 0 \n4=A 0\n"
        hlp = c.ask("HLP?\n")
        lines = hlp.split("\n")[:-1]
        assert len(lines) > 20 and all(x.endswith(" ") for x in lines[:-1])
        assert not lines[-1].endswith(" ") and "DRR?" in hlp
        assert c.ask("WMS? 1\n") == "1=262144\n"
        assert c.ask("CSV?\n") == "2.0\n"
        c.close()


def test_stop_all_character_without_lf_sets_error_10(problem):
    with DeviceServer(SimulatedController(problem, realtime=False)) as srv:
        c = RawClient(srv.address)
        assert c.ask("\x18ERR?\n") == "10\n"
        assert c.ask("#24\nERR?\n") == "10\n"
        c.close()


# -- through PIPython ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def played(problem, table_V):
    """One realtime run of the scan's table through PIPython: what the client saw."""
    ctrl = SimulatedController(problem, realtime=True)
    with DeviceServer(ctrl) as srv, connect(srv) as dev:
        out = {"idn": dev.qIDN(), "csv": dev.qCSV(), "wms": dev.qWMS(1)[1]}
        pitools.writewavepoints(dev, 1, table_V, 64)
        dev.WSL(1, 1)
        dev.WGC(1, 1)
        dev.WTR(1, 1, 0)
        dev.RTR(1)
        dev.DRC([1, 2], ["A", "1"], [2, 7])
        t0 = time.monotonic()
        dev.WGO(1, 1)
        wait_idle(dev)
        out["wall_s"] = time.monotonic() - t0
        out["drl"] = dict(dev.qDRL([1, 2]))
        out["header"] = dev.qDRR([1, 2], 1, len(table_V))
        while dev.bufstate is not True:
            time.sleep(0.01)
        out["pos_um"], out["u_V"] = (np.asarray(c) for c in dev.bufdata)
        out["vol"], out["pos"] = dev.qVOL(1)[1], dev.qPOS("A")["A"]
    out["ctrl"] = ctrl
    return out


def test_pipython_identifies_a_gcs2_controller(played, problem):
    assert played["csv"] == 2.0
    assert played["idn"].startswith("(c)2026 piezo-studio, E-517 simulator, scan scenario 0, ")
    assert played["wms"] == problem.device_spec().max_table_points


def test_pipython_uploads_in_bunches_and_records_the_whole_run(played, table_V, problem):
    n = len(table_V)
    waves = [c for c in played["ctrl"].commands if c.startswith("WAV")]
    assert len(waves) == -(-n // 64) and waves[1].startswith("WAV 1 & PNT 65 64 ")
    assert played["drl"] == {1: n, 2: n}
    hdr = played["header"]
    assert hdr["NDATA"] == n and hdr["DIM"] == 2 and hdr["SAMPLE_TIME"] == problem.Ts_s
    assert hdr["NAME0"] == "Real position of axis A"
    assert played["pos_um"].shape == (n,) and played["u_V"].shape == (n,)
    assert played["wall_s"] >= n * problem.Ts_s  # realtime: the run lasts its duration


def test_a_run_is_the_studio_s_ilc_trial(played, table_V, problem):
    from studio.learning.ilc import trial_seed
    from studio.simulate import IOChain

    ref = trial(problem, table_V, 0, trial_seed(problem.seed, 0))
    assert np.array_equal(played["pos_um"], ref.y_m[0] * 1e6)
    assert np.max(np.abs(played["pos_um"] * 1e-6 - ref.y_m[0])) <= 1e-12 * np.max(np.abs(ref.y_m))
    assert np.array_equal(played["u_V"], ref.u_V[0])
    # the applied voltage is the table one computation delay later, within the DAC's rounding
    io = IOChain.from_problem(problem)
    d, lsb_V = io.delay_samples, io.dac_lsb_V * io.amplifier_gain
    assert np.max(np.abs(played["u_V"][d:] - np.asarray(table_V)[:-d])) <= 0.5 * lsb_V * 1.001
    assert played["vol"] == played["u_V"][-1] and played["pos"] == played["pos_um"][-1]


def test_the_run_equals_the_trial_path_on_the_controller_alone(problem, table_V):
    from studio.device import simulator

    host = SimulatedController(problem, realtime=False).host
    y_m, u_V = simulator._trial_run(problem, host, problem.scenarios()[3], np.asarray(table_V),
                                    77)
    ref = trial(problem, table_V, 3, 77)
    assert np.max(np.abs(y_m - ref.y_m[0])) <= 1e-12 * np.max(np.abs(ref.y_m))
    assert np.array_equal(u_V, ref.u_V[0])


def test_run_j_has_the_noise_of_ilc_trial_j(problem, table_V):
    from studio.learning.ilc import trial_seed

    ctrl = SimulatedController(problem, scenario=5, seed=123, realtime=False)
    upload(ctrl, table_V)
    configure(ctrl)
    for j in range(2):
        assert start(ctrl) == 0
        rows = ctrl.handle(f"DRR? 1 {len(table_V)} 1").split("\n")
        pos_um = np.array([float(r) for r in rows[9:-1]])
        ref = trial(problem, table_V, 5, trial_seed(123, j))
        assert np.array_equal(pos_um, ref.y_m[0] * 1e6)
    assert ctrl.runs == 2


def test_the_recorder_text_round_trips_exactly(played):
    ctrl = played["ctrl"]
    text = ctrl.handle("DRR? 1 300 1 2")
    lines = text.split("\n")
    assert lines[9] == "# END_HEADER " and text.endswith("\n") and not text.endswith(" \n")
    data = [ln.split() for ln in lines[10:-1]]
    assert len(data) == 300 and all(len(r) == 2 for r in data)
    for k, (p, u) in enumerate(data):
        assert repr(float(p)) == p and repr(float(u)) == u
        assert float(p) == played["pos_um"][k] and float(u) == played["u_V"][k]


def test_a_long_record_reads_through_pipython(problem, table_V):
    ctrl = SimulatedController(problem, realtime=False)
    upload(ctrl, table_V)
    configure(ctrl, cycles=8)
    with DeviceServer(ctrl) as srv, connect(srv) as dev:
        dev.WGO(1, 1)
        wait_idle(dev)
        assert dev.qDRL(1)[1] == 8 * len(table_V)
        pos_um, u_V = read_record(dev, [1, 2], 1, 10001)
    assert len(pos_um) == len(u_V) == 10001
    assert np.array_equal(u_V, ctrl._run.column("voltage")[:10001])
    assert np.array_equal(pos_um, ctrl._run.column("position")[:10001])


def test_record_rate_decimates(problem, table_V):
    ctrl = SimulatedController(problem, realtime=False)
    upload(ctrl, table_V)
    configure(ctrl)
    assert error(ctrl, "RTR 2") == 0
    assert start(ctrl) == 0
    n = -(-len(table_V) // 2)
    assert ctrl.handle("DRL? 1 2") == f"1={n} \n2={n}\n"
    text = ctrl.handle(f"DRR? 1 {n} 2")
    assert "# SAMPLE_TIME = 8.000000e-05 " in text
    assert float(text.split("\n")[9]) == ctrl._run.u_V[0]
    assert float(text.split("\n")[10]) == ctrl._run.u_V[2]


# -- errors -------------------------------------------------------------------------------------

def test_a_too_long_table_is_error_67_and_changes_nothing(problem, table_V):
    ctrl = SimulatedController(problem, max_table_points=100, realtime=False)
    with DeviceServer(ctrl) as srv, connect(srv) as dev:
        assert dev.qWMS(1)[1] == 100
        with pytest.raises(GCSError) as exc:
            pitools.writewavepoints(dev, 1, table_V[:101], 64)
        assert exc.value.val == 67
        dev.WSL(1, 1)
        dev.WGC(1, 1)
        dev.WGO(1, 1)
        wait_idle(dev)
        assert dev.qDRL(1)[1] == 64  # the first bunch only
        assert dev.qERR() == 0
        with pytest.raises(GCSError) as exc:
            dev.qVOL(2)  # a failing query: an empty answer, the error at its ERR?
        assert exc.value.val == 17
        assert dev.qSAI() == ["A"]


def test_wav_while_running_is_73_and_stp_stops(problem, table_V):
    ctrl = SimulatedController(problem, realtime=True)
    upload(ctrl, table_V)
    configure(ctrl, cycles=8)
    n = 8 * len(table_V)
    with DeviceServer(ctrl) as srv, connect(srv) as dev:
        dev.WGO(1, 1)
        assert dev.qWGO(1)[1] == 1
        with pytest.raises(GCSError) as exc:
            pitools.writewavepoints(dev, 1, table_V[:10], 64)
        assert exc.value.val == 73
        with pytest.raises(GCSError) as exc:
            dev.STP()
        assert exc.value.val == 10
        assert dev.qWGO(1)[1] == 0
        k = dev.qDRL(1)[1]
        assert 0 < k < n
        time.sleep(0.05)
        assert dev.qDRL(1)[1] == k  # stopped: nothing more is recorded
        assert ctrl.wait(60.0)  # the stopped run's simulation (DRR? would wait for it too)
        pos_um, u_V = read_record(dev, [1, 2], 1, k)
        assert len(u_V) == k
        with pytest.raises(GCSError) as exc:
            dev.qDRR([1], 1, k + 1)
        assert exc.value.val == 77
        assert dev.qVOL(1)[1] == u_V[-1]
        dev.StopAll(noraise=True)
        assert dev.qERR() == 0


def test_drr_beyond_the_record_or_before_a_run_is_77(problem):
    ctrl = SimulatedController(problem, realtime=False)
    assert error(ctrl, "DRR? 1 1 1") == 77
    assert error(ctrl, "DRR? 1 0 1") == 17
    assert error(ctrl, "DRR? 0 5 1") == 17
    assert error(ctrl, "DRR? 1 5 9") == 57


def test_set_commands_with_an_error_have_no_effect(problem):
    ctrl = SimulatedController(problem, realtime=False)
    spec = problem.device_spec()
    assert error(ctrl, "WGO 1 1") == 75  # no table connected
    assert error(ctrl, "WSL 1 1") == 0
    assert error(ctrl, "WGO 1 1") == 401  # the table is empty
    assert error(ctrl, "WAV 1 X PNT 1 3 1.0 2.0") == 24
    assert error(ctrl, "WAV 1 & PNT 2 1 1.0") == 17
    assert error(ctrl, "WAV 1 X SIN_P 1 3 1.0 2.0 3.0") == 402
    assert error(ctrl, "WAV 1 X PNT 1 2 1.0 2.0") == 0
    assert error(ctrl, "WGO 1 1") == 17  # WGC 0: endless, refused
    assert error(ctrl, "WGC 1 2") == 0
    assert error(ctrl, "WTR 1 2 0") == 0
    assert error(ctrl, "WGO 1 1") == 17  # 2 servo cycles are not the control period
    assert error(ctrl, "WTR 1 1 1") == 17
    assert ctrl.handle("WTR? 1") == "1=2 0\n"
    assert error(ctrl, "WTR 1 1 0") == 0
    assert error(ctrl, "WGO 2 1") == 400
    assert error(ctrl, "WGO 1 3") == 406
    assert error(ctrl, "SVO A 1") == 34
    assert error(ctrl, "SVO B 0") == 15
    assert error(ctrl, "POS? B") == 15
    assert error(ctrl, f"SVA A {spec.u_max_V + 1}") == 302
    assert ctrl.handle("SVA? A") == "A=0.0\n"
    assert error(ctrl, "SVA A 12.5") == 0
    assert ctrl.handle("VOL? 1") == "1=12.5\n"
    assert error(ctrl, "DRC 1 A 5") == 58
    assert error(ctrl, "DRC 1 2 2") == 59
    assert error(ctrl, "DRC 2 A 7") == 59
    assert error(ctrl, "DRC 9 A 2") == 57
    assert ctrl.handle("DRC? 1 2") == "1=A 2 \n2=1 7\n"
    assert error(ctrl, "WOS 1 abc") == 1
    assert ctrl.handle("WOS? 1") == "1=0.0\n"


def test_a_failed_simulation_is_error_555_not_a_crash(problem, monkeypatch):
    from studio.device import simulator
    from studio.errors import StudioError

    def fail(*args):
        raise StudioError("the loop diverged")

    monkeypatch.setattr(simulator, "_trial_run", fail)
    ctrl = SimulatedController(problem, realtime=False)
    upload(ctrl, [0.0, 1.0, 2.0])
    configure(ctrl)
    assert start(ctrl) == 555
    assert "diverged" in ctrl.last_failure
    assert ctrl.handle("WGO? 1") == "1=0\n" and ctrl.handle("DRL? 1") == "1=0\n"


# -- limits -------------------------------------------------------------------------------------

def test_device_section_limits_and_the_simulator_s_override(problem, tmp_path):
    text = SCAN.read_text() + "\n[device]\nmax_table_points = 2000\nmax_record_points = 600\n"
    path = tmp_path / "small.toml"
    path.write_text(text)
    small = load_problem(path)
    assert SimulatedController(small).handle("WMS? 1") == "1=2000\n"
    ctrl = SimulatedController(small, max_table_points=1000, max_record_points=500,
                               realtime=False)
    assert ctrl.handle("WMS? 1") == "1=1000\n"
    assert small.device_spec().max_table_points == 2000
    upload(ctrl, [0.0] * 1000)
    assert error(ctrl, "WAV 1 & PNT 1001 1 0.0") == 67
    configure(ctrl)
    assert start(ctrl) == 0
    assert ctrl.handle("DRL? 1") == "1=500\n"  # the recorder stops when full
    assert error(ctrl, "DRR? 1 501 1") == 77
    assert SimulatedController(problem).max_record_points == 262144


def test_scenario_out_of_range_is_refused(problem):
    with pytest.raises(ValueError):
        SimulatedController(problem, scenario=len(problem.scenarios()))


# -- the command --------------------------------------------------------------------------------

def test_device_sim_command_serves_until_stopped():
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    proc = subprocess.Popen([sys.executable, "-m", "studio.cli", "device-sim", "--problem",
                             str(SCAN), "--port", "0", "--scenario", "2"],
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        line = proc.stderr.readline()
        assert line.startswith("serving scan (scenario 2) on 127.0.0.1:")
        port = int(line.rsplit(":", 1)[1])
        c = RawClient(("127.0.0.1", port))
        assert "scan scenario 2" in c.ask("*IDN?\n")
        c.close()
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    assert proc.returncode == 143  # SIGTERM: the command line's stop, 128 + 15


# -- what a run plays, and its clock (an instant stand-in for the studio's simulation) ----------

@pytest.fixture
def instant(monkeypatch):
    """Replace the simulation by an instant one that records its arguments: ``y = 0``,
    ``u = played``."""
    from studio.device import simulator

    calls = []

    def fake(problem, host, overrides, played_V, seed):
        calls.append({"overrides": overrides, "played_V": played_V.copy(), "seed": seed})
        return np.zeros(len(played_V)), played_V.copy()

    monkeypatch.setattr(simulator, "_trial_run", fake)
    return calls


def test_a_run_plays_table_plus_offset_cycles_times_with_run_seeds(problem, instant):
    from studio.learning.ilc import trial_seed

    ctrl = SimulatedController(problem, scenario=4, seed=9, realtime=False)
    upload(ctrl, [1.0, 2.0, 3.0])
    configure(ctrl, cycles=3)
    assert error(ctrl, "WOS 1 0.5") == 0 and ctrl.handle("WOS? 1") == "1=0.5\n"
    assert start(ctrl) == 0 and start(ctrl) == 0
    assert [c["seed"] for c in instant] == [trial_seed(9, 0), trial_seed(9, 1)]
    assert instant[0]["overrides"] == problem.scenarios()[4]
    assert instant[0]["played_V"].tolist() == [1.5, 2.5, 3.5] * 3
    assert ctrl.handle("VOL? 1") == "1=3.5\n" and ctrl.handle("POS? A") == "A=0.0\n"


def test_realtime_runs_last_their_duration(problem, instant):
    ctrl = SimulatedController(problem, realtime=True)
    upload(ctrl, [0.0] * 1000)
    configure(ctrl, cycles=5)  # 5000 periods of 40 us: 0.2 s
    t0 = time.monotonic()
    assert error(ctrl, "WGO 1 1") == 0
    seen = []
    while ctrl.handle("WGO? 1") == "1=1\n":
        seen.append(int(ctrl.handle("DRL? 1").split("=")[1]))
        time.sleep(0.01)
    wall_s = time.monotonic() - t0
    assert wall_s >= 5000 * problem.Ts_s
    assert ctrl.handle("DRL? 1") == "1=5000\n"
    assert seen and seen[0] < 5000 and seen == sorted(seen) and len(set(seen)) > 3
    assert error(ctrl, f"DRR? 1 {5000 + 1} 1") == 77
