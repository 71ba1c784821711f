"""One registry type for every component kind (agents, critics, envs, ...).

A component is a class plus a pydantic config model, registered once under a name::

    @CRITICS.register("mlp", config=MLPCriticConfig)
    class MLPCritic(nn.Module): ...

Capabilities are class attributes of the registered class; the suite validator and the
contract tests read them.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from harness.errors import ConfigError
from harness.validation import config_error_from_validation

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
