"""``highway/*``: highway-env traffic scenarios as level families (reference/generalization §4.2).

Four families, one per scenario: ``highway/highway`` (highway-env's ``highway-fast-v0``),
``highway/merge``, ``highway/roundabout`` and ``highway/intersection`` (the v1.12 generic and
connected-lane versions of ``merge-v0`` and ``roundabout-v0``, the connected-lane
``intersection-v0``). A level is
(scenario, lanes_count, vehicles_density, behaviour of the other vehicles, seed); every level of
every scenario has the same spaces, so levels of different scenarios can be mixed in one split:

- observation: highway-env's ``Kinematics``, float32 rows ``[15, 7]`` = ego first, then the
  14 nearest vehicles (absent rows are zeros), features :data:`FEATURES` with ``presence``
  first, coordinates relative to the ego (``absolute=False``), normalized and clipped to
  [-1, 1] over fixed per-scenario ranges (:data:`FEATURES_RANGE`) so that the number of lanes
  never rescales ``y``. ``observation_kind = "entities"``: the ``ego_attention`` critic reads it.
- actions: the 5 ``DiscreteMetaAction`` meta-actions :data:`ACTION_NAMES` in every scenario
  (intersection-v0's default is longitudinal-only; here its lateral actions are on and act as
  no-ops on its single-lane roads).
- rewards: highway-env's own, normalized to [0, 1] per step in every scenario.

Every step's ``info`` holds ``crashed`` (the ego collided) and ``success``: False on every step
but the last, where it is True when the episode ended without a collision. A collision ends the
episode, so a True on the last step means no step of the episode crashed (evaluation ORs
``success`` over an episode's steps).

highway-env is the ``highway`` extra; it is imported only when an env is built, never when this
module is imported, so suites that use these families validate without it.
"""

from __future__ import annotations

import functools
import importlib
import logging
import math
import multiprocessing
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
from pydantic import Field, ValidationInfo, field_validator, model_validator

from harness.envs.base import Level, LevelFamily, MultiLevelEnv, make_level
from harness.envs.cartpole import Range
from harness.errors import ConfigError, MissingExtraError
from harness.registry import ENVS, ComponentConfig

logger = logging.getLogger(__name__)

Scenario = Literal["highway", "merge", "roundabout", "intersection"]
Behavior = Literal["idm", "linear", "aggressive", "defensive"]

SCENARIOS: tuple[str, ...] = ("highway", "merge", "roundabout", "intersection")
LANE_SCENARIOS: tuple[str, ...] = ("highway", "merge")
"""Scenarios whose road has a configurable number of lanes."""
FAMILY_IDS: dict[str, str] = {scenario: f"highway/{scenario}" for scenario in SCENARIOS}

BEHAVIORS: dict[str, str] = {
    "idm": "IDMVehicle",
    "linear": "LinearVehicle",
    "aggressive": "AggressiveVehicle",
    "defensive": "DefensiveVehicle",
}
"""The whitelist of other-vehicle behaviours: name → class of ``highway_env.vehicle.behavior``
(IDM + MOBIL, and the linear-controller vehicles of Leurent's robust-control experiments)."""

# DiscreteMetaAction.ACTIONS_ALL: the same indexes in every scenario.
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
ACTION_NAMES: tuple[str, ...] = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")

ROWS = 15
FEATURES: tuple[str, ...] = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
MAX_LANES = 5

# highway-env's default ranges (x ±5 and speeds ±2 MAX_SPEED) with y pinned to the widest road
# (its default scales y with the ego's lane count, so a lane split would rescale every y);
# roundabout-v0 and intersection-v0 ship their own ranges, kept as they are.
_STRAIGHT_ROAD_RANGE = {"x": [-200.0, 200.0], "y": [-4.0 * MAX_LANES, 4.0 * MAX_LANES],
                        "vx": [-80.0, 80.0], "vy": [-80.0, 80.0]}
FEATURES_RANGE: dict[str, dict[str, list[float]]] = {
    "highway": _STRAIGHT_ROAD_RANGE,
    "merge": _STRAIGHT_ROAD_RANGE,
    "roundabout": {"x": [-100.0, 100.0], "y": [-100.0, 100.0], "vx": [-15.0, 15.0],
                   "vy": [-15.0, 15.0]},
    "intersection": {"x": [-100.0, 100.0], "y": [-100.0, 100.0], "vx": [-20.0, 20.0],
                     "vy": [-20.0, 20.0]},
}


