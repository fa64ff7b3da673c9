"""Tests of studio.identify.boucwen_benchmark: the Bouc-Wen hysteretic benchmark.

The fast tests use short synthetic records of the same model (a 1024-sample periodic multisine,
four fine points per sample, CasADi's virtual machine instead of compiled C).  The benchmark file
itself is looked up at ``$STUDIO_BOUCWEN_MAT`` or ``../shared/data/boucwen_benchmark/bouc-wen.mat``
relative to the repository root; the tests that need it skip when it is absent.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.io

from studio.errors import DataError, StudioError
from studio.identify import boucwen_benchmark as bw

# The benchmark's documented values (Noel and Schoukens 2016), with beta = 1 so that gamma and
# delta are the identifiable products beta*gamma and beta*delta.  Used only to generate synthetic
# records and to check estimates, never as a start.
TRUE = {"m": 2.0, "c": 10.0, "k": 5e4, "alpha": 5e4, "beta": 1.0, "gamma": 800.0,
        "delta": -1100.0, "nu": 1.0}
# A second, unrelated parameter set: softening-free loop, nu > 1, more hysteretic stiffness.
OTHER = {"m": 1.5, "c": 20.0, "k": 3e4, "alpha": 6e4, "beta": 1.0, "gamma": 500.0,
         "delta": -300.0, "nu": 1.2}

P_SHORT = 1024
L_SHORT = 4

DATA_PATH = bw.default_data_path()
needs_data = pytest.mark.skipif(
    not DATA_PATH.is_file(),
    reason=f"benchmark file {DATA_PATH} not present (set {bw.DATA_ENV_VAR} to its location)")


def _multisine(P=P_SHORT, seed=1, rms_N=50.0, band=(5.0, 150.0)):
    rng = np.random.default_rng(seed)
    f = np.fft.rfftfreq(P, 1 / bw.FS_HZ)
    spec = np.zeros(f.size, complex)
    sel = (f >= band[0]) & (f <= band[1])
    spec[sel] = np.exp(2j * np.pi * rng.random(sel.sum()))
    u = np.fft.irfft(spec, P)
    return u * rms_N / np.std(u)


@pytest.fixture(scope="module")
def vm_sim():
    return bw.BoucWenSimulator(L_SHORT, 1, free=(), jit=False)


def _record(params, sim, n_periods=3, noise_m=0.0, seed=5):
    u = _multisine()
    y = sim.simulate(bw.input_columns(u, L_SHORT, "fft", count=n_periods * P_SHORT), params)
    if noise_m:
        y = y + noise_m * np.random.default_rng(seed).standard_normal(y.size)
    return np.tile(u, n_periods), y


# -- input reconstruction --------------------------------------------------------------------

def test_fft_interpolation_is_exact_for_a_periodic_multisine():
    P, L = 256, 8
    t = np.arange(P * L) / (L * bw.FS_HZ)
    freqs = np.array([3, 17, 40, 101]) * bw.FS_HZ / P  # on the period's frequency grid
    phases = np.array([0.3, 1.1, -2.0, 0.7])
    u_fine = sum(np.sin(2 * np.pi * f * t + p) for f, p in zip(freqs, phases))
    got = bw.fft_interpolate_periodic(u_fine[::L], L)
    assert np.max(np.abs(got - u_fine)) < 1e-12
    assert np.array_equal(bw.fft_interpolate_periodic(u_fine[::L], 1), u_fine[::L])


def test_fine_input_methods_agree_at_the_samples():
    u = _multisine(P=128)
    for method in ("fft", "linear", "cubic"):
        fine = bw.fine_input(u, 5, method, periodic=True)
        assert fine.shape == (128 * 5 + 1,)
        assert np.allclose(fine[:-1:5], u, atol=1e-9), method
        assert fine[-1] == pytest.approx(fine[0])
        cols = bw.input_columns(u, 5, method, start=100, count=60)  # wraps around the period
        assert cols.shape == (6, 60)
        assert np.allclose(cols[0], np.roll(u, -100)[:60], atol=1e-9)
        assert np.allclose(cols[-1], np.roll(u, -101)[:60], atol=1e-9)
    zoh = bw.input_columns(u, 5, "zoh")
    assert np.array_equal(zoh, np.tile(u, (6, 1)))  # held over each whole sample
    with pytest.raises(StudioError, match="no fine grid"):
        bw.fine_input(u, 5, "zoh")
    with pytest.raises(StudioError, match="unknown interpolation"):
        bw.fine_input(u, 5, "sinc")


def test_sweep_reconstruction_fft_padding_and_chirp_fit():
    # A linear sweep like the benchmark's test signal (not periodic, ends mid-cycle).
    n, L = 6000, 10
    a, f0, r = 40.0, 18.0, 1.0
    sweep = lambda t: a * np.sin(2 * np.pi * (f0 * t + 0.5 * r * t ** 2))  # noqa: E731
    u = sweep(np.arange(n) / bw.FS_HZ)
    exact = sweep(np.arange(n * L + 1) / (L * bw.FS_HZ))
    fft = bw.fine_input(u, L, "fft", periodic=False)
    assert fft.shape == exact.shape
    assert np.max(np.abs(fft - exact)) < 1e-8  # N, of 40 N; linear is ~1 N off
    assert np.max(np.abs(bw.fine_input(u, L, "linear", periodic=False) - exact)[:-L]) > 0.1
    fitted, err = bw.fit_chirp(u)
    assert err < 1e-8
    assert np.max(np.abs(bw.fine_input(u, L, "chirp", periodic=False) - exact)) < 1e-7
    with pytest.raises(StudioError, match="not a linear sine sweep"):
        bw.fine_input(_multisine(P=512), 4, "chirp", periodic=False)


# -- model and simulation --------------------------------------------------------------------

def test_only_the_products_beta_gamma_and_beta_delta_matter(vm_sim):
    u = _multisine(P=256)
    cols = bw.input_columns(u, L_SHORT, count=512)
    documented = dict(TRUE, beta=1e3, gamma=0.8, delta=-1.1)
    y1 = vm_sim.simulate(cols, TRUE)
    y2 = vm_sim.simulate(cols, documented)
    assert np.max(np.abs(y1 - y2)) < 1e-12 * np.max(np.abs(y1))
    assert np.max(np.abs(y1)) > 1e-4  # a real excitation, m


def test_simulation_is_the_plant_of_the_studio():
    # The simulator integrates studio.models.plant.Plant: compare with its step function.
    from studio.models.hysteresis import BoucWenDisplacement
    from studio.models.plant import LinearParams, Plant

    hyst = BoucWenDisplacement({"alpha_N_per_m": 5e4, "beta": 1.0, "gamma": 800.0,
                                "delta": -1100.0, "nu": 1.0})
    plant = Plant(LinearParams(2.0, 10.0, 5e4, 1.0), hyst)
    step = plant.functions(1 / (bw.FS_HZ * 2), 1)["step"]
    u = _multisine(P=64)
    fine = bw.fine_input(u, 2, "linear")
    z = np.array([0.0, 0.0, 1e-12])
    ref = [z[0]]
    for j in range(2 * 64):
        z = np.asarray(step(z, fine[j], fine[j + 1], plant.param_vector())).ravel()
        if j % 2 == 1:
            ref.append(z[0])
    sim = bw.BoucWenSimulator(2, 1, free=(), jit=False, chunk=16)
    got = sim.simulate(bw.sample_columns(fine, 2), TRUE)
    assert np.max(np.abs(got - np.array(ref[:-1]))) < 1e-15


def test_sensitivities_match_finite_differences():
    u = _multisine(P=256)
    cols = bw.input_columns(u, L_SHORT, count=384)
    sim = bw.BoucWenSimulator(L_SHORT, 1, jit=False, chunk=128)
    p = dict(OTHER)
    y, J = sim.sensitivities(cols, p)
    assert J.shape == (384, len(sim.free))
    assert np.array_equal(y, sim.simulate(cols, p))
    for j, name in enumerate(sim.free):
        h = 1e-6 * abs(p[name])
        yp = sim.simulate(cols, dict(p, **{name: p[name] + h}))
        ym = sim.simulate(cols, dict(p, **{name: p[name] - h}))
        fd = (yp - ym) / (2 * h)
        assert np.max(np.abs(fd - J[:, j])) < 1e-4 * np.max(np.abs(fd)), name


# -- fitting ---------------------------------------------------------------------------------

@pytest.mark.parametrize("true", [TRUE, OTHER], ids=["benchmark-values", "other-values"])
def test_fit_recovers_known_parameters_from_a_generic_start(vm_sim, true):
    u, y = _record(true, vm_sim)
    fit = bw.fit_boucwen(u, y, P_SHORT, 1, factor=L_SHORT, transient=P_SHORT, jit=False)
    # The start is data-driven: a linear fit, split half-and-half, generic loop shape.
    assert fit.start["gamma"] > 0 and fit.start["delta"] == 0 and fit.start["nu"] == 1.0
    assert fit.start["k"] == pytest.approx(fit.start["alpha"])
    for name in bw.PARAM_NAMES:
        assert fit.params[name] == pytest.approx(true[name], rel=1e-6), name
    assert fit.stderr["beta"] is None
    assert fit.rms_m < 1e-10


def test_fit_with_noise_is_within_its_standard_errors(vm_sim):
    u, y = _record(TRUE, vm_sim, n_periods=5, noise_m=7e-6)
    fit = bw.fit_boucwen(u, y, P_SHORT, 1, factor=L_SHORT, transient=P_SHORT, jit=False)
    assert fit.noise_std_m == pytest.approx(7e-6, rel=0.05)
    assert fit.rms_m == pytest.approx(7e-6 / 2, rel=0.1)  # mean of four periods
    for name in bw._FREE_DEFAULT:
        assert abs(fit.params[name] - TRUE[name]) < 4 * fit.stderr[name], name
        # white synthetic noise: the coloured-noise errors agree with the white-noise ones
        assert fit.stderr[name] == pytest.approx(fit.stderr_white[name], rel=0.15), name
    assert abs(fit.residual_acf[0]) < 0.05


def test_fit_rejects_records_that_are_not_whole_periods():
    with pytest.raises(StudioError, match="whole periods"):
        bw.fit_boucwen(np.zeros(1000), np.zeros(1000), 300, 1, jit=False)


def test_linear_start_recovers_a_linear_system():
    P = 2048
    u = _multisine(P=P)
    m, c, k = 1.3, 7.0, 4e4
    w = 2 * np.pi * np.fft.rfftfreq(P, 1 / bw.FS_HZ)
    y = np.fft.irfft(np.fft.rfft(u) / (k - m * w ** 2 + 1j * c * w), P)
    est = bw.linear_start(u, y)
    assert est["m"] == pytest.approx(m, rel=1e-9)
    assert est["c"] == pytest.approx(c, rel=1e-9)
    assert est["k"] == pytest.approx(k, rel=1e-9)


# -- data file and problem file ------------------------------------------------------------

def test_data_path_env_override_and_missing_file(tmp_path, monkeypatch):
    missing = tmp_path / "nope.mat"
    monkeypatch.setenv(bw.DATA_ENV_VAR, str(missing))
    assert bw.default_data_path() == missing
    with pytest.raises(DataError, match=bw.DATA_ENV_VAR):
        bw.load_benchmark()
    monkeypatch.delenv(bw.DATA_ENV_VAR)
    assert bw.default_data_path().parts[-4:] == ("shared", "data", "boucwen_benchmark",
                                                 "bouc-wen.mat")


def test_loader_rejects_wrong_shapes(tmp_path):
    p = tmp_path / "bad.mat"
    scipy.io.savemat(p, {"u": np.zeros((100, 1)), "y": np.zeros((1, 100))})
    with pytest.raises(DataError, match="shape"):
        bw.load_benchmark(p)
    scipy.io.savemat(p, {"u": np.zeros((40960, 1))})
    with pytest.raises(DataError, match="'y' missing"):
        bw.load_benchmark(p)


@needs_data
def test_benchmark_file_loads_with_the_documented_shapes_and_units():
    d = bw.load_benchmark()
    assert d.fs_Hz == 750.0 and d.Ts_s == pytest.approx(1 / 750)
    assert d.u_train_N.shape == d.y_train_m.shape == (40960,)
    assert d.u_multisine_N.shape == d.y_multisine_m.shape == (8192,)
    assert d.u_sinesweep_N.shape == d.y_sinesweep_m.shape == (153000,)
    assert np.std(d.u_train_N) == pytest.approx(50.0, rel=1e-3)  # N RMS
    assert 1e-4 < np.std(d.y_train_m) < 1e-2  # m: a displacement of about 0.7 mm RMS
    u = d.u_train_N.reshape(5, 8192)
    assert np.array_equal(u, np.tile(u[0], (5, 1)))
    spec = np.abs(np.fft.rfft(u[0]))
    f = np.fft.rfftfreq(8192, d.Ts_s)
    assert f[spec > 1e-6 * spec.max()].max() < 151.0  # band-limited: FFT interpolation exact
    rec = d.train_record()
    assert rec.input_unit == "N" and rec.Ts_s == pytest.approx(1 / 750)


def test_problem_file_loads_and_configures_the_fit():
    from studio.problem import load_problem

    prob = load_problem(bw.default_problem_path())
    assert prob.Ts_s == pytest.approx(1 / 750)
    assert prob.hysteresis_model == "bouc-wen-x" and prob.linear.T_N_per_V == 1.0
    s = bw._settings_from_problem(prob)
    assert s["free"] == bw._FREE_DEFAULT
    assert s["interpolation"] == "fft" and s["factor"] >= 5


def test_bench_command_refuses_to_overwrite(tmp_path):
    from studio.commands.bench_boucwen import run_bench_boucwen

    out = tmp_path / "bench.json"
    out.write_text("{}")
    with pytest.raises(StudioError, match="exists"):
        run_bench_boucwen(out)
    assert json.loads(out.read_text()) == {}
    with pytest.raises(StudioError, match="does not exist"):
        run_bench_boucwen(tmp_path / "missing" / "bench.json")


@needs_data
@pytest.mark.slow
def test_benchmark_fit_meets_the_targets(tmp_path):
    from studio.commands.bench_boucwen import run_bench_boucwen

    out = tmp_path / "bench.json"
    r = run_bench_boucwen(out, study=False)
    assert json.loads(out.read_text())["params"] == r["params"]
    assert r["test_rms_m"]["multisine"] < 1e-6
    assert r["test_rms_m"]["sinesweep"] < 3e-6
    assert r["fit"]["transient_check_max_m"] < 1e-9
    assert set(r["published"]) == {"pnlss_34", "pnlss_217", "ss_nn_best", "polynomial_nlss",
                                   "best_reported"}
    for name in bw._FREE_DEFAULT:  # the documented values lie within the standard errors
        assert abs(r["params"][name] - TRUE[name]) < 4 * r["stderr"][name], name
