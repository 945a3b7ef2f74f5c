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

The markers, the value checker and :class:`SpecError` live in :mod:`cliport.schema` (and are
importable from here); this module holds the registries, schema extraction from constructors,
and the validation and building of spec trees. Both depend on the standard library only.
"""
from __future__ import annotations

import contextvars
import inspect
import types
import typing
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Union

from cliport.schema import (  # noqa: F401  (re-exported: the schema markers are part of this module's interface)
    DERIVED,
    Child,
    Constraint,
    MultipleOf,
    Option,
    Range,
    SpecError,
    check_constraints,
    check_value,
    join_path,
    strip_annotated,
    suggest,
    type_name,
)

__all__ = ["SpecError", "Registry", "Child", "DERIVED", "Option", "Constraint", "Range", "MultipleOf",
           "join_path", "current_path", "registries"]


_registries: dict[str, "Registry"] = {}


@dataclass(frozen=True)
class _Building:
    """What the ``build`` calls in progress tell the nested ones (one context variable).

    ``path``: the dotted spec path of the component being built. ``spec_paths``: id(spec node)
    -> the path where the spec writes it, for the nodes handed to a component's constructor
    while it runs; a parent may pass such a node on as a template (the policy's ``streams`` go
    to both heads), and built there its errors still name the path a user can set
    (``streams.semantic.vision.weights``), not where the template was used. ``validated``:
    id(resolved node) -> (node, role) for the tree the enclosing ``build`` validated, so the
    nested ``build`` calls of its components reuse those results instead of validating their
    subtree again. Read only: each ``build`` sets a new one.
    """

    path: str = ""
    spec_paths: dict[int, str] = field(default_factory=dict)
    validated: dict[int, tuple[dict, str]] = field(default_factory=dict)


_building: contextvars.ContextVar[_Building] = contextvars.ContextVar("cliport_building", default=_Building())  # noqa: B039 - read only (see _Building)


def registries() -> dict[str, "Registry"]:
    """All registries by role name."""
    return dict(_registries)


def current_path() -> str:
    """The dotted spec path of the component being built (``""`` outside a build), for the
    errors a constructor raises: ``SpecError(join_path(current_path(), "blocks"), ...)``."""
    return _building.get().path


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
                join_path(path, "type"), f"unknown {self.role} type {name!r}{suggest(name, self._entries)}"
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
            _, extras = strip_annotated(annotation)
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
                    f"{node['type']!r} has no option {key!r}{suggest(key, settable)}",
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
                    base, _ = strip_annotated(opt.annotation)
                    if typing.get_origin(base) not in (Union, types.UnionType) or type(None) not in typing.get_args(base):
                        raise SpecError(opath, f"a {opt.child.role} spec is required here")
                    resolved[oname] = None
                else:
                    resolved[oname] = _registries[opt.child.role]._validate(value, opath, seen)
            else:
                resolved[oname] = check_value(value, opt.annotation, opath)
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
        building = _building.get()
        path = building.spec_paths.get(id(node)) or (join_path(building.path, name) if name else building.path)
        known = building.validated.get(id(node))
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
        token = _building.set(replace(building, path=path, spec_paths={**building.spec_paths, **nodes},
                                      validated={**building.validated, **seen} if seen else building.validated))
        try:
            obj = cls(**kwargs)
        finally:
            _building.reset(token)
        try:
            obj.spec = resolved
        except AttributeError:  # pragma: no cover - objects without a __dict__
            pass
        return obj

    def __repr__(self) -> str:
        return f"Registry({self.role!r}, {len(self._entries)} entries)"


def _check_derived(value: Any, option: Option, path: str, component: str) -> None:
    _, extras = strip_annotated(option.annotation)
    try:
        check_constraints(value, extras, path)
    except SpecError as err:
        raise SpecError(path, f"{err.message} (a value the parent of {component!r} derives from the spec)") from None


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
