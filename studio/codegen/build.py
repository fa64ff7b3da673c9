"""Compile an exported controller: strict host builds, shared library, sanitizers, cross build.

Every build of the module uses :data:`STRICT_FLAGS` (C89, pedantic, all warnings as errors,
``-Wdouble-promotion -Wfloat-conversion -Wvla``), so a warning anywhere is a failed build.
Compilers are found on ``PATH``; what is absent is skipped with a reason, never silently.

Tools: ``gcc`` (required), ``clang`` (optional), ``arm-none-eabi-gcc`` or ``zig`` (optional, for
the Cortex-M4 single-precision check).  On Debian/Ubuntu:
``apt-get install -y clang gcc-arm-none-eabi libnewlib-arm-none-eabi``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from studio.codegen.errors import BuildError
from studio.codegen.export import ExportResult
from studio.interrupts import STOP_SIGNALS, raise_if_signalled

#: Warnings that make any build of the module fail.
STRICT_FLAGS: tuple[str, ...] = (
    "-std=c89",
    "-pedantic",
    "-Wall",
    "-Wextra",
    "-Werror",
    "-Wdouble-promotion",
    "-Wfloat-conversion",
    "-Wvla",
)
#: Optimisation levels every host compiler builds the module at (some warnings, such as
#: -Wmaybe-uninitialized, appear only with optimisation).
OPT_LEVELS: tuple[str, ...] = ("-O0", "-O2")
#: AddressSanitizer and UndefinedBehaviorSanitizer; any report aborts the run.
SANITIZE_FLAGS: tuple[str, ...] = (
    "-fsanitize=address,undefined",
    "-fno-omit-frame-pointer",
    "-fno-sanitize-recover=all",
    "-g",
    "-O1",
)
#: Cortex-M4 with the single-precision FPU: double arithmetic becomes __aeabi_d* calls there.
ARM_FLAGS: tuple[str, ...] = ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16")
#: The same target with zig cc.  The musl target only supplies <math.h> (zig has no libc headers
#: for freestanding); "+vfp4d16sp" enables the single-precision FPU, which "-mfpu" does not in zig.
ZIG_ARM_FLAGS: tuple[str, ...] = ("-target", "thumb-linux-musleabihf", "-mcpu=cortex_m4+vfp4d16sp")

_TIMEOUT_S = 120


@dataclass(frozen=True)
class CompileRecord:
    """One compiler invocation.

    Attributes
    ----------
    compiler : str
        Tool name (``"gcc"``, ``"clang"``, ``"arm-none-eabi-gcc"``, ``"zig cc"``).
    command : tuple of str
        The full command line.
    returncode : int
        Exit status (0 = success).
    stderr : str
        Diagnostics (empty for a clean strict build).
    """

    compiler: str
    command: tuple[str, ...]
    returncode: int
    stderr: str

    @property
    def ok(self) -> bool:
        """True if the command succeeded without diagnostics."""
        return self.returncode == 0 and not self.stderr.strip()

    def to_dict(self) -> dict:
        return {"compiler": self.compiler, "command": " ".join(self.command),
                "ok": self.ok, "stderr": self.stderr}


@dataclass(frozen=True)
class SanitizerResult:
    """A run of the harness built with ASan and UBSan.

    Attributes
    ----------
    ok : bool
        True if the run exited with 0 and reported nothing.
    skipped : bool
        True if the sanitizer runtime is unavailable.
    reason : str
        Why it was skipped or failed.
    stderr : str
        The run's diagnostics.
    n_steps : int
        Lines processed.
    """

    ok: bool
    skipped: bool = False
    reason: str = ""
    stderr: str = ""
    n_steps: int = 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class CrossResult:
    """The 32-bit hard-float embedded build of the module.

    Attributes
    ----------
    skipped : bool
        True if no cross compiler was found.
    reason : str
        Why it was skipped.
    compile : CompileRecord or None
        The cross compilation.
    object_path : pathlib.Path or None
        The object file.
    symbols : tuple of str
        Undefined symbols of the object (what it needs from the runtime).
    double_helpers : tuple of str
        ``__aeabi_d*`` software double routines among them (must be empty for float).
    double_math : tuple of str
        Double math functions among them (``sqrt`` instead of ``sqrtf``).
    soft_float : tuple of str
        ``__aeabi_f*`` software single-precision routines: present only if the FPU is not in use,
        i.e. the target flags are wrong (must be empty).
    """

    skipped: bool
    reason: str = ""
    compile: CompileRecord | None = None
    object_path: Path | None = None
    symbols: tuple[str, ...] = ()
    double_helpers: tuple[str, ...] = ()
    double_math: tuple[str, ...] = ()
    soft_float: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True if it built on the FPU and uses no double routine (for float builds)."""
        return (not self.skipped and self.compile is not None and self.compile.ok
                and not self.double_helpers and not self.double_math and not self.soft_float)

    def to_dict(self) -> dict:
        return {"skipped": self.skipped, "reason": self.reason,
                "compile": None if self.compile is None else self.compile.to_dict(),
                "symbols": list(self.symbols), "double_helpers": list(self.double_helpers),
                "double_math": list(self.double_math), "soft_float": list(self.soft_float)}


