"""Registries of named components and the validation of specs against their constructors.

A component is a class (usually an ``nn.Module``) whose keyword-only, annotated constructor
arguments are its schema. A spec node is plain data: ``{"type": NAME, option: value, ...}``.

Annotation markers extend plain types:

* ``Annotated[T, DERIVED]``: the value is computed and passed by the parent that builds the
  component (channel counts, for example). It must never be written in a spec.
* ``Annotated[dict | None, Child("fusions")]``: the value is a nested spec node validated
  against another registry (by role name). The component receives the resolved node and
  builds it itself with ``Registry.build(node, name, **derived)``.
* Constraints, declared once with the type: ``Annotated[int, Range(min=1)]``,
  ``Annotated[int, Range(min=16), MultipleOf(16)]``. Validation checks them after the type and
  raises :class:`SpecError` at the option's dotted path (``place.crop_size: must be a multiple
  of 16 ..., got 40``); ``None`` (for optional values) passes. On a derived option they check
  the value the parent passes, when it is built. Choices are ``Literal["a", "b"]``; a value
  outside them is refused with the valid choices listed.

Checks that relate several options go in a ``validate_spec(node, path)`` classmethod, called
with the resolved node; they raise ``SpecError(join_path(path, option), ...)``.
:func:`join_path` builds every dotted path (``join_path("place", "crop_size")``,
``join_path("sizes", 1)`` -> ``sizes[1]``).

Constructors trust their arguments: a spec is checked by ``validate`` (``build`` validates the
tree once, at its root, and the nested ``build`` calls of components reuse that result).
Constructing a component class directly in code skips the checks.

Schema inheritance: a variant that changes a few defaults of its parent declares only those
and takes the rest as ``**options``::

    class TransportImageGoal(Transport):
        def __init__(self, *, output_fusion: Annotated[dict | None, Child("fusions")] = None, **options):
            super().__init__(output_fusion=output_fusion, **options)

A constructor with ``**kwargs`` inherits the options of the next class in the MRO that defines
``__init__`` (in that class's order, with the variant's own declarations replacing the
parent's); ``options_of`` therefore lists every option with the variant's defaults.

Class attributes a component may declare for its parent to read (rather than its registered
name): heads declare ``kind`` (``"pick"`` or ``"place"``) and ``goal_image`` (whether the goal
is a goal image).

This module depends on the standard library only.
"""
from __future__ import annotations

import contextvars
import difflib
import inspect
import types
import typing
from dataclasses import dataclass
from typing import Any, Callable, Literal, Union

from cliport.errors import CliportError

__all__ = ["SpecError", "Registry", "Child", "DERIVED", "Option", "Constraint", "Range", "MultipleOf",
           "join_path", "current_path", "registries"]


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


def _constraints(extras) -> list[Constraint]:
    return [e for e in extras if isinstance(e, Constraint)]


def _check_constraints(value: Any, extras, path: str) -> None:
    if value is None:
        return
    for constraint in _constraints(extras):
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
        kind = f"spec of {self.child.role}" if self.child else _type_name(self.annotation)
        if self.required:
            return f"{self.name}: {kind} (required)"
        return f"{self.name}: {kind} = {self.default!r}"


_registries: dict[str, "Registry"] = {}
_build_path: contextvars.ContextVar[str] = contextvars.ContextVar("cliport_build_path", default="")
# id(spec node) -> the dotted path where the spec writes it, for the nodes handed to a
# component's constructor while it runs. A parent may pass such a node on as a template (the
# policy's ``streams`` go to both heads); built there, its errors still name the path a user
# can set (``streams.semantic.vision.weights``), not where the template was used.
_spec_paths: contextvars.ContextVar[dict[int, str]] = contextvars.ContextVar("cliport_spec_paths", default={})  # noqa: B039 - read only: build() sets a new dict, never mutates it


# id(resolved node) -> (node, role) for the tree the enclosing build() validated: the nested
# build() calls of its components reuse those results instead of validating their subtree again.
_validated: contextvars.ContextVar[dict[int, tuple[dict, str]]] = contextvars.ContextVar("cliport_validated", default={})  # noqa: B039 - read only: build() sets a new dict, never mutates it


def registries() -> dict[str, "Registry"]:
    """All registries by role name."""
    return dict(_registries)


