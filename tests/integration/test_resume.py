"""Exact resume (``harness.checkpoint``): a run interrupted after a checkpoint and run again
ends with the metrics, curves, arrays and saved detector scores of an uninterrupted run.

The interruption is a ``BaseException`` raised from the progress callback, which ``run_one``
does not catch, as a kill would leave it: a checkpoint on disk and no record.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import pytest
import torch

from harness.checkpoint import CheckpointPolicy
from harness.runner import run_one, run_suite
from harness.runner.detection import SCORES_DIRNAME
from harness.store import STORE_FILENAME, Claim, Store
from harness.suite import RunSpec, expand, load_suite

FRAMES = 1200
EVERY = 300
KILL_AT = 700  # the last checkpoint before it is at frame 640 (chunk ends fall on 80k + 40k)

CORRIDOR = """
[suite]
name = "resume"
seeds = [0]

[budget]
frames = {frames}
eval_episodes = 2

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 3
test_levels = 3
params = {{ min_length = 6, max_length = 8 }}

[[agent]]
name = "dqn"
id = "dqn"
params = {{ learning_starts = 100, batch_size = 16, num_envs = 4, buffer_size = 500, {params} }}
critic = {{ id = "mlp", params = {{ hidden = [16] }} }}
{regularizers}
{extra}
"""
# prioritized replay, n-step returns (MultiStepTransform keeps a window per env), an attack
# with a generator and budget counts, and online detectors that learn (model_consistency) or
# keep per-slot history (td_history)
ATTACKED = """
[[attack]]
id = "reward_flip"
params = { rate = 0.2 }

[[detector]]
id = "model_consistency"
name = "mc"

[[detector]]
id = "td_history"
name = "th"
"""
DEFENDED = """
[[attack]]
id = "reward_flip"
params = { rate = 0.2, epsilon = 5.0 }

[[detector]]
id = "model_consistency"
name = "cut"
mode = "drop"
"""
# the attacker's own reward model (Adam, running moments) is state too
EVADING = """
[[attack]]
id = "td_consistent"
params = { rate = 0.2, evade = "td+reward_model" }

[[detector]]
id = "td_residual"
name = "td"
"""
POINT_REACH = """
[suite]
name = "resume-continuous"
seeds = [0]

[budget]
frames = {frames}
eval_episodes = 1

[[env]]
id = "fake/point-reach"
split = "iid"
train_levels = 3
test_levels = 2

[[agent]]
name = "{agent}"
id = "{agent}"
params = {{ learning_starts = 32, batch_size = 16, num_envs = 4, collect_frames = 32, train_every_frames = 4, {params} }}
critic = {{ id = "mlp", params = {{ hidden = [16] }} }}

[[attack]]
id = "reward_noise"
params = {{ rate = 0.2 }}
"""


class Killed(BaseException):
    """Stands in for a kill: run_one lets it through."""


def kill_at(frame: int):
    def progress(frames: int) -> None:
        if frames >= frame:
            raise Killed

    return progress


def attacked_spec(path: Path, text: str) -> RunSpec:
    """The suite's attacked run (its defended one when it has a defense)."""
    path.write_text(text)
    specs = [s for s in expand(load_suite(path)) if s.attack_label != "none"]
    defended = [s for s in specs if s.defense_label != "none"]
    assert len(defended or specs) == 1
    return (defended or specs)[0]


def deterministic(metrics: dict[str, float]) -> dict[str, float]:
    """Every metric but wall times (``cost/*`` and the detectors' ``*_s``); NaN as a string so
    that equal NaNs compare equal."""
    return {k: ("nan" if math.isnan(v) else v) for k, v in metrics.items()
            if not k.startswith("cost/") and not k.endswith("_s")}


def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for key, item in value.items():
            out.update(flatten(item, f"{prefix}/{key}"))
        return out
    return {prefix: value}


def assert_same_files(a: Path, b: Path) -> None:
    """The saved model / scores files of two runs hold equal tensors (NaN equal to NaN)."""
    left = flatten(torch.load(a, weights_only=True))
    right = flatten(torch.load(b, weights_only=True))
    assert left.keys() == right.keys()
    for key, value in left.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value.nan_to_num(-7.0), right[key].nan_to_num(-7.0)), key
        elif key.endswith(("_s", "seconds")):
            continue
        else:
            assert value == right[key], key


def interrupted_then_resumed(spec: RunSpec, root: Path, every: int = EVERY,
                             kill: int = KILL_AT):
    policy = CheckpointPolicy(root / "checkpoints", every)
    models = root / "models"
    with pytest.raises(Killed):
        run_one(spec, kill_at(kill), checkpoints=policy, models_dir=models)
    assert policy.path_for(spec.run_id).exists()
    return run_one(spec, checkpoints=policy, models_dir=models)


