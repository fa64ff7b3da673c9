"""Hostile inputs: the generated step recovers from any input sequence, under ASan and UBSan.

Every thesis controller (ff, ff-pid, imc, imc2dof, mimc, fuzzy) with its default parameters for
``problems/tiny.toml`` is exported in float and double by :func:`studio.codegen.flow.codegen`
(so with the problem's input limit, :func:`studio.codegen.design.input_limit`) and compiled once,
with :data:`studio.codegen.build.SANITIZE_FLAGS` (``-fsanitize=address,undefined
-fno-sanitize-recover=all``), together with the small driver :data:`DRIVER_C`.  The driver reads
many input sequences from one binary file and writes, per step, the output in V, ``n_rejected``,
``n_reset`` and whether every state entry is finite.

The sequences: the normal open-loop inputs of the problem (its reference and a lagging noisy
measurement), with bursts of hostile samples -- NaN (quiet, negative, signalling), +-inf, huge
finite values (1e30, 1e38, the largest float and double), subnormals (1e-40 in float, the
smallest float and double), the input limit itself and the next value beyond it -- in ``r``, in
``y`` or in both, one value per burst or all of them alternating with normal samples; and random
sequences with hostile samples scattered at random.

Oracle and recovery bound
-------------------------
The step's rules (:mod:`studio.codegen.export`) make a hostile sample's effect exact, so the
disturbed run is compared with an undisturbed run of the same binary:

- a rejected sample (NaN, inf, or beyond the input limit in the module's precision) leaves the
  state as it was and holds the output, so the disturbed run *is* the undisturbed run of its
  normal samples (the burst deleted): from the first normal step after a burst the outputs are
  equal, bit for bit, since the same machine code runs on the same numbers.  The recovery bound
  is 0 steps.  (The run in which the burst's places keep their normal values is not the
  reference: it differs by the controller's own memory of samples it never saw, which an
  integrator or the slow pole of an internal model keeps in open loop, whatever the module does.)
- a subnormal sample is a zero of its sign; the undisturbed run has that zero in its place.
- in range, no controller overflows: ``n_reset`` stays 0.
- the backstop, tested on ``ff`` exported without an input limit (today's finite-input rule): a
  huge reference sample stored in its history overflows every later step; after
  :data:`~studio.codegen.export.RESET_AFTER` rejected results in a row the state is reset, and
  from then on the outputs equal a fresh run on the remaining inputs.  The recovery bound is
  ``RESET_AFTER`` steps after the sample.

Every step of every sequence must also have a finite output within ``[u_min_V, u_max_V]`` and a
finite state, and the sanitizers must report nothing.
"""

from __future__ import annotations

import re
import subprocess
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from studio.codegen.build import SANITIZE_FLAGS, run_compiler, strict_command
from studio.codegen.design import build as build_controller
from studio.codegen.export import RESET_AFTER, ExportResult, export_controller
from studio.codegen.flow import codegen
from studio.problem import load_problem

TINY = Path(__file__).resolve().parents[2] / "problems" / "tiny.toml"
CONTROLLERS = ["ff", "ff-pid", "imc", "imc2dof", "mimc", "fuzzy"]
PRECISIONS = ["float", "double"]
#: Steps of each normal sequence (0.2 s at 2 kHz: start-up and one cusp of the rectified sine).
N_STEPS = 400
#: Steps of a hostile burst; longer than every controller's reference history (at most 5).
BURST_STEPS = 25
#: Where a burst starts (after the start-up kick of the feedforward).
BURST_START = 120
#: Random sequences per binary and their probability of a hostile sample per step.
N_RANDOM = 8
P_HOSTILE = 0.15
_DTYPE = {"float": np.float32, "double": np.float64}

