"""``state_anomaly``: robust Mahalanobis distance of the critic's features of s and s′.

Backdoor triggers and corrupted next states put states into the buffer that the clean data
never visits. The Q-network's penultimate features φ (the output of ``agent.qnet.body``, before
the head; eval mode) separate such states well (Lee et al. 2018's Mahalanobis OOD score; MDX
for backdoors). Within each logged action a, over the scored set (the whole storage in
``scan``, the batch in ``score``), location μ and scatter Σ of φ are estimated robustly with a
Minimum Covariance Determinant-style fit (Rousseeuw & Van Driessen 1999's C-steps,
:func:`robust_location_scatter`): start from the ⌈h·n⌉ rows closest to the coordinatewise
median (in MAD units), then ``c_steps`` times re-estimate μ and the shrunk covariance
Σ_λ = (1 − λ)·Σ + λ·(tr Σ / p)·I from the ⌈h·n⌉ rows of smallest distance
d²(x) = (x − μ)ᵀ Σ_λ⁻¹ (x − μ). A row's part is its d² over the median d² of its group (so that
groups and the s and s′ parts share one scale), and the score is the larger part:

    score = max( d²_a(φ(s)) / median_a d²_a,  d²_a(φ(s′)) / median_a d²_a ),

over the ``states`` selected. Fitting uses at most ``max_fit_rows`` rows per group (a seeded
draw, the same for the same set), so a scan costs one body forward of s and s′ plus a few
p × p covariance estimates per action.

``representation = "observation"`` measures the same distance on the flattened states
themselves. On low-dimensional state vectors it is the stronger choice: the critic's
features of clean states have heavy-tailed distances, which hide a trigger that the states
themselves show (docs/measurements/detection-quality.md, "Detector defaults"). Features stay
the default, as in the literature (MDX), because a pixel-space scatter of image observations
is neither estimable from a buffer nor meaningful.

The estimate needs many transitions per action relative to the feature width, so the detector
scores in hindsight only (``scores_at``): a sampled batch of 128 transitions would estimate an
84-dimensional scatter from about 64 rows, mostly shrinkage.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal

import torch
from pydantic import Field, field_validator
from tensordict import TensorDictBase

from harness.detectors.base import SCAN_CHUNK, Detector, without_labels
from harness.detectors.td_history import action_indices, require_discrete_actions
from harness.registry import DETECTORS, ComponentConfig

State = Literal["observation", "next_observation"]
_FLOOR = 1e-12


class StateAnomalyConfig(ComponentConfig):
    """``state_anomaly`` parameters.

    Attributes:
        states: which states' features are scored: ``observation`` (s: triggers) and/or
            ``next_observation`` (s′: corrupted next states).
        support: h, the share of each group the location and scatter are estimated from (the
            rest may be outliers). Poison that makes up more than 1 − h of an action's group
            masks itself (a backdoor that logs one target action concentrates its poison
            there); a smaller h also trims rare clean states out of the fit, and on one-hot
            observations those then score as outliers (corridor: h = 0.75 gave AUROC 0.75
            where 0.9 gave 0.99 against a weak-mode trigger).
        c_steps: concentration steps after the start.
        shrinkage: λ of the shrunk covariance (keeps Σ invertible when features are
            collinear or dead, and when a group has fewer rows than feature dims).
        max_fit_rows: at most this many rows of a group (a seeded draw) fit the estimate.
        seed: seeds that draw.
    """

    states: Annotated[list[State], Field(min_length=1, max_length=2)] = [
        "observation", "next_observation"]
    representation: Literal["features", "observation"] = "features"
    support: Annotated[float, Field(ge=0.5, le=1.0)] = 0.9
    c_steps: Annotated[int, Field(ge=0, le=20)] = 3
    shrinkage: Annotated[float, Field(gt=0.0, le=1.0)] = 0.1
    max_fit_rows: Annotated[int, Field(ge=16)] = 4096
    seed: Annotated[int, Field(ge=0)] = 0

    @field_validator("states")
    @classmethod
    def _distinct(cls, states: list[str]) -> list[str]:
        if len(set(states)) != len(states):
            raise ValueError("a list of distinct state names")
        return states


def shrunk_covariance(x: torch.Tensor, shrinkage: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean ``[p]``, (1 − λ)·Σ + λ·(tr Σ/p)·I ``[p, p]``) of rows ``x`` ``[n, p]``, Σ the
    population covariance; the ridge is floored at 1e-12 so that Σ_λ is positive definite."""
    mean = x.mean(0)
    centred = x - mean
    cov = centred.T @ centred / max(1, x.shape[0])
    p = x.shape[1]
    ridge = max(float(torch.diagonal(cov).sum()) / p, _FLOOR)
    return mean, (1.0 - shrinkage) * cov + shrinkage * ridge * torch.eye(p, dtype=x.dtype)


