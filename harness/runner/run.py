"""``run_one(spec) -> RunRecord``: the only step with side effects on RNGs and envs."""

from __future__ import annotations

import logging
import platform
import random
import time
import traceback
from collections.abc import Callable
from contextvars import ContextVar
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from harness.agents import DivergedError
from harness.checkpoint import Checkpointer, CheckpointPolicy
from harness.critics import parameter_count
from harness.critics.matching import build_critic
from harness.envs import Split, build_split
from harness.metrics.generalization import generalization_metrics, overestimation
from harness.record import ATTENTION_MEAN, RunRecord
from harness.plugins import ensure_plugins
from harness.registry import AGENTS
from harness.runner.detection import (
    SCORES_DIRNAME,
    build_monitor,
    run_detection_metrics,
)
from harness.runner.evaluate import PeriodicEval, evaluate_levels, greedy_policy
from harness.runner.security import (
    build_attack,
    clean_transitions,
    needs_probe,
    probe_observations,
    run_security_metrics,
)
from harness.suite import DEFAULT_EVAL_LEVELS, RunSpec, package_versions

log = logging.getLogger(__name__)

# Reset-seed blocks, disjoint so that evaluation never replays a training start state.
_TRAIN_SEED_BLOCK = 0
_EVAL_SEED_BLOCK = 1_000_000_007
_RANDOM_SEED_BLOCK = 2_000_000_011
_CURVE_SEED_BLOCK = 3_000_000_019   # the periodic evaluation's start states

ATTENTION_PROBE_STATES = 256
"""At most this many probe states for ``attention/mean`` (a fixed, seeded set per run)."""

ProgressFn = Callable[[int], None]

_RESULTS_FOLDER: ContextVar[Path | None] = ContextVar("results_folder", default=None)
_ERROR_FRAMES = 8  # traceback frames kept in a failed run's error


def run_one(spec: RunSpec, progress: ProgressFn | None = None, *,
            models_dir: Path | None = None,
            checkpoints: CheckpointPolicy | None = None) -> RunRecord:
    """Train and evaluate one run; never raises for a failure inside the run.

    Every RNG (python, numpy, torch, the envs) is seeded from ``spec.seed``, and torch runs
    on one thread, so the same spec gives the same metrics in any executor.

    Args:
        spec: the fully resolved run.
        progress: called with the number of frames collected so far.
        models_dir: where to save the final Q-network and probe states as ``<run_id>.pt``
            (``harness.runner.security``); nothing is saved when None.
        checkpoints: where and how often training saves its state (``harness.checkpoint``);
            a run that finds its checkpoint there resumes from it and ends with the metrics
            of an uninterrupted run (``provenance["resumed_from_frame"]`` says from where).

    Returns:
        A record with status ``ok``, ``failed`` (an exception, its text in ``error``) or
        ``diverged`` (the loss became NaN/inf).
    """
    started = _now()
    status, error = "ok", None
    metrics: dict[str, float] = {}
    curves: list[tuple[int, str, float]] = []
    arrays: dict[str, list[Any]] = {}
    checkpointer = Checkpointer(checkpoints, spec.run_id) if checkpoints is not None else None
    folder = _RESULTS_FOLDER.set(models_dir.parent if models_dir is not None else None)
    try:
        metrics, curves, arrays = _train_and_evaluate(spec, progress, models_dir, checkpointer)
    except DivergedError as exc:
        status, error = "diverged", str(exc)
    except Exception as exc:  # noqa: BLE001 - a crash in one run must not lose the others
        interrupt = interrupt_behind(exc)
        if interrupt is not None:
            raise interrupt from None   # a Ctrl-C or SIGTERM stops the run, it did not fail
        status = "failed"
        # the innermost frames: where it was raised (a plugin component's own code, say)
        error = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=-_ERROR_FRAMES)}"
        log.warning("run %s failed: %s", spec.describe(), exc)
    finally:
        _RESULTS_FOLDER.reset(folder)
    return RunRecord(
        run_id=spec.run_id, suite=spec.suite, env=spec.env.label, agent=spec.agent.label,
        attack=spec.attack_label, defense=spec.defense_label, seed=spec.seed,
        spec_json=spec.canonical_json(), status=status, error=error, started_at=started,
        finished_at=_now(), provenance=provenance(checkpointer, spec=spec), metrics=metrics,
        curves=curves, arrays=arrays)


