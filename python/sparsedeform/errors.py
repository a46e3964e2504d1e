"""Exception classes of sparsedeform.

Every error the package raises on purpose is a :class:`SparseDeformError`. The Rust core's
error enum maps one-to-one onto these classes (see ``crates/sparsedeform-py``), and the CLI
turns them into a one-line message and a non-zero exit code, never a traceback.
"""

from __future__ import annotations

__all__ = ["SparseDeformError", "InputError", "FormatError", "NumericalError"]


class SparseDeformError(Exception):
    """Base class of every error raised by sparsedeform."""


class InputError(SparseDeformError, ValueError):
    """User data is invalid: wrong shape or topology, NaN, out-of-range or duplicate indices."""


class FormatError(SparseDeformError, ValueError):
    """A file is missing, unreadable, corrupt or not in a format sparsedeform knows."""


class NumericalError(SparseDeformError, ArithmeticError):
    """A numerical step failed (a factorisation that is not positive definite, say)."""
