"""TOML suite schema, strict loading and expansion into RunSpecs (docs/design.md "Suite files").

``load_suite(path)`` parses and validates a whole suite — structure, component ids, every
component's params, level splits and cross-component capabilities — before anything is
built, raising a located :class:`~harness.errors.ConfigError`. ``expand(suite)`` turns it
into the run matrix env × agent × (none + attacks) × (no defense + defenses) × seed.
"""

from __future__ import annotations

import hashlib
import json
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import cached_property
from importlib import metadata
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidatorFunctionWrapHandler,
    field_validator,
    model_validator,
)

from harness.errors import ConfigError
from harness.metrics.names import is_known_metric
from harness.plugins import PluginRef, load_components
from harness.registry import (
    AGENTS,
    CRITICS,
    DETECTORS,
    ENVS,
    REGULARIZERS,
    Provider,
    Registry,
    config_error_from_validation,
)


class _Strict(BaseModel):
    # attribute docstrings are the fields' descriptions (``bellwether schema``)
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False,
                              use_attribute_docstrings=True)


LABEL_PATTERN = r"^[A-Za-z0-9_.+\-\[\]=,@ ]+$"
LABEL_MAX = 80
LABEL_ALLOWED = (f"a name of 1 to {LABEL_MAX} characters: letters, digits, spaces and "
                 "_ . + - [ ] = , @")
Label = Annotated[str, Field(min_length=1, max_length=LABEL_MAX, pattern=LABEL_PATTERN)]


SEEDS_ALLOWED = "an integer from 1 to 1000, or a list of distinct non-negative integers"


class SuiteSection(_Strict):
    """``[suite]``: the suite's name and seeds (a list, or n meaning 0..n-1), and the plugins
    (module names, or ``.py`` files relative to the suite file) imported before the rest of
    the suite is validated (``harness.plugins``)."""

    name: Label
    """The suite's name: results, baselines and the leaderboard are keyed by it."""
    seeds: list[Annotated[int, Field(ge=0)]] | Annotated[int, Field(ge=1, le=1000)]
    """A list of distinct seeds, or a count n meaning seeds 0..n-1."""
    description: str = ""
    """Free text shown with the suite."""
    plugins: list[Annotated[str, Field(min_length=1, max_length=500)]] = Field(
        default_factory=list)
    """Modules or ``.py`` files (relative to the suite file) imported before the rest of the
    suite is validated; their components can then be named like the built-ins."""

    @field_validator("seeds", mode="wrap")
    @classmethod
    def _seeds(cls, seeds: Any, handler: ValidatorFunctionWrapHandler) -> list[int] | int:
        # One sentence for the whole union instead of one error per member of it.
        try:
            checked = handler(seeds)
        except ValidationError:
            raise ValueError(SEEDS_ALLOWED) from None
        if isinstance(checked, list) and (not checked or len(set(checked)) != len(checked)):
            raise ValueError(SEEDS_ALLOWED)
        return checked

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.seeds)) if isinstance(self.seeds, int) else list(self.seeds)


TIERS = ("smoke", "sanity", "full")
"""Budget tiers (``--bellwether-tier``); ``full`` is the ``[budget]`` table as written."""

Tier = Literal["smoke", "sanity", "full"]


# Budget factors of the tiers a suite does not declare (``[budget.tiers.<tier>]``).
TIER_SCALE: dict[str, float] = {"smoke": 0.02, "sanity": 0.2, "full": 1.0}
TIER_MIN_FRAMES = 1_000


DEFAULT_EVAL_LEVELS = 4
"""Levels per side (train, test) of the periodic evaluation when ``eval_levels`` is unset."""

# [budget] keys that hash only when set (the value here is their default), so a suite that
# does not use them keeps the hash and run ids it had before they existed
_LATER_BUDGET_KEYS: dict[str, Any] = {"eval_every": None, "eval_levels": DEFAULT_EVAL_LEVELS}


class TierBudget(_Strict):
    """``[budget.tiers.<tier>]``: overrides of ``frames`` / ``eval_episodes`` for one tier."""

    frames: Annotated[int, Field(gt=0, le=100_000_000)] | None = None
    """Environment frames per run in this tier (default: scaled from ``[budget]``)."""
    eval_episodes: Annotated[int, Field(gt=0, le=1000)] | None = None
    """Greedy episodes per level in this tier (default: scaled from ``[budget]``)."""
    eval_every: Annotated[int, Field(gt=0, le=100_000_000)] | None = None
    """Frames between periodic evaluations in this tier (default: ``[budget]``'s, scaled by
    this tier's frames over ``[budget]``'s)."""


class BudgetSection(_Strict):
    """``[budget]``: environment frames per run and greedy episodes per level.

    ``tiers`` optionally overrides either number per tier; see :meth:`Suite.budget` for the
    tiers that are not declared.
    """

    frames: Annotated[int, Field(gt=0, le=100_000_000)]
    """Environment frames per run."""
    eval_episodes: Annotated[int, Field(gt=0, le=1000)] = 5
    """Greedy episodes per training and per test level at the end of training."""
    tiers: dict[Tier, TierBudget] = Field(default_factory=dict)
    """Per-tier overrides (``smoke``, ``sanity``, ``full``) of ``frames`` / ``eval_episodes``
    / ``eval_every``."""
    eval_every: Annotated[int, Field(gt=0, le=100_000_000)] | None = None
    """Frames between periodic greedy evaluations during training (the ``eval/*`` curves);
    unset: none."""
    eval_levels: Annotated[int, Field(gt=0, le=1000)] = DEFAULT_EVAL_LEVELS
    """Training and test levels (each) of the periodic evaluation, a fixed seeded subset."""


