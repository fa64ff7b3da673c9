"""The ILC trial update exported to C (studio/codegen/table_learning.py, ``studio codegen table
--learning DIR``): built with gcc, its ``learn`` checked against the update formula computed in
numpy from studio/learning/ilc.py's functions, and its learning loop, closed over the studio's
simulated plant, against ``run_ilc``'s tables."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from studio.cli import main
from studio.codegen.build import build_shared_library
from studio.codegen.errors import CodegenError
from studio.codegen.flow import codegen
from studio.codegen.table_learning import (DSK6713_SDRAM_BYTES, TableLearnerC, TableLearning,
                                           check_learning_size)
from studio.controllers.registry import with_table_feedforward
from studio.learning.ilc import (MAX_ILC_SAMPLES, ILCDesign, design_jacobian, learning_filter,
                                 q_filter_matrix, run_ilc, trial_seed)
from studio.learning.trial_files import write_trials

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not on PATH")

#: a fixed law with a Q filter, so that both matrices are exported
DESIGN = ILCDesign(gain=0.8, q_cutoff=0.4, q_cutoff_Hz=None, rho_rel=1e-4, shift=2)
TRIALS = 4


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """problems/scan.toml shortened to 4 ms (101 samples), as a file."""
    from studio.problem import load_problem

    text = (ROOT / "problems" / "scan.toml").read_text(encoding="utf-8")
    text = text.replace("duration_s = 0.05\n", "duration_s = 0.004\n").replace(
        'parameters = ["gain_N_per_V", "stiffness_N_per_m", "b1_N_per_m"]',
        'parameters = ["gain_N_per_V"]')
    path = tmp_path_factory.mktemp("learn") / "short.toml"
    path.write_text(text, encoding="utf-8")
    return path, load_problem(path)


@pytest.fixture(scope="module")
def trials(short):
    """``run_ilc`` on the nominal plant over TRIALS trials, every table it played recorded (the
    runner is the simulation ``run_ilc`` runs itself: the trials of one scenario), and the run of
    its first update written as a ``studio tune ilc --out`` directory."""
    from studio.simulate import control_context, simulate

    path, problem = short
    host = with_table_feedforward("ff", control_context(problem))
    played, results = [], []

    def runner(tables, seed):
        played.append(np.array(tables[0]))
        res = simulate(problem, host, scenarios=[{}], table_V=tables, seed=seed)
        results.append(res)
        return res

    res = run_ilc(problem, "ff", trials=TRIALS, design=DESIGN, trial_runner=runner)
    first = run_ilc(problem, "ff", trials=1, design=DESIGN, scenarios=[{}])
    out = path.parent / "ilc1"
    write_trials(out, first, problem)
    return {"played": played, "results": results, "final": res.tables_V[0], "dir": out,
            "res": res, "first": first, "host": host}


def _export(problem, directory, tmp, precision):
    res = codegen(problem, "table", learning=directory, precision=precision, out_dir=tmp / "c",
                  prefix="lt")
    lrn = res.learning
    lib = build_shared_library(res.export, tmp / "build", "gcc")
    return res, TableLearnerC(lib, "lt", precision, lrn["n_learn"] + lrn["shift"],
                              lrn["n_learn"])


def _law(problem, trials):
    """``L`` and ``Q`` from ilc.py's functions, as run_ilc builds them (independently of the
    export): the design model linearised along the first table with trial 0's seed."""
    v0 = trials["played"][0]
    Jd = design_jacobian(problem, trials["host"], v0, trial_seed(problem.seed, 0))
    n, m = v0.size, DESIGN.shift
    return (learning_filter(Jd[m:, :n - m], DESIGN.rho_rel),
            q_filter_matrix(n - m, DESIGN.q_cutoff), v0)


def _sequential(M, x, dtype):
    """``M @ x`` summed in index order from zero (the C's order), in ``dtype``."""
    M, x = M.astype(dtype), x.astype(dtype)
    acc = np.zeros(M.shape[0], dtype)
    for k in range(M.shape[1]):
        acc = acc + M[:, k] * x[k]
    return acc


