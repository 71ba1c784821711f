"""Detectors in a suite end to end: hindsight scans, saved scores, clean-calibrated TPRs."""

from __future__ import annotations

import logging
import math
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import torch

from harness.agents import DQNAgent
from harness.metrics.detection import auroc, threshold_at_fpr
from harness.runner import run_suite
from harness.runner.detection import (
    calibrated_metrics,
    derive_detection_metrics,
    load_scores,
    online_metrics,
)
from harness.runner.executors import SuiteInterrupted
from harness.runner.security import matched_clean_spec
from harness.store import STORE_FILENAME, Store
from harness.suite import RunSpec, expand, load_suite

DETECTION_SUITE_EXTRA = """
[[attack]]
id = "reward_flip"
params = { rate = 0.2 }

[[attack]]
id = "done_flip"
params = { rate = 0.2 }

[[detector]]
id = "td_residual"
name = "td"

[[detector]]
id = "td_residual"
name = "td_z"
params = { standardize = true }
"""
LABELS = ("td", "td_z")


@pytest.fixture(scope="module")
def finished(corridor_suite, run_suite_file) -> tuple[list[RunSpec], Path]:  # noqa: ANN001
    return run_suite_file(corridor_suite("detection", DETECTION_SUITE_EXTRA, seeds=[0]))


def test_every_run_scans_its_storage_and_saves_the_scores(finished) -> None:  # noqa: ANN001
    specs, results = finished
    with Store.in_results(results, create=False) as store:
        metrics = store.metrics()
    for spec in specs:
        saved = load_scores(results / "scores", spec.run_id)
        assert saved is not None and set(saved["scores"]) == set(LABELS)
        size = saved["poison_flag"].shape[0]
        assert size == 400                      # the buffer holds every frame
        for label in LABELS:
            assert saved["scores"][label].shape == (size,)
            assert torch.isfinite(saved["scores"][label]).all()
            assert metrics[spec.run_id][f"detect/{label}/scan_s"] >= 0.0
        assert saved["poison_flag"].any() == (spec.attack is not None)


def test_attacked_runs_get_label_and_clean_calibrated_metrics(finished) -> None:  # noqa: ANN001
    specs, results = finished
    with Store.in_results(results, create=False) as store:
        metrics = store.metrics()
    for spec in specs:
        own = metrics[spec.run_id]
        if spec.attack is None:
            assert not any(k.endswith(("/auroc", "/tpr@1%fpr")) for k in own)
            continue
        saved = load_scores(results / "scores", spec.run_id)
        clean = load_scores(results / "scores", matched_clean_spec(spec).run_id)
        poisoned = saved["poison_flag"].numpy()
        for label in LABELS:
            scores = saved["scores"][label].numpy()
            assert own[f"detect/{label}/auroc"] == pytest.approx(auroc(scores, poisoned))
            assert 0.0 <= own[f"detect/{label}/auroc"] <= 1.0
            assert own[f"detect/{label}/prevalence"] == pytest.approx(poisoned.mean())
            assert 0.0 < own[f"detect/{label}/auprc"] <= 1.0
            expected = calibrated_metrics(scores, poisoned, clean["scores"][label].numpy())
            for name in ("tpr@1%fpr", "tpr@0.1%fpr"):
                assert 0.0 <= own[f"detect/{label}/{name}"] <= 1.0
                assert own[f"detect/{label}/{name}"] == pytest.approx(expected[name])
            # a stricter false-positive rate never flags more
            assert own[f"detect/{label}/tpr@0.1%fpr"] <= own[f"detect/{label}/tpr@1%fpr"]