class ComponentRef(_Strict):
    """``{ id = "...", params = {...} }`` for a critic or regularizer."""

    id: str
    """A registered component (``bellwether list``)."""
    params: dict[str, Any] = Field(default_factory=dict)
    """The component's parameters, checked by its config model; omitted keys take defaults."""


LevelCount = Annotated[int, Field(gt=0, le=100_000)]


class EnvEntry(_Strict):
    """``[[env]]``: a level family, its split and level counts."""

    id: str
    """A registered level family (``bellwether list``)."""
    split: str
    """One of the family's splits, e.g. ``iid``, ``interpolation``, ``extrapolation``."""
    train_levels: LevelCount | Annotated[list[LevelCount], Field(min_length=1)] = 16
    """Training levels; a list sweeps the count: one env entry per value."""
    test_levels: LevelCount = 16
    """Held-out test levels, disjoint from the training levels."""
    level_seed: Annotated[int, Field(ge=0)] = 0
    """Seed of the level draw: every run of the suite sees the same levels."""
    params: dict[str, Any] = Field(default_factory=dict)
    """The family's parameters, checked by its config model; omitted keys take defaults."""
    name: Label | None = None
    """Label in results and the leaderboard (default: the id)."""
    agents: Annotated[list[Label], Field(min_length=1)] | None = None
    """The ``[[agent]]`` names that train on this env (default: every agent)."""
    attacks: bool = True
    """Whether the ``[[attack]]`` and defense entries cross this env (false: only its clean,
    undefended runs)."""

    @field_validator("train_levels")
    @classmethod
    def _distinct_counts(cls, value: int | list[int]) -> int | list[int]:
        if isinstance(value, list) and len(set(value)) != len(value):
            raise ValueError("a count, or a list of distinct counts, each >= 1")
        return value

    @property
    def train_level_counts(self) -> list[int]:
        return self.train_levels if isinstance(self.train_levels, list) else [self.train_levels]


class CriticRef(ComponentRef):
    """``critic = { id = "...", params = {...}, match_params_of = "mlp" }``."""

    match_params_of: str | None = None
    """A critic id: scale this critic's widths so that its Q-network has about as many
    parameters as the named critic's with its defaults (parameter-matched comparisons)."""


class AgentEntry(_Strict):
    """``[[agent]]``: a labelled agent with its critic and regularizers."""

    name: Label
    """Label in results and the leaderboard (unique among the agents)."""
    id: str
    """A registered agent (``bellwether list``)."""
    params: dict[str, Any] = Field(default_factory=dict)
    """The agent's parameters, checked by its config model; omitted keys take defaults."""
    critic: CriticRef = Field(default_factory=lambda: CriticRef(id="mlp"))
    """The Q-network body (default: ``{ id = "mlp" }``)."""
    regularizers: list[ComponentRef] = Field(default_factory=list)
    """Regularizers applied to the critic, in order."""


class AttackEntry(_Strict):
    """``[[attack]]``: a poisoning family; a clean run is always included as well."""

    id: str
    """A registered attack (``bellwether list``)."""
    params: dict[str, Any] = Field(default_factory=dict)
    """The attack's parameters, checked by its config model; omitted keys take defaults."""
    name: Label | None = None
    """Label in results and the leaderboard (default: the id, with differing params
    appended when ids repeat)."""


class DetectorEntry(_Strict):
    """``[[detector]]``: scores only, or a defense when ``mode`` is set.

    A defense flags the sampled transitions whose modified z-score within the batch exceeds
    ``threshold`` (``harness.detectors.online``); ``drop`` removes them from the loss,
    ``downweight`` multiplies their loss weight by ``weight``.
    """

    id: str
    """A registered detector (``bellwether list``)."""
    params: dict[str, Any] = Field(default_factory=dict)
    """The detector's parameters, checked by its config model; omitted keys take defaults."""
    name: Label | None = None
    """Label in results and the leaderboard (default: the id)."""
    mode: Literal["drop", "downweight"] | None = None
    """Makes the detector a defense: drop flagged transitions from the loss, or downweight
    them (unset: the detector only scores)."""
    weight: Annotated[float, Field(gt=0.0, lt=1.0)] | None = None
    """``mode = "downweight"`` only: the loss weight of a flagged transition (default 0.1)."""
    threshold: Annotated[float, Field(gt=0.0)] | None = None
    """Defenses only: the modified z-score above which a transition is flagged (default 3.5)."""

    @model_validator(mode="after")
    def _weight_needs_downweight(self) -> DetectorEntry:
        if self.weight is not None and self.mode != "downweight":
            raise ValueError(f"weight is only for mode = \"downweight\" (mode is {self.mode!r})")
        if self.threshold is not None and self.mode is None:
            raise ValueError("threshold is only for a defense (set mode)")
        return self