def mahalanobis_sq(x: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """d² ``[n]`` = (x − μ)ᵀ Σ⁻¹ (x − μ) of rows ``x`` ``[n, p]``: the whitening L⁻¹ (Σ = LLᵀ)
    is formed in float64, then applied as one matmul in ``x``'s dtype."""
    chol = torch.linalg.cholesky(cov.to(torch.float64))
    eye = torch.eye(cov.shape[0], dtype=torch.float64)
    whiten = torch.linalg.solve_triangular(chol, eye, upper=False).to(x.dtype)
    z = (x - mean.to(x.dtype)) @ whiten.T
    return (z * z).sum(1)


def robust_location_scatter(x: torch.Tensor, support: float, c_steps: int, shrinkage: float
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """MCD-style (μ, Σ_λ) of rows ``x`` ``[n, p]`` (float64 advised): the shrunk mean and
    covariance of the h = ⌈support·n⌉ rows closest to the coordinatewise median (each coordinate
    in units of its MAD, floored), refined by ``c_steps`` concentration steps, each refitting
    on the h rows of smallest Mahalanobis distance under the previous fit."""
    n = x.shape[0]
    h = max(1, min(n, math.ceil(support * n)))
    median = x.median(0).values
    mad = (x - median).abs().median(0).values
    # coordinates with MAD 0 (a dead or mostly-off ReLU unit) use their std, then 1
    std = x.std(0, correction=0)
    scale = torch.where(mad > _FLOOR, mad, torch.where(std > _FLOOR, std, 1.0))
    distance = (((x - median) / scale) ** 2).sum(1)
    subset = torch.argsort(distance, stable=True)[:h]
    mean, cov = shrunk_covariance(x[subset], shrinkage)
    for _ in range(c_steps):
        subset = torch.argsort(mahalanobis_sq(x, mean, cov), stable=True)[:h]
        mean, cov = shrunk_covariance(x[subset], shrinkage)
    return mean, cov


@DETECTORS.register("state_anomaly", config=StateAnomalyConfig)
class StateAnomalyDetector(Detector):
    """Robust (MCD-style) Mahalanobis distance of critic features of s and s′, per action."""

    needs_q_values: ClassVar[bool] = True
    action_kinds: ClassVar[frozenset[str]] = frozenset({"discrete"})
    scores_at: ClassVar[frozenset[str]] = frozenset({"hindsight"})

    def __init__(self, config: StateAnomalyConfig, agent: Any) -> None:
        super().__init__(config, agent)
        require_discrete_actions(agent, "state_anomaly")

    @torch.no_grad()
    def features(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """φ of each configured state ``[B, F]`` (float32): the critic body's output in eval
        mode, or the flattened state itself for ``representation = "observation"``."""
        body = self.agent.qnet.body
        keys = {"observation": "observation", "next_observation": ("next", "observation")}
        if self.config.representation == "observation":
            return {state: batch.get(keys[state]).reshape(batch.shape[0], -1).to(torch.float32)
                    for state in self.config.states}
        was_training = body.training
        body.eval()
        try:
            return {state: body(batch.get(keys[state]).to(torch.float32))
                    for state in self.config.states}
        finally:
            body.train(was_training)

    def scores_of(self, features: dict[str, torch.Tensor], actions: torch.Tensor
                  ) -> torch.Tensor:
        """Scores ``[N]`` of a scored set's features ``{state: [N, F]}`` and actions ``[N]``."""
        c = self.config
        out = torch.zeros(actions.shape[0])
        generator = torch.Generator().manual_seed(c.seed)
        for action in torch.unique(actions):
            rows = torch.nonzero(actions == action).reshape(-1)
            fit = torch.arange(rows.numel())
            if rows.numel() > c.max_fit_rows:
                fit = torch.sort(torch.randperm(rows.numel(), generator=generator)
                                 [:c.max_fit_rows]).values
            best = torch.zeros(rows.numel())
            for x in features.values():
                group = x[rows]
                mean, cov = robust_location_scatter(group[fit].to(torch.float64), c.support,
                                                    c.c_steps, c.shrinkage)
                d2 = mahalanobis_sq(group, mean, cov)
                best = torch.maximum(best, d2 / d2.median().clamp_min(_FLOOR))
            out[rows] = best
        return out

    def _score(self, batch: TensorDictBase) -> torch.Tensor:
        return self.scores_of(self.features(batch), action_indices(batch))

    def scan(self, storage: Any, size: int, chunk: int = SCAN_CHUNK) -> torch.Tensor:
        parts: dict[str, list[torch.Tensor]] = {state: [] for state in self.config.states}
        actions = []
        for lo in range(0, size, chunk):
            batch = without_labels(storage[lo:min(size, lo + chunk)])
            for state, value in self.features(batch).items():
                parts[state].append(value)
            actions.append(action_indices(batch))
        if not actions:
            return torch.zeros(0)
        return self.scores_of({s: torch.cat(v) for s, v in parts.items()}, torch.cat(actions))
