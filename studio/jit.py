"""Just-in-time compilation of CasADi functions to machine code.

Compilation takes a second or more but makes a 10^5-step closed loop several times faster, which
dominates tuning and benchmarks.  Without a working C compiler the CasADi virtual machine gives
the same numbers, slower.  The compiler's scratch files go to one temporary directory per process
(removed at exit), never into the working directory.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile

import casadi as ca

_DIR: str | None = None


def _scratch_dir() -> str:
    global _DIR
    if _DIR is None:
        _DIR = tempfile.mkdtemp(prefix="studio-jit-")
        atexit.register(shutil.rmtree, _DIR, True)
    return _DIR


def jit_options(name: str) -> dict:
    """CasADi options that compile a function with the system C compiler (``-O2``), its scratch
    files in this process's temporary directory."""
    return {"jit": True, "compiler": "shell", "jit_name": f"jit_{name}", "jit_temp_suffix": True,
            "jit_options": {"flags": ["-O2"], "verbose": False, "directory": _scratch_dir() + "/"}}


def jit_function(name: str, inputs, outputs, jit: bool = True) -> ca.Function:
    """``casadi.Function(name, inputs, outputs)``, compiled with the system C compiler if ``jit``.

    Falls back to the (identical, slower) virtual machine if compilation fails.
    """
    if jit:
        try:
            return ca.Function(name, inputs, outputs, jit_options(name))
        except RuntimeError:
            pass
    return ca.Function(name, inputs, outputs)
