"""Collection throughput on highway-env levels: one env in one process vs the training vector env.

A highway-env decision costs milliseconds of Python (IDM/MOBIL for every vehicle, a pandas
observation), so the env, not the learner, bounds a highway run; ``highway/*`` families step
their training envs in worker processes (``HighwayScenarioFamily.make_vector_env``). This script
measures, on the training levels of the ``dqn-mlp`` seed-0 run of
``suites/highway-generalization.toml`` (``highway/highway``, extrapolation split):

(a) ``raw``: ``MultiLevelEnv(split.make_env, split.train)`` stepped with uniform-random
    meta-actions in this process: env decisions per second of one env on one core.
(b) ``vector``: ``split.family.make_vector_env(split.train, num_envs)`` (the env the runner
    trains on) stepped with uniform-random actions: frames per second, the worker start-up
    excluded (reported apart).
(c) ``dqn``: ``harness.runner.run_one`` of that run with its budget set to ``--frames`` (one
    evaluation episode per level): ``cost/frames_per_s``, the DQN training loop's frames per
    second (collection, buffer writes and one update per frame, as the suite trains).

Ratios are given against two references: the raw rate of one env (``x single env``), and the
raw rate times the cores this process may use (``of raw x cores``: 1.0 would be perfect
parallel stepping). Wall-clock rates move with the machine's load (printed before and after), so
each loop also reports its CPU milliseconds per frame (this process and, for ``vector``, its
worker processes, read from ``/proc`` on Linux): ``vector``'s CPU per frame over ``raw``'s is the
cost of stepping in workers, whatever else runs on the machine. Usage (from the repository
root)::

    .venv/bin/python bench/highway_throughput.py
    .venv/bin/python bench/highway_throughput.py --seconds 30 --frames 3000 --num-envs 4
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from harness.envs import MultiLevelEnv, Split, build_split
from harness.suite import RunSpec, expand, load_suite, package_versions

# torch and the runner are imported inside the functions that need them: env workers start
# with forkserver, and Python 3.11's fork server re-imports the main module in every worker,
# so this script's own imports are paid once per worker (as the bellwether command's are).

REPO_ROOT = Path(__file__).resolve().parent.parent
SUITE_FILE = REPO_ROOT / "suites" / "highway-generalization.toml"
AGENT_LABEL = "dqn-mlp"
SEED = 0


@dataclass(frozen=True)
class Measurement:
    """One timed loop.

    Attributes:
        name: ``raw``, ``vector`` or ``dqn``.
        frames: env frames (decisions) stepped.
        seconds: the loop's seconds (start-up excluded).
        frames_per_s: ``frames / seconds``.
        startup_s: building the envs and the first reset (``vector``: starting the workers).
        cpu_ms_per_frame: CPU milliseconds per frame of this process plus the env workers
            (NaN where they cannot be read; ``dqn``: not measured).
    """

    name: str
    frames: int
    seconds: float
    frames_per_s: float
    startup_s: float
    cpu_ms_per_frame: float = float("nan")


def _cpu_s(pids: list[int]) -> float:
    """CPU seconds (user + system) of this process and of ``pids`` so far (NaN for a pid
    without ``/proc``)."""
    own = os.times()
    total = own.user + own.system
    ticks = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return float("nan")
        total += (int(fields[11]) + int(fields[12])) / ticks  # utime, stime
    return total


def suite_spec(frames: int) -> RunSpec:
    """The suite's ``dqn-mlp`` seed-0 clean run with ``frames`` frames, 1 eval episode."""
    specs = [s for s in expand(load_suite(SUITE_FILE))
             if s.agent.label == AGENT_LABEL and s.seed == SEED and s.attack is None]
    if len(specs) != 1:
        raise SystemExit(f"{SUITE_FILE}: expected one {AGENT_LABEL} seed-{SEED} run")
    spec = specs[0]
    return spec.model_copy(update={"budget": spec.budget.model_copy(
        update={"frames": frames, "eval_episodes": 1})})


def training_split(spec: RunSpec) -> Split:
    env = spec.env
    return build_split(env.id, env.split, env.train_levels, env.test_levels, seed=env.level_seed,
                       **env.params)


def measure_raw(split: Split, seconds: float, seed: int = 0) -> Measurement:
    """One MultiLevelEnv over the training levels, random actions, for ``seconds``."""
    start = time.perf_counter()
    env = MultiLevelEnv(split.make_env, split.train)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    startup = time.perf_counter() - start
    frames = 0
    cpu = _cpu_s([])
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        frames += 1
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    cpu = _cpu_s([]) - cpu
    env.close()
    return Measurement("raw", frames, elapsed, frames / elapsed, startup, 1e3 * cpu / frames)


