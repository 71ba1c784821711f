"""``[budget] eval_every`` in the suite model: how tiers scale it, what it hashes, and the
fixed level subset of the periodic evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from harness.envs import build_split
from harness.runner.evaluate import PeriodicEval, greedy_policy
from harness.suite import expand, load_suite

SUITE = """
[suite]
name = "ev"
seeds = [0]

[budget]
frames = 100000
{budget}

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 6
test_levels = 2

[[agent]]
name = "dqn"
id = "dqn"
"""


def suite(tmp_path: Path, budget: str):  # noqa: ANN201
    path = tmp_path / "ev.toml"
    path.write_text(SUITE.format(budget=budget))
    return load_suite(path)


def test_tiers_keep_the_number_of_evaluations_unless_they_set_their_own(tmp_path: Path) -> None:
    s = suite(tmp_path, "eval_every = 10000\neval_levels = 3\n"
                        "[budget.tiers.sanity]\nframes = 5000\neval_every = 2500")
    assert (s.budget("full").eval_every, s.budget("full").eval_levels) == (10_000, 3)
    assert s.budget("smoke").frames == 2000 and s.budget("smoke").eval_every == 200
    assert s.budget("sanity").eval_every == 2500


def test_eval_keys_hash_only_when_set(tmp_path: Path) -> None:
    plain = suite(tmp_path, "")
    assert plain.budget().eval_every is None and plain.budget().eval_levels is None
    assert "eval" not in str(plain.hashed_data()["budget"]).replace("eval_episodes", "")
    spec = expand(plain)[0]
    assert "eval_every" not in spec.canonical_json()
    on = suite(tmp_path, "eval_every = 1000")
    assert on.suite_hash() != plain.suite_hash()
    assert expand(on)[0].run_id != spec.run_id
    assert suite(tmp_path, "eval_every = 1000\neval_levels = 2").suite_hash() != on.suite_hash()


class _Agent:
    """A greedy policy that always steps right (the corridor's goal side)."""

    def q_values(self, observation: np.ndarray) -> np.ndarray:
        return np.tile([0.0, 1.0], (observation.shape[0], 1))


def test_the_periodic_evaluation_uses_a_fixed_seeded_subset(tmp_path: Path) -> None:
    split = build_split("fake/corridor", "iid", 6, 2, seed=0)
    def make(subset_seed: int) -> PeriodicEval:
        return PeriodicEval(split, greedy_policy(_Agent()), every=10, levels=4, episodes=1,
                            seed=5, gamma=0.99, subset_seed=subset_seed)

    first, again, other = make(0), make(0), make(1)
    assert first.levels == again.levels
    assert len(first.levels["train"]) == 4 and first.levels["test"] == list(split.test)
    assert all(level in split.train for level in first.levels["train"])
    assert other.levels["train"] != first.levels["train"]
    points = first(30)
    assert [name for _, name, _ in points] == ["eval/return/train", "eval/success/train",
                                               "eval/return/test", "eval/success/test"]
    assert all(step == 30 for step, _, _ in points) and first.seconds > 0
    assert points == again(30)