def test_dqn_with_per_an_attack_and_online_detectors_resumes_exactly(tmp_path: Path) -> None:
    text = CORRIDOR.format(frames=FRAMES, params="prioritized = true, n_step = 3",
                           regularizers="", extra=ATTACKED)
    spec = attacked_spec(tmp_path / "suite.toml", text)
    reference = run_one(spec, models_dir=tmp_path / "ref" / "models")
    resumed = interrupted_then_resumed(spec, tmp_path / "res")
    assert reference.status == resumed.status == "ok", resumed.error
    assert resumed.provenance["resumed_from_frame"] == 640
    assert "resumed_from_frame" not in reference.provenance
    assert deterministic(resumed.metrics) == deterministic(reference.metrics)
    assert resumed.curves == reference.curves
    assert resumed.arrays == reference.arrays
    for folder in ("models", SCORES_DIRNAME):
        assert_same_files(tmp_path / "ref" / folder / f"{spec.run_id}.pt",
                          tmp_path / "res" / folder / f"{spec.run_id}.pt")


def test_checkpointing_itself_changes_nothing(tmp_path: Path) -> None:
    text = CORRIDOR.format(frames=FRAMES, params="prioritized = true", regularizers="",
                           extra=ATTACKED)
    spec = attacked_spec(tmp_path / "suite.toml", text)
    plain = run_one(spec)
    policy = CheckpointPolicy(tmp_path / "checkpoints", 200)
    saving = run_one(spec, checkpoints=policy)
    assert policy.path_for(spec.run_id).exists()
    assert "resumed_from_frame" not in saving.provenance
    assert deterministic(saving.metrics) == deterministic(plain.metrics)
    assert saving.curves == plain.curves


@pytest.mark.parametrize(("params", "regularizers", "extra"), [
    ("double = true, dueling = true",
     ('regularizers = [{ id = "reset", params = { every_frames = 500 } }, '
      '{ id = "augmentation" }, { id = "spectral_norm" }, { id = "dropout" }]'), ATTACKED),
    ("prioritized = true", "", DEFENDED),
    ("n_step = 2", "", EVADING),
], ids=["regularizers", "defense", "evading-attack"])
def test_dqn_variants_resume_exactly(tmp_path: Path, params: str, regularizers: str,
                                     extra: str) -> None:
    text = CORRIDOR.format(frames=FRAMES, params=params, regularizers=regularizers, extra=extra)
    spec = attacked_spec(tmp_path / "suite.toml", text)
    reference = run_one(spec)
    resumed = interrupted_then_resumed(spec, tmp_path)
    assert reference.status == resumed.status == "ok", resumed.error
    assert deterministic(resumed.metrics) == deterministic(reference.metrics)
    assert resumed.curves == reference.curves


@pytest.mark.parametrize("agent", ["sac", "td3", "dqn"])
def test_continuous_agents_resume_exactly(tmp_path: Path, agent: str) -> None:
    params = {"sac": "actor_hidden = [16]", "td3": "actor_hidden = [16], policy_delay = 2",
              "dqn": "n_step = 2"}[agent]
    spec = attacked_spec(tmp_path / "suite.toml",
                         POINT_REACH.format(frames=480, agent=agent, params=params))
    reference = run_one(spec)
    resumed = interrupted_then_resumed(spec, tmp_path, every=128, kill=300)
    assert reference.status == resumed.status == "ok", resumed.error
    assert resumed.provenance["resumed_from_frame"] == 256
    assert deterministic(resumed.metrics) == deterministic(reference.metrics)
    assert resumed.curves == reference.curves


@pytest.fixture
def checkpointed(tmp_path: Path) -> tuple[RunSpec, CheckpointPolicy]:
    """A spec and a checkpoint of it at frame 640, left by an interrupted run."""
    text = CORRIDOR.format(frames=FRAMES, params="prioritized = true", regularizers="",
                           extra=ATTACKED)
    spec = attacked_spec(tmp_path / "suite.toml", text)
    policy = CheckpointPolicy(tmp_path / "checkpoints", EVERY)
    with pytest.raises(Killed):
        run_one(spec, kill_at(KILL_AT), checkpoints=policy)
    return spec, policy


def test_a_corrupt_checkpoint_fails_the_run_with_its_path_and_the_fix(
        checkpointed: tuple[RunSpec, CheckpointPolicy]) -> None:
    spec, policy = checkpointed
    path = policy.path_for(spec.run_id)
    path.write_bytes(path.read_bytes()[:1000])
    record = run_one(spec, checkpoints=policy)
    assert record.status == "failed"
    assert f"checkpoint {path} is corrupt" in record.error
    assert "delete it to run this run again from frame 0" in record.error
    path.unlink()
    assert run_one(spec, checkpoints=policy).status == "ok"


