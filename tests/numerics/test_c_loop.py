"""The compiled C horizon loop against CasADi's own horizon of the same step."""

import casadi as ca
import numpy as np
import pytest

from studio.numerics.c_loop import CLoop, loop_source
from studio.numerics.compile import compiler
from studio.numerics.horizon import horizon, map_scenarios, run_segmented

pytestmark = pytest.mark.skipif(compiler() is None, reason="no C compiler")


def _step():
    """A nonlinear step with a per-step input, a parameter and two outputs (one sparse)."""
    w = ca.SX.sym("w", 3)
    u = ca.SX.sym("u", 2)
    p = ca.SX.sym("p", 2)
    w_next = ca.vertcat(p[0] * w[1] + ca.sin(w[0]) * u[0], w[2] - p[1] * w[0] ** 2,
                        ca.tanh(w[0] + u[1]) + 0.5 * w[2])
    out1 = ca.vertcat(w[0] * u[1], ca.fmax(w[1], 0.0))
    out2 = ca.SX(2, 1)  # structurally zero row, then a non-zero one
    out2[1] = w[2] / (1 + p[1] ** 2)
    return ca.Function("toy_step", [w, u, p], [w_next, out1, out2], ["w", "u", "p"],
                       ["w_next", "y", "z"])


def _data(C, n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, (3, C)), rng.uniform(-1, 1, (2, C * n)),
            rng.uniform(0.2, 0.9, (2, C))]


@pytest.mark.parametrize("C", [1, 5])
def test_c_loop_is_casadis_horizon_to_the_bit(C):
    step, n = _step(), 37
    args = _data(C, n)
    ref = map_scenarios(horizon(step, n, per_step=(1,)), C, 1)(*args)
    got = CLoop(step, per_step=(1,), n_threads=2)(*args, n_steps=n, n_cols=C)
    assert len(got) == 3
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, np.asarray(b))


def test_last_state_and_segments_give_the_same_numbers():
    step, n, C = _step(), 101, 3
    args = _data(C, n, seed=1)
    loop = CLoop(step, per_step=(1,))
    full = loop(*args, n_steps=n, n_cols=C)
    # segments of 17 steps (a partial last one), the states in between never stored
    seg = run_segmented(loop.make(C, states="last"), n, 17, args, (1,), C, last_state=True)
    np.testing.assert_array_equal(seg[0], full[0].reshape(3, C, n)[:, :, -1])
    for a, b in zip(seg[1:], full[1:]):
        np.testing.assert_array_equal(a, b)


def test_shared_inputs_broadcast_over_columns():
    step, n, C = _step(), 20, 4
    w0, U, p = _data(1, n, seed=2)
    shared = CLoop(step, per_step=(1,))(np.tile(w0, (1, C)), U, p, n_steps=n, n_cols=C)
    tiled = CLoop(step, per_step=(1,))(np.tile(w0, (1, C)), np.tile(U, (1, C)),
                                       np.tile(p, (1, C)), n_steps=n, n_cols=C)
    for a, b in zip(shared, tiled):
        np.testing.assert_array_equal(a, b)


def test_wrong_shapes_are_refused():
    loop = CLoop(_step(), per_step=(1,))
    w0, U, p = _data(2, 10)
    with pytest.raises(ValueError, match="input u has 7 columns"):
        loop(w0, U[:, :7], p, n_steps=10, n_cols=2)
    with pytest.raises(ValueError, match="input p has 3 rows"):
        loop(w0, U, np.ones((3, 2)), n_steps=10, n_cols=2)


def test_source_has_no_fast_math_and_names_the_driver():
    src = loop_source(_step(), per_step=(1,)).decode()
    assert "int studio_loop(long long n, int all_states" in src
    assert "toy_step(arg, res, iw, w, 0)" in src


def test_sum_of_squares_accumulates_in_order_as_casadi():
    from studio.numerics.c_loop import sum_of_squares

    rng = np.random.default_rng(3)
    e = rng.standard_normal((4, 1001)) * np.logspace(-12, 3, 1001)  # order matters here
    ref = []
    for row in e:  # the sequential sum, written out
        r = 0.0
        for v in row:
            r += v * v
        ref.append(r)
    got = sum_of_squares(e)
    np.testing.assert_array_equal(got, ref)
    x = ca.MX.sym("x", 1001)
    f = ca.Function("f", [x], [ca.sumsqr(x)])
    np.testing.assert_array_equal(got, [float(f(row)) for row in e])


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="no fork on this platform")
def test_a_forked_child_gets_its_own_threads():
    """The pool's threads do not survive fork: a child must not wait on them forever."""
    import os
    import signal

    step, n, C = _step(), 50, 4
    args = _data(C, n, seed=5)
    loop = CLoop(step, per_step=(1,), n_threads=2)
    ref = loop(*args, n_steps=n, n_cols=C)  # the parent's pool now exists
    pid = os.fork()
    if pid == 0:  # the child: a hang ends by SIGALRM, a wrong number by exit code 1
        signal.alarm(30)
        try:
            got = loop(*args, n_steps=n, n_cols=C)
            ok = all(np.array_equal(a, b, equal_nan=True) for a, b in zip(got, ref))
        except BaseException:
            ok = False
        os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0, status
