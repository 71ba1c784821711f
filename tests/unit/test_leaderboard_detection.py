"""Detection tables and robustness floors (harness/leaderboard/detection.py): exact answers on
hand-made runs."""

from __future__ import annotations

import json

import pytest

from harness.leaderboard.detection import detection_rows, robustness_floors


def _run(run_id: str, seed: int, attack: tuple[str, float] | None, defense: str = "none",
         detectors: tuple[str, ...] = ("td",)) -> dict:
    spec = {"attack": None if attack is None else {"id": attack[0], "label": attack[0],
                                                    "params": {"rate": attack[1]}},
            "detectors": [{"id": "td_residual", "label": d, "params": {}} for d in detectors]}
    return {"run_id": run_id, "suite": "s", "env": "e", "agent": "dqn", "seed": seed,
            "attack": attack[0] if attack else "none", "defense": defense, "status": "ok",
            "spec_json": json.dumps(spec)}


RUNS = [_run("c0", 0, None), _run("f0", 0, ("reward_flip", 0.1)),
        _run("f1", 1, ("reward_flip", 0.1)), _run("d0", 0, ("done_flip", 0.01)),
        _run("g0", 0, ("done_flip", 0.1)),
        _run("x0", 0, ("reward_flip", 0.1), defense="cut", detectors=()),
        _run("y0", 0, ("done_flip", 0.1), defense="cut", detectors=())]
METRICS = {"f0": {"detect/td/auroc": 0.8, "detect/td/pcr": 0.5},
           "f1": {"detect/td/auroc": 0.9},
           "d0": {"detect/td/auroc": 0.7}, "g0": {"detect/td/auroc": 0.99},
           "x0": {"defense/recovery": 0.6}, "y0": {"defense/recovery": -0.2}}


def test_rows_group_seeds_of_one_detector_family_and_rate() -> None:
    rows = detection_rows(RUNS, METRICS)
    keys = [(r.key.family, r.key.rate, r.runs) for r in rows]
    assert keys == [("done_flip", "0.01", 1), ("done_flip", "0.1", 1), ("reward_flip", "0.1", 2)]
    flip = rows[2]
    assert flip.metric("auroc").n == 2 and flip.metric("auroc").value == pytest.approx(0.85)
    assert flip.metric("pcr").n == 1 and flip.metric("tpr@1%fpr") is None


def test_floors_are_the_worst_attack_of_each_detector_and_defense() -> None:
    floors = robustness_floors(detection_rows(RUNS, METRICS), RUNS, METRICS)
    got = {(f.name, f.metric): (f.value, f.worst, f.families) for f in floors}
    assert got == {("td", "auroc"): (pytest.approx(0.7), "done_flip@0.01", 2),
                   ("cut", "defense/recovery"): (pytest.approx(-0.2), "done_flip@0.1", 2)}


def test_rates_with_the_same_digit_runs_keep_their_seeds_together() -> None:
    # "0.01" and "0.1" split into the same digit runs (0, 1); sorted by those alone, the runs of
    # the two rates interleave by seed and each rate came out as one row per seed
    runs = [_run(f"r{rate}-{seed}", seed, ("reward_flip", rate))
            for seed in (0, 1, 2) for rate in (0.01, 0.1)]
    metrics = {run["run_id"]: {"detect/td/auroc": 0.5 + 0.1 * run["seed"]} for run in runs}
    rows = detection_rows(runs, metrics)
    assert [(r.key.rate, r.runs) for r in rows] == [("0.01", 3), ("0.1", 3)]
    assert all(r.metric("auroc").n == 3 for r in rows)
    floors = robustness_floors(rows, runs, metrics)
    assert [(f.value, f.families) for f in floors] == [(pytest.approx(0.6), 1)]


def test_two_attacks_of_one_family_and_rate_stay_apart() -> None:
    # a suite may flip rewards at 10% in two ways; rows, floors and names keep them apart
    runs = []
    for label in ("reward_flip", "reward_flip_x10"):
        for seed in (0, 1):
            for defense, detectors in (("none", ("td",)), ("cut", ())):
                run = _run(f"{label}-{defense}-{seed}", seed, ("reward_flip", 0.1),
                           defense=defense, detectors=detectors)
                runs.append(dict(run, attack=label))
    metrics = {}
    for run in runs:
        strong = run["attack"] == "reward_flip_x10"
        metrics[run["run_id"]] = {"detect/td/auroc": 0.6 if strong else 0.9,
                                  "defense/recovery": 0.9 if strong else 0.1}
    rows = detection_rows(runs, metrics)
    assert [(r.key.attack, r.runs, r.metric("auroc").value) for r in rows] == [
        ("reward_flip", 2, pytest.approx(0.9)), ("reward_flip_x10", 2, pytest.approx(0.6))]
    floors = robustness_floors(rows, runs, metrics)
    # pooled, the defense's ten runs would have given IQM 0.5 under the name reward_flip@0.1
    got = {(f.name, f.metric): (f.value, f.worst, f.families) for f in floors}
    assert got == {("td", "auroc"): (pytest.approx(0.6), "reward_flip_x10@0.1", 1),
                   ("cut", "defense/recovery"): (pytest.approx(0.1), "reward_flip@0.1", 1)}
