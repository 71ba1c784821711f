"""One registry type for every component kind (agents, critics, envs, ...).

A component is a class plus a pydantic config model, registered once under a name::

    @CRITICS.register("mlp", config=MLPCriticConfig)
    class MLPCritic(nn.Module): ...

Capabilities are class attributes of the registered class; the suite validator and the
contract tests read them.
"""

from __future__ import annotations

import importlib
import types
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from harness.errors import ConfigError

T = TypeVar("T")


class ComponentConfig(BaseModel):
    """Base of every component config: strict types (no "1" for 1), frozen, unknown keys and
    NaN/inf rejected."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


@dataclass(frozen=True)
class Entry(Generic[T]):
    """A registered component: its name, class and config model."""

    name: str
    cls: T
    config: type[BaseModel]

    @property
    def summary(self) -> str:
        doc = (getattr(self.cls, "__doc__", None) or "").strip()
        return doc.splitlines()[0] if doc else ""

    def parse(self, params: Mapping[str, Any] | None, path: str = "params") -> BaseModel:
        """Validate ``params`` with the entry's config model; errors name ``path``."""
        try:
            return self.config.model_validate(dict(params or {}))
        except ValidationError as exc:
            raise config_error_from_validation(exc, self.config).under(path) from None


class Registry(Generic[T]):
    """Names → (class, config model). Duplicate names raise; unknown names say what exists."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, Entry[T]] = {}

    def register(self, name: str, *, config: type[BaseModel]) -> Callable[[T], T]:
        """Class decorator registering ``cls`` under ``name`` with its config model."""

        def decorator(cls: T) -> T:
            if name in self._entries:
                raise ValueError(f"{self.kind} {name!r} is registered twice")
            self._entries[name] = Entry(name=name, cls=cls, config=config)
            return cls

        return decorator

    def get(self, name: str, path: str = "id") -> Entry[T]:
        """Return the entry for ``name`` or raise a ConfigError listing what exists."""
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            raise ConfigError(path, name, self._entries) from None

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[Entry[T]]:
        return iter(self._entries[n] for n in self.names())

    def __len__(self) -> int:
        return len(self._entries)


AGENTS: Registry[Any] = Registry("agent")
CRITICS: Registry[Any] = Registry("critic")
REGULARIZERS: Registry[Any] = Registry("regularizer")
DETECTORS: Registry[Any] = Registry("detector")
ENVS: Registry[Any] = Registry("env")

# Modules whose import registers the built-in components. Optional backends register
# adapters that import their package lazily, so this never imports highway_env or metaworld.
_BUILTIN_MODULES = ("harness.envs", "harness.critics", "harness.regularizers", "harness.agents",
                    "attacks", "harness.detectors")


def load_builtin_components() -> None:
    """Import the packages that register Bellwether's own components (idempotent)."""
    for module in _BUILTIN_MODULES:
        importlib.import_module(module)


def all_registries() -> dict[str, Registry[Any]]:
    """Every registry by kind, attacks included, with the built-ins loaded."""
    load_builtin_components()
    from attacks import ATTACKS

    return {
        "env": ENVS, "agent": AGENTS, "critic": CRITICS, "regularizer": REGULARIZERS,
        "attack": ATTACKS, "detector": DETECTORS,
    }


def config_error_from_validation(exc: ValidationError, model: type[BaseModel]) -> ConfigError:
    """Turn pydantic's errors into one located ConfigError with what is allowed.

    The path is the one in the user's file: pydantic's union member tags
    (``list[constrained-int]``) and dict-key markers (``[key]``) are dropped. Of a union's
    errors, a member's plain type mismatch gives way to a member that accepted the type and
    failed further in; when every member refused the type, the union's alternatives are listed
    together. An unknown key is reported before any other error (a misspelled key also leaves
    its intended key missing), with the closest known key.
    """
    errors = _union_collapsed(model, exc.errors())
    errors.sort(key=lambda err: err[1]["type"] != "extra_forbidden")
    walked, err = errors[0]
    path = _dotted(walked.path)
    kind = err["type"]
    if kind == "extra_forbidden":
        owner = walked.owner
        allowed = sorted(owner.model_fields) if owner is not None else []
        return ConfigError(path, None, allowed, given_repr=f"unknown key {walked.path[-1]!r}") \
            ._with_suggestion(_suggest(str(walked.path[-1]), allowed))
    if kind == "missing":
        return ConfigError(path, None, "this key is required")
    if walked.key_error:
        keys = walked.key_choices
        allowed_keys: str | list[str] = keys if keys else _allowed_text(err)
        return ConfigError(path, None, allowed_keys,
                           given_repr=f"unknown key {walked.path[-1]!r}") \
            ._with_suggestion(_suggest(str(walked.path[-1]), keys) if keys else None)
    return ConfigError(path, err.get("input"), err.get("allowed") or _allowed_text(err))


def _allowed_text(err: Mapping[str, Any]) -> str:
    return str(err["msg"]).replace("Input should be", "a value that is").replace(
        "Value error, ", "")


