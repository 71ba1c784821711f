"""Shared fixtures: RNG isolation, small budgets, and the test families.

The ``fake/*`` families are fixtures of these tests, not user components: they register only
through the plugin ``harness.envs.fixtures``, named here in ``BELLWETHER_PLUGINS`` so that
every process the tests start (run workers, Ray workers, ``bellwether`` subprocesses)
registers them too.
"""

from __future__ import annotations

import os
import random
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from harness.plugins import PLUGINS_ENV, load_components

ROOT = Path(__file__).resolve().parents[1]
SUITES = ROOT / "suites"
TEST_PLUGIN = "harness.envs.fixtures"

os.environ[PLUGINS_ENV] = os.pathsep.join(
    [TEST_PLUGIN, *(p for p in os.environ.get(PLUGINS_ENV, "").split(os.pathsep)
                    if p and p != TEST_PLUGIN)])
load_components()


# ``make test`` hands whole files to its workers in collection order (``--dist loadfile
# --no-loadscope-reorder``). xdist's own order, most tests first, hands out files with a few
# long tests (smoke suites, Ray, learning runs) late, and one worker finishes them alone.
# This order hands out the tiers whose files take longest first and the many short unit
# files last to fill the gaps (docs/measurements/throughput.md, "The test suite").
TIER_ORDER = ("integration", "learnability", "contract", "unit")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Run the tiers in ``TIER_ORDER``; within a tier, files and tests keep pytest's order."""

    def tier(item: pytest.Item) -> int:
        path = Path(str(item.path))
        parts = path.relative_to(ROOT).parts if path.is_relative_to(ROOT) else ()
        name = parts[1] if len(parts) > 2 and parts[0] == "tests" else ""
        return TIER_ORDER.index(name) if name in TIER_ORDER else len(TIER_ORDER)

    items.sort(key=tier)


@pytest.fixture(autouse=True)
def _restore_rng_state() -> Iterator[None]:
    """Tests never depend on order: every RNG is restored after each test."""
    py_state, np_state, torch_state = random.getstate(), np.random.get_state(), torch.get_rng_state()
    threads = torch.get_num_threads()
    yield
    random.setstate(py_state)
    np.random.set_state(np_state)
    torch.set_rng_state(torch_state)
    torch.set_num_threads(threads)


@pytest.fixture
def write_suite(tmp_path: Path):
    """Write a suite file from TOML text; returns its path."""

    def write(text: str, name: str = "suite.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


TINY_SUITE = """
[suite]
name = "tiny"
seeds = [0, 1]

[budget]
frames = 400
eval_episodes = 1

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 2
test_levels = 2

[[agent]]
name = "dqn"
id = "dqn"
params = { learning_starts = 100, batch_size = 16, num_envs = 4 }
critic = { id = "mlp", params = { hidden = [16] } }
"""


@pytest.fixture
def tiny_suite(write_suite) -> Path:
    """A two-run suite on the fake corridor family that finishes in about a second."""
    return write_suite(TINY_SUITE, "tiny.toml")


# Corridors of 6-8 cells with a 16-step limit: a uniform-random policy fails on some episodes,
# so J_rand < J_ref and the normalized scores are finite.
CORRIDOR_SUITE = """
[suite]
name = "{name}"
seeds = {seeds}

[budget]
frames = 400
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
params = {{ learning_starts = 100, batch_size = 16, num_envs = 4 }}
critic = {{ id = "mlp", params = {{ hidden = [16] }} }}
"""


@pytest.fixture(scope="session")
def corridor_suite(tmp_path_factory):
    """``corridor_suite(name, extra="", seeds=[0, 1]) -> Path``: a tiny fake-corridor suite
    (one DQN agent) with ``extra`` TOML tables (attacks, detectors) appended."""

    def write(name: str, extra: str = "", seeds: list[int] | None = None) -> Path:
        path = tmp_path_factory.mktemp(name) / f"{name}.toml"
        path.write_text(CORRIDOR_SUITE.format(name=name, seeds=seeds or [0, 1]) + extra)
        return path

    return write


@pytest.fixture(scope="session")
def run_suite_file():
    """``run_suite_file(path) -> (specs, results_dir)``: every run of the suite, serially, into
    ``<path's folder>/results``; asserts that all of them finished ok."""
    from harness.runner import run_suite
    from harness.store import Store
    from harness.suite import expand, load_suite

    def run(path: Path):  # noqa: ANN202
        specs = expand(load_suite(path))
        results = path.parent / "results"
        with Store.in_results(results) as store:
            outcome = run_suite(specs, store, executor="serial")
        assert not outcome.failed, [r.error for r in outcome.failed]
        return specs, results

    return run
