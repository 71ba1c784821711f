"""What detectors cost: a full-storage scan against one batched forward pass, and the online
scoring against training without detectors — each measured against its reference in the same
process.

(a) **Scan.** A ``dqn`` agent of ``suites/quickstart.toml`` (MLP 120-84, CartPole
    observations) is trained for ``--train-frames`` frames, so that its networks are real, then
    its replay storage is filled with ``--buffer`` transitions collected by the same policy
    (ε = 1, uniformly random actions, over the quickstart's training levels). The reference is
    one batched pass of the online network over every stored observation plus one of the
    target network over every next observation, in the scan's chunks (4,096). Each detector of
    ``--detectors`` then scans the storage (``fit`` + ``scan``, as ``bellwether run`` does
    after training). Medians over ``--repeats``; ratio = scan / reference.
(b) **Online.** The quickstart DQN, seed 0, trained for ``--frames`` frames twice per repeat,
    in turn: without detectors, and with each detector scoring every written and every sampled
    batch (``harness.detectors.online``). Ratio = training seconds with / without, of the
    medians, and the median of each repeat's paired ratio (the detector's run against the run
    without detectors just before it). Also each detector's *in-run share*: the wall time of
    the monitor's calls from the training loop (the detector's scoring and learning and the
    monitor's bookkeeping, ``TransitionMonitor.total_seconds``: what a run stores as
    ``cost/monitor_s``) over the same run's training seconds, and
    the detector's own part of it (``TransitionMonitor.seconds``). The share is timed inside
    one run, so the host's drift between runs (larger than the effect on a shared host) does not
    enter it; it leaves out the indirect cost (updates a little slower beside the monitor's
    work), which the ratios include. With ``--own-values`` each detector that reads the DQN
    loss's y and φ(s) (``ensemble``) also trains, in the same repeats, computing its own: the
    row "(own y, φ)". With ``--at-once`` each deferrable detector also scores every sampled
    batch at once instead of at the flush: the row "(at once)". ``--variant LABEL ID PARAMS``
    adds a detector with parameters (a TOML inline table's body, as a suite's ``params``:
    ``'members = 1, hidden = [16]'``) as one more row of (a) and (b), after the
    ``--detectors`` rows (none without ``--detectors``: then only the variants run).

Usage (from the repository root)::

    .venv/bin/python bench/detector_cost.py
    .venv/bin/python bench/detector_cost.py --detectors td_residual td_history --repeats 5
    .venv/bin/python bench/detector_cost.py --detectors ensemble --skip-scan --own-values
    .venv/bin/python bench/detector_cost.py --detectors ensemble --skip-scan --at-once
    .venv/bin/python bench/detector_cost.py --detectors model_consistency --skip-scan \
        --variant mc_small model_consistency 'members = 1, hidden = [16], train_every = 16'
"""

from __future__ import annotations

import argparse
import statistics
import time
import tomllib
from pathlib import Path

import numpy as np
import torch
from pydantic import TypeAdapter, ValidationError

from harness.agents.dqn import _Chunk
from harness.detectors.base import SCAN_CHUNK
from harness.detectors.online import TransitionMonitor
from harness.registry import DETECTORS, config_error_from_validation, load_builtin_components
from harness.runner.detection import build_detector
from harness.runner.executors import quiet_torchrl
from harness.envs import build_split
from harness.errors import ConfigError
from harness.runner.run import _build_agent, _seed_everything, _training_envs, set_numerics
from harness.suite import ComponentSpec, Label, RunSpec, expand, load_suite

REPO_ROOT = Path(__file__).resolve().parent.parent
SUITE_FILE = REPO_ROOT / "suites" / "quickstart.toml"


def quickstart_spec(frames: int, buffer: int | None = None) -> RunSpec:
    """The quickstart's dqn run of seed 0, with ``frames`` frames (and buffer size)."""
    spec = next(s for s in expand(load_suite(SUITE_FILE))
                if s.agent.label == "dqn" and s.seed == 0)
    fields = spec.model_dump()
    fields["budget"]["frames"] = frames
    if buffer is not None:
        fields["agent"]["params"]["buffer_size"] = buffer
    return RunSpec.model_validate(fields)