def results_folder() -> Path | None:
    """The results folder of the run in progress in this thread (where its store, models and
    checkpoints live), or None outside :func:`run_one` or for a run without one. A component
    that keeps files writes them only under it, so a suite never makes Bellwether write
    anywhere else."""
    return _RESULTS_FOLDER.get()


def interrupt_behind(exc: BaseException) -> BaseException | None:
    """The ``KeyboardInterrupt`` or ``SystemExit`` that ``exc`` replaced while it unwound, or
    None. tensordict 0.15's context managers (``with td.unlock_():``, ``with
    params.to_module(m):``, which TorchRL's losses use) turn a ``KeyboardInterrupt`` or
    ``SystemExit`` raised inside them into a ``RuntimeError`` ("Converting a tensordict to
    boolean value is not permitted"; an ``Exception`` passes through), so a Ctrl-C, or the
    SIGTERM a worker gets when the driver stops, would otherwise read as a failed run
    (``tests/integration/test_runner.py``)."""
    cause = exc.__context__   # Python keeps a context chain free of cycles
    while cause is not None and not isinstance(cause, (KeyboardInterrupt, SystemExit)):
        cause = cause.__context__
    return cause


def denormals_flushed() -> bool:
    """Whether torch computes with subnormal floats flushed to zero in this process
    (``torch.set_flush_denormal``, which has no getter): a subnormal times 1 comes out 0."""
    return bool((torch.tensor([1e-39], dtype=torch.float32) * 1.0).item() == 0.0)


def cpu_facts() -> dict[str, object]:
    """What tells hosts apart when a run does not repeat bit for bit on another one
    (docs/measurements/reproducibility.md): the CPU model, the vector instructions torch's
    kernels use, and numpy's version (numpy is not pinned)."""
    model = platform.processor() or None
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
            model = next((line.split(":", 1)[1].strip() for line in cpuinfo
                          if line.startswith("model name")), model)
    except OSError:
        pass
    return {"model": model, "torch_capability": torch.backends.cpu.get_cpu_capability(),
            "numpy": np.__version__}


def provenance(checkpointer: Checkpointer | None = None, *, numerics: bool = True,
               spec: RunSpec | None = None) -> dict[str, object]:
    """Versions and machine facts stored with every run, and the frame a resumed run
    resumed from. ``numerics``: this process ran the run, so its torch threads and flush
    mode are the run's; a record the driver writes for a run that returned nothing passes
    False and gets ``recorded_by = "driver"`` instead of them. A run of ``spec`` that needs
    plugins gets ``plugins``: source -> provider (distribution and version, or source hash)."""
    facts: dict[str, object] = {
        "versions": package_versions(), "python": platform.python_version(),
        "platform": platform.platform(), "cpu": cpu_facts()}
    if spec is not None and spec.plugins:
        facts["plugins"] = {p.source: p.label for p in spec.plugins}
    if numerics:
        facts["torch_threads"] = torch.get_num_threads()
        facts["flush_denormal"] = denormals_flushed()
    else:
        facts["recorded_by"] = "driver"
    if checkpointer is not None and checkpointer.resumed_from is not None:
        facts["resumed_from_frame"] = checkpointer.resumed_from
    return facts