def _suggest(given: str, allowed: list[str]) -> str | None:
    from harness.errors import did_you_mean

    return did_you_mean(given, allowed)


def _dotted(loc: Sequence[Any]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


@dataclass(frozen=True)
class _Walked:
    """A pydantic error location followed through the model's types.

    Attributes:
        path: the location in the user's file (union tags and key markers dropped).
        union_at: ``len(path)`` where the first union member tag was dropped, else None.
        owner: the model that holds the last part of ``path``, when it is a model field.
        key_error: the error is about the last part of ``path`` as a dict key.
        key_choices: that dict's allowed keys when its key type is a ``Literal``.
    """

    path: tuple[Any, ...]
    union_at: int | None
    owner: type[BaseModel] | None
    key_error: bool
    key_choices: list[str]


def _walk(model: type[BaseModel], loc: Sequence[Any]) -> _Walked:
    """Follow ``loc`` through ``model``'s annotations (see :class:`_Walked`)."""
    current: Any = model
    path: list[Any] = []
    union_at: int | None = None
    owner: type[BaseModel] | None = None
    key_type: Any = None
    key_error = False
    tagged = False
    for part in loc:
        if part == "[key]":
            key_error = True
            break
        current = _unwrapped(current)
        if _is_union(current) and not tagged:
            # pydantic names the union member that failed: not a key of the user's file
            union_at = len(path) if union_at is None else union_at
            tagged = True
            continue
        tagged = False
        owner = current if _is_model(current) else None
        key_type = _dict_key_type(current)
        current = _step(current, part)
        path.append(part)
    choices = [str(a) for a in typing.get_args(_unwrapped(key_type))] if (
        key_error and typing.get_origin(_unwrapped(key_type)) is Literal) else []
    return _Walked(path=tuple(path), union_at=union_at, owner=owner, key_error=key_error,
                   key_choices=choices)


def _unwrapped(annotation: Any) -> Any:
    """``annotation`` without ``Annotated`` metadata and without ``| None``."""
    while True:
        origin = typing.get_origin(annotation)
        if origin is Annotated:
            annotation = typing.get_args(annotation)[0]
            continue
        if _is_union_origin(origin):
            members = [a for a in typing.get_args(annotation) if a is not type(None)]
            if len(members) == 1:
                annotation = members[0]
                continue
        return annotation


def _is_union_origin(origin: Any) -> bool:
    return origin is typing.Union or origin is types.UnionType


def _is_union(annotation: Any) -> bool:
    return _is_union_origin(typing.get_origin(annotation))


def _is_model(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def _dict_key_type(annotation: Any) -> Any:
    origin = typing.get_origin(annotation)
    if isinstance(origin, type) and issubclass(origin, Mapping):
        return typing.get_args(annotation)[0]
    return None


def _step(annotation: Any, part: Any) -> Any:
    """The type of ``part`` inside ``annotation`` (a union: of the member that has it); None
    when ``part`` leads out of the known types (an unknown key, ``Any``)."""
    annotation = _unwrapped(annotation)
    if _is_union(annotation):
        found = (_step(member, part) for member in typing.get_args(annotation))
        return next((t for t in found if t is not None), None)
    if _is_model(annotation):
        field = annotation.model_fields.get(str(part))
        return field.annotation if field is not None else None
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if not isinstance(origin, type) or not args:
        return None
    if issubclass(origin, Mapping) and isinstance(part, str):
        return args[-1]
    if issubclass(origin, (list, tuple, set, frozenset)) and isinstance(part, int):
        return args[0]
    return None


def _is_type_mismatch(walked: _Walked, err: Mapping[str, Any]) -> bool:
    """A union member that refused the value's type outright (nothing inside it checked)."""
    return len(walked.path) == walked.union_at and (
        err["type"].endswith("_type") or err["type"] == "literal_error")


def _union_collapsed(model: type[BaseModel], errors: Sequence[Mapping[str, Any]]
                     ) -> list[tuple[_Walked, dict[str, Any]]]:
    """Pydantic's errors located by :func:`_walk`, with each union's member errors reduced to
    the ones a user can act on (see :func:`config_error_from_validation`)."""
    walked = [(_walk(model, err["loc"]), dict(err)) for err in errors]
    groups: dict[tuple[Any, ...], list[tuple[_Walked, dict[str, Any]]]] = {}
    for w, err in walked:
        if w.union_at is not None:
            groups.setdefault(w.path[:w.union_at], []).append((w, err))
    out = []
    done: set[tuple[Any, ...]] = set()
    for w, err in walked:
        if w.union_at is None:
            out.append((w, err))
            continue
        prefix = w.path[:w.union_at]
        members = groups[prefix]
        if all(_is_type_mismatch(m, e) for m, e in members):
            if prefix not in done:
                done.add(prefix)
                allowed = ", or ".join(dict.fromkeys(
                    str(e["msg"]).replace("Input should be ", "") for _, e in members))
                out.append((w, {**err, "type": "union", "allowed": f"a value that is {allowed}"}))
        elif not _is_type_mismatch(w, err):
            out.append((w, err))
    return out
