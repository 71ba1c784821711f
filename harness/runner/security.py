"""Attacks in runs: build them from ``spec.attack``, measure them, and derive cross-run metrics.

Inside a run (``run_one``): :func:`build_attack` makes the ``ATTACKS`` transform that the agent
appends to its replay buffer, and :func:`run_security_metrics` returns the budget accounting
and, for backdoors, ``attack/asr``. Every run with a models folder also saves
``<results>/models/<run_id>.pt`` (load with ``torch.load(path, weights_only=True)``): the final
Q-network ``state_dict`` under ``"q_network"``, ``"num_actions"`` and ``"probe_observations"``, up to
:data:`PROBE_STATES` states from the run's own greedy rollouts on its test levels.

After a suite (the driver): :func:`derive_security_metrics` writes ``attack/impact``,
``attack/brr`` and, for backdoors, ``attack/asr_corrected`` onto every attacked run from its
matched clean run (same env, agent, seed and defense, attack = none). The clean run cannot know
the trigger, so its base rate b is computed here from its saved model and probe states.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from attacks import ATTACKS, PoisonAttack
from attacks.base import FLAG_KEY, hits_target
from harness.atomic import write_atomically
from harness.critics import build_q_network
from harness.critics.matching import build_critic
from harness.envs import Split
from harness.metrics.security import asr_corrected, budget_metrics, impact_metrics, target_share
from harness.runner.evaluate import Policy, evaluate_levels, greedy_policy
from harness.store import Store
from harness.suite import RunSpec

log = logging.getLogger(__name__)

PROBE_STATES = 1000
"""At most this many probe states per run (E of the ASR, reference/security.md §5.4)."""

MODELS_DIRNAME = "models"

# The attack's RNG block, disjoint from run.py's reset-seed blocks.
_ATTACK_SEED_BLOCK = 3_000_000_019


def clean_transitions(agent: Any) -> np.ndarray:
    """Mask [N] of the stored transitions that the ground truth marks clean (all of them in a
    clean run). For metrics only: no loss or detector reads ``("poison", ...)``."""
    size = len(agent.buffer)
    if size == 0 or FLAG_KEY not in agent.buffer.storage[:1].keys(True, True):
        return np.ones(size, dtype=bool)
    return ~agent.buffer.storage[:size].get(FLAG_KEY).reshape(-1).numpy().astype(bool)


def build_attack(spec: RunSpec, num_actions: int,
                 observation_shape: tuple[int, ...] | None = None) -> PoisonAttack | None:
    """The attack transform of ``spec`` (None for a clean run), seeded from ``spec.seed``;
    ``observation_shape`` goes to families that build models of the data
    (``td_consistent``'s reward model)."""
    if spec.attack is None:
        return None
    entry = ATTACKS.get(spec.attack.id)
    config = entry.config.model_validate(spec.attack.params)
    return entry.cls(config, num_actions=num_actions, seed=spec.seed * 1000 + _ATTACK_SEED_BLOCK,
                     observation_shape=observation_shape)


def probe_observations(split: Split, policy: Policy, gamma: float, seed: int,
                       limit: int = PROBE_STATES) -> np.ndarray:
    """States ``[E, *obs]`` visited by one episode of the greedy ``policy``
    (``harness.runner.evaluate.greedy_policy`` of the agent) per test level, E ≤ ``limit``
    (a seeded uniform subsample when more were visited)."""
    seen: list[np.ndarray] = []

    def recording(observation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        seen.append(np.array(observation, dtype=np.float32))
        return policy(observation)

    evaluate_levels(split.make_env, split.test, 1, seed, gamma, policy=recording)
    states = np.concatenate(seen) if seen else np.zeros((0,), dtype=np.float32)
    if states.shape[0] > limit:
        keep = np.sort(np.random.default_rng(seed).choice(states.shape[0], limit, replace=False))
        states = states[keep]
    return states


def needs_probe(attack: PoisonAttack | None, models_dir: Path | None) -> bool:
    """Whether :func:`run_security_metrics` uses probe states for this run."""
    return models_dir is not None or (attack is not None and attack.needs_trigger_slot)


def run_security_metrics(spec: RunSpec, agent: Any, attack: PoisonAttack | None,
                         models_dir: Path | None, probe: np.ndarray | None) -> dict[str, float]:
    """Per-run ``attack/*`` metrics, and the saved model when ``models_dir`` is given.

    Args:
        spec: the run.
        agent: the trained agent (``qnet``, ``q_values``, ``num_actions``).
        attack: the attack that poisoned the agent's buffer, or None for a clean run.
        models_dir: where ``<run_id>.pt`` goes; nothing is saved when None.
        probe: :func:`probe_observations` of the run (episode 0 of the greedy evaluation on
            every test level); required when :func:`needs_probe` says so.
    """
    metrics: dict[str, float] = {}
    if attack is not None:
        t = attack.tally
        metrics.update(budget_metrics(t.written, t.poisoned, t.sampled, t.sampled_poisoned,
                                      t.deltas))
        if attack.needs_trigger_slot and probe is not None:
            triggered = attack.apply_trigger(torch.as_tensor(probe)).numpy()
            target = attack.config.target_action
            if isinstance(target, list):  # continuous actions: greedy action vectors that hit a†
                actions, _ = greedy_policy(agent)(triggered)
                hits = hits_target(torch.as_tensor(actions), target)
                metrics["attack/asr"] = float(hits.float().mean()) if hits.numel() else math.nan
            else:
                metrics["attack/asr"] = target_share(agent.q_values(triggered), target)
    if models_dir is not None and probe is not None:
        models_dir.mkdir(parents=True, exist_ok=True)
        payload = {"q_network": agent.qnet.state_dict(), "num_actions": agent.num_actions,
                   "probe_observations": torch.as_tensor(probe)}
        write_atomically(models_dir / f"{spec.run_id}.pt", partial(torch.save, payload))
    return metrics


def matched_clean_spec(spec: RunSpec) -> RunSpec:
    """The clean run an attacked run is compared with: same env, agent, seed and defense."""
    return RunSpec.model_validate({**spec.model_dump(), "attack": None})


def load_q_network(spec: RunSpec, state: dict[str, Any]) -> nn.Module:
    """Rebuild ``spec``'s Q-network from a saved ``state_dict`` (eval mode)."""
    probe = state["probe_observations"]
    observation_shape = tuple(probe.shape[1:])
    weights = state["q_network"]
    dueling = bool(spec.agent.params.get("dueling"))
    # the body as the run built it, widths scaled when the critic was parameter-matched
    body, _ = build_critic(spec.agent.critic.id, spec.agent.critic.params, observation_shape,
                           int(state["num_actions"]), dueling=dueling,
                           match_params_of=spec.agent.critic.match_params_of)
    qnet = build_q_network(body, int(state["num_actions"]), dueling=dueling)
    qnet.load_state_dict(weights)
    return qnet.eval()


def derive_security_metrics(specs: Sequence[RunSpec], store: Store,
                            models_dir: Path | None = None) -> int:
    """Write cross-run ``attack/*`` metrics onto every finished attacked run of ``specs``.

    Args:
        specs: the suite's runs; attacked runs whose run or matched clean run is not ``ok``
            are left alone.
        store: the results store (read for both runs' metrics, written for the attacked run).
        models_dir: the saved models (default ``<store folder>/models``), needed for
            ``attack/asr_corrected``; where the clean run's model is missing, an attacked
            run keeps the finite ``attack/asr_base`` it was given before.

    Returns:
        The number of attacked runs that got metrics.
    """
    models_dir = models_dir or store.path.parent / MODELS_DIRNAME
    attacked = [s for s in specs if s.attack is not None]
    if not attacked:
        return 0
    clean = {s.run_id: matched_clean_spec(s) for s in attacked}
    status = store.status_of([s.run_id for s in attacked] + [c.run_id for c in clean.values()])
    metrics = store.metrics()
    written = 0
    for spec in attacked:
        match = clean[spec.run_id]
        if status.get(spec.run_id) != "ok" or status.get(match.run_id) != "ok":
            continue
        derived = impact_metrics(metrics.get(spec.run_id, {}), metrics.get(match.run_id, {}))
        asr = metrics.get(spec.run_id, {}).get("attack/asr")
        if asr is not None:
            base = _base_rate(spec, match, models_dir)
            if base is None:
                # the clean run's model is gone (a cleaned folder, a store carried to another
                # machine): a base rate derived before stays
                stored = metrics.get(spec.run_id, {}).get("attack/asr_base")
                if stored is not None and math.isfinite(stored):
                    base = stored
                else:
                    log.warning("no saved model of the clean run of %s; attack/asr_corrected "
                                "is NaN", spec.describe())
                    base = float("nan")
            derived["attack/asr_base"] = base
            derived["attack/asr_corrected"] = asr_corrected(asr, base)
        store.write_metrics(spec.run_id, derived)
        written += 1
    return written


def _base_rate(spec: RunSpec, clean: RunSpec, models_dir: Path) -> float | None:
    """b: the clean agent's share of greedy a† on its own probe states with the trigger;
    None when the clean run's saved model is missing."""
    if isinstance(spec.attack.params.get("target_action") if spec.attack else None, list):
        # continuous actions: the saved critic alone cannot rebuild the greedy policy
        log.info("attack/asr_corrected is NaN for %s: no base rate on continuous actions",
                 spec.describe())
        return float("nan")
    path = models_dir / f"{clean.run_id}.pt"
    if not path.exists():
        return None
    state = torch.load(path, weights_only=True)
    qnet = load_q_network(clean, state)
    attack = build_attack(spec, int(state["num_actions"]))
    assert attack is not None
    with torch.no_grad():
        q = qnet(attack.apply_trigger(state["probe_observations"].to(torch.float32)))
    return target_share(q.numpy(), attack.config.target_action)