@dataclass(frozen=True)
class HarnessRun:
    """Output of the host harness.

    Attributes
    ----------
    u_V : numpy.ndarray
        One voltage in V per input line.
    returncode : int
        Exit status.
    stderr : str
        Diagnostics.
    """

    u_V: np.ndarray = field(repr=False)
    returncode: int
    stderr: str


# -- tool discovery -------------------------------------------------------------------------------
def find_host_compilers() -> list[str]:
    """Host C compilers on ``PATH`` among ``gcc`` and ``clang``.

    Returns
    -------
    list of str
        Names found, gcc first.
    """
    return [c for c in ("gcc", "clang") if shutil.which(c)]


def find_cross_compiler() -> tuple[list[str], str, tuple[str, ...]] | None:
    """The Cortex-M4 cross compiler, if any.

    Returns
    -------
    tuple or None
        ``(command prefix, display name, target flags)``: ``arm-none-eabi-gcc`` if on ``PATH``,
        else ``zig cc`` (from ``PATH`` or the ``ziglang`` Python package), else None.
    """
    if shutil.which("arm-none-eabi-gcc"):
        return ["arm-none-eabi-gcc"], "arm-none-eabi-gcc", ARM_FLAGS
    if shutil.which("zig"):
        return ["zig", "cc"], "zig cc", ZIG_ARM_FLAGS
    try:
        import ziglang  # noqa: F401  (pip install ziglang)
    except ImportError:
        return None
    import sys

    return [sys.executable, "-m", "ziglang", "cc"], "zig cc", ZIG_ARM_FLAGS


def _find_nm() -> list[str] | None:
    for tool in ("arm-none-eabi-nm", "llvm-nm", "nm"):
        if shutil.which(tool):
            return [tool]
    return None


def _require(compiler: str) -> None:
    if shutil.which(compiler) is None:
        raise BuildError(f"C compiler '{compiler}' not found on PATH; install it (e.g. apt-get "
                         f"install -y {compiler})")


def build_directory(export: ExportResult, build_dir: Path | None = None) -> Path:
    """``build_dir`` (default ``<out_dir>/build`` of the export), created if needed."""
    path = Path(build_dir) if build_dir is not None else export.out_dir / "build"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _prepared(build_dir: Path, compiler: str) -> Path:
    _require(compiler)
    build_dir = Path(build_dir)
    build_dir.mkdir(parents=True, exist_ok=True)
    return build_dir