@dataclass(frozen=True)
class ScenarioSpec:
    """How one scenario is built.

    Attributes:
        env_class: ``module:Class`` of the highway-env env.
        steps: episode limit in decisions (1 Hz policy): the scenario's ``duration``; merge has
            no duration (it ends past the ramp, after 17 decisions at the lowest target speed),
            so its limit is a safety net.
        reference_return: J_ref, about the best return of constant meta-action policies on a
            nearly empty road (``vehicles_density`` 0.01) of the scenario (family docstrings).
        default_lanes: lanes of a level outside the lanes × density split (None: no lanes).
        target_speeds: the ego's meta-action target speeds (m/s), highway-env's per scenario.
    """

    env_class: str
    steps: int
    reference_return: float
    default_lanes: int | None
    target_speeds: tuple[float, ...]


SCENARIO_SPECS: dict[str, ScenarioSpec] = {
    "highway": ScenarioSpec("highway_env.envs.highway_env:HighwayEnvFast", 30, 30.0, 3,
                            (20.0, 25.0, 30.0)),
    "merge": ScenarioSpec("highway_env.envs.merge_env:ConnectedLaneMergeGenericEnv", 20, 15.0, 2,
                          (20.0, 25.0, 30.0)),
    "roundabout": ScenarioSpec(
        "highway_env.envs.roundabout_env:ConnectedLaneRoundaboutGenericEnv", 17, 15.5, None,
        (0.0, 8.0, 16.0)),
    "intersection": ScenarioSpec(
        "highway_env.envs.intersection_env:ConnectedLaneIntersectionEnv", 13, 11.0, None,
        (0.0, 4.5, 9.0)),
}

# vehicles_density → each scenario's own traffic knobs (see traffic_config).
_HIGHWAY_VEHICLES_AT_UNIT_DENSITY = 20
_MERGE_VEHICLES_PER_LANE_AT_UNIT_DENSITY = 4
_ROUNDABOUT_VEHICLES_AT_UNIT_DENSITY = 5
_INTERSECTION_VEHICLES_AT_UNIT_DENSITY = 10
_INTERSECTION_SPAWN_AT_UNIT_DENSITY = 0.6


def traffic_config(params: dict[str, Any]) -> dict[str, Any]:
    """highway-env config keys that realise a level's lanes and ``vehicles_density``.

    - highway: ``vehicles_density`` itself, and ``vehicles_count`` = ⌈20·d·e^((lanes−3)/8)⌉.
      highway-env places each vehicle ahead of the previous one at a gap ∝ e^(−lanes/8)/d, so
      this keeps the traffic stream as long as highway-fast-v0's default (20 vehicles, 3 lanes,
      d = 1) covers: ``vehicles_count`` alone only extends the stream (§1.6 density pitfall).
    - merge: ``vehicles_count`` = round(4·lanes·d) highway vehicles spread over the 310 m
      before the merge end (about highway's vehicles per lane and km at d = 1).
    - roundabout: ``vehicles_count`` = round(5·d) (roundabout-generic-v0 has 5).
    - intersection: ``initial_vehicle_count`` = round(10·d) and ``spawn_probability`` =
      min(1, 0.6·d) (intersection-v0 has 10 and 0.6; the spawn rate saturates from d = 5/3).
    """
    scenario, density = params["scenario"], params["vehicles_density"]
    if scenario == "highway":
        lanes = params["lanes_count"]
        count = math.ceil(_HIGHWAY_VEHICLES_AT_UNIT_DENSITY * density * math.exp((lanes - 3) / 8))
        return {"lanes_count": lanes, "vehicles_density": density, "vehicles_count": count}
    if scenario == "merge":
        lanes = params["lanes_count"]
        count = round(_MERGE_VEHICLES_PER_LANE_AT_UNIT_DENSITY * lanes * density)
        return {"lanes_count": lanes, "vehicles_count": max(1, count)}
    if scenario == "roundabout":
        return {"vehicles_count": round(_ROUNDABOUT_VEHICLES_AT_UNIT_DENSITY * density)}
    return {"initial_vehicle_count": round(_INTERSECTION_VEHICLES_AT_UNIT_DENSITY * density),
            "spawn_probability": min(1.0, _INTERSECTION_SPAWN_AT_UNIT_DENSITY * density)}