def trained_agent(spec: RunSpec, monitor_detectors: list[ComponentSpec] = (),  # noqa: ANN201
                  loss_values: bool = True, deferred: bool = True):
    """Build and train ``spec``'s agent; returns (agent, split, training seconds). Without
    ``loss_values`` the loss hands no y and φ(s) to the detectors (``reads_loss_values``):
    they compute their own; without ``deferred`` every detector scores each sampled batch at
    once, as one that is not ``deferrable`` does."""
    _seed_everything(spec.seed)
    split = build_split(spec.env.id, spec.env.split, spec.env.train_levels,
                        spec.env.test_levels, seed=spec.env.level_seed, **spec.env.params)
    agent, _ = _build_agent(spec, split)
    if monitor_detectors:
        detectors = {c.label: build_detector(c, agent) for c in monitor_detectors}
        for detector in detectors.values():
            # computing its own y and φ(s), a detector reads the networks of the moment
            detector.deferrable = detector.deferrable and deferred and (
                loss_values or not detector.reads_loss_values)
        agent.attach_monitor(TransitionMonitor(detectors, agent.config.buffer_size))
        if not loss_values:
            agent.loss.expose_values = False
    envs = _training_envs(split, agent.config.num_envs)
    try:
        stats = agent.train(envs, seed=spec.seed * 1000)
    finally:
        envs.close()
    return agent, split, stats.train_s


def component(name: str, label: str | None = None, params: str = "") -> ComponentSpec:
    """Detector ``name`` with ``params``, the body of a TOML inline table (as a suite's
    ``params``); a ConfigError names the variant, the key, what was given and what is allowed."""
    where = f"--variant {label} {name}" if label is not None else f"--detectors {name}"
    if label is not None:
        try:
            TypeAdapter(Label).validate_python(label)
        except ValidationError:
            raise ConfigError("LABEL", label, "1-80 letters, digits, spaces or _ . + - [ ] = , @ "
                              "(a suite's detector name)", file=where) from None
    try:
        entry = DETECTORS.get(name, "detector id")
    except ConfigError as exc:
        raise exc.in_file(where) from None
    try:
        given = tomllib.loads(f"params = {{ {params} }}")["params"]
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("params", params, "the body of a TOML inline table, e.g. "
                          "'members = 1, hidden = [16]'", file=where,
                          given_repr=f"{params!r} ({exc})") from None
    try:
        config = entry.config.model_validate(given)
    except ValidationError as exc:
        raise config_error_from_validation(exc, entry.config).in_file(where) from None
    return ComponentSpec(id=name, label=label or name, params=config.model_dump())


def variant_specs(variants: list[list[str]], taken: list[str]) -> list[ComponentSpec]:
    """The ``--variant LABEL ID PARAMS`` triples as detectors, each checked by
    :func:`component`, their labels unlike each other's and those in ``taken``."""
    specs = [component(detector_id, label, params) for label, detector_id, params in variants]
    given = [spec.label for spec in specs]
    if len(set(given)) != len(given) or set(given) & set(taken):
        raise ConfigError("LABEL", given, f"labels that must differ from each other and from "
                          f"{taken}", file="--variant")
    return specs


def fill_storage(agent, split, size: int) -> None:  # noqa: ANN001
    """Replace the agent's storage with ``size`` uniformly-random-policy transitions."""
    agent.buffer.empty()
    envs = _training_envs(split, agent.config.num_envs)
    obs, _ = envs.reset(seed=12345)
    agent.monitor = None
    try:
        while len(agent.buffer) < size:
            chunk = _Chunk(64, envs.num_envs, envs)
            for t in range(chunk.steps):
                actions = agent.explore(obs, 1.0)
                next_obs, reward, terminated, truncated, info = envs.step(actions)
                chunk.put(t, obs, actions, reward, next_obs, terminated, truncated)
                for i in np.flatnonzero(terminated | truncated):
                    chunk.next_obs[t, i] = info["final_obs"][i]
                obs = next_obs
            agent.write(chunk.transitions(chunk.steps))
    finally:
        envs.close()


@torch.no_grad()
def reference_pass(agent) -> float:  # noqa: ANN001
    """Seconds for one batched online pass over observations + target pass over next ones."""
    storage, size = agent.buffer.storage, len(agent.buffer)
    qnet = agent.qnet
    qnet.eval()
    start = time.perf_counter()
    for lo in range(0, size, SCAN_CHUNK):
        batch = storage[lo:min(size, lo + SCAN_CHUNK)]
        qnet(batch["observation"])
        with agent.loss.target_value_network_params.to_module(agent.loss.value_network):
            qnet(batch["next", "observation"])
    elapsed = time.perf_counter() - start
    qnet.train()
    return elapsed


def scan_seconds(agent, detector_spec: ComponentSpec) -> float:  # noqa: ANN001
    detector = build_detector(detector_spec, agent)
    start = time.perf_counter()
    detector.fit(agent.buffer.storage, len(agent.buffer))
    detector.scan(agent.buffer.storage, len(agent.buffer))
    return time.perf_counter() - start


