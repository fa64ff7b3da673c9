"""CasADi functions compiled to machine code, cached on disk.

A closed loop of 10^5 steps, an identification record or a tuning objective is a CasADi function
evaluated many times; CasADi's virtual machine spends most of that time on per-operation
dispatch, so compiling the generated C with the system compiler is 5-15x faster.  The same
expression graph is evaluated either way (IEEE arithmetic, no fast-math), so compiled and
interpreted functions give the same numbers.

:func:`compile_function` generates the C source of a function, names the shared library by the
sha256 of that source, of the compiler and of its flags, and keeps it in :func:`cache_root`
``/jit``: an unchanged function loads in milliseconds in the next process.  The library is
written under a temporary name and renamed, so concurrent processes never load half a file.

Where things live: :func:`cache_root` is ``$STUDIO_CACHE_DIR`` if set, else
``$XDG_CACHE_HOME/piezo-studio``, else ``~/.cache/piezo-studio``; the compiled functions are in
its ``jit/``, the design flow's stage cache in its ``flow/``.  Deleting it is always safe.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

from studio.errors import StudioError
from studio.interrupts import raise_if_signalled

__all__ = ["cache_root", "compiler", "compile_function", "build_library", "library_key",
           "generated_source",
           "threads", "CompileError", "DEFAULT_FLAGS"]

#: ``-O1``: measured 3 s to compile the identification's sensitivity step against 10-17 s at
#: ``-O2``, for the same run time within 10 %
DEFAULT_FLAGS = ("-O1",)

_LOADED: dict[str, ca.Function] = {}


class CompileError(StudioError):
    """No C compiler, or the compiler failed, where compiled code was required."""


def cache_root() -> Path:
    """The studio's cache directory (see the module docstring)."""
    env = os.environ.get("STUDIO_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "piezo-studio"


def compiler() -> str | None:
    """The C compiler: ``$CC``, else the first of gcc, cc, clang on the PATH (None: none)."""
    for cc in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def threads(requested: int | None = None) -> int:
    """Threads for scenario-parallel evaluation: ``requested``, else ``$STUDIO_THREADS``, else
    the cores this process may use."""
    if requested is not None:
        return max(1, int(requested))
    env = os.environ.get("STUDIO_THREADS")
    if env and env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _jit_dir() -> Path:
    d = cache_root() / "jit"
    try:
        d.mkdir(parents=True, exist_ok=True)
        return d
    except OSError:  # a read-only home: a private directory still avoids recompiling here
        d = Path(tempfile.gettempdir()) / f"piezo-studio-jit-{os.getuid()}"
        d.mkdir(parents=True, exist_ok=True)
        return d


def compile_function(fn: ca.Function, jit="auto", flags=DEFAULT_FLAGS) -> ca.Function:
    """``fn`` compiled to a shared library (cached on disk), or ``fn`` itself.

    Parameters
    ----------
    fn : casadi.Function
        An SX or MX function without free variables.
    jit : {"auto", True, False}
        "auto": compile when a C compiler is found, else return ``fn``; True: compile or raise
        :class:`CompileError`; False: return ``fn``.
    flags : sequence of str
        Compiler flags (optimisation level; never fast-math, which would change the numbers).

    Returns
    -------
    casadi.Function
        Same name, inputs and outputs as ``fn``.

    Raises
    ------
    CompileError
        With ``jit=True``: no compiler, or it failed (the message carries its first error line).
    KeyboardInterrupt
        Ctrl-C during compilation, or a compiler killed by a signal, is never taken for a failed
        compile (:func:`studio.interrupts.raise_if_signalled`); with ``jit="auto"`` it would
        otherwise fall back to the interpreter and carry on.
    """
    if jit is False:
        return fn
    cc = compiler()
    if cc is None:
        if jit is True:
            raise CompileError("no C compiler found; install gcc or set CC")
        return fn
    name = fn.name()
    src = generated_source(fn)
    key = library_key(src, cc, flags)
    if key in _LOADED:
        return _LOADED[key]
    lib = build_library(name, src, flags, required=jit is True, key=key)
    if lib is None:
        return fn
    out = ca.external(name, str(lib))
    _LOADED[key] = out
    return out


def generated_source(fn: ca.Function) -> bytes:
    """CasADi's generated C of ``fn`` (no header; the function under its own name)."""
    with tempfile.TemporaryDirectory(prefix="studio-cg-") as tmp:
        gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        return (Path(tmp) / f"{fn.name()}.c").read_bytes()


def library_key(src: bytes, cc: str, flags) -> str:
    """The cache key of a shared library: sha256 of its C source, the compiler and its flags."""
    h = hashlib.sha256(src)
    h.update("\0".join([cc, *flags]).encode())
    return h.hexdigest()[:24]


def build_library(name: str, src: bytes, flags=DEFAULT_FLAGS, *, required: bool = True,
                  key: str | None = None) -> Path | None:
    """The shared library compiled from the C source ``src``, from the cache or built into it.

    Parameters
    ----------
    name : str
        Stem of the library's file name (``<name>_<key>.so``).
    src : bytes
        C source.
    flags : sequence of str
        Compiler flags (never fast-math).
    required : bool
        True: raise :class:`CompileError` when there is no compiler or it fails; False: return
        None then.
    key : str, optional
        :func:`library_key` of the source (computed if not given).

    Returns
    -------
    pathlib.Path or None
    """
    cc = compiler()
    if cc is None:
        if required:
            raise CompileError("no C compiler found; install gcc or set CC")
        return None
    key = key or library_key(src, cc, flags)
    cache = _jit_dir()
    lib = cache / f"{name}_{key}.so"
    if lib.exists():
        return lib
    with tempfile.TemporaryDirectory(prefix="studio-cc-") as tmp:
        src_path = Path(tmp) / f"{name}.c"
        src_path.write_bytes(src)
        tmp_lib = cache / f".{lib.name}.{os.getpid()}.tmp"
        cmd = [cc, *flags, "-shared", "-fPIC", "-o", str(tmp_lib), str(src_path), "-lm"]
        try:
            # the compiler's own temporary files (cc1's .s, the assembler's .o) go into this
            # directory too, which is removed whatever happens: a compiler killed by a signal
            # leaves nothing in the user's TMPDIR
            proc = subprocess.run(cmd, capture_output=True, text=True,
                                  env=dict(os.environ, TMPDIR=tmp))
            # the compiler shares the terminal's process group: a Ctrl-C kills it too, and that
            # is a stop, not a failed compile to fall back from
            raise_if_signalled(proc.returncode)
            message = (proc.stderr.strip().splitlines() or ["(no message)"])[0]
            failed = proc.returncode != 0
        except OSError as exc:  # the compiler could not be started
            message, failed = str(exc), True
        except BaseException:
            tmp_lib.unlink(missing_ok=True)
            raise
        if failed:
            tmp_lib.unlink(missing_ok=True)
            if required:
                raise CompileError(f"compiling {name} with {cc} failed: {message[:200]}")
            return None
        os.replace(tmp_lib, lib)
    return lib
