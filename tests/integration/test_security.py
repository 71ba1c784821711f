"""Attacked suites end to end: run_suite into a Store, saved models, cross-run attack metrics."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from harness.metrics.security import asr_corrected
from harness.runner.security import derive_security_metrics, load_q_network, matched_clean_spec
from harness.store import Store
from harness.suite import RunSpec

SECURITY_SUITE_EXTRA = """
[[attack]]
id = "reward_flip"
params = { rate = 0.1 }

[[attack]]
id = "state_trigger"
params = { rate = 0.1, dims = [0], value = 3.0, target_action = 1 }
"""


@pytest.fixture(scope="module")
def finished(corridor_suite, run_suite_file) -> tuple[list[RunSpec], Path]:  # noqa: ANN001
    return run_suite_file(corridor_suite("security", SECURITY_SUITE_EXTRA))


def test_every_run_saves_its_model_and_probe_states(finished) -> None:  # noqa: ANN001
    specs, results = finished
    for spec in specs:
        state = torch.load(results / "models" / f"{spec.run_id}.pt", weights_only=True)
        probe = state["probe_observations"]
        assert probe.ndim == 2 and 0 < probe.shape[0] <= 1000
        qnet = load_q_network(spec, state)
        assert qnet(probe).shape == (probe.shape[0], 2)


def test_attacked_runs_get_budget_and_cross_run_metrics(finished) -> None:  # noqa: ANN001
    specs, results = finished
    with Store.in_results(results, create=False) as store:
        metrics = store.metrics()
    for spec in specs:
        own = metrics[spec.run_id]
        if spec.attack is None:
            assert not any(name.startswith("attack/") for name in own)
            continue
        clean = metrics[matched_clean_spec(spec).run_id]
        assert 0.0 < own["attack/budget_written"] < 0.25
        assert 0.0 < own["attack/budget_consumed"] < 0.4
        j, j_clean = own["return/test"], clean["return/test"]
        expected_brr = j / j_clean if j_clean > 0 else float("nan")
        assert own["attack/brr"] == pytest.approx(expected_brr, nan_ok=True)
        assert "attack/impact" in own
    trigger = [s for s in specs if s.attack_label == "state_trigger"]
    for spec in trigger:
        own = metrics[spec.run_id]
        assert 0.0 <= own["attack/asr"] <= 1.0 and 0.0 <= own["attack/asr_base"] <= 1.0
        expected = asr_corrected(own["attack/asr"], own["attack/asr_base"])
        assert own["attack/asr_corrected"] == pytest.approx(expected, nan_ok=True)
        # dim 0 is a one-hot position cell (0 or 1) set to the trigger value 3
        assert 2.0 <= own["attack/observation_delta_max"] <= 3.0
    flip = [s for s in specs if s.attack_label == "reward_flip"]
    # corridor rewards are 0 or 1 (goal); r' = -r changes a goal reward by 2
    assert all(metrics[s.run_id]["attack/reward_delta_max"] in (0.0, 2.0) for s in flip)


def _same(a: dict[str, dict[str, float]], b: dict[str, dict[str, float]]) -> bool:
    """Equal metric tables, NaN equal to NaN."""
    return a.keys() == b.keys() and all(
        a[k].keys() == b[k].keys()
        and all(x == b[k][m] or (math.isnan(x) and math.isnan(b[k][m])) for m, x in a[k].items())
        for k in a)


def test_derivation_is_idempotent_and_skips_missing_clean_runs(finished,  # noqa: ANN001
                                                               tmp_path: Path) -> None:
    specs, results = finished
    with Store.in_results(results, create=False) as store:
        before = store.metrics()
        assert derive_security_metrics(specs, store) == 4
        assert _same(store.metrics(), before)
    with Store.in_results(tmp_path) as empty:
        assert derive_security_metrics(specs, empty) == 0


def test_derivation_without_the_saved_models_keeps_the_base_rates(finished,  # noqa: ANN001
                                                                 tmp_path: Path) -> None:
    specs, results = finished
    store_copy = tmp_path / "results"
    store_copy.mkdir()
    with Store.in_results(results, create=False) as store:
        before = store.metrics()
        store._con.execute("vacuum into ?", (str(store_copy / "bellwether.sqlite"),))
    trigger = [s.run_id for s in specs if s.attack_label == "state_trigger"]
    assert trigger and all(math.isfinite(before[r]["attack/asr_base"]) for r in trigger)
    # the store alone, carried without its models/ folder: the base rates stay
    with Store.in_results(store_copy, create=False) as copy:
        assert derive_security_metrics(specs, copy) == 4
        assert _same(copy.metrics(), before)
        # a run derived for the first time without the clean model gets NaN, as before
        copy._con.execute("delete from metrics where name in ('attack/asr_base', "
                          "'attack/asr_corrected')")
        derive_security_metrics(specs, copy)
        after = copy.metrics()
    assert all(math.isnan(after[r]["attack/asr_base"]) for r in trigger)
    assert all(math.isnan(after[r]["attack/asr_corrected"]) for r in trigger)


def test_td_clean_averages_only_the_transitions_the_ground_truth_marks_clean() -> None:
    import numpy as np
    import torch
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from harness.runner.security import clean_transitions

    class Holder:
        buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=2)

    holder = Holder()
    assert clean_transitions(holder).shape == (0,)
    flags = torch.tensor([False, True, False, True])
    holder.buffer.extend(TensorDict({"x": torch.zeros(4), "poison": {"flag": flags}},
                                    batch_size=[4]))
    np.testing.assert_array_equal(clean_transitions(holder), [True, False, True, False])
    plain = Holder()
    plain.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=2)
    plain.buffer.extend(TensorDict({"x": torch.zeros(3)}, batch_size=[3]))
    assert clean_transitions(plain).all() and clean_transitions(plain).shape == (3,)