@pytest.mark.parametrize("prec", ["double", "float"])
def test_learn_is_the_update_formula_bit_for_bit(short, trials, tmp_path, prec):
    _, problem = short
    res, c = _export(problem, trials["dir"], tmp_path, prec)
    L, Q, v0 = _law(problem, trials)
    n, m, g = v0.size, DESIGN.shift, DESIGN.gain
    src = res.export.source.read_text()
    assert f"static {prec} lt_table_V[{n}]" in src and f"static const {prec} lt_table_V" not in src
    assert f"static const {prec} lt_Q[{(n - m) ** 2}]" in src and "int lt_learn(" in src
    header = res.export.header.read_text()
    assert f"#define LT_LEARN_MACS {2 * (n - m) ** 2}UL" in header and "256 KB" in header
    # the module starts from the file: the table after run_ilc's first update, and its dv
    doc = json.loads((trials["dir"] / "table.json").read_text())
    dt = np.float32 if prec == "float" else np.float64
    assert np.array_equal(c.table_V, np.asarray(doc["table_V"]).astype(dt))
    assert np.array_equal(c.dv_V, np.asarray(doc["dv_V"]).astype(dt))
    rng = np.random.default_rng(11)
    dv = np.asarray(doc["dv_V"])
    dv_t = dv.astype(dt)
    for j in range(3):
        e = rng.standard_normal(n) * 20e-9 * 2.0 ** -j      # errors of nanometres, m
        assert c.learn(e) == 0
        # the formula in double through numpy (BLAS): dv_next = Q (dv + gain L e[m:])
        dv = Q @ (dv + g * L @ e[m:])
        table = np.concatenate([v0[:n - m] + dv, np.full(m, v0[n - m - 1] + dv[-1])])
        # the same formula with the C's summation order, in the module's precision
        dv_t = _sequential(Q, dv_t + dt(g) * _sequential(L, e[m:], dt), dt)
        table_t = np.empty(n, dt)
        table_t[:n - m] = v0[:n - m].astype(dt) + dv_t
        table_t[n - m:] = table_t[n - m - 1]
        assert np.array_equal(c.dv_V, dv_t) and np.array_equal(c.table_V, table_t)   # bitwise
        # against the BLAS-order double formula: within the rounding of the dot products,
        # |error| <= gamma_(n+3) sum |terms| with gamma_k = k u / (1 - k u), u the unit roundoff
        # (a float module also rounds L, Q, e and v_start to single precision: 4 more u)
        u = np.finfo(dt).eps / 2
        k = n + 3 + (4 if prec == "float" else 0)
        terms = np.abs(Q) @ (np.abs(dv) + g * np.abs(L) @ np.abs(e[m:]))
        bound = (k * u / (1 - k * u)) * (terms * (j + 1) + np.abs(v0[:n - m])) + 4 * u * abs(
            table[:n - m])
        assert np.all(np.abs(c.table_V[:n - m] - table[:n - m]) <= bound)
    # a non-finite error is refused and changes nothing
    before_t, before_dv = c.table_V, c.dv_V
    for bad in (np.nan, np.inf, -np.inf):
        e = np.zeros(n)
        e[n // 3] = bad
        assert c.learn(e) == 1
        assert np.array_equal(c.table_V, before_t) and np.array_equal(c.dv_V, before_dv)
    e = np.zeros(n)
    e[0] = np.nan      # before the shift: not learned from, still refused
    assert c.learn(e) == 1


@pytest.mark.parametrize("prec", ["double", "float"])
def test_c_learning_loop_on_the_simulated_plant_reproduces_run_ilc(short, trials, tmp_path,
                                                                   prec):
    """Trials 1 to TRIALS - 1 played by the C module (its steps are the applied table),
    simulated by the studio on the nominal plant with run_ilc's noise seeds, learned by the C
    from ``r - y``: the tables of trials 2 to TRIALS, as run_ilc played them."""
    from studio.simulate import simulate

    _, problem = short
    _, c = _export(problem, trials["dir"], tmp_path, prec)
    played = trials["played"]
    n = played[0].size
    # trial 1's table (after run_ilc's first update) is the file's
    tol = 0.0 if prec == "double" else 1.0 * np.spacing(np.float32(np.max(np.abs(played[1]))))
    assert np.max(np.abs(c.table_V - played[1])) <= tol
    rows = []
    assert np.array_equal(played[TRIALS], trials["final"])   # the last table played is the last
    for j in range(1, TRIALS):
        c.reset()
        v = c.run(np.zeros(n), np.zeros(n))          # what the DSP applies in trial j
        assert c.index == n
        res = simulate(problem, trials["host"], scenarios=[{}], table_V=v[None, :],
                       seed=trial_seed(problem.seed, j))
        e = res.r_m - res.y_m[0]
        assert c.learn(e) == 0
        d = float(np.max(np.abs(c.table_V - played[j + 1])))
        rms = float(np.sqrt(np.mean((res.x_m[0] - res.r_m) ** 2)))
        rows.append((j, d, rms, float(trials["res"].rms_m[j, 0])))
    for j, d, rms, rms_ilc in rows:
        if prec == "double":
            # only the summation order differs (sequential in C, BLAS in numpy): measured
            # 7e-15 V, one ulp of the ~60 V table
            assert d < 1e-12, rows
            assert rms == pytest.approx(rms_ilc, rel=1e-9)
        else:
            # float: the played table and the update are single precision; the learning
            # contracts, so the difference stays a few float ulps of the table (measured 3.5e-6 V,
            # half an ulp at 64 V)
            assert d <= 4 * np.spacing(np.float32(np.max(np.abs(played[j + 1])))), rows
            assert rms == pytest.approx(rms_ilc, rel=1e-4)
    print(prec, "trial, max |table C - run_ilc| V, RMS C loop m, RMS run_ilc m:", rows)
    assert rows[-1][2] < 0.75 * rows[0][2]     # and it does learn


def test_learning_refusals_and_old_files(short, trials, tmp_path):
    from studio.controllers.table_file import load_table_file
    from studio.errors import StudioError

    path, problem = short
    src = trials["dir"]
    # sizes: one line each, with the reason
    with pytest.raises(CodegenError, match="MAX_ILC_SAMPLES"):
        check_learning_size(MAX_ILC_SAMPLES + 1, MAX_ILC_SAMPLES - 1, False, "float")
    with pytest.raises(CodegenError, match="SDRAM"):
        check_learning_size(1500, 1498, True, "double")
    assert 1398 ** 2 * 2 * 4 < DSK6713_SDRAM_BYTES
    with pytest.raises(CodegenError, match="bytes of C source"):
        check_learning_size(1400, 1398, True, "float")
    check_learning_size(250, 248, True, "double")
    # the header states where the law fits: 300 samples with Q in float take 0.7 MB, SDRAM
    rng = np.random.default_rng(2)
    n, m = 300, 2
    big = TableLearning(gain=0.5, shift=m, q_cutoff=0.3, rho_rel=1e-4,
                        L=rng.standard_normal((n - m, n - m)), Q=np.eye(n - m),
                        start_V=np.zeros(n), dv_V=np.zeros(n - m))
    text = " ".join(big.substitutions("big", "float")["learning_doc"].replace("\n *", " ").split())
    assert big.memory_bytes("float")["total"] == (2 * (n - m) ** 2 + 3 * (n - m)) * 4
    assert "above the C6713's 256 KB internal RAM" in text and "SDRAM" in text
    assert big.to_dict("float")["fits_internal_ram"] is False
    # a run under feedback is no law of the table alone
    fb = tmp_path / "fb"
    shutil.copytree(src, fb)
    doc = json.loads((fb / "scenarios.json").read_text())
    (fb / "scenarios.json").write_text(json.dumps({**doc, "base": "ff-pid"}))
    with pytest.raises(StudioError, match="base 'ff-pid'"):
        codegen(problem, "table", learning=fb, out_dir=tmp_path / "c1")
    with pytest.raises(StudioError, match="scenarios.json"):
        codegen(problem, "table", learning=tmp_path, table=src / "table.json",
                out_dir=tmp_path / "c2")
    # an edited table is not the first table plus the correction
    ed = tmp_path / "edited"
    shutil.copytree(src, ed)
    t = json.loads((ed / "table.json").read_text())
    t["table_V"][5] += 1e-3
    (ed / "table.json").write_text(json.dumps(t))
    with pytest.raises(StudioError, match="start_V \\+ dv_V"):
        codegen(problem, "table", learning=ed, out_dir=tmp_path / "c3")
    # start_V without dv_V, or of the wrong length, is no valid file
    for change, what in (({"dv_V": None}, "go together"), ({"start_V": [1.0]}, "start_V")):
        bad = {k: v for k, v in {**t, **change}.items() if v is not None}
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(StudioError, match=what):
            load_table_file(tmp_path / "bad.json", problem)
    # a table file of before start_V/dv_V: still valid, and its learning continued from the
    # re-derived first table (start 'inverse'), dv to the rounding of one subtraction
    old = tmp_path / "old"
    shutil.copytree(src, old)
    t = json.loads((old / "table.json").read_text())
    dv = np.asarray(t.pop("dv_V"))
    t.pop("start_V")
    (old / "table.json").write_text(json.dumps(t))
    assert "start_V" not in load_table_file(old / "table.json", problem)
    res = codegen(problem, "table", learning=old, precision="double", out_dir=tmp_path / "c4",
                  prefix="lt")
    assert res.learning["dv_derived"]
    c = TableLearnerC(build_shared_library(res.export, tmp_path / "b4", "gcc"), "lt", "double",
                      dv.size + DESIGN.shift, dv.size)
    assert np.max(np.abs(c.dv_V - dv)) <= 2 * np.spacing(np.max(np.abs(t["table_V"])))


def test_without_learning_the_export_is_unchanged(short, trials, tmp_path):
    """No --learning: the constant table of before, no learning symbol."""
    _, problem = short
    res = codegen(problem, "table", table=trials["dir"] / "table.json", out_dir=tmp_path / "c")
    src, header = res.export.source.read_text(), res.export.header.read_text()
    assert "static const float table_table_V[" in src and "_learn" not in src + header
    assert "keeps no global mutable data" in header and res.learning is None
    assert "learning" not in json.loads((tmp_path / "c" / "codegen.json").read_text())


def test_cli_codegen_table_learning_verify(short, trials, tmp_path, capsys):
    path, _ = short
    code = main(["codegen", "table", "--problem", str(path), "--learning", str(trials["dir"]),
                 "--verify", "--sil-horizon-s", "0.002", "--out", str(tmp_path / "c")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "learning: gain 0.8, shift 2, Q 0.4" in out and "C update vs law 0 V" in out
    d = json.loads((tmp_path / "c" / "codegen.json").read_text())
    assert d["ok"] and d["learning"]["max_abs_dtable_V"] == 0 and d["learning"]["q_stored"]
    assert d["options"]["learning"] == str(trials["dir"])
    fb = tmp_path / "fb"
    shutil.copytree(trials["dir"], fb)
    doc = json.loads((fb / "scenarios.json").read_text())
    (fb / "scenarios.json").write_text(json.dumps({**doc, "base": "pid"}))
    code = main(["codegen", "table", "--problem", str(path), "--learning", str(fb), "--out",
                 str(tmp_path / "c2")])
    _, err = capsys.readouterr()
    assert code == 2 and len(err.strip().splitlines()) == 1 and "base 'pid'" in err
    code = main(["codegen", "ff", "--problem", str(path), "--learning", str(fb)])
    _, err = capsys.readouterr()
    assert code == 2 and "--learning" in err
