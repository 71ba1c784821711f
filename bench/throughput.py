"""Throughput of the harness's DQN against a plain-PyTorch reference loop, in one process.

Each repeat runs, in this order (so that machine noise is spread over all three):

(a) ``harness``: the ``dqn`` agent, seed 0, of ``suites/quickstart.toml`` (its env and
    levels) with ``DQNConfig``'s default hyperparameters — the ones the reference implements —
    through ``harness.runner.run_one``, exactly as ``bellwether run`` trains and evaluates it.
    Its ``cost/frames_per_s`` times the training loop only (after the envs' first reset), as
    the reference does; ``cost/wall_s`` adds setup, evaluation and the TD-residual scan.
(b) ``reference-default``: ``bench/reference_dqn.py`` with torch's default Adam (as CleanRL).
(c) ``reference-fused``: the same loop with ``Adam(fused=True)``, as the harness builds it.

The table shows medians over repeats and the ratios harness / reference; a ratio below 1 means
the harness is slower. The paired lines give each repeat's own ratio (median, range), which the
machine's drift between repeats does not move. Usage (from the repository root; ``make bench``
runs the first)::

    .venv/bin/python bench/throughput.py
    .venv/bin/python bench/throughput.py --frames 20000 --repeats 5 --json results/bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

# Run as a script, this file's folder is on sys.path, which is how the sibling module imports
# (bench/ is a folder of scripts, not a package).
from reference_dqn import AdamKind, run_reference_dqn

from harness.agents import DQNConfig
from harness.critics import MLPCriticConfig
from harness.runner import run_one
from harness.runner.executors import quiet_torchrl
from harness.runner.run import cpu_facts
from harness.suite import RunSpec, expand, load_suite, package_versions

REPO_ROOT = Path(__file__).resolve().parent.parent
SUITE_FILE = REPO_ROOT / "suites" / "quickstart.toml"
AGENT_LABEL = "dqn"
SEED = 0
LOOPS = ("harness", "reference-default", "reference-fused")


@dataclass(frozen=True)
class Sample:
    """One timed run of one loop.

    Attributes:
        loop: one of ``LOOPS``.
        repeat: 0-based repeat index.
        frames_per_s: training-loop frames per second.
        train_s: training-loop seconds.
        wall_s: seconds for the whole run (for the harness: setup, training, evaluation and
            the TD-residual scan; for the reference: setup and training).
        sanity_return: harness: greedy evaluation return on the training levels
            (``return/train``); reference: mean of the last 20 ε-greedy training episodes.
    """

    loop: str
    repeat: int
    frames_per_s: float
    train_s: float
    wall_s: float
    sanity_return: float


def quickstart_dqn_spec(frames: int) -> RunSpec:
    """The quickstart suite's ``dqn`` seed-0 clean run (its env and levels) with DQNConfig's
    default hyperparameters and its budget set to ``frames``."""
    specs = [s for s in expand(load_suite(SUITE_FILE))
             if s.agent.label == AGENT_LABEL and s.seed == SEED and s.attack is None
             and s.defense is None]
    if len(specs) != 1:
        raise RuntimeError(f"{SUITE_FILE}: expected one clean {AGENT_LABEL!r} seed-{SEED} run, "
                           f"found {len(specs)}")
    data = specs[0].model_dump()
    data["budget"] = {**data["budget"], "frames": frames}
    # The quickstart tunes its agents for 50k frames (3-step returns, a larger buffer); the
    # reference implements DQNConfig's defaults, so the harness runs those too.
    data["agent"] = {**data["agent"], "params": DQNConfig().model_dump(mode="json"),
                     "critic": {**data["agent"]["critic"],
                                "params": MLPCriticConfig().model_dump(mode="json")}}
    # Validate afresh rather than model_copy, so that nothing cached on the suite's spec
    # (its run_id) survives the budget change.
    return RunSpec.model_validate(data)


def run_harness(spec: RunSpec, repeat: int) -> Sample:
    """One ``run_one`` of ``spec``; raises if the run did not finish ``ok``."""
    start = time.perf_counter()
    record = run_one(spec)
    wall_s = time.perf_counter() - start
    if record.status != "ok":
        raise RuntimeError(f"harness run {spec.describe()} ended {record.status}: {record.error}")
    m = record.metrics
    return Sample("harness", repeat, m["cost/frames_per_s"], m["cost/train_s"], wall_s,
                  m["return/train"])


def run_reference(frames: int, adam: AdamKind, repeat: int) -> Sample:
    """One reference run with the given Adam implementation."""
    start = time.perf_counter()
    result = run_reference_dqn(frames, adam=adam, seed=SEED)
    wall_s = time.perf_counter() - start
    return Sample(f"reference-{adam}", repeat, result.frames_per_s, result.train_s, wall_s,
                  result.last_return)


def summarize(samples: list[Sample]) -> dict[str, dict[str, float]]:
    """Median frames/s, train seconds, wall seconds and sanity return per loop."""
    out = {}
    for loop in LOOPS:
        rows = [s for s in samples if s.loop == loop]
        out[loop] = {
            "frames_per_s": statistics.median(s.frames_per_s for s in rows),
            "frames_per_s_min": min(s.frames_per_s for s in rows),
            "frames_per_s_max": max(s.frames_per_s for s in rows),
            "train_s": statistics.median(s.train_s for s in rows),
            "wall_s": statistics.median(s.wall_s for s in rows),
            "sanity_return": statistics.median(s.sanity_return for s in rows),
        }
    return out


def paired_ratios(samples: list[Sample]) -> dict[str, list[float]]:
    """Per repeat, the harness's frames/s over each reference's in the same repeat (the three
    loops of a repeat run back to back, so the machine's drift between repeats cancels)."""
    harness = {s.repeat: s.frames_per_s for s in samples if s.loop == "harness"}
    return {loop: [harness[s.repeat] / s.frames_per_s for s in samples if s.loop == loop]
            for loop in LOOPS[1:]}


def render_table(summary: dict[str, dict[str, float]], ratios: dict[str, float],
                 environment: dict[str, object], frames: int, repeats: int) -> str:
    """The report printed at the end, as a markdown table plus the ratios."""
    lines = [
        f"frames={frames:,} repeats={repeats} python {environment['python']} "
        f"torch {environment['torch']} torch.get_num_threads()={environment['torch_threads']} "
        f"cpus={environment['cpu_count']}",
        "",
        "| loop | median frames/s (min–max) | train s | wall s | sanity return |",
        "|---|---|---|---|---|",
    ]
    for loop, row in summary.items():
        lines.append(
            f"| {loop} | {row['frames_per_s']:,.0f} ({row['frames_per_s_min']:,.0f}–"
            f"{row['frames_per_s_max']:,.0f}) | {row['train_s']:.1f} | {row['wall_s']:.1f} | "
            f"{row['sanity_return']:.1f} |")
    lines += ["", *(f"{name}: {value:.2f}" for name, value in ratios.items()), "",
              "sanity return: harness = greedy eval return/train; reference = mean of the last "
              "20 training episodes (ε-greedy)"]
    return "\n".join(lines)


def main() -> None:
    """CLI: run the repeats, print the table, optionally write JSON."""
    quiet_torchrl()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=50_000, help="frame budget (default 50000)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each loop (default 3)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH",
                        help="also write every sample and the summary to PATH")
    args = parser.parse_args()
    if args.frames < 1:
        parser.error(f"--frames must be >= 1, got {args.frames}")
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")

    spec = quickstart_dqn_spec(args.frames)
    samples: list[Sample] = []
    for repeat in range(args.repeats):
        for sample in (run_harness(spec, repeat),
                       run_reference(args.frames, "default", repeat),
                       run_reference(args.frames, "fused", repeat)):
            samples.append(sample)
            # Progress on stderr so that stdout is only the report.
            print(f"repeat {repeat}: {sample.loop:<18} {sample.frames_per_s:8,.0f} frames/s "
                  f"(train {sample.train_s:.1f} s, wall {sample.wall_s:.1f} s)", file=sys.stderr)

    summary = summarize(samples)
    harness_fps = summary["harness"]["frames_per_s"]
    ratios = {
        "harness / reference(default Adam)": harness_fps / summary["reference-default"][
            "frames_per_s"],
        "harness / reference(fused Adam)": harness_fps / summary["reference-fused"][
            "frames_per_s"],
    }
    paired = paired_ratios(samples)
    environment = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        # run_one and the reference both set one thread; this reports what they ran with.
        "torch_threads": torch.get_num_threads(),
        "cpu_count": len(os.sched_getaffinity(0)),
        "platform": platform.platform(),
        "versions": package_versions(),
    }
    print(render_table(summary, ratios, environment, args.frames, args.repeats))
    for name, values in paired.items():
        print(f"paired, harness / {name} of the same repeat: median "
              f"{statistics.median(values):.2f} ({min(values):.2f}–{max(values):.2f}), "
              f"{sum(v >= 1.0 for v in values)} of {len(values)} repeats ≥ 1")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "command": " ".join(sys.argv), "frames": args.frames, "repeats": args.repeats,
            "environment": environment, "cpu": cpu_facts(), "summary": summary,
            "ratios": ratios,
            "paired_ratios": paired,
            "samples": [asdict(s) for s in samples],
        }, indent=2))


if __name__ == "__main__":
    main()
