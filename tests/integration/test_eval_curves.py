"""The periodic greedy evaluation (``[budget] eval_every``): its curves on train and test
levels, that it leaves training as it was, determinism, exact resume, the run ids of suites
without it, and the suite page's plot of its curves."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from harness.checkpoint import CheckpointPolicy
from harness.leaderboard import write_leaderboard
from harness.runner import run_one
from harness.store import Store
from harness.suite import RunSpec, expand, load_suite

ROOT = Path(__file__).resolve().parents[2]

# collect_frames 80 over 4 envs: chunks end at 80, 160, ...; an evaluation runs after the
# first chunk at or past each multiple of eval_every = 100
SUITE = """
[suite]
name = "evalcurves"
seeds = [0, 1]

[budget]
frames = {frames}
eval_episodes = 2
{eval_every}

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 6
test_levels = 2
params = {{ min_length = 6, max_length = 8 }}

[[agent]]
name = "dqn"
id = "dqn"
params = {{ learning_starts = 100, batch_size = 16, num_envs = 4, buffer_size = 500 }}
critic = {{ id = "mlp", params = {{ hidden = [16] }} }}
"""
EVAL_STEPS = [160, 240, 320, 400]
EVAL_NAMES = ("eval/return/train", "eval/return/test", "eval/success/train",
              "eval/success/test")


class Killed(BaseException):
    """Stands in for a kill: run_one lets it through."""


def specs(tmp_path: Path, frames: int = 400, eval_every: int | None = 100) -> list[RunSpec]:
    path = tmp_path / f"evalcurves-{frames}-{eval_every}.toml"
    path.write_text(SUITE.format(
        frames=frames, eval_every="" if eval_every is None else f"eval_every = {eval_every}"))
    return expand(load_suite(path))


def eval_points(curves: list[tuple[int, str, float]]) -> dict[str, list[tuple[int, float]]]:
    out: dict[str, list[tuple[int, float]]] = {}
    for step, name, value in curves:
        if name.startswith("eval/"):
            out.setdefault(name, []).append((step, value))
    return out


def deterministic(metrics: dict[str, float]) -> dict[str, float]:
    """Every metric but wall times; NaN as a string so that equal NaNs compare equal."""
    return {k: ("nan" if math.isnan(v) else v) for k, v in metrics.items()
            if not k.startswith("cost/") and not k.endswith("_s")}


def test_a_suite_with_eval_every_stores_eval_curves_and_its_page_plots_them(
        tmp_path: Path, run_suite_file) -> None:  # noqa: ANN001
    path = tmp_path / "evalcurves.toml"
    path.write_text(SUITE.format(frames=400, eval_every="eval_every = 100"))
    ran, results = run_suite_file(path)
    with Store.in_results(results) as store:
        curves, metrics = store.curves(), store.metrics()
        for spec in ran:
            points = eval_points(curves[spec.run_id])
            assert sorted(points) == sorted(EVAL_NAMES)
            for name in EVAL_NAMES:
                assert [step for step, _ in points[name]] == EVAL_STEPS, name
                assert all(0.0 <= value <= 1.0 for _, value in points[name]), name
            assert metrics[spec.run_id]["cost/eval_curve_s"] > 0.0
            # the training curves are there as before
            assert any(name == "train/episode_return" for _, name, _ in curves[spec.run_id])
        pages = {p.name: p.read_text(encoding="utf-8")
                 for p in write_leaderboard(store, tmp_path / "leaderboard")}
    page = pages["evalcurves.html"]
    assert "Evaluation curves (greedy eval/return/train, eval/return/test" in page
    assert "dqn / none / none / train levels" in page
    assert "dqn / none / none / test levels" in page


def test_the_evaluation_leaves_training_bit_identical_and_repeats(tmp_path: Path) -> None:
    with_eval = specs(tmp_path)[0]
    without = specs(tmp_path, eval_every=None)[0]
    assert with_eval.run_id != without.run_id
    first, again, plain = run_one(with_eval), run_one(with_eval), run_one(without)
    assert first.status == again.status == plain.status == "ok", first.error
    assert eval_points(first.curves) == eval_points(again.curves)
    assert deterministic(first.metrics) == deterministic(plain.metrics)
    assert [c for c in first.curves if not c[1].startswith("eval/")] == plain.curves
    assert "cost/eval_curve_s" not in plain.metrics
    assert not eval_points(plain.curves)


def test_a_resumed_run_gives_the_same_eval_curve(tmp_path: Path) -> None:
    spec = specs(tmp_path, frames=1200, eval_every=100)[0]
    reference = run_one(spec)
    policy = CheckpointPolicy(tmp_path / "checkpoints", 300)

    def kill(frames: int) -> None:
        if frames >= 700:
            raise Killed

    with pytest.raises(Killed):
        run_one(spec, kill, checkpoints=policy)
    assert policy.path_for(spec.run_id).exists()
    resumed = run_one(spec, checkpoints=policy)
    assert reference.status == resumed.status == "ok", resumed.error
    assert resumed.provenance["resumed_from_frame"] == 640
    assert resumed.curves == reference.curves
    assert [s for s, _ in eval_points(resumed.curves)["eval/return/test"]] == [
        160, 240, 320, 400, 560, 640, 720, 800, 960, 1040, 1120, 1200]
    assert deterministic(resumed.metrics) == deterministic(reference.metrics)


def test_a_suite_without_eval_every_keeps_its_hash_and_run_ids() -> None:
    # the committed baseline's gate suite at tier smoke, as computed before eval_every existed
    suite = load_suite(ROOT / "suites" / "gate.toml")
    assert suite.suite_hash() == "97cb60f481653423"
    seed0 = [s for s in expand(suite, "smoke") if s.seed == 0]
    assert [s.run_id for s in seed0] == ["4317d5aca472e154a7a7"]
    assert "eval_every" not in seed0[0].canonical_json()


POINT_REACH = """
[suite]
name = "evalcurves-continuous"
seeds = [0]

[budget]
frames = 256
eval_episodes = 1
{eval_every}

[[env]]
id = "fake/point-reach"
split = "iid"
train_levels = 3
test_levels = 2

[[agent]]
name = "{agent}"
id = "{agent}"
params = {{ learning_starts = 32, batch_size = 16, num_envs = 4, collect_frames = 32, train_every_frames = 4 }}
critic = {{ id = "mlp", params = {{ hidden = [16] }} }}
"""


@pytest.mark.parametrize("agent", ["sac", "td3", "dqn"])
def test_continuous_agents_get_eval_curves_and_train_as_without_them(
        agent: str, tmp_path: Path) -> None:
    def spec(eval_every: str) -> RunSpec:
        path = tmp_path / f"{agent}-{bool(eval_every)}.toml"
        path.write_text(POINT_REACH.format(agent=agent, eval_every=eval_every))
        return expand(load_suite(path))[0]

    with_eval, plain = run_one(spec("eval_every = 64")), run_one(spec(""))
    assert with_eval.status == plain.status == "ok", with_eval.error
    points = eval_points(with_eval.curves)
    assert [s for s, _ in points["eval/return/train"]] == [64, 128, 192, 256]
    assert [s for s, _ in points["eval/return/test"]] == [64, 128, 192, 256]
    assert deterministic(with_eval.metrics) == deterministic(plain.metrics)
    assert [c for c in with_eval.curves if not c[1].startswith("eval/")] == plain.curves