#: The driver: sequences ``[n as double][n pairs (r_m, y_m) in the module's precision]`` from
#: argv[1]; per step ``(u_V, n_rejected, n_reset, state finite)`` as doubles to argv[2].  The state
#: struct is filled with garbage before ``init``, so an unset field shows.
DRIVER_C = r"""/* Driver of tests/codegen/test_hostile_inputs.py. */
#include <float.h>
#include <stdio.h>
#include <string.h>
#include "${prefix}.h"

int main(int argc, char **argv)
{
    FILE *fin;
    FILE *fout;
    double n_d;
    ${prefix}_state s;

    if (argc != 3) {
        return 2;
    }
    fin = fopen(argv[1], "rb");
    fout = fopen(argv[2], "wb");
    if (fin == NULL || fout == NULL) {
        return 2;
    }
    while (fread(&n_d, sizeof n_d, 1, fin) == 1) {
        unsigned long k;
        unsigned long n = (unsigned long) n_d;

        memset(&s, 0xA5, sizeof s);
        ${prefix}_init(&s);
        for (k = 0; k < n; ++k) {
            ${real} ry[2];
            ${real} u_V;
            double out[4];
            int i;
            int finite = 1;

            if (fread(ry, sizeof ry[0], 2, fin) != 2) {
                return 3;
            }
            u_V = ${prefix}_step(&s, ry[0], ry[1]);
            for (i = 0; i < ${PREFIX}_N_STATE; ++i) {
                finite = finite && s.x[i] >= -${REAL_MAX} && s.x[i] <= ${REAL_MAX};
            }
            out[0] = (double) u_V;
            out[1] = (double) s.n_rejected;
            out[2] = (double) s.n_reset;
            out[3] = finite;
            if (fwrite(out, sizeof out[0], 4, fout) != 4) {
                return 4;
            }
        }
    }
    fclose(fin);
    return fclose(fout) != 0 ? 4 : 0;
}
"""