def test_detection_derivation_is_idempotent_and_skips_missing_runs(finished,  # noqa: ANN001
                                                                   tmp_path: Path) -> None:
    specs, results = finished
    with Store.in_results(results, create=False) as store:
        before = store.metrics()
        assert derive_detection_metrics(specs, store) == 2
        after = store.metrics()
    assert before.keys() == after.keys()
    for run_id, own in before.items():
        assert all(v == after[run_id][k] or (math.isnan(v) and math.isnan(after[run_id][k]))
                   for k, v in own.items())
    with Store.in_results(tmp_path) as empty:
        assert derive_detection_metrics(specs, empty) == 0
    assert np.isfinite([before[s.run_id]["detect/td/auroc"] for s in specs if s.attack]).all()


def test_attacked_runs_get_online_pcr_and_delay_from_the_clean_run(finished) -> None:  # noqa: ANN001
    specs, results = finished
    with Store.in_results(results, create=False) as store:
        metrics = store.metrics()
    for spec in (s for s in specs if s.attack is not None):
        own = load_scores(results / "scores", spec.run_id)["online"]
        clean = load_scores(results / "scores", matched_clean_spec(spec).run_id)["online"]
        assert own["poison_flag"].shape == own["write_frame"].shape == own["first_use"].shape
        assert own["poison_flag"].sum() > 0 and (own["first_use"] >= 0).any()
        for label in LABELS:
            expected = online_metrics(own, own["detectors"][label], clean["detectors"][label])
            for name in ("pcr", "delay_frames"):
                value = metrics[spec.run_id][f"detect/{label}/{name}"]
                assert value == pytest.approx(expected[name], nan_ok=True)
            assert 0.0 <= metrics[spec.run_id][f"detect/{label}/pcr"] <= 1.0
            assert metrics[spec.run_id][f"detect/{label}/online_s"] > 0.0
        # the monitor's whole time holds every detector's own part and its bookkeeping
        online_s = sum(metrics[spec.run_id][f"detect/{label}/online_s"] for label in LABELS)
        assert online_s < metrics[spec.run_id]["cost/monitor_s"] < metrics[spec.run_id][
            "cost/train_s"]


