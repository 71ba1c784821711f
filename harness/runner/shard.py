"""Shards: a deterministic 1/N of a suite's runs, so that a CI matrix can split a suite.

Runs that a cross-run metric compares (an attacked run and its clean run, a defended run and
its undefended ones: same env, agent and seed) form one group, keyed by the run id of the
group's run without attack and defense, and a group is never split: each shard can derive
every cross-run metric of its own runs, so the shards' stores, merged, hold what one store
that ran everything holds. The groups, sorted by that run id, are dealt out in turn, so the
shards' sizes differ by at most one group and every process computes the same split.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from harness.suite import RunSpec

_SHARD = re.compile(r"\s*(\d+)\s*/\s*(\d+)\s*")


def parse_shard(text: str) -> tuple[int, int]:
    """``(index, count)`` of a shard written ``I/N``, 1 <= I <= N.

    Raises:
        ValueError: ``text`` is not ``I/N`` with integers 1 <= I <= N (the message says
            what was given and what is allowed).
    """
    match = _SHARD.fullmatch(text)
    allowed = "I/N with integers 1 <= I <= N, such as 1/4"
    if match is None:
        raise ValueError(f"given {text!r}; allowed: {allowed}")
    index, count = int(match[1]), int(match[2])
    if not 1 <= index <= count:
        raise ValueError(f"given {text!r} (shard {index} of {count}); allowed: {allowed}")
    return index, count


def group_key(spec: RunSpec) -> str:
    """The run id of ``spec``'s run without attack and defense, shared by every run that a
    cross-run metric compares with it."""
    if spec.attack is None and spec.defense is None:
        return spec.run_id
    return RunSpec.model_validate({**spec.model_dump(), "attack": None,
                                   "defense": None}).run_id


def shard_specs(specs: Sequence[RunSpec], index: int, count: int) -> list[RunSpec]:
    """The runs of shard ``index`` of ``count`` (1-based), in ``specs``' order.

    The shards of 1..count are disjoint and together hold every spec.
    """
    if not 1 <= index <= count:
        raise ValueError(f"shard {index} of {count}; allowed: 1 <= index <= count")
    keys = {spec.run_id: group_key(spec) for spec in specs}
    mine = set(sorted(set(keys.values()))[index - 1::count])
    return [spec for spec in specs if keys[spec.run_id] in mine]
