"""Shared fixtures: RNG isolation and small budgets."""

from __future__ import annotations

import random
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SUITES = ROOT / "suites"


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