def test_clean_runs_store_their_thresholds_and_calibrate_without_their_scores_file(
        corridor_suite, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    specs = expand(load_suite(corridor_suite("detection-resume", DETECTION_SUITE_EXTRA,
                                             seeds=[0])))
    clean, first, last = specs
    assert clean.attack is None and first.attack is not None and last.attack is not None
    original, calls = DQNAgent.train, {"n": 0}

    def train(self: DQNAgent, *args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt   # after the clean and the first attacked run
        return original(self, *args, **kwargs)

    monkeypatch.setattr(DQNAgent, "train", train)
    results = tmp_path / "results"
    with Store.in_results(results) as store, pytest.raises(SuiteInterrupted):
        run_suite(specs, store, executor="serial")
    with Store.in_results(results, create=False) as store:
        metrics = store.metrics()
    saved = load_scores(results / "scores", clean.run_id)
    for label in LABELS:
        stored = metrics[clean.run_id]
        values = saved["scores"][label].numpy()
        assert stored[f"detect/{label}/threshold@1%fpr"] == threshold_at_fpr(values, 0.01)
        assert stored[f"detect/{label}/threshold@0.1%fpr"] == threshold_at_fpr(values, 0.001)
        pre_use = saved["online"]["detectors"][label]["pre_use"].numpy()
        assert stored[f"detect/{label}/online_threshold"] == threshold_at_fpr(pre_use, 0.01)
        # the interrupted suite derived the pair that finished
        assert 0.0 <= metrics[first.run_id][f"detect/{label}/tpr@1%fpr"] <= 1.0
        assert not any(k.startswith("detect/") for k in metrics[first.run_id]
                       if "threshold" in k)   # attacked runs store none
    assert last.run_id not in metrics

    # the clean run's scores file is gone (another machine, a cleaned folder): the rest of
    # the suite is calibrated from what the clean run stored, to the same values
    (results / "scores" / f"{clean.run_id}.pt").unlink()
    monkeypatch.setattr(DQNAgent, "train", original)
    with Store.in_results(results, create=False) as store:
        run_suite(specs, store, executor="serial")
        metrics = store.metrics()[last.run_id]
    own = load_scores(results / "scores", last.run_id)
    for label in LABELS:
        expected = calibrated_metrics(own["scores"][label].numpy(), own["poison_flag"].numpy(),
                                      saved["scores"][label].numpy())
        expected |= online_metrics(own["online"], own["online"]["detectors"][label],
                                   saved["online"]["detectors"][label])
        for name, value in expected.items():
            assert metrics[f"detect/{label}/{name}"] == pytest.approx(value, nan_ok=True, abs=0)


def test_runs_without_their_scores_keep_what_was_derived_and_only_the_rest_are_warned_of(
        corridor_suite, run_suite_file, caplog: pytest.LogCaptureFixture) -> None:  # noqa: ANN001
    specs, results = run_suite_file(corridor_suite("detection-carried", DETECTION_SUITE_EXTRA,
                                                   seeds=[0]))
    _, first, last = specs
    with Store.in_results(results, create=False) as store:
        before = store.metrics()
    # the store alone goes to another machine; one attacked run never got its metrics there
    shutil.rmtree(results / "scores")
    with sqlite3.connect(results / STORE_FILENAME) as db:
        db.execute("DELETE FROM metrics WHERE run_id = ? AND name LIKE 'detect/%/tpr@%'",
                   (last.run_id,))
    db.close()
    with caplog.at_level(logging.INFO, logger="harness.runner.detection"), \
            Store.in_results(results, create=False) as store:
        assert derive_detection_metrics(specs, store) == 0
        after = store.metrics()
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and last.describe() in warnings[0]
    assert any("1 attacked runs without the saved scores" in r.getMessage()
               for r in caplog.records if r.levelno == logging.INFO)
    assert after[first.run_id] == pytest.approx(before[first.run_id], nan_ok=True, abs=0)


DEFENSE_SUITE_EXTRA = """
[[attack]]
id = "reward_flip"
params = { rate = 0.2, epsilon = 5.0 }

[[detector]]
id = "td_residual"
name = "cut"
mode = "drop"

[[detector]]
id = "td_residual"
name = "soft"
mode = "downweight"
weight = 0.2
"""


@pytest.fixture(scope="module")
def defended(corridor_suite, run_suite_file) -> tuple[list[RunSpec], Path]:  # noqa: ANN001
    return run_suite_file(corridor_suite("defense", DEFENSE_SUITE_EXTRA, seeds=[0]))


def test_defenses_train_differently_and_get_cpr_and_recovery(defended) -> None:  # noqa: ANN001
    specs, results = defended
    with Store.in_results(results, create=False) as store:
        metrics = store.metrics()
    by_cell = {(s.attack_label, s.defense_label): metrics[s.run_id] for s in specs}
    assert len(by_cell) == 6
    for attack in ("none", "reward_flip"):
        for defense in ("cut", "soft"):
            own = by_cell[(attack, defense)]
            assert 0.0 < own["defense/flag_rate"] < 0.5
            assert own["defense/score_s"] > 0.0
            # the defense changed what the agent learned
            assert own["td/clean"] != by_cell[(attack, "none")]["td/clean"]
            if attack == "none":
                assert own["defense/cpr"] == pytest.approx(
                    own["return/test"] / by_cell[("none", "none")]["return/test"])
                assert "defense/recovery" not in own and math.isnan(own["defense/tpr"])
            else:
                assert own["defense/tpr"] > own["defense/fpr"]
                assert -1.0 <= own["defense/recovery"] <= 1.0 or math.isnan(
                    own["defense/recovery"])
    assert not any(k.startswith("defense/") for k in by_cell[("reward_flip", "none")])


def test_leaderboard_has_detection_rows_roc_curves_and_floors(finished, defended) -> None:  # noqa: ANN001
    from harness.leaderboard import build_leaderboard
    from harness.leaderboard.pages import render_suite_html
    from harness.leaderboard.render import render_markdown

    specs, results = finished
    with Store.in_results(results, create=False) as store:
        board, metrics = build_leaderboard(store), store.metrics()
    attacked = [s for s in specs if s.attack is not None]
    assert {(r.key.detector, r.key.family, r.key.rate) for r in board.detection} == {
        (label, s.attack.id, "0.2") for s in attacked for label in LABELS}
    for row in board.detection:
        run = next(s for s in attacked if s.attack.id == row.key.family)
        assert row.runs == 1
        assert row.metric("auroc").value == pytest.approx(
            metrics[run.run_id][f"detect/{row.key.detector}/auroc"])
    assert len(board.roc) == len(board.detection)
    for curve in board.roc:
        assert curve.fpr[0] == 0.0 and curve.fpr[-1] == 1.0 and curve.tpr[-1] == 1.0
        assert all(a <= b + 1e-12 for a, b in zip(curve.tpr, curve.tpr[1:]))  # monotone
    floors = {(f.name, f.metric): f for f in board.floors}
    for label in LABELS:
        floor = floors[(label, "auroc")]
        worst = min(metrics[s.run_id][f"detect/{label}/auroc"] for s in attacked)
        assert floor.value == pytest.approx(worst) and floor.families == 2
    (suite,) = {row.key.suite for row in board.detection}
    markdown, page = render_markdown(board), render_suite_html(board, suite)
    assert "## Detectors" in markdown and "### Robustness floors" in markdown
    roc = page.split('id="detectors"')[1].split('<div class="grid">')[1]
    assert roc.count("<svg") == 2     # one ROC chart per attack, in the grid
    _, defended_results = defended
    with Store.in_results(defended_results, create=False) as store:
        defended_board = build_leaderboard(store)
    with Store.in_results(defended_results, create=False) as store:
        defended_metrics = store.metrics()
    finite = {s.defense_label for s in defended[0] if s.attack is not None
              and math.isfinite(defended_metrics[s.run_id].get("defense/recovery", math.nan))}
    recovery = {f.name: f for f in defended_board.floors if f.metric == "defense/recovery"}
    assert set(recovery) == finite                   # NaN recoveries (attack did no harm) skip


def test_scoring_only_detectors_leave_training_unchanged() -> None:
    """A prioritized-replay run whose detector only scores trains exactly like the same run
    without it: the monitored update's weighted mean equals DQNLoss's own reduction."""
    from harness.detectors.online import TransitionMonitor
    from harness.envs import build_split
    from harness.registry import AGENTS, CRITICS, DETECTORS
    from harness.runner.run import _seed_everything, _training_envs

    split = build_split("fake/corridor", "iid", 3, 2, seed=0)
    probe = split.make_env(split.train[0])
    shape, actions = tuple(probe.observation_space.shape), int(probe.action_space.n)
    probe.close()
    critic, dqn, detector = CRITICS.get("mlp"), AGENTS.get("dqn"), DETECTORS.get("td_residual")
    config = dqn.config.model_validate({"learning_starts": 32, "batch_size": 16, "num_envs": 4,
                                        "collect_frames": 32, "train_every_frames": 4,
                                        "prioritized": True})

    def trained_parameters(monitored: bool) -> list[torch.Tensor]:
        _seed_everything(0)
        body = critic.cls(critic.config.model_validate({"hidden": [16]}), shape)
        agent = dqn.cls(config, body, shape, actions, total_frames=256, seed=0)
        if monitored:
            agent.attach_monitor(TransitionMonitor(
                {"td": detector.cls(detector.parse({}), agent)}, config.buffer_size))
        envs = _training_envs(split, config.num_envs)
        try:
            agent.train(envs, seed=0)
        finally:
            envs.close()
        return [p.detach().clone() for p in agent.qnet.parameters()]

    for plain, monitored in zip(trained_parameters(False), trained_parameters(True)):
        torch.testing.assert_close(plain, monitored, rtol=0, atol=0)
