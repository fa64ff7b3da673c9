"""Errors raised by the C export and its build checks."""

from __future__ import annotations

from studio.errors import StudioError


class CodegenError(StudioError):
    """The controller function cannot be exported as requested (signature, sizes, values)."""


class BuildError(CodegenError):
    """A compiler, linker, sanitizer or generated-code check failed."""