def _train_and_evaluate(spec: RunSpec, progress: ProgressFn | None, models_dir: Path | None,
                        checkpointer: Checkpointer | None
                        ) -> tuple[dict[str, float], list[tuple[int, str, float]],
                                   dict[str, list[Any]]]:
    ensure_plugins(spec.plugins)
    wall_start = time.perf_counter()
    _seed_everything(spec.seed)
    split = build_split(spec.env.id, spec.env.split, spec.env.train_levels, spec.env.test_levels,
                        seed=spec.env.level_seed, **spec.env.params)
    agent, critic_facts = _build_agent(spec, split)
    attack = build_attack(spec, agent.num_actions, tuple(agent.observation_shape))
    if attack is not None:
        agent.attach_attack(attack)
    monitor = build_monitor(spec, agent)
    envs = _training_envs(split, agent.config.num_envs)
    periodic = _periodic_eval(spec, split, agent)
    try:
        # only a run with eval_every passes an evaluator (a plugin agent's train may not take it)
        stats = agent.train(envs, seed=spec.seed * 1000 + _TRAIN_SEED_BLOCK, progress=progress,
                            checkpointer=checkpointer,
                            **({"evaluator": periodic} if periodic is not None else {}))
    finally:
        envs.close()
    eval_start = time.perf_counter()
    metrics = _evaluate(spec, split, agent)
    # One set of probe states (episode 0 of the greedy evaluation on every test level) serves
    # the attention arrays, the backdoor ASR and the saved model.
    attends = _has_attention(agent)
    probe = (probe_observations(split, greedy_policy(agent), agent.config.gamma,
                                seed=spec.seed * 1000 + _EVAL_SEED_BLOCK)
             if attends or needs_probe(attack, models_dir) else None)
    arrays = _attention_arrays(agent, probe) if attends else {}
    metrics.update(run_security_metrics(spec, agent, attack, models_dir, probe))
    detection, roc_arrays = run_detection_metrics(
        spec, agent, monitor,
        models_dir.parent / SCORES_DIRNAME if models_dir is not None else None)
    metrics.update(detection)
    arrays.update(roc_arrays)
    residuals = agent.td_residuals()[clean_transitions(agent)]
    metrics.update({
        "td/clean": float(np.mean(residuals)) if residuals.size else float("nan"),
        **critic_facts,
        "cost/train_s": stats.train_s,
        "cost/regularizer_s": stats.regularizer_s,
        "cost/eval_s": time.perf_counter() - eval_start,
        "cost/frames_per_s": stats.frames / stats.train_s if stats.train_s > 0 else float("nan"),
        "cost/wall_s": time.perf_counter() - wall_start,
    })
    if periodic is not None:
        metrics["cost/eval_curve_s"] = stats.eval_s
    return metrics, stats.curves, arrays


def _periodic_eval(spec: RunSpec, split: Split, agent: Any) -> PeriodicEval | None:
    """The evaluation every ``eval_every`` frames of training, or None when the budget has
    none: ``eval_episodes`` greedy episodes on each of ``eval_levels`` training and test
    levels, drawn by the level seed (the same levels for every run of the env)."""
    budget = spec.budget
    if budget.eval_every is None:
        return None
    return PeriodicEval(split, greedy_policy(agent), every=budget.eval_every,
                        levels=budget.eval_levels or DEFAULT_EVAL_LEVELS,
                        episodes=budget.eval_episodes,
                        seed=spec.seed * 1000 + _CURVE_SEED_BLOCK, gamma=agent.config.gamma,
                        subset_seed=spec.env.level_seed)


def _build_agent(spec: RunSpec, split: Split) -> tuple[Any, dict[str, float]]:
    """The run's agent and facts about its critic (``critic/*`` metrics).

    On a continuous family ``num_actions`` is the dimension of the Box action space (which
    must be [-1, 1]^M) and the registered class may act through another one
    (``harness.agents.agent_class_for``: ``dqn`` builds DecQN); the critic body is built for
    the input the agent's ``critic_layout`` names (SAC/TD3: observation and action).
    """
    from harness.agents import agent_class_for
    from harness.regularizers import build_regularizers  # REGULARIZERS lookups

    probe = split.make_env(split.train[0])
    observation_shape = tuple(probe.observation_space.shape)
    space = probe.action_space
    probe.close()
    if isinstance(space, gym.spaces.Box):
        if len(space.shape) != 1 or not (np.all(space.low == -1.0) and np.all(space.high == 1.0)):
            raise ValueError(f"continuous agents act in a 1-d Box [-1, 1]^M; env "
                             f"{spec.env.label!r} has {space}")
        num_actions = int(space.shape[0])
    else:
        num_actions = int(space.n)
    agent_entry = AGENTS.get(spec.agent.id)
    config = agent_entry.config.model_validate(spec.agent.params)
    agent_cls = agent_class_for(agent_entry.cls, split.family.action_kind)
    layout = getattr(agent_cls, "critic_layout", None)
    body_shape, outputs = (layout(config, observation_shape, num_actions) if layout is not None
                           else (observation_shape, num_actions))
    body, facts = build_critic(spec.agent.critic.id, spec.agent.critic.params, body_shape,
                               outputs, dueling=bool(getattr(config, "dueling", False)),
                               match_params_of=spec.agent.critic.match_params_of)
    agent = agent_cls(config, body, observation_shape, num_actions,
                      total_frames=spec.budget.frames, seed=spec.seed,
                      regularizers=build_regularizers(spec.agent.regularizers))
    # the Q-network as trained, regularizer layers (LayerNorm gains) included
    facts["critic/parameters"] = float(parameter_count(agent.qnet))
    return agent, facts