@dataclass(frozen=True)
class Driver:
    """A module compiled with the sanitizers and the driver."""

    export: ExportResult
    exe: Path

    @property
    def dtype(self):
        return _DTYPE[self.export.precision]

    def run(self, sequences: list[tuple[np.ndarray, np.ndarray]], tag: str) -> list[np.ndarray]:
        """Run every ``(r_m, y_m)`` sequence from ``init``; per sequence an array of rows
        ``(u_V, n_rejected, n_reset, state finite)``.  Fails the test on a sanitizer report."""
        d = self.exe.parent
        fin, fout = d / f"{tag}.in", d / f"{tag}.out"
        with open(fin, "wb") as f:
            for r, y in sequences:
                f.write(np.float64(len(r)).tobytes())
                f.write(np.column_stack([r, y]).astype(self.dtype).tobytes())
        env = {"ASAN_OPTIONS": "detect_leaks=1:halt_on_error=1",
               "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}
        proc = subprocess.run([str(self.exe), str(fin), str(fout)], capture_output=True, text=True,
                              env=env, timeout=120)
        reported = re.search(r"runtime error|AddressSanitizer|LeakSanitizer|UndefinedBehavior",
                             proc.stderr)
        assert proc.returncode == 0 and reported is None, (
            f"{self.exe.name}: exit {proc.returncode}: {proc.stderr[:2000]}")
        rows = np.fromfile(fout, dtype=np.float64).reshape(-1, 4)
        lengths = [len(r) for r, _ in sequences]
        assert rows.shape[0] == sum(lengths)
        return np.split(rows, np.cumsum(lengths)[:-1])


def _sanitizers_available(tmp: Path) -> str:
    """Empty if gcc builds and runs a program with ASan and UBSan, else the reason."""
    src = tmp / "probe.c"
    src.write_text("int main(void) { return 0; }\n")
    try:
        proc = subprocess.run(["gcc", *SANITIZE_FLAGS, str(src), "-o", str(tmp / "probe")],
                              capture_output=True, text=True, timeout=60)
    except FileNotFoundError:
        return "gcc not found on PATH"
    if proc.returncode != 0:
        return f"gcc cannot build with -fsanitize=address,undefined: {proc.stderr.strip()[:200]}"
    if subprocess.run([str(tmp / "probe")], capture_output=True).returncode != 0:
        return "a program built with -fsanitize=address,undefined does not run here"
    return ""


def _compile(export: ExportResult) -> Driver:
    real_max = "FLT_MAX" if export.precision == "float" else "DBL_MAX"
    text = (DRIVER_C.replace("${prefix}", export.prefix).replace("${PREFIX}", export.prefix.upper())
            .replace("${real}", export.precision).replace("${REAL_MAX}", real_max))
    src = export.out_dir / "hostile_driver.c"
    src.write_text(text)
    exe = export.out_dir / "hostile_driver"
    cmd = strict_command(["gcc"], SANITIZE_FLAGS, export, [src, export.source], exe, link=True)
    rec = run_compiler(cmd, "gcc")
    assert rec.ok, f"sanitizer build of {export.source.name} failed: {rec.stderr[:2000]}"
    return Driver(export, exe)


@pytest.fixture(scope="module")
def problem():
    return load_problem(TINY)


@pytest.fixture(scope="module")
def drivers(problem, tmp_path_factory):
    """``(name, precision) -> Driver`` for every controller, and ``("ff-unlimited", precision)``:
    ``ff`` exported with the largest finite input limit, i.e. only non-finite inputs rejected."""
    root = tmp_path_factory.mktemp("hostile")
    reason = _sanitizers_available(root)
    if reason:
        pytest.skip(f"sanitizers unavailable: {reason}")
    exports = {}
    for name in CONTROLLERS:
        for prec in PRECISIONS:
            exports[name, prec] = codegen(problem, name, precision=prec,
                                          out_dir=root / f"{name}_{prec}").export
    ff = build_controller(problem, "ff")
    for prec in PRECISIONS:
        exports["ff-unlimited", prec] = export_controller(
            ff.function(), ff.param_vector(), ff.init(), "ffu", root / f"ffu_{prec}", prec,
            problem.actuator.u_min_V, problem.actuator.u_max_V, Ts_s=problem.Ts_s,
            input_limit_m=float(np.finfo(_DTYPE[prec]).max))
    with ThreadPoolExecutor(max_workers=2) as pool:  # the compiles are subprocesses
        return dict(zip(exports, pool.map(_compile, exports.values())))


def _normal_inputs(problem, n: int = N_STEPS, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The problem's reference (m) and a measurement lagging two samples, 0.9 of it, with 1 nm of
    noise (m): a tracking error that changes sign, as in closed loop."""
    r = np.asarray(problem.reference_m(), dtype=float)[:n]
    rng = np.random.default_rng(seed)
    y = 0.9 * np.concatenate([[0.0, 0.0], r[:-2]]) + 1e-9 * rng.standard_normal(r.size)
    return r, y


def _hostile_values(precision: str, limit_m: float) -> np.ndarray:
    """Hostile samples in the module's precision (m)."""
    dt = _DTYPE[precision]
    fi = np.finfo(dt)
    lim = dt(limit_m)
    beyond = np.nextafter(lim, dt(np.inf))
    snan = (np.array([0x7FA00000], np.uint32).view(np.float32)[0] if precision == "float"
            else np.array([0x7FF4000000000000], np.uint64).view(np.float64)[0])
    vals = [np.nan, -np.nan, snan, np.inf, -np.inf, 1e30, -1e30, 1e38, -1e38,
            fi.max, -fi.max, fi.smallest_subnormal, -fi.smallest_subnormal, fi.tiny / 2,
            1e-40, -1e-40, beyond, -beyond, lim, -lim]
    if precision == "double":
        vals += [1e300, -1e300, 1e-310, -1e-310]
    with np.errstate(over="ignore"):
        out = np.array(vals, dtype=dt)
    out[2] = snan  # keep the signalling NaN's bit pattern
    return out


def _undisturbed(r: np.ndarray, y: np.ndarray, export: ExportResult):
    """The run's normal samples as the module takes them, and which steps it rejects.

    Returns
    -------
    r_m, y_m : numpy.ndarray
        The accepted samples in order, subnormals as zeros of their sign (m).
    rejected : numpy.ndarray of bool
        Steps whose ``r`` or ``y`` is NaN, infinite or beyond the input limit.
    """
    dt = _DTYPE[export.precision]
    with np.errstate(over="ignore"):
        r, y = r.astype(dt), y.astype(dt)
    lim, tiny = dt(export.input_limit_m), np.finfo(dt).tiny
    with np.errstate(invalid="ignore"):
        rejected = ~((np.abs(r) <= lim) & (np.abs(y) <= lim))
        r_ok, y_ok = r[~rejected], y[~rejected]
        r_ok = np.where(np.abs(r_ok) < tiny, r_ok * 0, r_ok)
        y_ok = np.where(np.abs(y_ok) < tiny, y_ok * 0, y_ok)
    return r_ok, y_ok, rejected


def _bursts(problem, values: np.ndarray, rng) -> list[tuple[np.ndarray, np.ndarray]]:
    """The normal inputs with hostile bursts: each value in r, in y and in both; every value
    alternating with normal samples; a burst from the first step; random scatterings."""
    dt = values.dtype  # in the module's precision, so NaN payloads reach the C unchanged
    r0, y0 = (a.astype(dt) for a in _normal_inputs(problem))
    burst = slice(BURST_START, BURST_START + BURST_STEPS)
    out = []
    for v in values:
        for where in ("r", "y", "ry"):
            r, y = r0.copy(), y0.copy()
            if "r" in where:
                r[burst] = v
            if "y" in where:
                y[burst] = v
            out.append((r, y))
    r, y = r0.copy(), y0.copy()
    for j, k in enumerate(range(BURST_START, BURST_START + 3 * len(values), 3)):
        (r if j % 2 == 0 else y)[k] = values[j % len(values)]
        if j % 5 == 4:
            r[k + 1] = y[k + 1] = values[(j + 3) % len(values)]
    out.append((r, y))
    r, y = r0.copy(), y0.copy()
    r[:BURST_STEPS] = values[0]
    y[:BURST_STEPS] = values[3]
    out.append((r, y))
    lo, hi = problem.sensor.range_min_m, problem.sensor.range_max_m
    for i in range(N_RANDOM):
        if i % 2:
            r, y = r0.copy(), y0.copy()
        else:  # jumps across the whole sensor range at every step
            r, y = rng.uniform(lo, hi, N_STEPS).astype(dt), rng.uniform(lo, hi, N_STEPS).astype(dt)
        for arr in (r, y):
            hit = rng.random(N_STEPS) < P_HOSTILE
            arr[hit] = rng.choice(values, int(hit.sum()))
        out.append((r, y))
    return out


def _check_run(rows: np.ndarray, clean_rows: np.ndarray, rejected: np.ndarray,
               export: ExportResult) -> list[str]:
    """Problems of one disturbed run against its undisturbed run (empty if none)."""
    u, n_rej, n_reset, finite = rows.T
    bad = []
    if not np.all(np.isfinite(u)):
        bad.append(f"non-finite output at step {int(np.flatnonzero(~np.isfinite(u))[0])}")
    out = ~((u >= export.u_min_V) & (u <= export.u_max_V))
    if np.any(out):
        k = int(np.flatnonzero(out)[0])
        bad.append(f"output {u[k]} V outside [{export.u_min_V}, {export.u_max_V}] V at step {k}")
    if not np.all(finite == 1):
        bad.append(f"non-finite state at step {int(np.flatnonzero(finite != 1)[0])}")
    # accepted steps: the undisturbed run's outputs, from the first normal step on (bound 0)
    u_acc, u_clean = u[~rejected], clean_rows[:, 0]
    if not np.array_equal(u_acc, u_clean):
        i = int(np.flatnonzero(u_acc != u_clean)[0])
        k = int(np.flatnonzero(~rejected)[i])
        first = int(np.flatnonzero(rejected)[0]) if rejected.any() else -1
        bad.append(f"step {k} (first rejected step {first}): {u[k]!r} V, undisturbed run "
                   f"{u_clean[i]!r} V")
    # rejected steps: the previous output held (the safe 0 V before a first valid step)
    u_prev = np.concatenate([[min(max(0.0, export.u_min_V), export.u_max_V)], u[:-1]])
    if not np.array_equal(u[rejected], u_prev[rejected]):
        bad.append("a rejected step does not hold the previous output")
    if not np.array_equal(n_rej, np.cumsum(rejected)):
        bad.append(f"n_rejected {int(n_rej[-1])} for {int(rejected.sum())} rejected inputs")
    if np.any(n_reset != 0) or np.any(clean_rows[:, 2] != 0):
        bad.append("state reset with inputs in range")
    return bad


@pytest.mark.parametrize("prec", PRECISIONS)
@pytest.mark.parametrize("name", CONTROLLERS)
def test_hostile_bursts_and_random_sequences_recover(drivers, problem, name, prec):
    drv = drivers[name, prec]
    values = _hostile_values(prec, drv.export.input_limit_m)
    seqs = _bursts(problem, values, np.random.default_rng(CONTROLLERS.index(name)))
    cleans = [_undisturbed(r, y, drv.export) for r, y in seqs]
    rows = drv.run(seqs + [(r, y) for r, y, _ in cleans], "hostile")
    problems = []
    for i, (rej_rows, clean_rows, (_, _, rejected)) in enumerate(
            zip(rows[: len(seqs)], rows[len(seqs):], cleans)):
        problems += [f"sequence {i}: {p}" for p in
                     _check_run(rej_rows, clean_rows, rejected, drv.export)]
        if len(problems) > 5:
            break
    assert not problems, f"{name} ({prec}): " + "; ".join(problems[:6])
    assert sum(int(rej.sum()) for _, _, rej in cleans) > 0  # the hostile samples were there


@pytest.mark.parametrize("prec, huge_m", [("float", 1e30), ("double", 1e300)])
def test_overflowing_state_is_reset(drivers, problem, prec, huge_m):
    # ff without an input limit accepts one huge reference sample into its history: once the
    # sample reaches the stencils' far end every step overflows and is rejected; the reset after
    # RESET_AFTER of them restores the outputs.  Bound: the history length plus RESET_AFTER.
    drv = drivers["ff-unlimited", prec]
    history = build_controller(problem, "ff").buffer_length
    r, y = _normal_inputs(problem)
    k_bad = BURST_START
    r[k_bad] = huge_m
    (rows,) = drv.run([(r, y)], "reset")
    u, n_rej, n_reset, finite = rows.T
    assert np.all(np.isfinite(u)) and np.all(finite == 1)
    assert np.all((u >= drv.export.u_min_V) & (u <= drv.export.u_max_V))
    rejected = np.flatnonzero(np.diff(np.concatenate([[0.0], n_rej])))
    resets = np.flatnonzero(np.diff(np.concatenate([[0.0], n_reset])))
    assert resets.size == 1 and rejected.size == RESET_AFTER, (rejected, resets)
    k_first, k_reset = int(rejected[0]), int(resets[0])
    assert k_bad <= k_first <= k_bad + history
    np.testing.assert_array_equal(rejected, np.arange(k_first, k_first + RESET_AFTER))
    assert k_reset == rejected[-1]  # at most history + RESET_AFTER steps after the sample
    assert np.all(u[k_first : k_reset + 1] == u[k_first - 1])  # held while rejected
    (fresh,) = drv.run([(r[k_reset + 1 :], y[k_reset + 1 :])], "fresh")
    np.testing.assert_array_equal(u[k_reset + 1 :], fresh[:, 0])