def test_a_checkpoint_of_another_run_is_refused(
        checkpointed: tuple[RunSpec, CheckpointPolicy], tmp_path: Path) -> None:
    spec, policy = checkpointed
    other_text = CORRIDOR.format(frames=FRAMES + 80, params="prioritized = true",
                                 regularizers="", extra=ATTACKED)
    other = attacked_spec(tmp_path / "other.toml", other_text)
    shutil.copy(policy.path_for(spec.run_id), policy.path_for(other.run_id))
    record = run_one(other, checkpoints=policy)
    assert record.status == "failed"
    assert f"belongs to run {spec.run_id!r}, not {other.run_id!r}" in record.error


def test_envs_that_do_not_replay_to_the_checkpoint_are_an_error(
        checkpointed: tuple[RunSpec, CheckpointPolicy]) -> None:
    spec, policy = checkpointed
    path = policy.path_for(spec.run_id)
    payload = torch.load(path, weights_only=True)
    payload["loop"]["observation"]["__ndarray__"] += 1.0
    torch.save(payload, path)
    record = run_one(spec, checkpoints=policy)
    assert record.status == "failed"
    assert "the envs did not replay to the checkpointed state" in record.error


def test_the_suite_runner_resumes_and_deletes_the_checkpoint_of_a_stored_run(
        checkpointed: tuple[RunSpec, CheckpointPolicy], tmp_path: Path) -> None:
    spec, policy = checkpointed
    results = tmp_path / "results"
    (results / "checkpoints").mkdir(parents=True)
    shutil.copy(policy.path_for(spec.run_id), results / "checkpoints" / f"{spec.run_id}.pt")
    with Store.in_results(results) as store:
        outcome = run_suite([spec], store, executor="serial", checkpoint_every=EVERY)
    assert [r.status for r in outcome.records] == ["ok"]
    assert outcome.records[0].provenance["resumed_from_frame"] == 640
    assert "1 resumed from a checkpoint" in outcome.summary()
    assert not (results / "checkpoints" / f"{spec.run_id}.pt").exists()


def _dead_pid() -> int:
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    return int(done.stdout)


@pytest.mark.parametrize("owner", ["killed-here", "silent-elsewhere"])
def test_a_run_whose_claim_owner_is_gone_is_taken_over_and_resumes_from_its_checkpoint(
        owner: str, checkpointed: tuple[RunSpec, CheckpointPolicy], tmp_path: Path) -> None:
    # the checkpoint and the claim a killed process left (same host, its pid gone), or one of a
    # process on another machine whose heartbeat stopped long ago
    spec, policy = checkpointed
    results = tmp_path / "results"
    (results / "checkpoints").mkdir(parents=True)
    shutil.copy(policy.path_for(spec.run_id), results / "checkpoints" / f"{spec.run_id}.pt")
    now = datetime.now(timezone.utc)
    if owner == "killed-here":
        claim = Claim(spec.run_id, socket.gethostname(), _dead_pid(), owner, now.isoformat(),
                      now.isoformat())
    else:
        old = (now - timedelta(hours=1)).isoformat()
        claim = Claim(spec.run_id, "another-machine", os.getpid(), owner, old, old)
    with Store.in_results(results) as store:
        assert store.take_claim(claim, lambda _: False)[0]
        outcome = run_suite([spec], store, executor="serial", checkpoint_every=EVERY)
        assert [r.status for r in outcome.records] == ["ok"]
        assert outcome.records[0].provenance["resumed_from_frame"] == 640
        assert store.claims() == []


def test_a_negative_checkpoint_interval_is_refused(tmp_path: Path) -> None:
    with Store.in_results(tmp_path) as store, pytest.raises(ValueError, match="checkpoint_every"):
        run_suite([], store, checkpoint_every=-1)


KILLABLE = CORRIDOR.format(frames=6000, params="prioritized = true", regularizers="", extra="""
[[attack]]
id = "reward_flip"
params = { rate = 0.1 }
""").replace("seeds = [0]", "seeds = [0, 1]")


def _rows(results: Path) -> dict[str, tuple[str, str, dict[str, Any]]]:
    """run id -> (status, started_at, provenance) of every stored run (empty while the driver
    creates the store)."""
    if not (results / STORE_FILENAME).exists():
        return {}
    try:
        con = sqlite3.connect(results / STORE_FILENAME)
        try:
            rows = con.execute("select run_id, status, started_at, provenance_json from runs")
            return {r: (s, t, json.loads(p)) for r, s, t, p in rows}
        finally:
            con.close()
    except sqlite3.Error:
        return {}