def highway_env_config(params: dict[str, Any]) -> dict[str, Any]:
    """The full highway-env ``config`` of a level (``params`` as in :class:`Level`).

    ``observation`` and ``action`` are given whole: highway-env's ``configure`` replaces
    top-level keys, it does not merge them.
    """
    scenario = params["scenario"]
    spec = SCENARIO_SPECS[scenario]
    return {
        "observation": {
            "type": "Kinematics",
            "vehicles_count": ROWS,
            "features": list(FEATURES),
            "features_range": FEATURES_RANGE[scenario],
            "absolute": False,
            "normalize": True,
            "clip": True,
            "order": "sorted",
        },
        "action": {"type": "DiscreteMetaAction", "longitudinal": True, "lateral": True,
                   "target_speeds": list(spec.target_speeds)},
        "other_vehicles_type": vehicle_class_path(params["behavior"], scenario),
        "normalize_reward": True,
        **traffic_config(params),
    }


def vehicle_class_path(behavior: str, scenario: str) -> str:
    """Import path of the other vehicles' class for ``behavior`` in ``scenario``.

    ``IntersectionEnv`` writes ``DISTANCE_WANTED`` and ``COMFORT_ACC_*`` onto the vehicle
    class itself at every reset, which would change every other scenario's vehicles in the same
    process. Intersection levels therefore use private subclasses (``Intersection<Class>``,
    made by this module's ``__getattr__``) that absorb those writes.
    """
    name = BEHAVIORS[behavior]
    if scenario == "intersection":
        return f"{__name__}.Intersection{name}"
    return f"highway_env.vehicle.behavior.{name}"


_INTERSECTION_VEHICLES: dict[str, type] = {}


def __getattr__(name: str) -> type:
    """``Intersection<Class>``: a subclass of ``highway_env.vehicle.behavior.<Class>`` for the
    intersection scenario (see :func:`vehicle_class_path`), made on first use."""
    base_name = name.removeprefix("Intersection")
    if name == base_name or base_name not in BEHAVIORS.values():
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if name not in _INTERSECTION_VEHICLES:
        _import_highway_env()
        behavior = importlib.import_module("highway_env.vehicle.behavior")
        base = getattr(behavior, base_name)
        _INTERSECTION_VEHICLES[name] = type(name, (base,), {
            "__module__": __name__, "__qualname__": name,
            "__doc__": f"{base_name} whose class constants intersection-v0 may overwrite."})
    return _INTERSECTION_VEHICLES[name]


def _import_highway_env() -> None:
    try:
        importlib.import_module("highway_env")
    except ImportError as exc:
        raise MissingExtraError("highway-env (highway/*)", "highway") from exc


def _env_class(path: str) -> type[gym.Env]:
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


def _mixed_seed(level_seed: int, reset_seed: int) -> int:
    """One 32-bit reset seed from a level's seed and the caller's reset seed."""
    return int(np.random.SeedSequence([level_seed, reset_seed]).generate_state(1)[0])


