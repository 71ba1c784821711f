"""Components from the user's own code: entry points, ``[suite] plugins`` and
``BELLWETHER_PLUGINS``.

A plugin is a module (or a Python file) whose import registers components with the same
decorators as the built-ins (``@ENVS.register("mine/maze", config=MazeConfig)``). They are
found, in this order, after the built-ins:

1. entry points of the group ``bellwether.components`` of every installed distribution
   (``[project.entry-points."bellwether.components"] mine = "mypkg.bellwether"``);
2. the modules and files listed in the ``BELLWETHER_PLUGINS`` environment variable
   (separated by ``os.pathsep``; files relative to the working directory);
3. a suite's ``[suite] plugins``: module names, or files relative to the suite file.

Each is imported at most once per process; a file plugin is imported again when its source
has changed, its components replacing the old ones. A plugin is refused (a located
:class:`~harness.errors.ConfigError`, nothing registered) when it fails to import, when one of
its component names is taken by a built-in or another plugin, or when a component breaks the
contract of its kind (:data:`REQUIRED_ATTRIBUTES`, a config subclassing ``ComponentConfig``).

Each plugin has a :class:`~harness.registry.Provider`: an installed distribution is identified
by its name and version, anything else by a hash of its source. That identity enters the run id
of every run that uses one of its components (``RunSpec.run_id``) and the run's provenance, so
a changed plugin never reuses stale runs and the baseline gate refuses a baseline made with
another version. Bellwether's own modules loaded as plugins (its test families,
``harness.envs.fixtures``) are versioned with Bellwether, as the built-ins are: nothing of
them enters a run id.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import os
import re
import sys
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from pydantic import BaseModel

from harness.errors import ConfigError
from harness.registry import (
    BUILTIN,
    ComponentClash,
    ComponentConfig,
    Entry,
    Provider,
    _importing,
    all_registries,
    load_builtin_components,
)

if TYPE_CHECKING:
    from harness.suite import PluginSpec

ENTRY_POINT_GROUP = "bellwether.components"
PLUGINS_ENV = "BELLWETHER_PLUGINS"

MODULE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")

# What the suite validator and the runner use of each kind (the built-ins' base classes
# provide most of it: LevelFamily, Regularizer, Detector, PoisonAttack).
REQUIRED_ATTRIBUTES: dict[str, tuple[str, ...]] = {
    "env": ("family_id", "splits", "has_success", "reference_return", "action_kind",
            "observation_kind", "trigger_dims", "num_actions", "check_extra", "levels",
            "draw_levels", "make_env", "make_vector_env"),
    "agent": ("action_kinds", "train", "q_values", "td_residuals", "attach_attack"),
    "critic": ("observation_kinds", "forward"),
    "regularizer": ("applies_to", "checkpoint_attrs", "check_fits", "modify_body",
                    "optimizer_options", "transform_batch", "loss_term", "on_frames"),
    "attack": ("family", "fields", "action_kinds", "needs_trigger_slot", "needs_surrogate",
               "checkpoint_attrs", "used_target", "poison"),
    "detector": ("needs_q_values", "action_kinds", "scores_at", "deferrable",
                 "reads_loss_values", "checkpoint_attrs", "score", "observe_write",
                 "observe_sample", "fit", "scan"),
}

# Bellwether's own top-level packages: a plugin module under one is versioned with Bellwether.
_OWN_PACKAGES = ("harness", "attacks")

_modules: dict[str, Provider] = {}               # module name -> its provider
_files: dict[Path, tuple[str, Provider]] = {}    # file -> (source sha256, its provider)
_entry_points_loaded = False


@dataclass(frozen=True)
class PluginRef:
    """One plugin to import and where it was named, for located errors.

    Attributes:
        source: a dotted module name, or a file path (absolute, or relative to ``base``).
        where: the dotted path that named it (``suite.plugins[1]``, ``BELLWETHER_PLUGINS[0]``,
            ``entry point 'mine'``).
        base: the folder a relative file path is relative to.
        file: the file that named it (the suite file), for the error.
    """

    source: str
    where: str
    base: Path = Path(".")
    file: Path | None = None

    @property
    def is_file(self) -> bool:
        return self.source.endswith(".py") or "/" in self.source or os.sep in self.source


def load_components(plugins: Iterable[PluginRef] = ()) -> list[Provider]:
    """Import the built-ins, then the entry points, then ``BELLWETHER_PLUGINS``, then
    ``plugins`` (idempotent); returns the providers of ``plugins`` in order.

    Raises:
        ConfigError: a plugin fails to import, clashes or breaks a contract; it names the
            plugin and registers nothing of it.
    """
    load_builtin_components()
    _load_entry_points()
    for ref in env_plugins():
        load_plugin(ref)
    return [load_plugin(ref) for ref in plugins]


def env_plugins() -> list[PluginRef]:
    """The plugins named by ``BELLWETHER_PLUGINS`` (files relative to the working folder)."""
    text = os.environ.get(PLUGINS_ENV, "")
    names = [n.strip() for n in text.split(os.pathsep) if n.strip()]
    return [PluginRef(name, f"{PLUGINS_ENV}[{i}]", Path.cwd()) for i, name in enumerate(names)]


def ensure_plugins(plugins: Sequence[PluginSpec]) -> None:
    """Import the plugins a run needs (``RunSpec.plugins``) in the process that runs it (a
    spawn-started or Ray worker has imported none of them) and check that each is still the
    version the run id was made with.

    Raises:
        RuntimeError: a plugin is another version here than when the suite was loaded.
        ConfigError: a plugin cannot be imported here.
    """
    providers = load_components(PluginRef(p.source, "run plugin") for p in plugins)
    for plugin, provider in zip(plugins, providers):
        if provider.identity != plugin.identity:
            raise RuntimeError(f"plugin {plugin.source!r} is {provider.label} here, but the run "
                               f"was made with {plugin.label}: load the suite again")


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    for ep in sorted(metadata.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        dist = getattr(ep, "dist", None)
        where = f"entry point {ep.name!r} (group {ENTRY_POINT_GROUP}"
        where += f", distribution {dist.name} {dist.version})" if dist is not None else ")"
        module = ep.value.partition(":")[0].strip()
        provider = None
        if dist is not None and dist.name != "bellwether":
            provider = Provider(f"{dist.name} {dist.version}", f"{dist.name} {dist.version}",
                                module)
        _load_module(PluginRef(module, where), provider)
    _entry_points_loaded = True


def load_plugin(ref: PluginRef) -> Provider:
    """Import one plugin (once; a file again when its source changed); returns its provider.

    Raises:
        ConfigError: the plugin cannot be found or imported, clashes or breaks a contract.
    """
    if not ref.is_file:
        if not MODULE_NAME.match(ref.source):
            _refuse(ref, "a dotted module name (mypkg.components) or a .py file")
        return _load_module(ref)
    path = (ref.base / ref.source).resolve()
    if not path.is_file():
        _refuse(ref, f"a Python file ({path} does not exist"
                + (", relative to the suite file)" if ref.file else ")"))
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    known = _files.get(path)
    if known is not None and known[0] == digest:
        return known[1]
    label = f"file {_relative(path, ref.base)} sha256:{digest[:12]}"
    provider = Provider(label, f"file sha256:{digest}", str(path))
    if known is not None:  # the source changed: its components are replaced
        _reassign(known[1], None)
    stem = re.sub(r"\W", "_", path.stem)
    name = f"_bellwether_plugin_{stem}_{hashlib.sha256(str(path).encode()).hexdigest()[:8]}"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module

    def run() -> None:
        spec.loader.exec_module(module)  # type: ignore[union-attr]
        return None

    try:
        _import_as(provider, ref, run, path)
    except ConfigError:
        sys.modules.pop(name, None)
        _files.pop(path, None)
        raise
    _files[path] = (digest, provider)
    return provider


def _load_module(ref: PluginRef, provider: Provider | None = None) -> Provider:
    if ref.source in _modules:
        return _modules[ref.source]
    pending = Provider(f"plugin {ref.source} (importing)", source=ref.source)
    already = ref.source in sys.modules
    try:
        module = _import_as(pending, ref, lambda: importlib.import_module(ref.source))
    except ConfigError:
        if not already:
            sys.modules.pop(ref.source, None)
        raise
    final = provider or _module_provider(ref.source, module)
    _reassign(pending, final)
    # a module imported before it was loaded as a plugin registered its components then,
    # unattributed: they are the plugin's too
    for registry in all_registries().values():
        for entry in registry.provided_by(BUILTIN):
            owner = getattr(entry.cls, "__module__", "")
            if owner == ref.source or owner.startswith(f"{ref.source}."):
                registry.set_provider(entry.name, final)
    _modules[ref.source] = final
    return final


def _import_as(provider: Provider, ref: PluginRef, run: Callable[[], ModuleType | None],
               path: Path | None = None) -> ModuleType | None:
    """Run the import ``run`` with what it registers attributed to ``provider``; check what
    it registered. A failure drops all of it and raises a located ConfigError."""
    _importing.append(provider)
    try:
        module = run()
    except ComponentClash as exc:
        _reassign(provider, None)
        other = exc.first if exc.second == provider else exc.second
        _refuse(ref, "a component name that no other provider registers",
                given=f"whose {exc.kind} {exc.name!r} is registered by {other.label} already")
    except Exception as exc:  # noqa: BLE001 - any error of the plugin's own code
        _reassign(provider, None)
        _refuse(ref, "a plugin that imports without error",
                given=f"which fails to import: {_import_error(exc, path)}")
    finally:
        _importing.remove(provider)
    for kind, registry in all_registries().items():
        for entry in registry.provided_by(provider):
            broken = contract_breaches(kind, entry)
            if broken:
                _reassign(provider, None)
                _refuse(ref, "components that keep the contract of their kind",
                        given=f"whose {kind} {entry.name!r} breaks the contract of a {kind}: "
                              + "; ".join(broken))
    return module


def contract_breaches(kind: str, entry: Entry) -> list[str]:
    """What ``entry`` lacks for its kind: the class attributes of :data:`REQUIRED_ATTRIBUTES`,
    implementations of abstract methods, and a config subclassing ``ComponentConfig``."""
    out = []
    cls = entry.cls
    if not inspect.isclass(cls):
        return [f"{cls!r} is not a class"]
    missing = [a for a in REQUIRED_ATTRIBUTES.get(kind, ()) if not hasattr(cls, a)]
    if missing:
        out.append(f"{cls.__name__} lacks {', '.join(missing)}")
    abstract = sorted(getattr(cls, "__abstractmethods__", ()))
    if abstract:
        out.append(f"{cls.__name__} does not implement {', '.join(abstract)}")
    config = entry.config
    if not (inspect.isclass(config) and issubclass(config, BaseModel)
            and issubclass(config, ComponentConfig)):
        out.append(f"config {getattr(config, '__name__', repr(config))} is not a pydantic model "
                   "subclassing harness.registry.ComponentConfig")
    return out


def _module_provider(name: str, module: ModuleType | None) -> Provider:
    """Bellwether's version for one of its own modules; else the distribution that installs
    ``name``; else a hash of the module's source (a package: of every ``.py`` file under it)."""
    top = name.partition(".")[0]
    if top in _OWN_PACKAGES:
        return Provider(BUILTIN.label, None, name)
    for dist in metadata.packages_distributions().get(top, []):
        version = metadata.version(dist)
        return Provider(f"{dist} {version}", f"{dist} {version}", name)
    origin = Path(getattr(module, "__file__", None) or "")
    files = sorted(origin.parent.rglob("*.py")) if origin.name == "__init__.py" else [origin]
    digest = hashlib.sha256()
    for file in files:
        if file.is_file():
            digest.update(str(file.relative_to(origin.parent)).encode() + b"\0")
            digest.update(file.read_bytes())
    hexdigest = digest.hexdigest()
    return Provider(f"module {name} sha256:{hexdigest[:12]}", f"module {name} sha256:{hexdigest}",
                    name)