def scan_table(detectors: list[ComponentSpec], args: argparse.Namespace) -> None:
    """(a): each detector's full-storage scan against the reference pass."""
    agent, split, _ = trained_agent(quickstart_spec(args.train_frames, args.buffer))
    fill_storage(agent, split, args.buffer)
    reference = [reference_pass(agent) for _ in range(args.repeats)]
    ref = statistics.median(reference)
    print(f"\n(a) scan of {len(agent.buffer):,} transitions (median of {args.repeats})")
    print(f"{'reference: online + target forward':<40} {ref:8.3f} s   1.00x")
    for detector in detectors:
        seconds = statistics.median(scan_seconds(agent, detector) for _ in range(args.repeats))
        print(f"{detector.label:<40} {seconds:8.3f} s   {seconds / ref:5.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--detectors", nargs="+", default=None,
                        help="detector ids (default: every registered detector)")
    parser.add_argument("--buffer", type=int, default=100_000)
    parser.add_argument("--train-frames", type=int, default=20_000)
    parser.add_argument("--frames", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-online", action="store_true")
    parser.add_argument("--skip-scan", action="store_true")
    parser.add_argument("--own-values", action="store_true",
                        help="also train each detector that reads the loss's y and φ(s) "
                             "computing its own, in the same repeats")
    parser.add_argument("--at-once", action="store_true",
                        help="also train each deferrable detector scoring every sampled batch "
                             "at once, in the same repeats")
    parser.add_argument("--variant", nargs=3, action="append", default=[],
                        metavar=("LABEL", "ID", "PARAMS"),
                        help="one more detector row: detector ID with PARAMS, the body of a "
                             "TOML inline table ('members = 1, hidden = [16]'); repeatable; "
                             "without --detectors only the variants run")
    args = parser.parse_args()
    quiet_torchrl()
    load_builtin_components()
    names = args.detectors or ([] if args.variant else [entry.name for entry in DETECTORS])
    try:
        detectors = [component(name) for name in names]
        detectors += variant_specs(args.variant, names)
    except ConfigError as exc:
        parser.error(str(exc))
    set_numerics()   # as every run computes: one thread, subnormals flushed
    shown = names + [f"{label} = {detector_id} {{ {params} }}"
                     for label, detector_id, params in args.variant]
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, detectors {shown}")

    if not args.skip_scan:
        scan_table(detectors, args)

    if args.skip_online:
        return
    print(f"\n(b) online scoring while training {args.frames:,} frames "
          f"(median of {args.repeats}; training seconds)")
    spec = quickstart_spec(args.frames)
    runs: dict[str, list[float]] = {"none": []}
    shares: dict[str, list[float]] = {}            # the monitor's calls, all in
    detector_shares: dict[str, list[float]] = {}   # of which the detector's own work
    # (row label, detector, whether the loss hands over y and φ(s), whether deferred)
    variants = [(d.label, d, True, True) for d in detectors]
    if args.own_values:
        variants += [(f"{d.label} (own y, φ)", d, False, True) for d in detectors
                     if DETECTORS.get(d.id).cls.reads_loss_values]
    if args.at_once:
        # ensemble defers where the loss hands it y and φ(s) (the quickstart's DQN does)
        variants += [(f"{d.label} (at once)", d, True, False) for d in detectors
                     if DETECTORS.get(d.id).cls.deferrable
                     or DETECTORS.get(d.id).cls.reads_loss_values]
    for _ in range(args.repeats):
        runs["none"].append(trained_agent(spec)[2])
        for label, detector, loss_values, deferred in variants:
            agent, _, seconds = trained_agent(spec, [detector], loss_values, deferred)
            runs.setdefault(label, []).append(seconds)
            shares.setdefault(label, []).append(agent.monitor.total_seconds / seconds)
            detector_shares.setdefault(label, []).append(
                agent.monitor.seconds(detector.label) / seconds)
    names = [label for label, *_ in variants]
    base = statistics.median(runs["none"])
    print(f"{'no detectors':<40} {base:8.2f} s   1.00x")
    for name in names:
        seconds = statistics.median(runs[name])
        # each repeat's ratio against the run without detectors just before it: machine
        # noise drifts over minutes, and the paired ratio cancels most of it
        paired = [with_ / without for with_, without in zip(runs[name], runs["none"],
                                                             strict=True)]
        print(f"{name:<40} {seconds:8.2f} s   {seconds / base:5.2f}x   paired: median "
              f"{statistics.median(paired):.3f}x ({min(paired):.3f}-{max(paired):.3f})")
    print("in-run share of the same run's training seconds: the monitor's calls "
          "(of which the detector's own work)")
    for name in names:
        share, own = shares[name], detector_shares[name]
        print(f"{name:<40} {100 * statistics.median(share):7.1f} %   "
              f"({100 * min(share):.1f}-{100 * max(share):.1f} %; detector "
              f"{100 * statistics.median(own):.1f} %)")


if __name__ == "__main__":
    main()