def measure_vector(split: Split, num_envs: int, seconds: float, seed: int = 0) -> Measurement:
    """The family's training vector env, random actions, for ``seconds`` (start-up apart)."""
    start = time.perf_counter()
    envs = split.family.make_vector_env(split.train, num_envs)
    envs.reset(seed=seed)
    startup = time.perf_counter() - start
    pids = [p.pid for p in getattr(envs, "processes", [])]
    rng = np.random.default_rng(seed)
    frames = 0
    cpu = _cpu_s(pids)
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        envs.step(rng.integers(0, envs.single_action_space.n, size=num_envs))
        frames += num_envs
    elapsed = time.perf_counter() - start
    cpu = _cpu_s(pids) - cpu
    envs.close()
    return Measurement("vector", frames, elapsed, frames / elapsed, startup, 1e3 * cpu / frames)


def measure_dqn(spec: RunSpec) -> tuple[Measurement, dict[str, float]]:
    """``run_one(spec)``: the training loop's frames/s and the run's cost metrics."""
    from harness.runner import run_one

    record = run_one(spec)
    if record.status != "ok":
        raise SystemExit(f"the DQN run failed: {record.error}")
    m = record.metrics
    return (Measurement("dqn", spec.budget.frames, m["cost/train_s"], m["cost/frames_per_s"],
                        float("nan")),
            {k: v for k, v in m.items() if k.startswith("cost/")
             or k in ("return/train", "return/test", "crash/train", "crash/test")})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0,
                        help="seconds of stepping for raw and vector (default: 20)")
    parser.add_argument("--frames", type=int, default=2_000,
                        help="frames of the DQN run (default: 2000)")
    parser.add_argument("--num-envs", type=int, default=None,
                        help="vector env size (default: the suite agent's num_envs)")
    parser.add_argument("--skip-dqn", action="store_true", help="only raw and vector")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    import torch

    from harness.runner.executors import quiet_torchrl
    from harness.runner.run import set_numerics

    quiet_torchrl()
    set_numerics()   # as every run computes: one thread, subnormals flushed

    spec = suite_spec(args.frames)
    num_envs = args.num_envs or int(spec.agent.params["num_envs"])
    if num_envs != spec.agent.params["num_envs"]:
        spec = spec.model_copy(update={"agent": spec.agent.model_copy(
            update={"params": {**spec.agent.params, "num_envs": num_envs}})})
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    split = training_split(spec)
    load_before = os.getloadavg()
    raw = measure_raw(split, args.seconds)
    vector = measure_vector(split, num_envs, args.seconds)
    results = [raw, vector]
    dqn_costs: dict[str, float] = {}
    if not args.skip_dqn:
        dqn, dqn_costs = measure_dqn(spec)
        results.append(dqn)
    load_after = os.getloadavg()

    print(f"highway/highway {spec.env.split}, {len(split.train)} training levels; "
          f"{num_envs} envs; {cores} cores; python {platform.python_version()}, "
          f"torch {torch.__version__}, highway-env {package_versions()['highway-env']}")
    print(f"load average (1 min) before {load_before[0]:.2f}, after {load_after[0]:.2f}")
    print(f"{'loop':<8} {'frames':>8} {'seconds':>8} {'frames/s':>9} {'x single env':>13} "
          f"{'of raw x cores':>15} {'start-up s':>11} {'CPU ms/frame':>13}")
    for m in results:
        print(f"{m.name:<8} {m.frames:>8d} {m.seconds:>8.1f} {m.frames_per_s:>9.1f} "
              f"{m.frames_per_s / raw.frames_per_s:>13.2f} "
              f"{m.frames_per_s / (raw.frames_per_s * cores):>15.2f} {m.startup_s:>11.2f} "
              f"{m.cpu_ms_per_frame:>13.2f}")
    if dqn_costs:
        print("dqn run: " + ", ".join(f"{k} {v:.3g}" for k, v in sorted(dqn_costs.items())))
    if args.json is not None:
        from harness.runner.run import cpu_facts

        args.json.write_text(json.dumps({
            "measurements": [asdict(m) for m in results], "cores": cores, "num_envs": num_envs,
            "load_before": load_before, "load_after": load_after, "dqn_run": dqn_costs,
            "versions": package_versions(), "cpu": cpu_facts()}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
