"""The schema language of spec nodes: annotation markers (``DERIVED``, ``Child``, the
constraints ``Range`` and ``MultipleOf``), the value checker behind ``Registry.validate``, and
:class:`SpecError` with its dotted paths (:func:`join_path`). A component's keyword-only,
annotated constructor arguments are its schema (see :mod:`cliport.registry`).

This module depends on the standard library only.
"""
from __future__ import annotations

import difflib
import inspect
import types
import typing
from dataclasses import dataclass
from typing import Any, Literal, Union

from cliport.errors import CliportError

__all__ = ["SpecError", "Child", "DERIVED", "Option", "Constraint", "Range", "MultipleOf", "join_path",
           "check_value", "type_name", "suggest", "strip_annotated", "check_constraints"]

class SpecError(CliportError, ValueError):
    """A spec is invalid. ``path`` is the dotted path of the offending node or option."""

    def __init__(self, path: str, message: str):
        self.path = path or "<root>"
        self.message = message
        super().__init__(f"{self.path}: {message}")


class _DerivedMarker:
    def __repr__(self) -> str:  # pragma: no cover - cosmetic
        return "DERIVED"


#: Marks a constructor argument whose value the parent derives; see the module docstring.
DERIVED = _DerivedMarker()


@dataclass(frozen=True)
class Child:
    """Marks a constructor argument that is a nested spec for the registry of ``role``."""

    role: str


class Constraint:
    """Base of the constraint markers: ``problem(value)`` says what is wrong, or None."""

    reason: str = ""

    def problem(self, value: Any) -> str | None:  # pragma: no cover - abstract
        raise NotImplementedError

    def describe(self) -> str:  # pragma: no cover - abstract
        raise NotImplementedError

    def _why(self) -> str:
        return f" ({self.reason})" if self.reason else ""


@dataclass(frozen=True)
class Range(Constraint):
    """A number within ``[min, max]`` (either bound may be omitted)."""

    min: float | None = None
    max: float | None = None
    reason: str = ""

    def problem(self, value: Any) -> str | None:
        if self.min is not None and value < self.min:
            return f"must be at least {self.min}{self._why()}, got {value!r}"
        if self.max is not None and value > self.max:
            return f"must be at most {self.max}{self._why()}, got {value!r}"
        return None

    def describe(self) -> str:
        bounds = [f">= {self.min}"] if self.min is not None else []
        return ", ".join(bounds + ([f"<= {self.max}"] if self.max is not None else []))


@dataclass(frozen=True)
class MultipleOf(Constraint):
    """An integer multiple of ``factor``."""

    factor: int
    reason: str = ""

    def problem(self, value: Any) -> str | None:
        if value % self.factor:
            return f"must be a multiple of {self.factor}{self._why()}, got {value!r}"
        return None

    def describe(self) -> str:
        return f"multiple of {self.factor}"


def constraints_of(extras) -> list[Constraint]:
    return [e for e in extras if isinstance(e, Constraint)]


def check_constraints(value: Any, extras, path: str) -> None:
    if value is None:
        return
    for constraint in constraints_of(extras):
        problem = constraint.problem(value)
        if problem is not None:
            raise SpecError(path, problem)


@dataclass
class Option:
    name: str
    annotation: Any
    default: Any
    required: bool
    derived: bool
    child: Child | None

    def describe(self) -> str:
        kind = f"spec of {self.child.role}" if self.child else type_name(self.annotation)
        if self.required:
            return f"{self.name}: {kind} (required)"
        return f"{self.name}: {kind} = {self.default!r}"


def join_path(path: str, name: str | int) -> str:
    """The dotted spec path of ``name`` below ``path``: ``join_path("place", "crop_size")`` is
    ``place.crop_size``, ``join_path("", "goal")`` is ``goal``, ``join_path("sizes", 1)`` is
    ``sizes[1]``. Every error path of the library is built with it."""
    if isinstance(name, int):
        return f"{path}[{name}]"
    return f"{path}.{name}" if path else name


def suggest(word: str, choices) -> str:
    choices = sorted(choices)
    close = difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"{hint} Valid choices: {', '.join(choices) if choices else '(none)'}"


def strip_annotated(annotation):
    if typing.get_origin(annotation) is typing.Annotated:
        args = typing.get_args(annotation)
        return args[0], args[1:]
    return annotation, ()


def type_name(annotation) -> str:
    annotation, extras = strip_annotated(annotation)
    constraints = ", ".join(c.describe() for c in constraints_of(extras))
    if constraints:
        return f"{type_name(annotation)} ({constraints})"
    if annotation is inspect.Parameter.empty:
        return "any"
    origin = typing.get_origin(annotation)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(annotation))
    if origin in (Union, types.UnionType):
        return " | ".join(type_name(a) for a in typing.get_args(annotation))
    if annotation is type(None):
        return "null"
    if origin is not None:
        args = ", ".join(type_name(a) for a in typing.get_args(annotation) if a is not Ellipsis)
        return f"{getattr(origin, '__name__', str(origin))}[{args}]"
    return getattr(annotation, "__name__", str(annotation))


def check_value(value, annotation, path: str):
    """Return the value (ints widened to float where a float is asked) or raise SpecError.

    The type is checked first, then the constraint markers of the annotation."""
    base, extras = strip_annotated(annotation)
    value = check_type(value, base, path)
    check_constraints(value, extras, path)
    return value


def check_type(value, annotation, path: str):
    if annotation is inspect.Parameter.empty or annotation is Any:
        return value
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Literal:
        if value in args and not (isinstance(value, bool) and not any(isinstance(a, bool) for a in args)):
            return value
        if isinstance(value, str):
            raise SpecError(path, f"{value!r} is not a valid choice{suggest(value, [str(a) for a in args])}")
        raise SpecError(path, f"expected {type_name(annotation)}, got {value!r}")
    if origin in (Union, types.UnionType):
        errors = []
        for arg in args:
            base, extras = strip_annotated(arg)
            try:
                checked = check_type(value, base, path)
            except SpecError as err:
                errors.append(err)
                continue
            check_constraints(checked, extras, path)  # the type fits: its constraint is the problem
            return checked
        literal_errors = [e for e in errors if "valid choice" in e.message]
        if literal_errors:
            raise literal_errors[0]
        raise SpecError(path, f"expected {type_name(annotation)}, got {value!r}")
    if annotation is type(None):
        if value is None:
            return None
        raise SpecError(path, f"expected null, got {value!r}")
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise SpecError(path, f"expected bool, got {value!r}")
    if annotation is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise SpecError(path, f"expected int, got {value!r}")
    if annotation is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise SpecError(path, f"expected float, got {value!r}")
    if annotation is str:
        if isinstance(value, str):
            return value
        raise SpecError(path, f"expected str, got {value!r}")
    if origin in (list, tuple) or annotation in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise SpecError(path, f"expected a list ({type_name(annotation)}), got {value!r}")
        if not args:
            return list(value)
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise SpecError(path, f"expected {len(args)} items ({type_name(annotation)}), got {len(value)}")
            return [check_value(v, a, join_path(path, i)) for i, (v, a) in enumerate(zip(value, args))]
        return [check_value(v, args[0], join_path(path, i)) for i, v in enumerate(value)]
    if origin is dict or annotation is dict:
        if not isinstance(value, dict):
            raise SpecError(path, f"expected a mapping, got {value!r}")
        return dict(value)
    if isinstance(annotation, type):
        if isinstance(value, annotation):
            return value
        raise SpecError(path, f"expected {annotation.__name__}, got {value!r}")
    return value