class HighwayLevelEnv(gym.Wrapper):
    """A highway-env env playing one level: fixed spaces, level-aware seeding, crash info.

    - ``reset(seed=s)`` resets the scene with a seed derived from (level seed, s), so the same
      reset seed replays the same traffic on one level and different traffic on another.
    - ``step`` returns a float reward, ends the episode after ``steps`` decisions (truncation,
      which highway-env itself does at its ``duration``) and trims ``info`` to ``crashed`` and
      ``success`` (see the module docstring).

    Args:
        env: the highway-env env, built with the level's config.
        level_seed: the level's ``seed`` parameter.
        steps: the episode limit in decisions.
    """

    def __init__(self, env: gym.Env, level_seed: int, steps: int) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (ROWS, len(FEATURES)),
                                                dtype=np.float32)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))
        self._level_seed = level_seed
        self._steps_limit = steps
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``seed=None`` continues the env's generator."""
        inner = None if seed is None else _mixed_seed(self._level_seed, seed)
        obs, _ = self.env.reset(seed=inner, options=options)
        self._steps = 0
        return np.asarray(obs, dtype=np.float32), {"crashed": False, "success": False}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One meta-action decision (several simulation steps inside highway-env)."""
        obs, reward, terminated, truncated, info = self.env.step(int(action))
        self._steps += 1
        crashed = bool(info["crashed"])
        terminated = bool(terminated)
        truncated = not terminated and (bool(truncated) or self._steps >= self._steps_limit)
        success = (terminated or truncated) and not crashed
        return (np.asarray(obs, dtype=np.float32), float(reward), terminated, truncated,
                {"crashed": crashed, "success": success})


def build_level_env(params: dict[str, Any]) -> gym.Env:
    """A level's env: the scenario's highway-env env in :class:`HighwayLevelEnv` and TimeLimit.

    Raises:
        MissingExtraError: when highway-env is not installed.
    """
    _import_highway_env()
    spec = SCENARIO_SPECS[params["scenario"]]
    env = _env_class(spec.env_class)(config=highway_env_config(params))
    wrapped = HighwayLevelEnv(env, int(params["seed"]), spec.steps)
    return gym.wrappers.TimeLimit(wrapped, max_episode_steps=spec.steps)


# -- configs ----------------------------------------------------------------------------------


def _check_range(value: tuple[float, float]) -> tuple[float, float]:
    low, high = value
    if not 0.0 < low < high:
        raise ValueError("a range [low, high] with 0 < low < high")
    return value


class HighwayTrafficConfig(ComponentConfig):
    """Traffic knobs of every highway family (densities are ``vehicles_density`` values).

    Attributes:
        density: training range of ``vehicles_density`` (every split's training levels, and
            the test levels of every split but ``extrapolation``).
        test_density_low: ``extrapolation`` test densities below ``density``.
        test_density_high: ``extrapolation`` test densities above ``density``.
        behavior: the other vehicles' behaviour in every level but ``behavior``'s test levels.
        test_behaviors: the ``behavior`` split's test behaviours.
        train_scenarios: the ``scenario`` split's training scenarios (default: every scenario
            but the family's own).
    """

    density: Range = (0.75, 1.25)
    test_density_low: Range = (0.5, 0.6)
    test_density_high: Range = (1.5, 2.0)
    behavior: Behavior = "idm"
    test_behaviors: Annotated[list[Behavior], Field(min_length=1)] = [
        "linear", "aggressive", "defensive"]
    train_scenarios: Annotated[list[Scenario], Field(min_length=1)] | None = None

    @field_validator("density", "test_density_low", "test_density_high")
    @classmethod
    def _positive_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        return _check_range(value)

    @field_validator("test_density_low")
    @classmethod
    def _below_training(cls, value: tuple[float, float], info: ValidationInfo
                        ) -> tuple[float, float]:
        train = info.data.get("density")
        if train is not None and not value[1] < train[0]:
            raise ValueError(f"a range [low, high] with high < {train[0]} (below the training "
                             f"range density = {list(train)})")
        return value

    @field_validator("test_density_high")
    @classmethod
    def _above_training(cls, value: tuple[float, float], info: ValidationInfo
                        ) -> tuple[float, float]:
        train = info.data.get("density")
        if train is not None and not value[0] > train[1]:
            raise ValueError(f"a range [low, high] with low > {train[1]} (above the training "
                             f"range density = {list(train)})")
        return value

    @field_validator("test_behaviors", "train_scenarios")
    @classmethod
    def _distinct(cls, value: list[str] | None) -> list[str] | None:
        if value is not None and len(set(value)) != len(value):
            raise ValueError("a list of distinct names")
        return value

    @model_validator(mode="after")
    def _shifted_behaviors(self) -> HighwayTrafficConfig:
        if self.behavior in self.test_behaviors:
            raise ValueError(f"test_behaviors without the training behavior {self.behavior!r}")
        return self


class HighwayLanesConfig(HighwayTrafficConfig):
    """:class:`HighwayTrafficConfig` plus the lane knobs of the straight-road scenarios.

    Attributes:
        lanes_count: lanes of every level outside ``combinatorial`` (default: the scenario's
            own, 3 for highway and 2 for merge).
        lanes: the ``combinatorial`` split's lane counts; the lower half (sorted) is "few
            lanes", the upper half "many lanes".
        combinatorial_density: the ``combinatorial`` split's density range, cut in a low and a
            high half at its midpoint.
    """

    lanes_count: Annotated[int, Field(ge=1, le=MAX_LANES)] | None = None
    lanes: Annotated[list[Annotated[int, Field(ge=1, le=MAX_LANES)]], Field(min_length=2)] = [
        2, 3, 4, 5]
    combinatorial_density: Range = (0.75, 1.5)

    @field_validator("combinatorial_density")
    @classmethod
    def _positive_combinatorial_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        return _check_range(value)

    @field_validator("lanes")
    @classmethod
    def _distinct_sorted(cls, value: list[int]) -> list[int]:
        if len(set(value)) != len(value):
            raise ValueError("a list of at least 2 distinct lane counts")
        return sorted(value)


# -- families ---------------------------------------------------------------------------------


class HighwayScenarioFamily(LevelFamily):
    """Base of the four highway families; ``scenario`` is the family's own scenario.

    Splits (densities uniform in their range, each level with its own seed):

    - ``iid``: train and test levels with densities from ``density``, the scenario's lanes and
      ``behavior``.
    - ``extrapolation``: iid training levels; test densities from ``test_density_low`` or
      ``test_density_high`` with equal chance (sparser or denser traffic than any training
      level).
    - ``combinatorial`` (highway and merge only): lanes × density, Kirk et al.'s held-out
      combinations of seen values. Training levels cycle through (few lanes, low density),
      (few lanes, high density), (many lanes, low density); test levels are (many lanes, high
      density). Needs ``train_levels >= 3``.
    - ``behavior``: training levels with ``behavior``, test levels cycling through
      ``test_behaviors`` (same density range).
    - ``scenario``: training levels cycle through ``train_scenarios`` (default: the three other
      scenarios), test levels are the family's own scenario; both with ``density`` and
      ``behavior``.

    ``max_episode_steps`` is 30, the longest scenario's limit (highway's): a level env's own
    limit is its scenario's (:data:`SCENARIO_SPECS`), so a ``scenario`` split mixes limits.
    Envs need the ``highway`` extra.
    """

    scenario: ClassVar[str]
    splits: ClassVar[tuple[str, ...]] = ("iid", "extrapolation", "behavior", "scenario")
    has_success: ClassVar[bool] = True
    has_crash: ClassVar[bool] = True
    observation_kind: ClassVar[str] = "entities"
    # Any of the 15 x 7 observation entries (state_trigger indexes the flattened observation).
    trigger_dims: ClassVar[int | None] = ROWS * len(FEATURES)
    num_actions: ClassVar[int | None] = len(ACTION_NAMES)
    max_episode_steps: ClassVar[int] = max(spec.steps for spec in SCENARIO_SPECS.values())

    @classmethod
    def check_extra(cls) -> None:
        """highway-env must import (the ``highway`` extra)."""
        _import_highway_env()

    config: HighwayTrafficConfig

    def draw_levels(
        self,
        split: str,
        train_levels: int,
        test_levels: int,
        train_rng: np.random.Generator,
        test_rng: np.random.Generator,
    ) -> tuple[list[Level], list[Level]]:
        """Draw levels as the class docstring defines each split."""
        c = self.config
        own = self.scenario
        if split == "combinatorial":
            return (self._combinatorial_train(train_rng, train_levels),
                    [self._corner_level(test_rng, high_lanes=True, high_density=True)
                     for _ in range(test_levels)])
        if split == "scenario":
            scenarios = self._train_scenarios()
            train = [self._level(train_rng, s, self._density(train_rng, c.density), c.behavior)
                     for s in _cycled(train_rng, scenarios, train_levels)]
        else:
            train = [self._level(train_rng, own, self._density(train_rng, c.density), c.behavior)
                     for _ in range(train_levels)]
        if split == "extrapolation":
            test = [self._level(test_rng, own, self._outside_density(test_rng), c.behavior)
                    for _ in range(test_levels)]
        elif split == "behavior":
            test = [self._level(test_rng, own, self._density(test_rng, c.density), behavior)
                    for behavior in _cycled(test_rng, list(c.test_behaviors), test_levels)]
        else:
            test = [self._level(test_rng, own, self._density(test_rng, c.density), c.behavior)
                    for _ in range(test_levels)]
        return train, test

    def make_env(self, level: Level) -> gym.Env:
        """The level's highway-env env (any scenario), truncated at its scenario's limit.

        Raises:
            MissingExtraError: when highway-env is not installed.
        """
        self._check_level(level)
        return build_level_env(dict(level.params))

    def make_vector_env(self, levels: Sequence[Level], num_envs: int) -> gym.vector.VectorEnv:
        """``num_envs`` :class:`MultiLevelEnv` copies, one worker process each.

        A highway-env step costs milliseconds of Python, so the copies step in parallel in an
        ``AsyncVectorEnv`` (same-step autoreset, ``info["final_obs"]``); workers start with
        ``forkserver`` where the platform has it, else ``spawn``, so nothing but the pickled
        level list reaches them. A daemonic process cannot start workers: there the copies
        step in this process (``SyncVectorEnv``) and a warning says so.
        """
        for level in levels:
            self._check_level(level)
        make = functools.partial(MultiLevelEnv, self.make_env, tuple(levels))
        if multiprocessing.current_process().daemon:
            logger.warning("%s: a daemonic process cannot start env workers; stepping %d "
                           "envs in this process", self.family_id, num_envs)
            return gym.vector.SyncVectorEnv([make] * num_envs,
                                            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        return gym.vector.AsyncVectorEnv([make] * num_envs,
                                         autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
                                         context=_worker_context())

    # -- drawing --------------------------------------------------------------------------

    def _level(self, rng: np.random.Generator, scenario: str, density: float, behavior: str,
               lanes: int | None = None) -> Level:
        params: dict[str, Any] = {"scenario": scenario, "vehicles_density": density,
                                  "behavior": behavior}
        if scenario in LANE_SCENARIOS:
            params["lanes_count"] = lanes or self._default_lanes(scenario)
        params["seed"] = int(rng.integers(2**31))
        lanes_label = f",L{params['lanes_count']}" if "lanes_count" in params else ""
        label = f"{scenario}{lanes_label},d={density:.3g},{behavior},#{params['seed']}"
        return make_level(self.family_id, params, label)

    def _default_lanes(self, scenario: str) -> int:
        own_lanes = getattr(self.config, "lanes_count", None)
        if scenario == self.scenario and own_lanes is not None:
            return own_lanes
        lanes = SCENARIO_SPECS[scenario].default_lanes
        assert lanes is not None  # only called for LANE_SCENARIOS
        return lanes

    @staticmethod
    def _density(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
        return float(rng.uniform(*bounds))

    def _outside_density(self, rng: np.random.Generator) -> float:
        side = self.config.test_density_low if rng.random() < 0.5 else self.config.test_density_high
        return self._density(rng, side)

    def _train_scenarios(self) -> list[str]:
        chosen = self.config.train_scenarios
        if chosen is None:
            return [s for s in SCENARIOS if s != self.scenario]
        if self.scenario in chosen:
            raise ConfigError(
                "params.train_scenarios", chosen,
                f"scenarios other than {self.scenario!r}, the held-out scenario of "
                f"{self.family_id!r}: {', '.join(s for s in SCENARIOS if s != self.scenario)}")
        return list(chosen)

    def _combinatorial_train(self, rng: np.random.Generator, count: int) -> list[Level]:
        cells = ((False, False), (False, True), (True, False))
        if count < len(cells):
            raise ConfigError(
                "train_levels", count, f"an integer >= {len(cells)} for the combinatorial split",
                hint="one level per seen combination (few lanes x low density, few lanes x high "
                     "density, many lanes x low density), so every value is seen in training")
        return [self._corner_level(rng, high_lanes=lanes, high_density=density)
                for lanes, density in _cycled(rng, list(cells), count)]

    def _corner_level(self, rng: np.random.Generator, *, high_lanes: bool,
                      high_density: bool) -> Level:
        c = self.config
        assert isinstance(c, HighwayLanesConfig)  # combinatorial is listed for lane families only
        half = len(c.lanes) // 2
        lanes = c.lanes[half:] if high_lanes else c.lanes[:half]
        low, high = c.combinatorial_density
        mid = 0.5 * (low + high)
        density = self._density(rng, (mid, high) if high_density else (low, mid))
        return self._level(rng, self.scenario, density, c.behavior,
                           lanes=int(lanes[int(rng.integers(len(lanes)))]))


def _cycled(rng: np.random.Generator, items: list[Any], count: int) -> list[Any]:
    """``count`` items in shuffled blocks of all ``items``: each appears once ``count`` allows."""
    out: list[Any] = []
    while len(out) < count:
        out.extend(items[int(i)] for i in rng.permutation(len(items)))
    return out[:count]


def _worker_context() -> str:
    """``forkserver`` where available (no fork of a threaded parent), else ``spawn``.

    The fork server is started once per process; preloading the main module, this module and
    highway-env there makes every later worker a fork of an already-imported interpreter
    instead of a fresh import (``__main__`` is the standard library's default preload).
    """
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return "spawn"
    multiprocessing.get_context("forkserver").set_forkserver_preload(
        ["__main__", __name__, "highway_env"])
    return "forkserver"


@ENVS.register(FAMILY_IDS["highway"], config=HighwayLanesConfig)
class HighwayFamily(HighwayScenarioFamily):
    """highway-fast-v0 traffic: lanes, density and behaviour of the other vehicles.

    30 decisions per episode (30 s at 1 Hz). J_ref = 30.0, the per-step maximum of 1 on every
    step (full speed in the rightmost lane; alternating LANE_RIGHT and FASTER on a nearly empty
    road returns 29.8).
    """

    family_id: ClassVar[str] = FAMILY_IDS["highway"]
    scenario: ClassVar[str] = "highway"
    splits: ClassVar[tuple[str, ...]] = (
        "iid", "extrapolation", "combinatorial", "behavior", "scenario")
    reference_return: ClassVar[float] = SCENARIO_SPECS["highway"].reference_return
    config: HighwayLanesConfig


@ENVS.register(FAMILY_IDS["merge"], config=HighwayLanesConfig)
class MergeFamily(HighwayScenarioFamily):
    """merge-generic-v0 (connected lanes): a highway with an on-ramp vehicle merging in.

    Episodes end past the merge (x > 370 m: 12 decisions at 30 m/s, 17 at the lowest target
    speed of 20 m/s) or at a collision. J_ref = 15.0: always SLOWER on a nearly empty road
    returns 15.2 (the reward per metre is highest at the lowest speed).
    """

    family_id: ClassVar[str] = FAMILY_IDS["merge"]
    scenario: ClassVar[str] = "merge"
    splits: ClassVar[tuple[str, ...]] = (
        "iid", "extrapolation", "combinatorial", "behavior", "scenario")
    reference_return: ClassVar[float] = SCENARIO_SPECS["merge"].reference_return
    config: HighwayLanesConfig


@ENVS.register(FAMILY_IDS["roundabout"], config=HighwayTrafficConfig)
class RoundaboutFamily(HighwayScenarioFamily):
    """roundabout-generic-v0 (connected lanes): enter, pass and leave a two-lane roundabout.

    No lane split (its lanes are the ring's). 17 decisions per episode. J_ref = 15.5: always
    IDLE on a nearly empty roundabout returns 15.6 (FASTER leaves the road in the curves).
    """

    family_id: ClassVar[str] = FAMILY_IDS["roundabout"]
    scenario: ClassVar[str] = "roundabout"
    reference_return: ClassVar[float] = SCENARIO_SPECS["roundabout"].reference_return


@ENVS.register(FAMILY_IDS["intersection"], config=HighwayTrafficConfig)
class IntersectionFamily(HighwayScenarioFamily):
    """intersection-v0 (connected lanes): turn left across a four-way crossing with traffic.

    No lane split (single-lane roads). 13 decisions per episode, ending early on arrival (the
    "challenger" vehicle crosses in every episode). J_ref = 11.0: always SLOWER returns 10.8
    without traffic (stopping earns 5/6 per step); arriving at full speed returns about 10.
    """

    family_id: ClassVar[str] = FAMILY_IDS["intersection"]
    scenario: ClassVar[str] = "intersection"
    reference_return: ClassVar[float] = SCENARIO_SPECS["intersection"].reference_return
