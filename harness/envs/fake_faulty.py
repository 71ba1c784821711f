"""``fake/faulty``: the corridor family with an injected fault, for executor and fault tests.

With the default ``fault = "none"`` it is ``fake/corridor`` under another id. Otherwise every
level env misbehaves once it has taken ``fault_at_step`` steps (counted per env copy, across
episodes):

- ``raise``: ``step`` raises ``RuntimeError`` (the run ends ``failed``);
- ``hang``: ``step`` sleeps ``hang_s`` seconds (a run timeout must kill the worker);
- ``crash``: the process kills itself with SIGKILL, as the kernel's OOM killer would (only
  under the ``process`` or ``ray`` executor: under ``serial`` it kills the caller);
- ``nan_reward``: every reward from then on is NaN (the loss diverges).

``tally_dir`` makes faults countable across processes: each fault that fires first leaves a
file ``fault-<n>`` there, and with ``max_faults`` a fault fires only while fewer than
``max_faults`` such files exist (``crash`` once, then succeed on the retry). It is a relative
path inside the run's results folder (``harness.runner.run.results_folder``), so a suite
cannot make a run write anywhere else.
"""

from __future__ import annotations

import itertools
import os
import signal
import time
from pathlib import PurePath, PureWindowsPath
from typing import Any, ClassVar, Literal

import gymnasium as gym
from pydantic import Field, field_validator, model_validator

from harness.envs.base import Level
from harness.envs.fake import FakeCorridorConfig, FakeCorridorEnv, FakeCorridorFamily
from harness.registry import ENVS

FAMILY_ID = "fake/faulty"

Fault = Literal["none", "raise", "hang", "crash", "nan_reward"]


class FaultyCorridorConfig(FakeCorridorConfig):
    """The corridor's lengths plus which fault fires, when, and how often."""

    fault: Fault = "none"
    fault_at_step: int = Field(0, ge=0, le=1_000_000)
    hang_s: float = Field(3600.0, gt=0.0, le=86_400.0)
    tally_dir: str | None = Field(None, min_length=1, max_length=200)
    max_faults: int | None = Field(None, ge=1, le=1000)

    @field_validator("tally_dir")
    @classmethod
    def _inside_the_results_folder(cls, value: str | None) -> str | None:
        if value is not None:
            path = PurePath(value)
            if path.is_absolute() or PureWindowsPath(value).is_absolute() or ".." in path.parts:
                raise ValueError("a relative path inside the results folder, without '..' "
                                 "(e.g. \"fault-tally\")")
        return value

    @model_validator(mode="after")
    def _max_faults_needs_a_tally(self) -> FaultyCorridorConfig:
        if self.max_faults is not None and self.tally_dir is None:
            raise ValueError("max_faults counts the files in tally_dir: set tally_dir too")
        return self


class FaultInjection(gym.Wrapper):
    """Fires ``config.fault`` at every step from the ``fault_at_step``-th on (0-based)."""

    def __init__(self, env: gym.Env, config: FaultyCorridorConfig) -> None:
        super().__init__(env)
        self._config = config
        self._steps = 0
        self._armed: bool | None = None  # decided (and a tally slot taken) when first due

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Step the corridor, then misbehave as configured once the fault is due."""
        step = self._steps
        self._steps += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        fault = self._config.fault
        if fault == "none" or step < self._config.fault_at_step:
            return obs, reward, terminated, truncated, info
        if self._armed is None:
            self._armed = _claim_fault(self._config)
        if not self._armed:
            return obs, reward, terminated, truncated, info
        if fault == "raise":
            raise RuntimeError(f"{FAMILY_ID}: injected fault at step {step}")
        if fault == "hang":
            time.sleep(self._config.hang_s)
        elif fault == "crash":
            os.kill(os.getpid(), signal.SIGKILL)
        else:  # nan_reward
            reward = float("nan")
        return obs, reward, terminated, truncated, info


def _claim_fault(config: FaultyCorridorConfig) -> bool:
    """Whether the fault may fire now; with ``tally_dir``, atomically takes one slot there."""
    if config.tally_dir is None:
        return True
    from harness.runner.run import results_folder

    root = results_folder()
    if root is None:
        raise RuntimeError(f"{FAMILY_ID}: tally_dir needs a run with a results folder "
                           "(run_suite)")
    tally = root / config.tally_dir
    tally.mkdir(parents=True, exist_ok=True)
    for n in itertools.count():
        if config.max_faults is not None and n >= config.max_faults:
            return False
        try:
            os.close(os.open(tally / f"fault-{n}", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            continue
        return True
    raise AssertionError("unreachable")  # pragma: no cover


@ENVS.register(FAMILY_ID, config=FaultyCorridorConfig)
class FaultyCorridorFamily(FakeCorridorFamily):
    """Corridor levels whose envs fail on purpose (raise, hang, crash, NaN reward): tests of
    executors, timeouts and retries."""

    family_id: ClassVar[str] = FAMILY_ID

    config: FaultyCorridorConfig

    def make_env(self, level: Level) -> gym.Env:
        """The level's corridor with the fault injected, truncated like ``fake/corridor``."""
        self._check_level(level)
        env = FaultInjection(
            FakeCorridorEnv(level.params["length"], level.params["start"],
                            self.config.min_length, self.config.max_length),
            self.config)
        return gym.wrappers.TimeLimit(env, max_episode_steps=self.max_episode_steps)