def join_path(path: str, name: str | int) -> str:
    """The dotted spec path of ``name`` below ``path``: ``join_path("place", "crop_size")`` is
    ``place.crop_size``, ``join_path("", "goal")`` is ``goal``, ``join_path("sizes", 1)`` is
    ``sizes[1]``. Every error path of the library is built with it."""
    if isinstance(name, int):
        return f"{path}[{name}]"
    return f"{path}.{name}" if path else name



def current_path() -> str:
    """The dotted spec path of the component being built (``""`` outside a build), for the
    errors a constructor raises: ``SpecError(join_path(current_path(), "blocks"), ...)``."""
    return _build_path.get()


def _suggest(word: str, choices) -> str:
    choices = sorted(choices)
    close = difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"{hint} Valid choices: {', '.join(choices) if choices else '(none)'}"


def _strip_annotated(annotation):
    if typing.get_origin(annotation) is typing.Annotated:
        args = typing.get_args(annotation)
        return args[0], args[1:]
    return annotation, ()


def _type_name(annotation) -> str:
    annotation, extras = _strip_annotated(annotation)
    constraints = ", ".join(c.describe() for c in _constraints(extras))
    if constraints:
        return f"{_type_name(annotation)} ({constraints})"
    if annotation is inspect.Parameter.empty:
        return "any"
    origin = typing.get_origin(annotation)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(annotation))
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in typing.get_args(annotation))
    if annotation is type(None):
        return "null"
    if origin is not None:
        args = ", ".join(_type_name(a) for a in typing.get_args(annotation) if a is not Ellipsis)
        return f"{getattr(origin, '__name__', str(origin))}[{args}]"
    return getattr(annotation, "__name__", str(annotation))


def _check_value(value, annotation, path: str):
    """Return the value (ints widened to float where a float is asked) or raise SpecError.

    The type is checked first, then the constraint markers of the annotation."""
    base, extras = _strip_annotated(annotation)
    value = _check_type(value, base, path)
    _check_constraints(value, extras, path)
    return value


def _check_type(value, annotation, path: str):
    if annotation is inspect.Parameter.empty or annotation is Any:
        return value
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Literal:
        if value in args and not (isinstance(value, bool) and not any(isinstance(a, bool) for a in args)):
            return value
        if isinstance(value, str):
            raise SpecError(path, f"{value!r} is not a valid choice{_suggest(value, [str(a) for a in args])}")
        raise SpecError(path, f"expected {_type_name(annotation)}, got {value!r}")
    if origin in (Union, types.UnionType):
        errors = []
        for arg in args:
            base, extras = _strip_annotated(arg)
            try:
                checked = _check_type(value, base, path)
            except SpecError as err:
                errors.append(err)
                continue
            _check_constraints(checked, extras, path)  # the type fits: its constraint is the problem
            return checked
        literal_errors = [e for e in errors if "valid choice" in e.message]
        if literal_errors:
            raise literal_errors[0]
        raise SpecError(path, f"expected {_type_name(annotation)}, got {value!r}")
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
            raise SpecError(path, f"expected a list ({_type_name(annotation)}), got {value!r}")
        if not args:
            return list(value)
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise SpecError(path, f"expected {len(args)} items ({_type_name(annotation)}), got {len(value)}")
            return [_check_value(v, a, join_path(path, i)) for i, (v, a) in enumerate(zip(value, args))]
        return [_check_value(v, args[0], join_path(path, i)) for i, v in enumerate(value)]
    if origin is dict or annotation is dict:
        if not isinstance(value, dict):
            raise SpecError(path, f"expected a mapping, got {value!r}")
        return dict(value)
    if isinstance(annotation, type):
        if isinstance(value, annotation):
            return value
        raise SpecError(path, f"expected {annotation.__name__}, got {value!r}")
    return value