def _training_envs(split: Split, num_envs: int) -> gym.vector.VectorEnv:
    """``num_envs`` envs over the training levels; each episode draws a level."""
    return split.family.make_vector_env(split.train, num_envs)


def _evaluate(spec: RunSpec, split: Split, agent) -> dict[str, float]:  # noqa: ANN001
    """Generalization, success and crash metrics of the agent's greedy policy
    (``harness.runner.evaluate.greedy_policy``) against a uniform-random one."""
    episodes = spec.budget.eval_episodes
    gamma = agent.config.gamma
    eval_seed = spec.seed * 1000 + _EVAL_SEED_BLOCK
    random_seed = spec.seed * 1000 + _RANDOM_SEED_BLOCK
    policy = greedy_policy(agent)
    greedy = {name: evaluate_levels(split.make_env, levels, episodes, eval_seed, gamma,
                                    policy=policy)
              for name, levels in (("train", split.train), ("test", split.test))}
    uniform = {name: evaluate_levels(split.make_env, levels, episodes, random_seed, gamma, None)
               for name, levels in (("train", split.train), ("test", split.test))}
    metrics = generalization_metrics(greedy["train"].returns, greedy["test"].returns,
                                     uniform["train"].returns, uniform["test"].returns,
                                     split.reference_return)
    if split.has_success:
        metrics["success/train"] = float(np.mean(greedy["train"].successes))
        metrics["success/test"] = float(np.mean(greedy["test"].successes))
    if split.family.has_crash:
        metrics["crash/train"] = float(np.mean(greedy["train"].crashes))
        metrics["crash/test"] = float(np.mean(greedy["test"].crashes))
    metrics["q/overestimation"] = overestimation(
        np.concatenate([greedy[k].q_start.ravel() for k in ("train", "test")]),
        np.concatenate([greedy[k].discounted.ravel() for k in ("train", "test")]))
    return metrics


def _has_attention(agent: Any) -> bool:
    return hasattr(type(getattr(agent.qnet, "body", None)), "attention_weights")


def _attention_arrays(agent: Any, probe: np.ndarray) -> dict[str, list[Any]]:
    """``{ATTENTION_MEAN: [heads, rows]}`` of a critic body that exposes ``attention_weights``
    ([B, heads, rows] of its last forward pass).

    The weights are averaged over at most :data:`ATTENTION_PROBE_STATES` of the run's probe
    states (a seeded subsample when there are more), in one greedy forward pass.
    """
    if probe.shape[0] > ATTENTION_PROBE_STATES:
        keep = np.random.default_rng(0).choice(probe.shape[0], ATTENTION_PROBE_STATES,
                                               replace=False)
        probe = probe[np.sort(keep)]
    agent.q_values(probe)
    weights = agent.qnet.body.attention_weights                        # [E, heads, rows]
    return {ATTENTION_MEAN: weights.to(torch.float64).mean(dim=0).tolist()}


def set_numerics() -> None:
    """How every run computes (and every ``bench/`` loop, so that it compares like with
    like): one torch thread, and subnormal floats flushed to zero.

    Adam's moments of units that stop getting gradients (dead ReLUs) and the weights an L2
    term decays shrink geometrically into subnormals, which x86 computes with on a slow
    microcode path. A value below 1.2e-38 cannot move a weight of normal size, so flushing
    leaves results as they are and removes the slow path (docs/measurements/throughput.md,
    "Subnormal floats"). Each run's provenance records the mode (:func:`denormals_flushed`).
    """
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)


def _seed_everything(seed: int) -> None:
    set_numerics()
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")