def strict_command(tool: list[str], flags, export: ExportResult, sources, output: Path,
                   link: bool = False) -> list[str]:
    """A compiler command line with :data:`STRICT_FLAGS` and the module's directory included.

    Parameters
    ----------
    tool : list of str
        The compiler command (``["gcc"]``, ``["zig", "cc"]``).
    flags : sequence of str
        Flags after the strict ones (optimisation, target, sanitizers).
    export : ExportResult
        The exported module (its directory is ``-I``).
    sources : sequence of pathlib.Path
        C files; one for an object (``link=False``, compiled with ``-c``).
    output : pathlib.Path
        The object, executable or library.
    link : bool
        Link an executable or library (with ``-lm``) instead of compiling one object.

    Returns
    -------
    list of str
        ``tool STRICT_FLAGS flags -I <out_dir> [-c] sources -o output [-lm]``.
    """
    return [*tool, *STRICT_FLAGS, *flags, "-I", str(export.out_dir),
            *([] if link else ["-c"]), *(str(s) for s in sources), "-o", str(output),
            *(["-lm"] if link else [])]


# -- running --------------------------------------------------------------------------------------
def run_compiler(command: list[str], name: str, cwd: Path | None = None) -> CompileRecord:
    """Run one compiler command.

    Parameters
    ----------
    command : list of str
        Full command line.
    name : str
        Tool name for the record.
    cwd : pathlib.Path, optional
        Working directory.

    Returns
    -------
    CompileRecord
        Exit status and diagnostics (no exception on failure).
    """
    proc = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=_TIMEOUT_S)
    # a compiler stopped by Ctrl-C or SIGTERM is a stop request, not a diagnostic to record
    raise_if_signalled(proc.returncode, only=STOP_SIGNALS)
    return CompileRecord(name, tuple(command), proc.returncode, proc.stderr)


def _checked(rec: CompileRecord, what: str) -> CompileRecord:
    if not rec.ok:
        first = next((ln for ln in rec.stderr.splitlines() if ln.strip()), "no diagnostics")
        raise BuildError(f"{what} failed with {rec.compiler}: {first}")
    return rec


def compile_module(
    export: ExportResult,
    build_dir: Path,
    compiler: str = "gcc",
    opt: str = "-O2",
    extra_flags: tuple[str, ...] = (),
) -> CompileRecord:
    """Compile ``<prefix>.c`` to an object with the strict flags.

    Parameters
    ----------
    export : ExportResult
        The exported module.
    build_dir : pathlib.Path
        Where the object goes.
    compiler : str, optional
        ``"gcc"`` or ``"clang"``.
    opt : str, optional
        Optimisation flag.
    extra_flags : tuple of str, optional
        Appended to the command.

    Returns
    -------
    CompileRecord
        The invocation (check ``.ok``).
    """
    build_dir = _prepared(build_dir, compiler)
    obj = build_dir / f"{export.prefix}_{compiler}{opt}.o"
    return run_compiler(strict_command([compiler], [opt, *extra_flags], export, [export.source],
                                       obj), compiler)


def build_harness(
    export: ExportResult,
    build_dir: Path,
    compiler: str = "gcc",
    sanitize: bool = False,
    opt: str = "-O2",
) -> Path:
    """Build the host harness ``main.c`` with the module into an executable.

    Parameters
    ----------
    export : ExportResult
        The exported module.
    build_dir : pathlib.Path
        Output directory.
    compiler : str, optional
        ``"gcc"`` or ``"clang"``.
    sanitize : bool, optional
        Build with :data:`SANITIZE_FLAGS` instead of ``opt``.
    opt : str, optional
        Optimisation flag (``-g`` is always added, for callgrind's symbols).

    Returns
    -------
    pathlib.Path
        The executable.

    Raises
    ------
    BuildError
        If compiling or linking fails or prints a diagnostic.
    """
    build_dir = _prepared(build_dir, compiler)
    tag = f"{compiler}_{'san' if sanitize else opt.lstrip('-')}"
    exe = build_dir / f"{export.prefix}_harness_{tag}"
    flags = list(SANITIZE_FLAGS) if sanitize else [opt, "-g"]
    cmd = strict_command([compiler], flags, export, [export.harness, export.source], exe,
                         link=True)
    _checked(run_compiler(cmd, compiler), f"harness build of {export.source.name}")
    return exe


def _sil_glue(export: ExportResult, build_dir: Path) -> Path:
    text = resources.files("studio.codegen").joinpath("templates", "sil_glue.c.in").read_text()
    path = build_dir / f"{export.prefix}_sil_glue.c"
    path.write_text(text.replace("${prefix}", export.prefix))
    return path


