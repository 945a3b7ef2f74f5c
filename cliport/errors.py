"""The base class of the library's errors.

Every error class cliport defines derives from :class:`CliportError` and from the built-in
exception it specialises (``ValueError``, ``RuntimeError``, ``FileNotFoundError``, ...), so
``except CliportError`` catches any of them and the existing ``except ValueError`` clauses
keep working. This module depends on the standard library only.
"""
from __future__ import annotations

__all__ = ["CliportError"]


class CliportError(Exception):
    """Base class of every error raised by cliport itself (spec, file, data and backend errors)."""