class Registry:
    """Named components of one role (vision encoders, fusion ops, heads, ...)."""

    def __init__(self, role: str, doc: str = ""):
        if role in _registries:
            raise ValueError(f"a registry for role {role!r} already exists")
        self.role = role
        self.doc = doc
        self._entries: dict[str, type] = {}
        _registries[role] = self

    # -- registration -------------------------------------------------------------------------
    def register(self, name: str) -> Callable[[type], type]:
        """Class decorator: ``@FUSIONS.register("mult")``."""

        def decorator(cls: type) -> type:
            if name in self._entries and self._entries[name] is not cls:
                raise ValueError(f"{self.role}: {name!r} is already registered to {self._entries[name]!r}")
            self.options_of(cls)  # fail early on a malformed schema
            self._entries[name] = cls
            cls.registry_name = name
            return cls

        return decorator

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: str) -> bool:
        return name in self._entries

    def get(self, name: str, path: str = "") -> type:
        if not isinstance(name, str):
            raise SpecError(join_path(path, "type"), f"expected the name of a {self.role} entry, got {name!r}")
        try:
            return self._entries[name]
        except KeyError:
            raise SpecError(
                join_path(path, "type"), f"unknown {self.role} type {name!r}{_suggest(name, self._entries)}"
            ) from None

    # -- schema -------------------------------------------------------------------------------
    @staticmethod
    def options_of(cls: type) -> dict[str, Option]:
        """The schema of ``cls``: its keyword-only constructor arguments, in order.

        A constructor that takes ``**kwargs`` inherits the options of the next class in the MRO
        that defines ``__init__`` (its own declarations replace the inherited ones in place).
        """
        owner = next((c for c in cls.__mro__ if "__init__" in vars(c)), object)
        if owner is object:
            return {}
        init = vars(owner)["__init__"]
        signature = inspect.signature(init)
        hints = typing.get_type_hints(init, include_extras=True)
        options: dict[str, Option] = {}
        inherits = False
        for pname, param in list(signature.parameters.items())[1:]:
            if param.kind is param.VAR_KEYWORD:
                inherits = True
                continue
            if param.kind is param.VAR_POSITIONAL:
                continue
            if param.kind is not param.KEYWORD_ONLY:
                raise TypeError(f"{cls.__name__}: constructor argument {pname!r} must be keyword-only")
            annotation = hints.get(pname, param.annotation)
            _, extras = _strip_annotated(annotation)
            child = next((e for e in extras if isinstance(e, Child)), None)
            derived = any(e is DERIVED for e in extras)
            required = param.default is inspect.Parameter.empty
            options[pname] = Option(pname, annotation, None if required else param.default, required, derived, child)
        if not inherits:
            return options
        parent = owner.__mro__[1] if len(owner.__mro__) > 1 else object
        inherited = Registry.options_of(parent)
        merged = {n: options.get(n, o) for n, o in inherited.items()}
        merged.update((n, o) for n, o in options.items() if n not in merged)
        return merged

    def options(self, name: str) -> dict[str, Option]:
        return self.options_of(self.get(name))

    # -- validation ---------------------------------------------------------------------------
    def validate(self, node: Any, path: str = "") -> dict:
        """Check a spec node (and its children) and return it with every default filled in."""
        return self._validate(node, path, {})

    def _validate(self, node: Any, path: str, seen: dict[int, tuple[dict, str]]) -> dict:
        """``validate``; records every resolved node in ``seen`` (``id -> (node, role)``)."""
        if not isinstance(node, dict):
            raise SpecError(path, f"expected a {self.role} spec (a mapping with 'type'), got {node!r}")
        if "type" not in node:
            raise SpecError(path, f"missing 'type'; valid {self.role} types: {', '.join(self.names())}")
        cls = self.get(node["type"], path)
        options = self.options_of(cls)
        settable = {n for n, o in options.items() if not o.derived}
        for key in node:
            if key == "type":
                continue
            if key not in options:
                raise SpecError(
                    join_path(path, key),
                    f"{node['type']!r} has no option {key!r}{_suggest(key, settable)}",
                )
            if options[key].derived:
                raise SpecError(
                    join_path(path, key),
                    f"{key!r} is derived by the parent of {node['type']!r} and must not be written in a spec",
                )
        resolved: dict[str, Any] = {"type": node["type"]}
        for oname, opt in options.items():
            if opt.derived:
                continue
            opath = join_path(path, oname)
            if oname in node:
                value = node[oname]
            elif opt.required:
                raise SpecError(opath, f"{node['type']!r} requires option {oname!r} ({opt.describe()})")
            else:
                value = opt.default
            if opt.child is not None:
                if value is None:
                    base, _ = _strip_annotated(opt.annotation)
                    if typing.get_origin(base) not in (Union, types.UnionType) or type(None) not in typing.get_args(base):
                        raise SpecError(opath, f"a {opt.child.role} spec is required here")
                    resolved[oname] = None
                else:
                    resolved[oname] = _registries[opt.child.role]._validate(value, opath, seen)
            else:
                resolved[oname] = _check_value(value, opt.annotation, opath)
        hook = getattr(cls, "validate_spec", None)
        if hook is not None:
            hook(resolved, path)
        seen[id(resolved)] = (resolved, self.role)
        return resolved

    # -- building -----------------------------------------------------------------------------
    def build(self, node: Any, name: str | None = None, /, **derived) -> Any:
        """Build a component from a resolved (or raw) spec node.

        ``name`` is the child's option name, used for the dotted path in errors; ``derived``
        are the values the parent computes. An already-built object passes through unchanged.

        The node is validated unless it is a node of the tree that the enclosing ``build``
        validated (the resolved children a parent receives and builds), so one build validates
        its tree once.
        """
        if node is None or not isinstance(node, dict):
            return node
        parent = _build_path.get()
        path = _spec_paths.get().get(id(node)) or (join_path(parent, name) if name else parent)
        known = _validated.get().get(id(node))
        seen: dict[int, tuple[dict, str]] = {}
        if known is not None and known[0] is node and known[1] == self.role:
            resolved = node
        else:
            resolved = self._validate(node, path, seen)
        cls = self.get(resolved["type"], path)
        options = self.options_of(cls)
        missing = [n for n, o in options.items() if o.derived and o.required and n not in derived]
        if missing:
            raise SpecError(path, f"{resolved['type']!r} needs derived values {missing} from its parent")
        undeclared = sorted(k for k in derived if k not in options)
        if undeclared:
            raise SpecError(path, f"{resolved['type']!r} does not declare {undeclared}, which its parent derives "
                            f"and passes; declare them as Annotated[..., DERIVED] constructor arguments")
        kwargs = {k: v for k, v in resolved.items() if k != "type"}
        for k, v in derived.items():
            if not options[k].derived and k in node and _differs(v, kwargs[k]):
                raise SpecError(join_path(path, k), f"the spec sets {k}={kwargs[k]!r}, but the parent of "
                                f"{resolved['type']!r} builds it with {k}={v!r}; remove the option from the spec")
            if options[k].derived:
                _check_derived(v, options[k], join_path(path, k), resolved["type"])
            kwargs[k] = v
        nodes = {id(v): join_path(path, k) for k, v in kwargs.items() if k in resolved and isinstance(v, dict)}
        token = _build_path.set(path)
        paths_token = _spec_paths.set({**_spec_paths.get(), **nodes})
        validated_token = _validated.set({**_validated.get(), **seen}) if seen else None
        try:
            obj = cls(**kwargs)
        finally:
            if validated_token is not None:
                _validated.reset(validated_token)
            _spec_paths.reset(paths_token)
            _build_path.reset(token)
        try:
            obj.spec = resolved
        except AttributeError:  # pragma: no cover - objects without a __dict__
            pass
        return obj

    def __repr__(self) -> str:
        return f"Registry({self.role!r}, {len(self._entries)} entries)"


def _check_derived(value: Any, option: Option, path: str, type_name: str) -> None:
    _, extras = _strip_annotated(option.annotation)
    try:
        _check_constraints(value, extras, path)
    except SpecError as err:
        raise SpecError(path, f"{err.message} (a value the parent of {type_name!r} derives from the spec)") from None


def _differs(a: Any, b: Any) -> bool:
    try:
        return bool(a != b)
    except Exception:  # values without a plain truth value (tensors, arrays): compare identity
        return a is not b


# One registry per role. Components register themselves where they are defined; the package's
# ``__init__`` imports those modules so that every built-in entry is available.
VISION_ENCODERS = Registry("vision_encoders", "image backbones exposing multi-scale features")
TEXT_ENCODERS = Registry("text_encoders", "instruction encoders producing sentence and token features")
STREAMS = Registry("streams", "dense networks: spatial ResNets, semantic LingUNet decoders")
FCNS = Registry("fcns", "one- or two-stream fully convolutional networks assembled from streams")
FUSIONS = Registry("fusions", "operations combining two feature maps or a feature map and a vector")
HEADS = Registry("heads", "pick (attention) and place (transport) heads")
POLICIES = Registry("policies", "complete pick-and-place policies")
