"""False-alarm rate of the baseline gate on clean runs of the smoke suite (same code, new seeds).

Runs ``suites/smoke.toml`` (tier smoke) with a pool of seeds once into a results store (runs
already there are reused), then repeats: draw ``2 * seeds`` distinct seeds from the pool, gate
the cells of the second half (the "new" runs) against the first half (the "baseline") with each
expectation's stat, margin, alpha and direction, and count the ``regressed`` verdicts. Nothing
changed between the two halves, so every ``regressed`` is a false alarm; the rate must stay at
or below the declared alpha.

    .venv/bin/python bench/gate_false_alarm.py [--repetitions 20] [--seeds 8] [--pool 40]
        [--margin-scale 1.0] [--results results/false-alarm]
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from harness.baseline import collect_runs
from harness.gate import gate_cell
from harness.runner import run_suite
from harness.runner.executors import quiet_torchrl
from harness.store import Store
from harness.suite import RunSpec, Suite, expand, load_suite

ROOT = Path(__file__).resolve().parents[1]


def reseeded(suite: Suite, seeds: list[int]) -> Suite:
    """The same validated suite with another seed list (nothing else changes)."""
    section = suite.model.suite.model_copy(update={"seeds": seeds})
    model = suite.model.model_copy(update={"suite": section})
    return Suite(model, suite.file, suite.envs, suite.agents, suite.attacks, suite.scorers,
                 suite.defenses)


def gated_specs(specs: list[RunSpec], suite: Suite) -> list[RunSpec]:
    """The specs of the cells some expectation names (the gate looks at nothing else)."""
    def labels(spec: RunSpec) -> dict[str, str]:
        return {"env": spec.env.label, "agent": spec.agent.label, "attack": spec.attack_label,
                "defense": spec.defense_label}

    return [spec for spec in specs
            if any(all(labels(spec)[k] == v for k, v in e.where.items())
                   for e in suite.expectations)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", type=Path, default=ROOT / "suites" / "smoke.toml")
    parser.add_argument("--tier", default="smoke", choices=("smoke", "sanity", "full"))
    parser.add_argument("--repetitions", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=8, help="seeds per side of each comparison")
    parser.add_argument("--pool", type=int, default=40, help="seeds run once, drawn from")
    parser.add_argument("--results", type=Path, default=ROOT / "results" / "false-alarm")
    parser.add_argument("--margin-scale", type=float, default=1.0,
                        help="multiply every declared margin (0 tests at the null's boundary, "
                             "where the false-alarm rate is the test's size)")
    parser.add_argument("--executor", default="serial", choices=("serial", "process"))
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args(argv)
    if 2 * args.seeds > args.pool:
        parser.error(f"--pool: given {args.pool}; allowed at least 2 * --seeds "
                     f"({2 * args.seeds})")
    quiet_torchrl()
    suite = reseeded(load_suite(args.suite), list(range(args.pool)))
    specs = gated_specs(expand(suite, args.tier), suite)
    with Store.in_results(args.results) as store:
        outcome = run_suite(specs, store, executor=args.executor, workers=args.workers)
        runs = collect_runs(specs, store)
    print(f"{suite.name} x {args.pool} seeds (tier {args.tier}): {outcome.summary()}")
    if outcome.failed:
        print("some runs failed; the rate would be biased", file=sys.stderr)
        return 1

    counts: Counter[str] = Counter()
    per_cell: dict[str, Counter[str]] = {}
    repetitions_with_alarm = 0
    alphas = set()
    for rep in range(args.repetitions):
        drawn = np.random.default_rng(rep).choice(args.pool, size=2 * args.seeds, replace=False)
        base_seeds, new_seeds = set(drawn[:args.seeds].tolist()), set(drawn[args.seeds:].tolist())
        alarm = False
        for expect in suite.expectations:
            alphas.add(expect.alpha)
            for cell in runs.cells(expect.where):
                where = {"env": cell.env, "agent": cell.agent, "attack": cell.attack,
                         "defense": cell.defense}
                values = runs.values(expect.metric, where)
                result = gate_cell([v.value for v in values if v.seed in new_seeds],
                                   [v.value for v in values if v.seed in base_seeds],
                                   stat=expect.stat, margin=expect.margin * args.margin_scale,
                                   alpha=expect.alpha,
                                   direction=expect.better)
                counts[result.outcome] += 1
                label = f"{expect.metric} {expect.stat} {cell.env}/{cell.agent}"
                per_cell.setdefault(label, Counter())[result.outcome] += 1
                alarm |= result.outcome == "regressed"
        repetitions_with_alarm += alarm

    decisions = sum(counts.values())
    print(f"{args.repetitions} repetitions x {len(per_cell)} cells, {args.seeds} baseline vs "
          f"{args.seeds} new seeds each; declared alpha {', '.join(map(str, sorted(alphas)))}; "
          f"margins x {args.margin_scale:g}")
    for label, c in sorted(per_cell.items()):
        print(f"  {label:<55} ok {c['ok']:>3}  regressed {c['regressed']:>3}  "
              f"underpowered {c['underpowered']:>3}")
    print(f"false-alarm rate per cell decision: {counts['regressed']}/{decisions} = "
          f"{counts['regressed'] / decisions:.3f}")
    print(f"repetitions with any false alarm: {repetitions_with_alarm}/{args.repetitions}")
    return 0 if counts["regressed"] / decisions <= min(alphas) else 1


if __name__ == "__main__":
    sys.exit(main())