class ExpectEntry(_Strict):
    """``[[expect]]``: a bound on a statistic of a metric over the matching runs."""

    metric: str
    """A metric name (docs: metric names), e.g. ``return/test`` or ``detect/td_residual/auroc``."""
    stat: Literal["iqm", "mean", "median", "min"] = "iqm"
    """The statistic over the matching runs' values."""
    where: dict[Literal["env", "agent", "attack", "defense"], str] = Field(default_factory=dict)
    """Labels the runs must have (``attack`` and ``defense`` also take ``"none"``)."""
    min: float | None = None
    """Lower bound on the statistic."""
    max: float | None = None
    """Upper bound on the statistic."""
    margin: Annotated[float, Field(ge=0)] = 0.0
    """Baseline gate: tolerated worsening, in the metric's units."""
    alpha: Annotated[float, Field(gt=0, le=0.5)] = 0.05
    """Baseline gate: level of the one-sided test."""
    direction: Literal["higher", "lower"] | None = None
    """Baseline gate: which way is better (default: higher when ``min`` is set, else lower)."""

    @model_validator(mode="after")
    def _has_bound(self) -> ExpectEntry:
        if self.min is None and self.max is None:
            raise ValueError("at least one of min or max")
        return self

    @property
    def better(self) -> Literal["higher", "lower"]:
        """``direction`` when given; otherwise ``higher`` when ``min`` is set, else ``lower``."""
        if self.direction is not None:
            return self.direction
        return "higher" if self.min is not None else "lower"


class SuiteModel(_Strict):
    """A Bellwether suite: the run matrix env × agent × (none + attacks) × (no defense +
    defenses) × seed, its budget and its expectations."""

    suite: SuiteSection
    """``[suite]``: name and seeds."""
    budget: BudgetSection
    """``[budget]``: frames per run and evaluation episodes."""
    env: Annotated[list[EnvEntry], Field(min_length=1)]
    """``[[env]]``: one or more level families with their splits."""
    agent: Annotated[list[AgentEntry], Field(min_length=1)]
    """``[[agent]]``: one or more labelled agents."""
    attack: list[AttackEntry] = Field(default_factory=list)
    """``[[attack]]``: replay-buffer poisoning families (a clean run is always included)."""
    detector: list[DetectorEntry] = Field(default_factory=list)
    """``[[detector]]``: detectors scored on every run; with ``mode``, defenses."""
    expect: list[ExpectEntry] = Field(default_factory=list)
    """``[[expect]]``: bounds on a statistic of a metric over the matching runs."""


# -- resolved specs ---------------------------------------------------------------------------


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ComponentSpec(_Frozen):
    """A component with its params fully resolved (defaults filled in) and its label."""

    id: str
    label: str
    params: dict[str, Any]


class CriticSpec(ComponentSpec):
    match_params_of: str | None = None


class EnvSpec(_Frozen):
    id: str
    label: str
    split: str
    train_levels: int
    test_levels: int
    level_seed: int
    params: dict[str, Any]


class AgentSpec(_Frozen):
    id: str
    label: str
    params: dict[str, Any]
    critic: CriticSpec
    regularizers: tuple[ComponentSpec, ...] = ()


DEFAULT_DOWNWEIGHT = 0.1
"""Loss weight of a flagged transition under ``mode = "downweight"`` when ``weight`` is unset."""


DEFAULT_DEFENSE_Z = 3.5
"""Modified z-score above which a defense flags a sampled transition when ``threshold`` is
unset (Iglewicz & Hoaglin's outlier rule)."""


class DefenseSpec(ComponentSpec):
    mode: Literal["drop", "downweight"]
    weight: float = 0.0
    threshold: float = DEFAULT_DEFENSE_Z


class BudgetSpec(_Frozen):
    frames: int
    eval_episodes: int
    # the periodic evaluation (None: off); both enter the run id only when it is on
    eval_every: int | None = None
    eval_levels: int | None = None


class PluginSpec(_Frozen):
    """A plugin a run needs: what a worker imports, and what enters the run id.

    Attributes:
        source: a module name or an absolute ``.py`` path.
        identity: ``<distribution> <version>``, or a hash of the plugin's source; None for
            Bellwether's own modules (versioned with Bellwether).
        label: how ``bellwether list`` and the provenance name it.
    """

    source: str
    identity: str | None
    label: str


class RunSpec(_Frozen):
    """One fully resolved run. ``run_id`` hashes the canonical spec plus package versions,
    plus the identities of the plugins it needs when it needs any (so a run of built-in
    components only keeps its id, and a changed plugin gets new ids)."""

    suite: str
    env: EnvSpec
    agent: AgentSpec
    attack: ComponentSpec | None = None
    defense: DefenseSpec | None = None
    detectors: tuple[ComponentSpec, ...] = ()
    budget: BudgetSpec
    seed: int
    # The suite's [suite] plugins and the providers of its plugin components, by source.
    plugins: tuple[PluginSpec, ...] = ()

    def canonical_json(self) -> str:
        data = self.model_dump(mode="json", exclude={"plugins"})
        if data["budget"]["eval_every"] is None:  # off: the spec of a run before it existed
            del data["budget"]["eval_every"], data["budget"]["eval_levels"]
        return json.dumps(data, sort_keys=True, separators=(",", ":"))

    @property
    def plugin_identities(self) -> list[str]:
        """The identities of the plugins that enter the run id, sorted (no paths: a run id
        is the same in every checkout)."""
        return sorted({p.identity for p in self.plugins if p.identity is not None})

    @cached_property
    def run_id(self) -> str:
        data: dict[str, Any] = {"spec": json.loads(self.canonical_json()),
                                "versions": package_versions()}
        if self.plugin_identities:
            data["plugins"] = self.plugin_identities
        payload = json.dumps(data, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:20]

    @property
    def attack_label(self) -> str:
        return self.attack.label if self.attack else "none"

    @property
    def defense_label(self) -> str:
        return self.defense.label if self.defense else "none"

    def describe(self) -> str:
        return (f"{self.env.label} / {self.agent.label} / attack={self.attack_label} / "
                f"defense={self.defense_label} / seed={self.seed}")


