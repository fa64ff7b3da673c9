"""Discrete PID (incremental form, filtered derivative, back-calculation) and the registry.

The linear behaviour is checked against python-control's backward-difference discretisation of
the continuous PID ``Kp (1 + 1/(Ti s) + Td s / (1 + Td s / N))``; the anti-windup and the
feedback's purpose (rejecting a model error the feedforward cannot see) in closed loop.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

control = pytest.importorskip("control")

from studio.controllers.base import ControlContext  # noqa: E402
from studio.controllers.feedforward import FeedForward  # noqa: E402
from studio.controllers.pid import PID, FeedForwardPID  # noqa: E402
from studio.controllers.registry import CONTROLLERS, make_controller  # noqa: E402
from studio.errors import DesignError  # noqa: E402
from studio.metrics import settling_window  # noqa: E402
from studio.problem import load_problem  # noqa: E402
from studio.simulate import IOChain, control_context, simulate  # noqa: E402

PROBLEM = "problems/thesis.toml"
TS = 1e-4
# Limits far away: the linear part alone
WIDE = ControlContext(Ts_s=TS, u_min_V=-1e12, u_max_V=1e12)
GAINS = {"kp_V_per_m": 3e7, "ti_s": 0.02, "td_s": 2e-4, "tt_s": 1e-3, "n_filter": 8.0}


def rms(e):
    return float(np.sqrt(np.mean(np.square(e))))


@pytest.fixture(scope="module")
def problem():
    return load_problem(PROBLEM)


def run(ctrl, r, y):
    f = ctrl.function().mapaccum("pid_run", len(r), [0], [1])
    u, _ = f(ctrl.init(), np.asarray(r)[None, :], np.asarray(y)[None, :], ctrl.param_vector())
    return np.array(u).ravel()


def reference_pid(g):
    """python-control's backward-difference discretisation of the continuous PID.

    Realised in state space as the parallel sum P + I + filtered D: the transfer-function form
    ``(Kp Td (1 + 1/N) s^2 + ...) / (Td/N s^2 + s)`` loses about 2e-9 (relative) of the integral's
    unit pole to rounding, enough to show over a step response.
    """
    kp, ti, td, n = g["kp_V_per_m"], g["ti_s"], g["td_s"], g["n_filter"]
    C = control.parallel(control.tf([kp], [1]), control.tf([kp / ti], [1, 0]),
                         control.tf([kp * td, 0], [td / n, 1]))
    return control.c2d(control.ss(C), TS, method="backward_diff")


@pytest.mark.parametrize("derivative_on", ["measurement", "error"])
@pytest.mark.parametrize("signal", ["impulse", "step", "random"])
def test_linear_part_matches_python_control(derivative_on, signal):
    n = 400
    t = np.arange(n) * TS
    x = {"impulse": np.r_[1.0, np.zeros(n - 1)], "step": np.ones(n),
         "random": np.random.default_rng(7).standard_normal(n)}[signal] * 1e-9
    Cd = reference_pid(GAINS)
    ctrl = PID(WIDE, GAINS, derivative_on=derivative_on)
    if derivative_on == "measurement":
        # r = 0: u = C(z) (0 - y), the derivative acting on -y is the same map
        u = run(ctrl, np.zeros(n), x)
        u_ref = -control.forced_response(Cd, T=t, U=x).outputs
    else:
        u = run(ctrl, x, np.zeros(n))
        u_ref = control.forced_response(Cd, T=t, U=x).outputs
    err = np.max(np.abs(u - u_ref)) / np.max(np.abs(u_ref))
    assert err < 1e-9, err


def test_derivative_on_measurement_has_no_kick():
    """A reference step moves u by Kp (1 + Ts/Ti) only; on the error the derivative kicks too."""
    n = 5
    r = np.full(n, 1e-9)
    g = GAINS
    u_m = run(PID(WIDE, g), r, np.zeros(n))
    u_e = run(PID(WIDE, g, derivative_on="error"), r, np.zeros(n))
    kick = g["kp_V_per_m"] * g["td_s"] * g["n_filter"] / (g["td_s"] + g["n_filter"] * TS) * 1e-9
    assert u_m[0] == pytest.approx(g["kp_V_per_m"] * (1 + TS / g["ti_s"]) * 1e-9, rel=1e-12)
    assert u_e[0] - u_m[0] == pytest.approx(kick, rel=1e-9)


def test_back_calculation_recovers_faster(problem):
    """A 100 um step saturates the amplifier; the PID with back-calculation settles faster."""
    io = IOChain(u_min_V=problem.actuator.u_min_V, u_max_V=problem.actuator.u_max_V)
    ctx = control_context(problem, io)
    t = np.arange(int(round(0.6 / problem.Ts_s)) + 1) * problem.Ts_s
    r = np.full(t.size, 100e-6)
    out = {}
    for aw in (True, False):
        res = simulate(problem, PID(ctx, anti_windup=aw), io=io, r_ctrl=r, t_s=t)
        e = res.e_m.squeeze()
        n_sat = int(np.sum(res.u_V.squeeze() >= ctx.u_max_V))
        ts = settling_window(t, e, 1e-6)  # within 1 % of the step
        out[aw] = (ts, float(-e.min()), n_sat)
    print(f"\nsaturated 100 um step: settling (1 %) with back-calculation {out[True][0]} s, "
          f"overshoot {out[True][1] * 1e6:.2f} um; without {out[False][0]} s, "
          f"overshoot {out[False][1] * 1e6:.2f} um; saturated samples {out[True][2]}, "
          f"{out[False][2]}")
    assert out[True][2] > 100 and out[False][2] > 100  # the step does saturate
    assert out[True][0] is not None
    assert out[False][0] is None or out[False][0] > 2 * out[True][0]
    assert out[False][1] > 5 * out[True][1]


def test_feedback_rejects_stiffness_error(problem):
    """+2 % stiffness: the feedforward alone is off by about 2 %, the feedback removes it."""
    pb = dataclasses.replace(problem, reference=dataclasses.replace(problem.reference,
                                                                    duration_s=2.0))
    ctx = control_context(pb)
    scen = [{"K_N_per_m": 1.02 * pb.linear.K_N_per_m}]
    e_ff = rms(simulate(pb, FeedForward(ctx), scenarios=scen).e_m[:, 2000:])
    e_pid = rms(simulate(pb, FeedForwardPID(ctx), scenarios=scen).e_m[:, 2000:])
    print(f"\n+2 % K, after 0.2 s: FF RMS {e_ff * 1e9:.1f} nm, FF+PID RMS {e_pid * 1e9:.2f} nm")
    assert e_ff > 500e-9
    assert e_pid < 0.01 * e_ff


@pytest.mark.parametrize("with_ff", [False, True])
def test_gradient_matches_finite_differences(problem, with_ff):
    ctrl = FeedForwardPID(control_context(problem), with_feedforward=with_ff)
    f = ctrl.function()
    rng = np.random.default_rng(11)
    state = ctrl.init()
    nf = ctrl.n_ff_state
    if with_ff:
        k = np.arange(ctrl.feedforward.buffer_length)
        state[:k.size] = 20e-6 + 3e-8 * k
        state[k.size:nf] = [1e-9, 2e-5]
    # previous error, measurement, derivative (V), accumulated feedback (V)
    state[nf:] = [3e-8, 19.9e-6, 0.4, 2.0]
    r = 20e-6 + 3e-8 * (ctrl.preview_samples + 1) if with_ff else 20e-6
    y = 19.97e-6 + 1e-9 * rng.standard_normal()
    p0 = ctrl.param_vector()
    ps = ca.MX.sym("p", len(p0))
    u_sym = f(state, r, y, ps)[0]
    g = np.array(ca.Function("J", [ps], [ca.jacobian(u_sym, ps)])(p0)).ravel()
    u0 = float(f(state, r, y, p0)[0])
    assert ctrl.context.u_min_V < u0 < ctrl.context.u_max_V
    for i, name in enumerate(ctrl.param_names):
        dp = np.zeros_like(p0)
        dp[i] = 1e-6 * abs(p0[i]) if p0[i] != 0 else 1e-6
        fd = (float(f(state, r, y, p0 + dp)[0]) - float(f(state, r, y, p0 - dp)[0])) / (2 * dp[i])
        floor = 1e-15 * max(abs(u0), 1.0) / dp[i]
        assert abs(g[i] - fd) <= 1e-6 * abs(g[i]) + 10 * floor, (name, g[i], fd)
    # unsaturated, every gain but the tracking time acts on u
    names = ctrl.param_names
    assert all(g[names.index(k)] != 0 for k in ("kp_V_per_m", "ti_s", "td_s", "n_filter"))
    assert g[names.index("tt_s")] == 0


def test_back_calculation_gradient_through_saturation(problem):
    """Saturated, u does not depend on the gains but the next state does, through Tt."""
    ctrl = PID(control_context(problem))
    f = ctrl.function()
    p0 = ctrl.param_vector()
    ps = ca.MX.sym("p", len(p0))
    state = np.array([1e-6, 0.0, 0.0, 150.0])
    u, s = f(state, 1e-6, 0.0, ps)
    assert float(ca.Function("u", [ps], [u])(p0)) == ctrl.context.u_max_V
    j = np.array(ca.Function("J", [ps], [ca.jacobian(s[3], ps)])(p0)).ravel()
    assert j[ctrl.param_names.index("tt_s")] != 0


def test_structure_and_bounds(problem):
    ctx = control_context(problem)
    pid = PID(ctx)
    assert pid.name == "pid" and pid.preview_samples == 0 and pid.n_state == 4
    assert FeedForwardPID(ctx, with_feedforward=False).name == "pid"
    ffpid = FeedForwardPID(ctx)
    assert ffpid.name == "ff-pid"
    assert ffpid.preview_samples == FeedForward(ctx).preview_samples == ctx.delay_samples + 3
    assert ffpid.param_names[:5] == ["kp_V_per_m", "ti_s", "td_s", "tt_s", "n_filter"]
    assert "ff_M_kg" in ffpid.param_names
    b = pid.tunable()
    for k, (lo, hi) in b.items():
        assert 0 < lo < pid.params[k] < hi, k
    assert b["tt_s"][0] >= ctx.Ts_s
    # without a feedforward and with the same gains, both classes are the same function
    rng = np.random.default_rng(0)
    plain = FeedForwardPID(ctx, with_feedforward=False)
    for _ in range(5):
        st = rng.standard_normal(4) * [1e-7, 1e-5, 1.0, 10.0]
        r, y = rng.uniform(0, 1e-4, 2)
        assert pid.step(st, r, y)[0] == plain.step(st, r, y)[0]
    with pytest.raises(DesignError, match="derivative_on"):
        PID(ctx, derivative_on="reference")


def test_registry(problem):
    ctx = control_context(problem)
    for name, cls in [("ff", FeedForward), ("ff-pid", FeedForwardPID), ("pid", PID)]:
        c = make_controller(name, ctx)
        assert type(c) is cls and c.name == name
    assert make_controller("pid", ctx, {"kp_V_per_m": 1e6}, anti_windup=False).anti_windup is False
    assert make_controller("ff", ctx, hold="midpoint").hold == "midpoint"
    assert make_controller("static-inverse", ctx).name == "static-inverse"
    assert make_controller("open-loop", ctx).name == "open-loop"
    assert {"imc", "imc2dof", "mimc", "fuzzy"} <= set(CONTROLLERS)
    try:
        fz = make_controller("fuzzy", ctx)
    except DesignError as exc:  # the fuzzy module is optional for this test
        pytest.skip(str(exc))
    assert isinstance(fz.feedforward, FeedForward)
    with pytest.raises(DesignError, match="unknown controller 'lqg'.*ff-pid"):
        make_controller("lqg", ctx)