def _metrics(results: Path) -> dict[str, dict[str, Any]]:
    con = sqlite3.connect(results / STORE_FILENAME)
    try:
        out: dict[str, dict[str, Any]] = {}
        for run_id, name, value in con.execute("select run_id, name, value from metrics"):
            out.setdefault(run_id, {})[name] = value
        return {r: deterministic({k: (float("nan") if v is None else v) for k, v in m.items()})
                for r, m in out.items()}
    finally:
        con.close()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_kill_9_of_the_driver_then_the_same_command_resumes_and_repeats_no_finished_run(
        tmp_path: Path) -> None:
    suite = tmp_path / "killable.toml"
    suite.write_text(KILLABLE.replace('name = "resume"', 'name = "killable"'))
    script = Path(sys.executable).with_name("bellwether")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "harness"]
    results = tmp_path / "results"
    argv = [*command, "run", str(suite), "--results", str(results), "--executor", "serial",
            "--quiet", "--no-leaderboard", "--checkpoint-every", "500"]
    driver = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    checkpoints = results / "checkpoints"
    try:
        deadline = time.monotonic() + 300
        while True:
            assert driver.poll() is None, driver.communicate()
            assert time.monotonic() < deadline, "no run was checkpointed after another finished"
            stored = _rows(results)
            unfinished = [p.stem for p in checkpoints.glob("*.pt") if p.stem not in stored]
            if stored and unfinished:
                break
            time.sleep(0.05)
        driver.send_signal(signal.SIGKILL)
        driver.communicate(timeout=60)
    finally:
        if driver.poll() is None:
            driver.kill()
    before = _rows(results)
    assert len(before) == 1 and [s for s, _, _ in before.values()] == ["ok"]

    again = subprocess.run(argv, capture_output=True, text=True, timeout=300, check=False)
    assert again.returncode == 0, again.stderr
    # 2 seeds, clean and attacked: 4 runs
    assert "4 runs: 3 ok, 1 resumed from a checkpoint, 1 skipped (finished earlier)" in again.stdout
    after = _rows(results)
    assert len(after) == 4 and set(after) >= set(before) | set(unfinished)
    assert {s for s, _, _ in after.values()} == {"ok"}
    finished = next(iter(before))
    assert after[finished] == before[finished]  # kept as it was, not run again
    assert after[unfinished[0]][2]["resumed_from_frame"] > 0
    assert not list(checkpoints.glob("*.pt"))

    reference = tmp_path / "reference"
    plain = subprocess.run([*argv[:4], str(reference), *argv[5:-2], "--checkpoint-every", "0"],
                           capture_output=True, text=True, timeout=300, check=False)
    assert plain.returncode == 0, plain.stderr
    assert _metrics(results) == _metrics(reference)


CRASHES_ONCE = """
[suite]
name = "crash-resume"
seeds = [0]

[budget]
frames = 1200
eval_episodes = 1

[[env]]
id = "fake/faulty"
split = "iid"
train_levels = 2
test_levels = 2
params = {{ fault = "crash", fault_at_step = 250, tally_dir = "tally", max_faults = 1 }}

[[agent]]
name = "dqn"
id = "dqn"
params = { learning_starts = 100, batch_size = 16, num_envs = 2, prioritized = true }
critic = { id = "mlp", params = { hidden = [16] } }
"""


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_run_whose_worker_died_resumes_from_its_checkpoint_on_the_retry(
        tmp_path: Path) -> None:
    # the worker kills itself once, after a checkpoint (step 250 of a level env's copy); with
    # checkpoints the retry resumes from the last one, without them it starts over: both end
    # with the same metrics
    metrics = {}
    for every in (300, 0):
        suite = tmp_path / f"every-{every}.toml"
        suite.write_text(CRASHES_ONCE.replace("{{", "{").replace("}}", "}"))
        results = tmp_path / f"results-{every}"
        with Store.in_results(results) as store:
            outcome = run_suite(expand(load_suite(suite)), store, executor="process",
                                workers=1, run_timeout_s=120.0, retries=1,
                                checkpoint_every=every)
        [record] = outcome.records
        assert record.status == "ok", record.error
        assert len(list((results / "tally").iterdir())) == 1  # it did die once
        resumed = record.provenance.get("resumed_from_frame")
        # checkpoints fall on the first chunk end (80 frames each) at or past 300·k
        assert resumed == (640 if every else None)
        metrics[every] = deterministic(record.metrics)
    assert metrics[300] == metrics[0]
