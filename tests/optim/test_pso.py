"""Tests of studio.optim.pso against analytical optima and the thesis' settings."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from studio.errors import StudioError
from studio.optim.pso import ParticleSwarm, constriction_factor, inertia_schedule
from studio.optim.base import (
    STATUS_CONVERGED,
    STATUS_FAILED,
    STATUS_MAX_ITER,
    STATUS_STALLED,
    OptimResult,
)
from studio.testing.optimizer_suite import STANDARD_PROBLEMS, RecordingCost, check_optimizer


def sphere(X):
    return np.sum(X**2, axis=1)


LO2, HI2 = np.array([-5.0, -5.0]), np.array([5.0, 5.0])


# -- shared suite -------------------------------------------------------------------------------

def test_standard_problems_with_thesis_defaults():
    check_optimizer(lambda: ParticleSwarm(seed=0, max_iter=800))


def test_standard_problems_with_sobol_init():
    check_optimizer(lambda: ParticleSwarm(seed=1, init="sobol", max_iter=800))


def test_suite_detects_a_wrong_answer():
    # A swarm stopped after its first iteration cannot be within 1e-4 of the minimiser; the
    # suite must say so, otherwise it would pass any optimiser.
    with pytest.raises(AssertionError):
        check_optimizer(lambda: ParticleSwarm(seed=0, max_iter=1))


# -- defaults and pure helpers ------------------------------------------------------------------

def test_defaults_are_the_thesis_settings():
    p = ParticleSwarm().get_params()
    assert p["n_particles"] == 10
    assert (p["w_start"], p["w_end"], p["w_iterations"]) == (0.9, 0.4, 500)
    assert (p["c1"], p["c2"]) == (2.0, 2.0)
    assert p["max_iter"] == 2000
    assert p["tol"] == 1e-6
    assert p["stall_iterations"] == 500


def test_init_stores_arguments_only():
    # Invalid values are accepted by __init__ and reported by minimize (scikit-learn rule).
    opt = ParticleSwarm(n_particles=-3, init="nonsense")
    assert opt.n_particles == -3 and opt.init == "nonsense"
    with pytest.raises(StudioError, match="n_particles"):
        opt.minimize(sphere, LO2, HI2)


def test_inertia_schedule():
    assert inertia_schedule(0, 0.9, 0.4, 500) == pytest.approx(0.9, abs=1e-15)
    assert inertia_schedule(250, 0.9, 0.4, 500) == pytest.approx(0.65, abs=1e-15)
    assert inertia_schedule(500, 0.9, 0.4, 500) == pytest.approx(0.4, abs=1e-15)
    assert inertia_schedule(1999, 0.9, 0.4, 500) == pytest.approx(0.4, abs=1e-15)
    w = [inertia_schedule(k, 0.9, 0.4, 500) for k in range(600)]
    steps = np.diff(w[:501])
    assert np.allclose(steps, -0.5 / 500, atol=1e-15)
    assert all(v == w[500] for v in w[500:])
    with pytest.raises(StudioError):
        inertia_schedule(-1)
    with pytest.raises(StudioError):
        inertia_schedule(0, n_iter=0)


def test_constriction_factor():
    # phi = 4: the Clerc formula gives exactly 1, so the thesis' chi is inactive.
    assert constriction_factor(2.0, 2.0) == 1.0
    # Clerc & Kennedy's classic value for phi = 4.1.
    assert constriction_factor(2.05, 2.05) == pytest.approx(0.7298437881, rel=1e-9)
    phi = 5.0
    expected = 2.0 / abs(2.0 - phi - math.sqrt(phi**2 - 4 * phi))
    assert constriction_factor(2.5, 2.5) == pytest.approx(expected, rel=1e-14)
    assert constriction_factor(1.0, 1.0, kappa=0.5) == 0.5


# -- reproducibility ----------------------------------------------------------------------------

@pytest.mark.parametrize("init", ["random", "sobol"])
def test_same_seed_is_bit_identical_other_seed_differs(init):
    def run(seed):
        rec = RecordingCost(sphere)
        res = ParticleSwarm(seed=seed, init=init, max_iter=50).minimize(rec, LO2, HI2)
        return res, rec.points

    a, pa = run(7)
    b, pb = run(7)
    c, pc = run(8)
    assert np.array_equal(a.x, b.x) and a.f == b.f
    assert np.array_equal(a.history, b.history)
    assert np.array_equal(pa, pb)
    assert not np.array_equal(pa, pc)
    assert not np.array_equal(a.history, c.history)


def test_seed_none_gives_different_runs():
    a = ParticleSwarm(max_iter=5).minimize(sphere, LO2, HI2)
    b = ParticleSwarm(max_iter=5).minimize(sphere, LO2, HI2)
    assert not np.array_equal(a.history, b.history)


# -- initialisation -----------------------------------------------------------------------------

def test_sobol_initial_swarm_is_stratified():
    # The first 2^m points of a (scrambled) Sobol sequence put exactly one point in each of the
    # 2^m equal slices of every coordinate; uniform random points almost never do (p ~ 1e-6).
    lo, hi = np.array([0.1, 1000.0, 1e4, 0.01]), np.array([0.2, 5000.0, 5e4, 0.1])
    for init, expect in (("sobol", True), ("random", False)):
        rec = RecordingCost(lambda X: np.sum(((X - lo) / (hi - lo)) ** 2, axis=1))
        ParticleSwarm(n_particles=16, init=init, seed=3, max_iter=0).minimize(rec, lo, hi)
        X0 = rec.batches[0]
        assert X0.shape == (16, 4)
        cells = np.floor((X0 - lo) / (hi - lo) * 16).astype(int)
        stratified = all(sorted(cells[:, j]) == list(range(16)) for j in range(4))
        assert stratified is expect, init


def test_x0_seeds_the_swarm():
    x_star = np.array([1.25, -0.5])
    res = ParticleSwarm(seed=0, max_iter=0).minimize(
        lambda X: np.sum((X - x_star) ** 2, axis=1), LO2, HI2, x0=x_star)
    assert res.f == 0.0 and np.array_equal(res.x, x_star)
    with pytest.raises(StudioError, match="x0"):
        ParticleSwarm(seed=0).minimize(sphere, LO2, HI2, x0=[6.0, 0.0])
    with pytest.raises(StudioError, match="x0"):
        ParticleSwarm(seed=0).minimize(sphere, LO2, HI2, x0=[0.0, 0.0, 0.0])


# -- bounds -------------------------------------------------------------------------------------

def test_bounds_honoured_at_every_evaluation_with_no_velocity_clamp():
    # Minimiser far outside the box and no clamp: particles are pushed hard against the walls.
    lo, hi = np.array([0.1, 1000.0, 1e4, 0.01]), np.array([0.2, 5000.0, 5e4, 0.1])
    target = np.array([10.0, -1e5, 1e7, -3.0])
    scale = hi - lo
    rec = RecordingCost(lambda X: np.sum(((X - target) / scale) ** 2, axis=1))
    res = ParticleSwarm(seed=2, v_max_fraction=None, max_iter=200).minimize(rec, lo, hi)
    pts = rec.points
    assert pts.shape == (10 * 201, 4)
    assert np.all(pts >= lo) and np.all(pts <= hi)
    # Known constrained minimiser: the corner nearest the target.
    assert np.array_equal(res.x, np.array([0.2, 1000.0, 5e4, 0.01]))


def test_velocity_clamp_limits_steps():
    rec = RecordingCost(sphere)
    ParticleSwarm(seed=4, v_max_fraction=0.05, max_iter=30, n_particles=5).minimize(rec, LO2, HI2)
    steps = np.abs(np.diff(np.stack(rec.batches), axis=0))
    assert np.all(steps <= 0.05 * 10.0 + 1e-12)


# -- stopping rules -----------------------------------------------------------------------------

def test_max_iter_status_and_counts():
    res = ParticleSwarm(seed=0, max_iter=25).minimize(sphere, LO2, HI2)
    assert res.status == STATUS_MAX_ITER and not res.converged
    assert res.iterations == 25
    assert res.evaluations == 10 * 26
    assert res.history.shape == (26, 2)
    assert np.array_equal(res.history[:, 0], 10.0 * np.arange(1, 27))


def test_evaluation_budget():
    rec = RecordingCost(sphere)
    res = ParticleSwarm(seed=0, max_evaluations=95).minimize(rec, LO2, HI2)
    assert res.status == STATUS_MAX_ITER
    assert res.evaluations == 90 == rec.points.shape[0]
    assert "max_evaluations" in res.message
    with pytest.raises(StudioError, match="max_evaluations"):
        ParticleSwarm(max_evaluations=5).minimize(sphere, LO2, HI2)


def test_plateau_stalls_after_exactly_stall_iterations():
    res = ParticleSwarm(seed=0, stall_iterations=40).minimize(
        lambda X: np.ones(X.shape[0]), LO2, HI2)
    assert res.status == STATUS_STALLED and not res.converged
    assert res.iterations == 40
    assert res.f == 1.0


def test_tolerance_rule_converges():
    # Minimum 1 at x = (0.3, -0.2): once the swarm contracts, improvements shrink geometrically
    # and fall below the relative tolerance long before max_iter.  The short inertia ramp keeps
    # the 30-iteration window out of the exploratory phase, where the best may legitimately sit
    # unchanged for 30 iterations (that would be reported as stalled).
    c = np.array([0.3, -0.2])
    tol, stall = 1e-4, 30
    res = ParticleSwarm(seed=5, tol=tol, stall_iterations=stall, w_iterations=20).minimize(
        lambda X: 1.0 + np.sum((X - c) ** 2, axis=1), LO2, HI2)
    assert res.status == STATUS_CONVERGED and res.converged
    assert res.iterations < 2000
    f_ref, f_end = res.history[-(stall + 1), 1], res.history[-1, 1]
    assert 0.0 < f_ref - f_end <= tol * f_ref
    assert res.f - 1.0 < 1e-3


def test_relative_tolerance_is_scale_free_absolute_is_not():
    # With a cost offset of 1e6 an absolute 1e-6 needs sub-ulp progress, a relative one does not.
    def cost(X):
        return 1e6 + np.sum(X**2, axis=1)

    rel = ParticleSwarm(seed=0, stall_iterations=20, max_iter=400).minimize(cost, LO2, HI2)
    ab = ParticleSwarm(seed=0, stall_iterations=20, max_iter=400, tol_mode="absolute",
                       tol=1e-12).minimize(cost, LO2, HI2)
    assert rel.iterations < ab.iterations
    assert rel.status in (STATUS_CONVERGED, STATUS_STALLED)


def test_disabling_stall_rule_runs_to_max_iter():
    res = ParticleSwarm(seed=0, stall_iterations=None, max_iter=60).minimize(
        lambda X: np.ones(X.shape[0]), LO2, HI2)
    assert res.status == STATUS_MAX_ITER and res.iterations == 60


# -- non-finite costs ---------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_costs_are_never_chosen(bad):
    # Cost defined only for x0 >= 0.5: the constrained minimiser is (0.5, 0), f* = 0.25.
    def cost(X):
        f = np.sum(X**2, axis=1)
        f[X[:, 0] < 0.5] = bad
        return f

    res = ParticleSwarm(seed=1, max_iter=400).minimize(cost, np.array([-1.0, -1.0]),
                                                       np.array([1.0, 1.0]))
    assert math.isfinite(res.f)
    assert res.x[0] >= 0.5
    assert res.f == pytest.approx(0.25, abs=1e-6)
    assert np.all(np.isfinite(res.history[:, 1]))


def test_all_non_finite_fails():
    res = ParticleSwarm(seed=0, stall_iterations=20).minimize(
        lambda X: np.full(X.shape[0], np.nan), LO2, HI2)
    assert res.status == STATUS_FAILED and not res.converged
    assert res.f == math.inf
    d = res.to_dict()
    assert d["f"] is None
    json.dumps(d, allow_nan=False)


# -- validation ---------------------------------------------------------------------------------

@pytest.mark.parametrize("lower, upper", [
    ([0.0, 1.0], [1.0, 1.0]),
    ([0.0], [1.0, 1.0]),
    ([[0.0, 0.0]], [[1.0, 1.0]]),
    ([], []),
    ([0.0, np.nan], [1.0, 1.0]),
])
def test_bad_bounds(lower, upper):
    with pytest.raises(StudioError):
        ParticleSwarm(seed=0).minimize(sphere, lower, upper)


@pytest.mark.parametrize("bad_cost", [
    lambda X: np.zeros(X.shape[0] - 1),
    lambda X: np.zeros((X.shape[0], 2)),
    lambda X: 0.0,
    lambda X: ["a"] * X.shape[0],
])
def test_cost_of_wrong_shape(bad_cost):
    with pytest.raises(StudioError, match="cost_batch"):
        ParticleSwarm(seed=0).minimize(bad_cost, LO2, HI2)


def test_casadi_row_vector_accepted():
    # A mapped CasADi Function returns a 1 x n matrix.
    res = ParticleSwarm(seed=0, max_iter=10).minimize(lambda X: sphere(X)[None, :], LO2, HI2)
    assert res.iterations == 10


@pytest.mark.parametrize("kwargs", [
    {"init": "halton"}, {"tol_mode": "percent"}, {"constriction": 1.5},
    {"constriction": "kennedy"}, {"c1": -1.0}, {"w_iterations": 0}, {"max_iter": -1},
    {"stall_iterations": 0}, {"v_max_fraction": 0.0}, {"callback": 3}, {"n_particles": 1},
])
def test_bad_settings(kwargs):
    with pytest.raises(StudioError):
        ParticleSwarm(seed=0, **kwargs).minimize(sphere, LO2, HI2)


# -- hooks and result ---------------------------------------------------------------------------

def test_callback_sees_every_iteration(capsys):
    seen = []
    res = ParticleSwarm(seed=0, max_iter=15, progress=True,
                        callback=lambda k, f: seen.append((k, f))).minimize(sphere, LO2, HI2)
    assert [k for k, _ in seen] == list(range(1, 16))
    assert np.array_equal([f for _, f in seen], res.history[1:, 1])
    # stderr is not a terminal under pytest: no progress bar is drawn.
    assert capsys.readouterr().err == ""


def test_progress_bar_on_a_terminal(monkeypatch):
    import studio.progress as progress

    monkeypatch.setattr(progress, "wanted", lambda requested=True, stream=None: requested)
    a = ParticleSwarm(seed=0, max_iter=10, progress=True).minimize(sphere, LO2, HI2)
    b = ParticleSwarm(seed=0, max_iter=10).minimize(sphere, LO2, HI2)
    assert np.array_equal(a.history, b.history)


def test_result_is_read_only_and_json():
    res = ParticleSwarm(seed=0, max_iter=5).minimize(sphere, LO2, HI2)
    assert isinstance(res, OptimResult)
    with pytest.raises(ValueError):
        res.x[0] = 1.0
    with pytest.raises(AttributeError):
        res.f = 0.0
    d = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    assert d["status"] == STATUS_MAX_ITER and len(d["history"]) == 6 and len(d["x"]) == 2


# -- peer comparison ----------------------------------------------------------------------------

def test_agrees_with_pyswarms_on_sphere():
    ps = pytest.importorskip("pyswarms")
    import logging

    logging.getLogger("pyswarms").setLevel(logging.ERROR)
    problem = next(p for p in STANDARD_PROBLEMS if p.name == "sphere-2d")
    lo, hi = np.array(problem.lower), np.array(problem.upper)
    np.random.seed(0)  # pyswarms draws from numpy's global generator
    peer = ps.single.GlobalBestPSO(n_particles=10, dimensions=2,
                                   options={"c1": 2.0, "c2": 2.0, "w": 0.6}, bounds=(lo, hi))
    f_peer, x_peer = peer.optimize(problem.cost_batch, iters=300, verbose=False)
    ours = ParticleSwarm(seed=0, max_iter=300).minimize(problem.cost_batch, lo, hi)
    x_star = np.asarray(problem.x_star)
    for f, x in ((f_peer, x_peer), (ours.f, ours.x)):
        assert f < 1e-8
        assert np.max(np.abs(x - x_star)) < 1e-4