def _reassign(old: Provider, new: Provider | None) -> None:
    for registry in all_registries().values():
        registry.reassign(old, new)


def _relative(path: Path, base: Path) -> str:
    try:
        return str(path.relative_to(base.resolve()))
    except ValueError:
        return str(path)


def _import_error(exc: BaseException, path: Path | None) -> str:
    """``Type: message`` of an import error and where in the plugin it was raised."""
    text = "".join(traceback.format_exception_only(type(exc), exc)).strip().splitlines()[-1]
    if isinstance(exc, SyntaxError):
        return text
    frames = traceback.extract_tb(exc.__traceback__)
    mine = [f for f in frames if path is not None and Path(f.filename) == path] or frames[-1:]
    if mine:
        text += f" (at {mine[-1].filename}, line {mine[-1].lineno})"
    return text


def _refuse(ref: PluginRef, allowed: str, given: str | None = None) -> None:
    kind = "file plugin" if ref.is_file else "module plugin"
    text = f"{ref.source!r} ({kind})" + (f", {given}" if given else "")
    raise ConfigError(ref.where, ref.source, allowed, given_repr=text, file=ref.file)


def plugin_of(kind: str, name: str) -> Provider:
    """The provider of the registered ``kind`` component ``name``."""
    return all_registries()[kind].get(name).provider


__all__ = ["BUILTIN", "ENTRY_POINT_GROUP", "PLUGINS_ENV", "PluginRef", "REQUIRED_ATTRIBUTES",
           "contract_breaches", "ensure_plugins", "env_plugins", "load_components",
           "load_plugin", "plugin_of"]