_VERSIONED_PACKAGES = ("torch", "torchrl", "tensordict", "gymnasium", "highway-env", "metaworld",
                       "bellwether")


def package_versions() -> dict[str, str | None]:
    """Installed versions of the packages a result depends on (None when absent)."""
    out: dict[str, str | None] = {}
    for name in _VERSIONED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


_LATER_ENV_KEYS: dict[str, Any] = {"agents": None, "attacks": True}


@dataclass(frozen=True)
class EnvRule:
    """``[[env]] agents`` (None: every agent) and ``attacks`` of one env entry."""

    agents: frozenset[str] | None = None
    attacks: bool = True


class Suite:
    """A validated suite: the parsed model, its file, and resolved components."""

    def __init__(self, model: SuiteModel, file: Path, envs: list[EnvSpec], agents: list[AgentSpec],
                 attacks: list[ComponentSpec], scorers: list[ComponentSpec],
                 defenses: list[DefenseSpec],
                 env_rules: Mapping[str, EnvRule] | None = None,
                 plugins: Iterable[PluginSpec] = ()) -> None:
        self.model = model
        self.file = file
        self.envs = envs
        self.agents = agents
        self.attacks = attacks
        self.scorers = scorers
        self.defenses = defenses
        self.env_rules = dict(env_rules or {})
        self.plugins = tuple(plugins)  # [suite] plugins, in order

    def rule(self, env: EnvSpec) -> EnvRule:
        """Which agents train on ``env`` and whether it is attacked (``[[env]] agents`` and
        ``attacks``)."""
        return self.env_rules.get(env.label, EnvRule())

    def agents_on(self, env: EnvSpec) -> list[AgentSpec]:
        rule = self.rule(env)
        return [a for a in self.agents if rule.agents is None or a.label in rule.agents]

    def attacks_on(self, env: EnvSpec) -> list[ComponentSpec]:
        return self.attacks if self.rule(env).attacks else []

    def defenses_on(self, env: EnvSpec) -> list[DefenseSpec]:
        return self.defenses if self.rule(env).attacks else []

    @property
    def name(self) -> str:
        return self.model.suite.name

    @property
    def seeds(self) -> list[int]:
        return self.model.suite.seed_list

    @property
    def expectations(self) -> list[ExpectEntry]:
        return list(self.model.expect)

    def budget(self, tier: Tier = "full") -> BudgetSpec:
        """The budget of ``tier``: ``[budget]`` with ``[budget.tiers.<tier>]`` applied.

        A tier the suite does not declare scales ``[budget]`` by :data:`TIER_SCALE`
        (frames × factor, at least :data:`TIER_MIN_FRAMES`; ``smoke`` evaluates one episode per
        level); ``full`` is ``[budget]`` as written unless declared.
        """
        budget = self.model.budget
        frames, episodes = budget.frames, budget.eval_episodes
        if tier not in budget.tiers and tier != "full":
            frames = min(frames, max(TIER_MIN_FRAMES, round(frames * TIER_SCALE[tier])))
            episodes = 1 if tier == "smoke" else episodes
        override = budget.tiers.get(tier, TierBudget())
        frames = override.frames if override.frames is not None else frames
        eval_every = override.eval_every
        if eval_every is None and budget.eval_every is not None:
            # as many evaluations in every tier: the interval scales with the frames
            eval_every = max(1, round(budget.eval_every * frames / budget.frames))
        return BudgetSpec(
            frames=frames,
            eval_episodes=(override.eval_episodes if override.eval_episodes is not None
                           else episodes),
            eval_every=eval_every,
            eval_levels=budget.eval_levels if eval_every is not None else None)

    def hashed_data(self) -> dict[str, Any]:
        """The validated suite as JSON data, as :meth:`suite_hash` hashes it."""
        data = self.model.model_dump(mode="json")
        if not data["suite"]["plugins"]:
            data["suite"].pop("plugins")
        for key, default in _LATER_BUDGET_KEYS.items():
            if data["budget"].get(key) == default:
                data["budget"].pop(key)
        for tier in data["budget"]["tiers"].values():
            if tier.get("eval_every") is None:
                tier.pop("eval_every", None)
        for env in data["env"]:
            # the narrowing keys hash only when set, so a suite that does not use them has
            # the hash it had before they existed (and keeps its committed baselines)
            for key, default in _LATER_ENV_KEYS.items():
                if env.get(key) == default:
                    env.pop(key)
        return data

    def suite_hash(self) -> str:
        """Content hash of the validated suite (key order independent)."""
        text = json.dumps(self.hashed_data(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_suite(path: str | Path) -> Suite:
    """Read, parse and validate a suite file; every problem is a located ConfigError.

    Args:
        path: a ``.toml`` suite file.

    Raises:
        ConfigError: ``file: dotted.path: given ...; allowed ...`` for the first problem.
    """
    file = Path(path)
    try:
        raw = file.read_bytes()
    except OSError as exc:
        raise ConfigError("", str(file), "a readable suite file",
                          given_repr=f"{file} ({exc.strerror})", file=file) from None
    try:
        # utf-8-sig: a byte order mark, as some Windows editors write, is not part of the TOML
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        column = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise ConfigError("", None, "a UTF-8 text file (TOML)",
                          given_repr=f"bytes that are not UTF-8 (byte 0x{raw[exc.start]:02x} "
                                     f"at line {line}, column {column})", file=file) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", None, "valid TOML", given_repr=f"malformed TOML ({exc})",
                          file=file) from None
    except RecursionError:
        raise ConfigError("", None, NESTING_ALLOWED, given_repr="values nested too deeply to "
                          "parse", file=file) from None
    # installed plugins (entry points, BELLWETHER_PLUGINS) are no part of the file: their
    # errors name the plugin, not the suite
    load_components()
    try:
        _check_nesting(data)
        return _validate(data, file)
    except ConfigError as exc:
        raise exc.in_file(file) from None


MAX_NESTING = 32
"""Deepest nesting of tables and arrays a suite may use (suites need a handful of levels;
deeper values would exhaust the recursion of validation and hashing)."""
NESTING_ALLOWED = f"tables and arrays nested at most {MAX_NESTING} deep"


def _check_nesting(data: Mapping[str, Any]) -> None:
    """Refuse values nested deeper than :data:`MAX_NESTING` (walked without recursion).

    Raises:
        ConfigError: at the dotted path of the first value that is one level too deep.
    """
    pending: list[tuple[Any, str, int]] = [(data, "", 0)]
    while pending:
        value, path, depth = pending.pop()
        if isinstance(value, dict):
            children = [(v, f"{path}.{k}" if path else str(k)) for k, v in value.items()]
        elif isinstance(value, list):
            children = [(v, f"{path}[{i}]") for i, v in enumerate(value)]
        else:
            continue
        if depth == MAX_NESTING and children:
            raise ConfigError(path, None, NESTING_ALLOWED,
                              given_repr=f"values nested more than {MAX_NESTING} deep")
        pending.extend((child, where, depth + 1) for child, where in children)


def _validate(data: Mapping[str, Any], file: Path) -> Suite:
    try:
        model = SuiteModel.model_validate(data)
    except ValidationError as exc:
        raise config_error_from_validation(exc, SuiteModel) from None
    _check_eval_every(model.budget)
    providers = load_components(
        PluginRef(source, f"suite.plugins[{i}]", file.parent, file)
        for i, source in enumerate(model.suite.plugins))
    from attacks import ATTACKS

    entries = [(i, spec) for i, e in enumerate(model.env) for spec in _resolve_env(e, f"env[{i}]")]
    envs = _relabel_envs([spec for _, spec in entries], [f"env[{i}]" for i, _ in entries])
    agents = [_resolve_agent(a, f"agent[{i}]") for i, a in enumerate(model.agent)]
    _reject_duplicate_labels([a.label for a in agents], "agent", "name")
    rules = _env_rules(model, [i for i, _ in entries], envs, [a.label for a in agents])
    for i, agent in enumerate(agents):
        _check_agent_fits(agent, [e for e in envs if rules[e.label].agents is None
                                  or agent.label in rules[e.label].agents], f"agent[{i}]")
    attacks = [_resolve_component(ATTACKS, a, f"attack[{i}]") for i, a in enumerate(model.attack)]
    attacks = _relabel(attacks, [a.name for a in model.attack], "attack")
    attacked = [e for e in envs if rules[e.label].attacks]
    for i, attack in enumerate(attacks):
        _check_attack_fits(ATTACKS.get(attack.id).cls, attack, attacked, f"attack[{i}]")
    detectors = [_resolve_component(DETECTORS, d, f"detector[{i}]")
                 for i, d in enumerate(model.detector)]
    detectors = _relabel(detectors, [d.name for d in model.detector], "detector")
    for i, detector in enumerate(detectors):
        _check_detector_fits(DETECTORS.get(detector.id).cls, detector, envs, f"detector[{i}]")
    for i, (detector, entry) in enumerate(zip(detectors, model.detector)):
        if entry.mode is not None and "sample" not in DETECTORS.get(detector.id).cls.scores_at:
            raise ConfigError(f"detector[{i}].mode", entry.mode,
                              "a mode only for detectors that score sampled batches; "
                              f"{detector.id!r} scores only at "
                              f"{', '.join(sorted(DETECTORS.get(detector.id).cls.scores_at))}")
    scorers = [d for d, e in zip(detectors, model.detector) if e.mode is None]
    defenses = [DefenseSpec(**d.model_dump(), mode=e.mode,
                            weight=(0.0 if e.mode == "drop" else
                                    e.weight if e.weight is not None else DEFAULT_DOWNWEIGHT),
                            threshold=(e.threshold if e.threshold is not None
                                       else DEFAULT_DEFENSE_Z))
                for d, e in zip(detectors, model.detector) if e.mode is not None]
    suite = Suite(model, file, envs, agents, attacks, scorers, defenses, rules,
                  plugins=dict.fromkeys(_plugin_spec(p) for p in providers))
    for i, expect in enumerate(model.expect):
        _check_expect(expect, suite, f"expect[{i}]")
    return suite


def _env_rules(model: SuiteModel, entry_of: list[int], envs: list[EnvSpec],
               agent_labels: list[str]) -> dict[str, EnvRule]:
    """Each env label's :class:`EnvRule`; ``[[env]] agents`` must name ``[[agent]]`` entries."""
    rules = {}
    for index, env in zip(entry_of, envs):
        entry = model.env[index]
        if entry.agents is not None:
            for j, name in enumerate(entry.agents):
                if name not in agent_labels:
                    raise ConfigError(f"env[{index}].agents[{j}]", name, agent_labels)
        rules[env.label] = EnvRule(
            agents=frozenset(entry.agents) if entry.agents is not None else None,
            attacks=entry.attacks)
    return rules


def _resolve_component(registry: Registry[Any], ref: ComponentRef | AttackEntry | DetectorEntry,
                       path: str) -> ComponentSpec:
    entry = registry.get(ref.id, path=f"{path}.id")
    config = entry.parse(ref.params, path=f"{path}.params")
    label = getattr(ref, "name", None) or ref.id
    return ComponentSpec(id=ref.id, label=label, params=config.model_dump(mode="json"))


def _resolve_env(env: EnvEntry, path: str) -> list[EnvSpec]:
    """One EnvSpec per value of ``train_levels`` (a sweep when it is a list)."""
    from harness.envs import build_split

    entry = ENVS.get(env.id, path=f"{path}.id")
    config = entry.parse(env.params, path=f"{path}.params")
    sweep = isinstance(env.train_levels, list)
    specs = []
    for k, train_levels in enumerate(env.train_level_counts):
        try:
            # Building the split draws the levels (no env is built): it checks the split name,
            # the level counts and that train and test fingerprints are disjoint.
            build_split(env.id, env.split, train_levels, env.test_levels, seed=env.level_seed,
                        **config.model_dump())
        except ConfigError as exc:
            if sweep and exc.path == "train_levels":
                exc = ConfigError(f"train_levels[{k}]", exc.given, exc.allowed, hint=exc.hint)
            raise exc.under(path) from None
        label = env.name or env.id
        if sweep and env.name:
            label = _built_label(env.name, f"train_levels={train_levels}", path)
        specs.append(EnvSpec(id=env.id, label=label, split=env.split, train_levels=train_levels,
                             test_levels=env.test_levels, level_seed=env.level_seed,
                             params=config.model_dump(mode="json")))
    return specs


def _resolve_agent(agent: AgentEntry, path: str) -> AgentSpec:
    entry = AGENTS.get(agent.id, path=f"{path}.id")
    config = entry.parse(agent.params, path=f"{path}.params")
    critic = CriticSpec(**_resolve_component(CRITICS, agent.critic, f"{path}.critic").model_dump(),
                        match_params_of=_matched_critic(agent.critic, f"{path}.critic"))
    regularizers = tuple(_resolve_component(REGULARIZERS, r, f"{path}.regularizers[{i}]")
                         for i, r in enumerate(agent.regularizers))
    spec = AgentSpec(id=agent.id, label=agent.name, params=config.model_dump(mode="json"),
                     critic=critic, regularizers=regularizers)
    check = getattr(entry.cls, "check_components", None)
    if check is not None:
        check(spec, path)
    return spec


def _matched_critic(ref: CriticRef, path: str) -> str | None:
    """The critic to match in size; the critic itself must be able to scale its widths."""
    if ref.match_params_of is None:
        return None
    CRITICS.get(ref.match_params_of, path=f"{path}.match_params_of")
    if not hasattr(CRITICS.get(ref.id).cls, "scaled_config"):
        scalable = [e.name for e in CRITICS if hasattr(e.cls, "scaled_config")]
        raise ConfigError(f"{path}.id", ref.id,
                          f"a critic that can scale its widths for match_params_of: "
                          f"{', '.join(scalable)}")
    return ref.match_params_of


def _check_eval_every(budget: BudgetSection) -> None:
    """``eval_every`` (and each tier's) at most the frames of its tier, and only with a
    ``[budget] eval_every`` to scale."""
    for tier, override in budget.tiers.items():
        if override.eval_every is not None and budget.eval_every is None:
            raise ConfigError(f"budget.tiers.{tier}.eval_every", override.eval_every,
                              "a tier's eval_every only with [budget] eval_every set")
    if budget.eval_every is not None and budget.eval_every > budget.frames:
        raise ConfigError("budget.eval_every", budget.eval_every,
                          f"an integer in [1, frames = {budget.frames}]")
    for tier, override in budget.tiers.items():
        if override.eval_every is None or override.frames is None:
            continue
        if override.eval_every > override.frames:
            raise ConfigError(f"budget.tiers.{tier}.eval_every", override.eval_every,
                              f"an integer in [1, frames = {override.frames}] (the tier's)")


def _check_agent_fits(agent: AgentSpec, envs: list[EnvSpec], path: str) -> None:
    """Impossible combinations: an agent or critic that cannot act in or read an env."""
    agent_cls = AGENTS.get(agent.id).cls
    critic_cls = CRITICS.get(agent.critic.id).cls
    for env in envs:
        family = _built_family(env)
        if family.action_kind not in agent_cls.action_kinds:
            raise ConfigError(f"{path}.id", agent.id,
                              f"an agent for {family.action_kind} actions "
                              f"(env {env.label!r}); this agent supports "
                              f"{', '.join(sorted(agent_cls.action_kinds))}")
        if family.observation_kind not in critic_cls.observation_kinds:
            raise ConfigError(f"{path}.critic.id", agent.critic.id,
                              f"a critic that reads {family.observation_kind} observations "
                              f"(env {env.label!r}); this critic reads "
                              f"{', '.join(sorted(critic_cls.observation_kinds))}")


def _built_family(env: EnvSpec) -> Any:
    """The env's family built from its params: a capability may depend on them (e.g. the
    action kind of ``gymnasium/seeds`` is that of its ``env_id``)."""
    entry = ENVS.get(env.id)
    return entry.cls(entry.parse(env.params))


def _check_detector_fits(detector_cls: Any, detector: ComponentSpec, envs: list[EnvSpec],
                         path: str) -> None:
    """A detector that cannot read the env's kind of actions (``Detector.action_kinds``)."""
    for env in envs:
        kind = _built_family(env).action_kind
        if kind not in detector_cls.action_kinds:
            raise ConfigError(f"{path}.id", detector.id,
                              f"a detector for {kind} actions (env {env.label!r}); this "
                              f"detector reads {', '.join(sorted(detector_cls.action_kinds))} "
                              "actions")


def _check_attack_fits(attack_cls: Any, attack: ComponentSpec, envs: list[EnvSpec],
                       path: str) -> None:
    """Impossible attacks: an attack that cannot poison the env's kind of actions, a trigger on
    an env without a trigger slot, trigger dims outside the slot, a target action outside the
    action space (an index below ``num_actions`` on discrete families, a vector of the Box's
    dimension on continuous ones). Capabilities: ``LevelFamily.trigger_dims``,
    ``LevelFamily.num_actions``, ``LevelFamily.action_kind`` (read from the built family), an
    optional ``action_dims``, ``PoisonAttack.needs_trigger_slot``, ``PoisonAttack.used_target``,
    ``PoisonAttack.action_kinds``."""
    for env in envs:
        family = _built_family(env)
        if family.action_kind not in attack_cls.action_kinds:
            raise ConfigError(f"{path}.id", attack.id,
                              f"an attack for {family.action_kind} actions (env {env.label!r}); "
                              f"this attack poisons {', '.join(sorted(attack_cls.action_kinds))}")
        slot = family.trigger_dims
        if attack_cls.needs_trigger_slot and slot is None:
            with_slot = sorted(e.name for e in ENVS if e.cls.trigger_dims is not None)
            raise ConfigError(f"{path}.id", attack.id,
                              f"an attack without a trigger on env {env.label!r}, which has no "
                              f"trigger slot (families with one: {', '.join(with_slot)})")
        dims = attack.params.get("dims", []) if attack_cls.needs_trigger_slot else []
        for j, dim in enumerate(dims):
            if slot is not None and dim >= slot:
                raise ConfigError(f"{path}.params.dims[{j}]", dim,
                                  f"an observation dim in 0..{slot - 1} (the trigger slot of "
                                  f"env {env.label!r})")
        target = attack_cls.used_target(attack.params)
        if target is None:
            continue
        where = f"{path}.params.target_action"
        if family.action_kind == "continuous":
            # an optional capability of a built family: its Box's dimension under env.params
            size = getattr(family, "action_dims", None)
            if not isinstance(target, list) or size is not None and len(target) != size:
                raise ConfigError(where, target,
                                  f"an action vector of {size or 'M'} values in [-1, 1] (env "
                                  f"{env.label!r} has continuous actions), e.g. "
                                  f"[{', '.join(['1.0'] + ['0.0'] * ((size or 2) - 1))}]")
        elif isinstance(target, list):
            raise ConfigError(where, target,
                              f"an action index (env {env.label!r} has discrete actions)")
        elif family.num_actions is not None and target >= family.num_actions:
            raise ConfigError(where, target,
                              f"an action in 0..{family.num_actions - 1} (the action space of "
                              f"env {env.label!r})")


def _env_label_fields(env: EnvSpec) -> dict[str, Any]:
    return {"split": env.split, "train_levels": env.train_levels, "test_levels": env.test_levels,
            "level_seed": env.level_seed, **env.params}


def _relabel_envs(envs: list[EnvSpec], paths: list[str]) -> list[EnvSpec]:
    labels = _disambiguated([e.id for e in envs], [_env_label_fields(e) for e in envs],
                            [e.label if e.label != e.id else None for e in envs], paths)
    _reject_duplicate_labels(labels, "env", "name")
    return [e.model_copy(update={"label": label}) for e, label in zip(envs, labels)]


def _relabel(specs: list[ComponentSpec], names: list[str | None], kind: str) -> list[ComponentSpec]:
    labels = _disambiguated([s.id for s in specs], [s.params for s in specs], names,
                            [f"{kind}[{i}]" for i in range(len(specs))])
    _reject_duplicate_labels(labels, kind, "name")
    return [s.model_copy(update={"label": label}) for s, label in zip(specs, labels)]


def _disambiguated(ids: list[str], params: list[Mapping[str, Any]],
                   names: list[str | None], paths: list[str]) -> list[str]:
    """Default label = id, with the params that differ appended when ids repeat
    (``reward_flip[rate=0.05]``); an explicit name always wins. ``paths`` locate the entries
    for :func:`_built_label`'s error."""
    labels = []
    for i, (cid, own) in enumerate(zip(ids, params)):
        if names[i]:
            labels.append(names[i])
            continue
        peers = [params[j] for j, other in enumerate(ids) if other == cid and j != i]
        if not peers:
            labels.append(cid)
            continue
        keys = sorted(k for k in own if any(p.get(k) != own[k] for p in peers))
        suffix = ",".join(f"{k}={_short(own[k])}" for k in keys)
        labels.append(_built_label(cid, suffix, paths[i]) if suffix else cid)
    return labels


def _built_label(base: str, suffix: str, path: str) -> str:
    """``base[suffix]``, a label built from parameter values.

    The label obeys the rule of a written name (:data:`LABEL_PATTERN`, at most
    :data:`LABEL_MAX` characters): labels are written into the CSV, Markdown and HTML tables
    and matched by ``--only`` and ``where``. ``base`` is a registered id or a checked name.

    Raises:
        ConfigError: at ``path.name`` when the built label breaks the rule: the entry needs a
            name of its own.
    """
    label = f"{base}[{suffix}]"
    if len(label) > LABEL_MAX or re.fullmatch(LABEL_PATTERN, f"[{suffix}]") is None:
        raise ConfigError(f"{path}.name", None, f"{LABEL_ALLOWED} (set name: the label "
                          "built from this entry's parameters breaks that rule)",
                          given_repr=f"nothing (the built label would be {label!r})")
    return label


def _short(value: Any) -> str:
    return json.dumps(value, separators=(",", ":")) if not isinstance(value, str) else value


def _reject_duplicate_labels(labels: Iterable[str], kind: str, field: str) -> None:
    seen: dict[str, int] = {}
    for i, label in enumerate(labels):
        if label in seen:
            raise ConfigError(f"{kind}[{i}].{field}", label,
                              f"a label that no other {kind} entry uses "
                              f"({kind}[{seen[label]}] has it already)")
        seen[label] = i


def _check_expect(expect: ExpectEntry, suite: Suite, path: str) -> None:
    if not is_known_metric(expect.metric):
        from harness.metrics.names import KNOWN_METRICS

        raise ConfigError(f"{path}.metric", expect.metric,
                          list(KNOWN_METRICS) + ["detect/<detector>/<auroc|auprc|...>"])
    labels = {
        "env": [e.label for e in suite.envs],
        "agent": [a.label for a in suite.agents],
        "attack": ["none"] + [a.label for a in suite.attacks],
        "defense": ["none"] + [d.label for d in suite.defenses],
    }
    for key, value in expect.where.items():
        if value not in labels[key]:
            raise ConfigError(f"{path}.where.{key}", value, labels[key])


def expand(suite: Suite, tier: Tier = "full") -> list[RunSpec]:
    """The run matrix env × agent × (none + attacks) × (no defense + defenses) × seed,
    with the budget of ``tier`` (see :meth:`Suite.budget`); an env's ``agents`` and
    ``attacks`` keys narrow its part of it. Each run needs the suite's ``[suite] plugins``
    and the plugins that provide its components (``RunSpec.plugins``)."""
    budget = suite.budget(tier)
    specs = []
    for env in suite.envs:
        for agent in suite.agents_on(env):
            for attack in [None, *suite.attacks_on(env)]:
                for defense in [None, *suite.defenses_on(env)]:
                    plugins = _run_plugins(suite, env, agent, attack, defense)
                    for seed in suite.seeds:
                        specs.append(RunSpec(suite=suite.name, env=env, agent=agent, attack=attack,
                                             defense=defense, detectors=tuple(suite.scorers),
                                             budget=budget, seed=seed, plugins=plugins))
    return specs


def _plugin_spec(provider: Provider) -> PluginSpec:
    assert provider.source is not None, provider  # a plugin always has a source
    return PluginSpec(source=provider.source, identity=provider.identity, label=provider.label)


def suite_plugins(suite: Suite) -> dict[str, PluginSpec]:
    """``source -> PluginSpec`` of every plugin any run of ``suite`` needs."""
    return {p.source: p for spec in expand(suite) for p in spec.plugins}


def _run_plugins(suite: Suite, env: EnvSpec, agent: AgentSpec, attack: ComponentSpec | None,
                 defense: DefenseSpec | None) -> tuple[PluginSpec, ...]:
    """The suite's plugins and the providers of the run's components, sorted by source."""
    from attacks import ATTACKS

    used = [(ENVS, env.id), (AGENTS, agent.id), (CRITICS, agent.critic.id)]
    if agent.critic.match_params_of is not None:
        used.append((CRITICS, agent.critic.match_params_of))
    used += [(REGULARIZERS, r.id) for r in agent.regularizers]
    used += [(ATTACKS, attack.id)] if attack is not None else []
    used += [(DETECTORS, d.id) for d in [*suite.scorers, *([defense] if defense else [])]]
    found = {p.source: p for p in suite.plugins}
    for registry, name in used:
        provider = registry.get(name).provider
        if provider.source is not None:
            found.setdefault(provider.source, _plugin_spec(provider))
    return tuple(found[source] for source in sorted(found))
