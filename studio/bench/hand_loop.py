"""The peer of the simulation benchmark: the generated loop step called from a hand-written C loop.

``studio bench sim`` compares the studio's closed-loop simulation with the fastest way to run
the same arithmetic: CasADi's generated C of ``loop_step`` (the controller, the I/O chain and
the plant step, exactly the code the studio runs) called from a plain C ``for`` loop in a
program of its own, compiled with the same flags, timed inside the program (no Python, no
threads, the state kept in two local buffers, only the four outputs stored).  The program reads
its inputs from a binary file and writes its outputs to one, so the benchmark also checks that
it computes the studio's numbers to the bit.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from studio.interrupts import raise_if_signalled
from studio.numerics.c_loop import C_LOOP_FLAGS
from studio.numerics.compile import CompileError, compiler, generated_source

__all__ = ["run_hand_loop"]

_MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static double now_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec + 1e-9 * t.tv_nsec;
}

static double *read_doubles(FILE *f, long long count) {
  double *p = (double *)malloc(sizeof(double) * (count > 0 ? count : 1));
  if (!p || (long long)fread(p, sizeof(double), count, f) != count) exit(3);
  return p;
}

/* argv: input file, output file, repeats.  Input: n, then w0, r (NR x n, column k at k NR),
   noise (n), dither (2 x n), p_plant, p_ctrl as doubles. */
int main(int argc, char **argv) {
  FILE *f = fopen(argv[1], "rb");
  double nd;
  long long n, k, rep, repeats = atoll(argv[3]);
  double *w0, *r, *noise, *dither, *pp, *pc, *out, best = 1e300;
  double state[2][NW];
  const casadi_real *arg[SZ_ARG];
  casadi_real *res[SZ_RES];
  static casadi_int iw[SZ_IW + 1];
  static casadi_real w[SZ_W + 1];
  if (!f || fread(&nd, sizeof(double), 1, f) != 1) return 2;
  n = (long long)nd;
  w0 = read_doubles(f, NW);
  r = read_doubles(f, NR * n);
  noise = read_doubles(f, n);
  dither = read_doubles(f, 2 * n);
  pp = read_doubles(f, NPP);
  pc = read_doubles(f, NPC);
  fclose(f);
  out = (double *)malloc(sizeof(double) * 4 * n);
  for (rep = 0; rep < repeats; ++rep) {
    double t0 = now_s(), dt;
    const double *s = w0;
    for (k = 0; k < n; ++k) {
      arg[0] = s;
      arg[1] = r + k * NR;
      arg[2] = noise + k;
      arg[3] = dither + 2 * k;
      arg[4] = pp;
      arg[5] = pc;
      res[0] = state[k % 2];
      res[1] = out + 4 * k;
      if (loop_step(arg, res, iw, w, 0)) return 4;
      s = state[k % 2];
    }
    dt = now_s() - t0;
    if (dt < best) best = dt;
  }
  f = fopen(argv[2], "wb");
  if (!f || (long long)fwrite(out, sizeof(double), 4 * n, f) != 4 * n) return 5;
  fclose(f);
  printf("%.9e\n", best);
  return 0;
}
"""


def run_hand_loop(step: ca.Function, args, n: int, repeats: int = 3) -> tuple[float, np.ndarray]:
    """Run ``loop_step`` over ``n`` steps from a hand-written C loop.

    Parameters
    ----------
    step : casadi.Function
        :meth:`studio.simulate.ClosedLoop.step_function` (inputs ``w, r, noise, dither,
        p_plant, p_ctrl``; outputs ``w_next, out``).
    args : sequence of numpy.ndarray
        ``w0 (nw,)``, ``r (nr, n)``, ``noise (n,)``, ``dither (2, n)``, ``p_plant``, ``p_ctrl``.
    n : int
        Steps.
    repeats : int
        Timed repetitions inside the program (the best is returned).

    Returns
    -------
    (float, numpy.ndarray)
        The best wall time of the loop, s, and ``out`` ``(4, n)`` (x, y, u, u_cmd).

    Raises
    ------
    studio.numerics.compile.CompileError
        No C compiler, or it failed.
    """
    cc = compiler()
    if cc is None:
        raise CompileError("no C compiler found; install gcc or set CC")
    if step.name() != "loop_step" or step.n_in() != 6 or step.size1_out(1) != 4:
        raise ValueError("run_hand_loop needs the closed loop's loop_step")
    w0, r, noise, dither, pp, pc = (np.asarray(a, float) for a in args)
    nr = step.size1_in(1)
    defines = {"NW": step.size1_in(0), "NR": nr, "NPP": step.size1_in(4), "NPC": step.size1_in(5),
               "SZ_ARG": step.sz_arg(), "SZ_RES": step.sz_res(), "SZ_IW": step.sz_iw(),
               "SZ_W": step.sz_w()}
    with tempfile.TemporaryDirectory(prefix="studio-hand-") as tmp:
        head = "".join(f"#define {k} {v}\n" for k, v in defines.items())
        main = Path(tmp) / "main.c"
        main.write_text(generated_source(step).decode() + head + _MAIN)
        exe = Path(tmp) / "hand_loop"
        proc = subprocess.run([cc, *C_LOOP_FLAGS, "-o", str(exe), str(main), "-lm"],
                              capture_output=True, text=True, env=dict(os.environ, TMPDIR=tmp))
        raise_if_signalled(proc.returncode)
        if proc.returncode:
            raise CompileError(f"compiling the hand-written loop failed: "
                               f"{(proc.stderr.strip().splitlines() or ['?'])[0][:200]}")
        data = np.concatenate([[float(n)], w0.ravel(), r.reshape(nr, n).T.ravel(),
                               noise.ravel()[:n], dither.reshape(2, n).T.ravel(), pp.ravel(),
                               pc.ravel()])
        fin, fout = Path(tmp) / "in.bin", Path(tmp) / "out.bin"
        data.astype("<f8").tofile(fin)
        proc = subprocess.run([str(exe), str(fin), str(fout), str(int(repeats))],
                              capture_output=True, text=True, timeout=600)
        raise_if_signalled(proc.returncode)
        if proc.returncode:
            raise RuntimeError(f"the hand-written loop failed (exit {proc.returncode})")
        out = np.fromfile(fout, "<f8").reshape(n, 4).T
        return float(proc.stdout.split()[0]), out