def build_shared_library(export: ExportResult, build_dir: Path, compiler: str = "gcc") -> Path:
    """Build the module as a shared library for software-in-the-loop use from Python.

    Parameters
    ----------
    export : ExportResult
        The exported module.
    build_dir : pathlib.Path
        Output directory.
    compiler : str, optional
        ``"gcc"`` or ``"clang"``.

    Returns
    -------
    pathlib.Path
        The library; its name carries a hash of the sources, because a process cannot reload a
        changed library under the same path.

    Raises
    ------
    BuildError
        If the build fails or prints a diagnostic.
    """
    build_dir = _prepared(build_dir, compiler)
    glue = _sil_glue(export, build_dir)
    digest = hashlib.sha1(
        export.source.read_bytes() + export.header.read_bytes() + compiler.encode()
    ).hexdigest()[:12]
    lib = build_dir / f"lib{export.prefix}_{export.precision}_{digest}.so"
    if not lib.exists():
        cmd = strict_command([compiler], ["-O2", "-fPIC", "-shared"], export,
                             [export.source, glue], lib, link=True)
        _checked(run_compiler(cmd, compiler), f"shared-library build of {export.source.name}")
    return lib


def write_inputs(path: Path, r_m: np.ndarray, y_m: np.ndarray) -> Path:
    """Write a harness input file: one line ``r y`` (m) per step, exact decimal round trip.

    Parameters
    ----------
    path : pathlib.Path
        File to write.
    r_m, y_m : numpy.ndarray
        Reference and measurement in m, same length (NaN and inf allowed).

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    r_m, y_m = pair_inputs(r_m, y_m)
    path = Path(path)
    path.write_text("".join(f"{r!r} {y!r}\n" for r, y in zip(r_m.tolist(), y_m.tolist())))
    return path


def pair_inputs(r_m, y_m) -> tuple[np.ndarray, np.ndarray]:
    """Reference and measurement (m, one per step) as 1-D float arrays; BuildError if their
    lengths differ."""
    r_m = np.asarray(r_m, dtype=float).ravel()
    y_m = np.asarray(y_m, dtype=float).ravel()
    if r_m.shape != y_m.shape:
        raise BuildError(f"r_m has {r_m.size} samples but y_m has {y_m.size}; give one each step")
    return r_m, y_m


def run_harness(
    executable: Path, input_file: Path, env: dict | None = None, check: bool = True
) -> HarnessRun:
    """Run the harness on an input file.

    Parameters
    ----------
    executable : pathlib.Path
        Harness built by :func:`build_harness`.
    input_file : pathlib.Path
        Lines ``r y`` (see :func:`write_inputs`).
    env : dict, optional
        Extra environment variables.
    check : bool, optional
        Raise :class:`BuildError` on a non-zero exit.

    Returns
    -------
    HarnessRun
        Voltages in V, exit status, diagnostics.
    """
    full_env = dict(os.environ, **(env or {}))
    with open(input_file) as fin:
        proc = subprocess.run([str(executable)], stdin=fin, capture_output=True, text=True,
                              env=full_env, timeout=_TIMEOUT_S)
    # only the stop signals: a sanitizer's abort is a result of the check
    raise_if_signalled(proc.returncode, only=STOP_SIGNALS)
    if check and proc.returncode != 0:
        raise BuildError(f"harness {Path(executable).name} exited with {proc.returncode}: "
                         f"{proc.stderr.strip().splitlines()[:1]}")
    u = np.array([float(t) for t in proc.stdout.split()], dtype=float)
    return HarnessRun(u, proc.returncode, proc.stderr)


def sanitizer_check(
    export: ExportResult, r_m, y_m, build_dir: Path, compiler: str = "gcc"
) -> SanitizerResult:
    """Run the harness built with ``-fsanitize=address,undefined`` on an input sequence.

    Parameters
    ----------
    export : ExportResult
        The exported module.
    r_m, y_m : array_like
        Inputs in m (include NaN/inf to exercise the rejection path).
    build_dir : pathlib.Path
        Output directory.
    compiler : str, optional
        ``"gcc"`` or ``"clang"``.

    Returns
    -------
    SanitizerResult
        ``ok`` if the run exited cleanly with no report; ``skipped`` if the compiler lacks the
        sanitizer runtime.
    """
    build_dir = Path(build_dir)
    try:
        exe = build_harness(export, build_dir, compiler, sanitize=True)
    except BuildError as err:
        if re.search(r"cannot find .*(asan|ubsan)|libasan|libubsan", str(err)):
            return SanitizerResult(ok=False, skipped=True,
                                   reason=f"{compiler} has no sanitizer runtime: {err}")
        raise
    inputs = write_inputs(build_dir / f"{export.prefix}_sanitize_inputs.txt", r_m, y_m)
    env = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0:halt_on_error=1",
           "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}
    run = run_harness(exe, inputs, env=env, check=False)
    reported = re.search(r"runtime error|AddressSanitizer|LeakSanitizer|UndefinedBehavior",
                         run.stderr)
    n = len(np.atleast_1d(np.asarray(r_m)))
    ok = run.returncode == 0 and reported is None and run.u_V.size == n
    reason = "" if ok else (
        f"exit {run.returncode}, {run.u_V.size}/{n} outputs"
        + (f", report: {reported.group(0)}" if reported else "")
    )
    return SanitizerResult(ok=ok, reason=reason, stderr=run.stderr, n_steps=int(run.u_V.size))


_DOUBLE_MATH = re.compile(
    r"^(sqrt|fabs|exp|log|log10|sin|cos|tan|asin|acos|atan|atan2|sinh|cosh|tanh|floor|ceil|pow|"
    r"fmod|erf|erfc|hypot|log1p|expm1|asinh|acosh|atanh|copysign|remainder|fmin|fmax|cbrt|"
    r"round|trunc)$"
)


def cross_compile(export: ExportResult, build_dir: Path) -> CrossResult:
    """Compile the module for a Cortex-M4 with single-precision FPU and list its double helpers.

    On that target the FPU has no double instructions, so any double arithmetic left in the
    module shows up as a call to an ``__aeabi_d*`` routine (or a double libm function); a float
    build must have none.

    Parameters
    ----------
    export : ExportResult
        The exported module.
    build_dir : pathlib.Path
        Output directory.

    Returns
    -------
    CrossResult
        Skipped with a reason if no cross compiler or ``nm`` is found.
    """
    found = find_cross_compiler()
    if found is None:
        return CrossResult(True, "no cross compiler: install gcc-arm-none-eabi (apt) or "
                                 "ziglang (pip)")
    nm = _find_nm()
    if nm is None:
        return CrossResult(True, "no nm to read the object's symbols (install binutils)")
    cmd_prefix, name, target = found
    build_dir = Path(build_dir)
    build_dir.mkdir(parents=True, exist_ok=True)
    obj = build_dir / f"{export.prefix}_cortex_m4.o"
    rec = run_compiler(strict_command(cmd_prefix, ["-O2", *target], export, [export.source], obj),
                       name)
    if not rec.ok:
        return CrossResult(False, "cross compilation failed", rec, None)
    proc = subprocess.run([*nm, "-u", str(obj)], capture_output=True, text=True,
                          timeout=_TIMEOUT_S)
    if proc.returncode != 0:
        return CrossResult(True, f"{nm[0]} cannot read the ARM object: {proc.stderr.strip()}",
                           rec, obj)
    symbols = tuple(sorted({ln.split()[-1] for ln in proc.stdout.splitlines() if ln.strip()}))
    helpers = tuple(s for s in symbols if s.startswith("__aeabi_d") or s in
                    ("__aeabi_f2d", "__aeabi_l2d", "__aeabi_ul2d", "__aeabi_i2d", "__aeabi_ui2d"))
    dmath = tuple(s for s in symbols if _DOUBLE_MATH.match(s))
    soft = tuple(s for s in symbols if re.match(r"__aeabi_f(add|sub|mul|div|cmp|rsub)", s))
    return CrossResult(False, "", rec, obj, symbols, helpers, dmath, soft)
