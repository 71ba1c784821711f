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
from dataclasses import dataclass, replace
from importlib import metadata
from typing import Any, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from harness.errors import ConfigError
from harness.validation import config_error_from_validation

T = TypeVar("T")


class ComponentConfig(BaseModel):
    """Base of every component config: strict types (no "1" for 1), frozen, unknown keys and
    NaN/inf rejected."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


def _bellwether_version() -> str:
    try:
        return metadata.version("bellwether")
    except metadata.PackageNotFoundError:
        return "(not installed)"


@dataclass(frozen=True)
class Provider:
    """Who registered a component (``bellwether list`` shows it; a name clash names both).

    Attributes:
        label: ``bellwether <version>`` for Bellwether's own components, ``<distribution>
            <version>`` for an installed package, ``file <path> sha256:<12 hex>`` for a file.
        identity: what enters the run id of every run that uses one of its components, so a
            changed plugin never reuses stale runs; None for Bellwether's own (the run id
            holds bellwether's version already).
        source: what a worker process imports to register the same components: a module
            name or an absolute file path; None for the built-ins.
    """

    label: str
    identity: str | None = None
    source: str | None = None


BUILTIN = Provider(f"bellwether {_bellwether_version()}")

# The providers whose import is in progress, innermost last: what they register is theirs.
_importing: list[Provider] = []


@dataclass(frozen=True)
class Entry(Generic[T]):
    """A registered component: its name, class, config model and provider."""

    name: str
    cls: T
    config: type[BaseModel]
    provider: Provider = BUILTIN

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


class ComponentClash(ValueError):
    """A component name that two providers register."""

    def __init__(self, kind: str, name: str, first: Provider, second: Provider) -> None:
        self.kind, self.name, self.first, self.second = kind, name, first, second
        super().__init__(f"{kind} {name!r} is registered twice: by {first.label} and by "
                         f"{second.label}")


class Registry(Generic[T]):
    """Names → (class, config model, provider). Duplicate names raise naming both providers;
    unknown names say what exists."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, Entry[T]] = {}

    def register(self, name: str, *, config: type[BaseModel]) -> Callable[[T], T]:
        """Class decorator registering ``cls`` under ``name`` with its config model."""

        def decorator(cls: T) -> T:
            provider = _importing[-1] if _importing else BUILTIN
            if name in self._entries:
                raise ComponentClash(self.kind, name, self._entries[name].provider, provider)
            self._entries[name] = Entry(name=name, cls=cls, config=config, provider=provider)
            return cls

        return decorator

    def provided_by(self, provider: Provider) -> list[Entry[T]]:
        """The entries ``provider`` registered, by name."""
        return [e for e in self if e.provider == provider]

    def reassign(self, old: Provider, new: Provider | None) -> None:
        """Hand ``old``'s entries to ``new``, or drop them when ``new`` is None (a plugin
        whose import failed, or a file plugin imported again after its source changed)."""
        for entry in self.provided_by(old):
            if new is None:
                del self._entries[entry.name]
            else:
                self._entries[entry.name] = replace(entry, provider=new)

    def set_provider(self, name: str, provider: Provider) -> None:
        """Attribute the entry ``name`` to ``provider`` (a module that registered components
        on an earlier import, before it was loaded as a plugin)."""
        self._entries[name] = replace(self._entries[name], provider=provider)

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
