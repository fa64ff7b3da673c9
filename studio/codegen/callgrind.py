"""Instructions per controller step, counted by valgrind's callgrind on the host harness.

Collection is switched on only inside ``<prefix>_step`` (``--toggle-collect``), so the count
includes the kernel and the libm calls it makes but not the harness's input parsing or
printing.  The count is of x86-64 instructions at ``-O2``: a machine-independent measure of
cost for comparing controllers and spotting regressions, not a C6713 cycle count.  It depends
on the data only through branches (saturation, libm argument ranges), so the same inputs give
the same count on every run.

Requires ``valgrind`` (Debian/Ubuntu: ``apt-get install -y valgrind``).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from studio.codegen.build import build_directory, build_harness, pair_inputs, write_inputs
from studio.codegen.errors import BuildError
from studio.codegen.export import ExportResult
from studio.codegen.verify import default_inputs
from studio.interrupts import STOP_SIGNALS, raise_if_signalled


@dataclass(frozen=True)
class CallgrindResult:
    """Instruction count of the step function.

    Attributes
    ----------
    instructions_per_step : int
        Total instructions inside ``<prefix>_step`` divided by the steps, rounded.
    total_instructions : int
        Instructions inside ``<prefix>_step`` over the whole run.
    n_steps : int
        Steps run.
    function : str
        The function counted.
    """

    instructions_per_step: int
    total_instructions: int
    n_steps: int
    function: str

    def to_dict(self) -> dict:
        return {"instructions_per_step": self.instructions_per_step,
                "total_instructions": self.total_instructions, "n_steps": self.n_steps,
                "function": self.function}


def valgrind_available() -> bool:
    """True if ``valgrind`` is on ``PATH``."""
    return shutil.which("valgrind") is not None


def _total(out_file: Path) -> int:
    text = out_file.read_text()
    m = re.search(r"^totals:\s+(\d+)", text, re.M) or re.search(r"^summary:\s+(\d+)", text, re.M)
    if m is None:
        raise BuildError(f"{out_file.name}: no 'totals:' line in the callgrind output")
    return int(m.group(1))


def instructions_per_step(
    export: ExportResult,
    r_m=None,
    y_m=None,
    build_dir: Path | None = None,
    compiler: str = "gcc",
) -> CallgrindResult:
    """Count the instructions of one controller step with callgrind.

    Parameters
    ----------
    export : ExportResult
        The exported module.
    r_m, y_m : array_like, optional
        Input sequence in m; default :func:`studio.codegen.verify.default_inputs` (400 steps).
    build_dir : pathlib.Path, optional
        Build directory (default ``<out_dir>/build``).
    compiler : str, optional
        Host compiler for the ``-O2`` harness.

    Returns
    -------
    CallgrindResult
        Mean instructions per step over the sequence (an integer), and the total.

    Raises
    ------
    BuildError
        If valgrind is missing, the run fails, or the step function was never entered.
    """
    if not valgrind_available():
        raise BuildError("valgrind not found on PATH; install it (apt-get install -y valgrind)")
    if r_m is None or y_m is None:
        r_m, y_m = default_inputs()
    r_m, y_m = pair_inputs(r_m, y_m)
    if r_m.size == 0:
        raise BuildError("instructions_per_step needs at least one input sample")
    build_dir = build_directory(export, build_dir)
    exe = build_harness(export, build_dir, compiler, opt="-O2")
    inputs = write_inputs(build_dir / f"{export.prefix}_callgrind_inputs.txt", r_m, y_m)
    out_file = build_dir / f"{export.prefix}.callgrind.out"
    func = f"{export.prefix}_step"
    cmd = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out_file}",
           "--collect-atstart=no", f"--toggle-collect={func}", str(exe)]
    with open(inputs) as fin:
        proc = subprocess.run(cmd, stdin=fin, capture_output=True, text=True, timeout=300)
    raise_if_signalled(proc.returncode, only=STOP_SIGNALS)  # a stop, not a failed measurement
    if proc.returncode != 0:
        raise BuildError(f"callgrind run failed ({proc.returncode}): "
                         f"{proc.stderr.strip().splitlines()[-1:]}")
    n_out = len(proc.stdout.split())
    if n_out != r_m.size:
        raise BuildError(f"harness printed {n_out} outputs for {r_m.size} inputs under callgrind")
    total = _total(out_file)
    if total <= 0:
        raise BuildError(f"callgrind counted no instruction inside {func}; was it inlined?")
    return CallgrindResult(int(np.rint(total / r_m.size)), total, int(r_m.size), func)
