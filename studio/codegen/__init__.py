"""C export of controllers for the TMS320C6713 DSP, around CasADi's code generator.

The flow: :func:`export_controller` writes the C module of a controller's CasADi step function;
:func:`verify` compiles it strictly (C89, pedantic, warnings as errors, no double in a float
build), compares it step by step with its model, runs it under ASan+UBSan and cross-compiles it
for a single-precision FPU; :class:`CController` runs the compiled code from Python for
software-in-the-loop simulation; :func:`instructions_per_step` counts its cost with callgrind.
"""

from studio.codegen.build import (
    build_harness,
    build_shared_library,
    cross_compile,
    find_cross_compiler,
    find_host_compilers,
    run_harness,
    sanitizer_check,
    write_inputs,
)
from studio.codegen.callgrind import CallgrindResult, instructions_per_step, valgrind_available
from studio.codegen.errors import BuildError, CodegenError
from studio.codegen.export import ExportResult, export_controller
from studio.codegen.float32_eval import Float32Evaluator, evaluate_float32
from studio.codegen.floatify import find_double_usage, floatify
from studio.codegen.sil import CController, ModelController
from studio.codegen.verify import (
    Comparison,
    VerifyResult,
    compare_open_loop,
    default_inputs,
    verify,
    with_faults,
)

__all__ = [
    "BuildError",
    "CController",
    "CallgrindResult",
    "CodegenError",
    "Comparison",
    "ExportResult",
    "Float32Evaluator",
    "ModelController",
    "VerifyResult",
    "build_harness",
    "build_shared_library",
    "compare_open_loop",
    "cross_compile",
    "default_inputs",
    "evaluate_float32",
    "export_controller",
    "find_cross_compiler",
    "find_double_usage",
    "find_host_compilers",
    "floatify",
    "instructions_per_step",
    "run_harness",
    "sanitizer_check",
    "valgrind_available",
    "verify",
    "with_faults",
    "write_inputs",
]
