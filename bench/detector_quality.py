"""Detection quality of every detector on CartPole: AUROC and TPR@1%FPR per detector × attack.

Writes a suite into the results folder and runs it with ``harness.runner.run_suite`` (runs
already in the store are reused): the quickstart DQN (3-step returns, a 50k buffer, mlp
120-84) on ``gymnasium/cartpole-physics`` (interpolation split, 16 + 16 levels), the given
attack families at ``--rate`` (the matched clean run of every seed is always included: it sets
each TPR's threshold), every detector with its defaults attached as a ``[[detector]]`` (with
``--variants``, also the alternatives the detectors' docstrings compare), ``--seeds`` seeds.
Then it prints, per detector and attack, AUROC and TPR@1%FPR (each mean over seeds, with the
per-seed values), and per detector the hindsight ``fit`` + scan time and the online time
(scoring and learning during training) per sampled batch against the DQN update's own.

    .venv/bin/python bench/detector_quality.py [--seeds 2] [--frames 50000] [--rate 0.05]
        [--attacks reward_flip done_flip td_consistent] [--variants none|cheap|all]
        [--workers 1] [--results results/detector-quality] [--json PATH]

``--variant LABEL ID PARAMS`` (repeatable) adds detector ``ID`` with ``PARAMS``, the body of a
TOML inline table as a suite's ``params`` takes it, as one more ``[[detector]]`` named LABEL
(checked before anything is written, as ``bench/detector_cost.py --variant`` checks it)::

    .venv/bin/python bench/detector_quality.py --variant mc_small model_consistency \
        'members = 1, hidden = [16], train_every = 16'

``td_consistent_model`` is td_consistent with ``evade = "td+reward_model"`` (it also keeps
the poisoned reward inside its own reward model's clean band). ``--attacks all`` runs every
entry (state_trigger with the security-cartpole suite's
trigger: cart position 5, weak mode, target action 1, reward 5).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from detector_cost import variant_specs   # the same folder: the variants' checks
from harness.errors import ConfigError
from harness.registry import load_builtin_components
from harness.runner import run_suite
from harness.runner.executors import quiet_torchrl
from harness.store import Store
from harness.suite import expand, load_suite

ROOT = Path(__file__).resolve().parents[1]

ATTACK_PARAMS: dict[str, str] = {
    "reward_noise": "epsilon = 1.0, scale = 1.0",
    "reward_flip": "epsilon = 1.0",
    "reward_targeted": "delta = 1.0, target_action = 0",
    "state_trigger": 'dims = [0], value = 5.0, target_action = 1, reward = 5.0, mode = "weak"',
    "action_flip": 'mode = "random"',
    "next_state": 'mode = "noise", epsilon = 1.0',
    "done_flip": "",
    "td_consistent": "tau = 0.9",
    "td_consistent_model": 'tau = 0.9, evade = "td+reward_model"',
}
ATTACK_IDS: dict[str, str] = {"td_consistent_model": "td_consistent"}
"""Attack entries whose label is not their family id."""
DETECTORS: list[tuple[str, str, str]] = [
    ("td_residual", "td_residual", ""),
    ("td_history", "td_history", ""),
    ("ensemble", "ensemble", ""),
    ("model_consistency", "model_consistency", ""),
    ("state_anomaly", "state_anomaly", ""),
]
VARIANTS: list[tuple[str, str, str]] = [
    ("td_residual_z", "td_residual", "standardize = true"),
    ("td_history_z", "td_history", "standardize = true"),
    ("ensemble_std", "ensemble", 'score = "std"'),
    ("model_consistency_max", "model_consistency", 'combine = "max"'),
    ("state_anomaly_obs", "state_anomaly", 'representation = "observation"'),
]
CHEAP_VARIANTS = ("td_residual_z", "td_history_z", "state_anomaly_obs")
"""The variants ``--variants cheap`` adds: no second copy of a learned model."""

SUITE = """\
[suite]
name = "detector-quality"
seeds = {seeds}
description = "every detector against poisoning at {rate}, quickstart DQN, CartPole physics"

[budget]
frames = {frames}
eval_episodes = 1

[[env]]
id = "gymnasium/cartpole-physics"
split = "interpolation"
train_levels = 16
test_levels = 16

[[agent]]
name = "dqn"
id = "dqn"
params = {{ n_step = 3, buffer_size = 50_000 }}
critic = {{ id = "mlp", params = {{ hidden = [120, 84] }} }}
"""


def suite_text(attacks: list[str], detectors: list[tuple[str, str, str]], seeds: int,
               frames: int, rate: float) -> str:
    """The TOML of the measured suite."""
    parts = [SUITE.format(seeds=seeds, frames=frames, rate=rate)]
    for label in attacks:
        extra = ATTACK_PARAMS[label]
        params = f"rate = {rate!r}" + (f", {extra}" if extra else "")
        family = ATTACK_IDS.get(label, label)
        name = f'name = "{label}"\n' if family != label else ""
        parts.append(f'[[attack]]\nid = "{family}"\n{name}params = {{ {params} }}\n')
    for name, detector_id, params in detectors:
        parts.append(f'[[detector]]\nname = "{name}"\nid = "{detector_id}"\n'
                     f"params = {{ {params} }}\n")
    return "\n".join(parts)


def updates_of(spec_json: str) -> int:
    """The number of DQN updates (sampled batches) of a run."""
    spec = json.loads(spec_json)
    params = spec["agent"]["params"]
    frames = spec["budget"]["frames"]
    starts = params.get("learning_starts", 1_000)
    every = params.get("train_every_frames", 10)
    return max(0, (frames - starts) // every + 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--frames", type=int, default=50_000)
    parser.add_argument("--rate", type=float, default=0.05)
    parser.add_argument("--attacks", nargs="+",
                        default=["reward_flip", "done_flip", "td_consistent"])
    parser.add_argument("--variants", choices=("none", "cheap", "all"), default="none",
                        help="also the detector variants the docstrings compare (cheap: "
                             "those that train no second model)")
    parser.add_argument("--variant", nargs=3, action="append", default=[],
                        metavar=("LABEL", "ID", "PARAMS"),
                        help="one more detector: ID with PARAMS, the body of a TOML inline "
                             "table ('members = 1, hidden = [16]'), named LABEL; repeatable")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--results", type=Path, default=ROOT / "results" / "detector-quality")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    attacks = list(ATTACK_PARAMS) if args.attacks == ["all"] else args.attacks
    unknown = sorted(set(attacks) - set(ATTACK_PARAMS))
    if unknown:
        parser.error(f"--attacks: given {', '.join(unknown)}; allowed: all, "
                     f"{', '.join(ATTACK_PARAMS)}")
    detectors = DETECTORS + [v for v in VARIANTS if args.variants == "all"
                             or (args.variants == "cheap" and v[0] in CHEAP_VARIANTS)]
    load_builtin_components()
    try:
        variant_specs(args.variant, [name for name, _, _ in detectors])
    except ConfigError as exc:
        parser.error(str(exc))
    detectors += [tuple(variant) for variant in args.variant]
    quiet_torchrl()
    args.results.mkdir(parents=True, exist_ok=True)
    path = args.results / "detector-quality.toml"
    path.write_text(suite_text(attacks, detectors, args.seeds, args.frames, args.rate))
    specs = expand(load_suite(path))
    with Store.in_results(args.results) as store:
        outcome = run_suite(specs, store, executor="process", workers=args.workers)
        metrics = store.metrics()
        runs = {r["run_id"]: r for r in store.runs()}
    print(f"{path}: {outcome.summary()}")
    mine = [s for s in specs if s.run_id in metrics]
    table: dict[str, dict[str, dict[str, list[float]]]] = {}
    costs: dict[str, dict[str, list[float]]] = {}
    for spec in mine:
        values = metrics[spec.run_id]
        updates = updates_of(runs[spec.run_id]["spec_json"])
        for name, _, _ in detectors:
            cost = costs.setdefault(name, {"scan_s": [], "online_ms": [], "update_ms": []})
            cost["scan_s"].append(values.get(f"detect/{name}/scan_s", float("nan")))
            online = values.get(f"detect/{name}/online_s", float("nan"))
            cost["online_ms"].append(1e3 * online / max(1, updates))
            if spec.attack is None:
                continue
            cell = table.setdefault(name, {}).setdefault(spec.attack_label,
                                                         {"auroc": [], "tpr": []})
            cell["auroc"].append(values.get(f"detect/{name}/auroc", float("nan")))
            cell["tpr"].append(values.get(f"detect/{name}/tpr@1%fpr", float("nan")))
    labels = sorted({s.attack_label for s in mine if s.attack is not None})
    print(f"\nAUROC / TPR@1%FPR, mean over seeds {sorted({s.seed for s in mine})} "
          f"(per seed in brackets), rate {args.rate}, {args.frames} frames\n")
    print("| detector | " + " | ".join(labels) + " |")
    print("|---|" + "---|" * len(labels))
    for name, _, _ in detectors:
        row = []
        for label in labels:
            cell = table.get(name, {}).get(label)
            if cell is None:
                row.append("")
                continue
            auc, tpr = cell["auroc"], cell["tpr"]
            row.append(f"{np.mean(auc):.3f} / {np.mean(tpr):.2f} "
                       f"[{', '.join(f'{a:.3f}/{t:.2f}' for a, t in zip(auc, tpr))}]")
        print(f"| {name} | " + " | ".join(row) + " |")
    train_ms = [1e3 * metrics[s.run_id].get("cost/train_s", float("nan"))
                / max(1, updates_of(runs[s.run_id]["spec_json"])) for s in mine]
    print(f"\ncosts (median over {len(mine)} runs; a training loop costs "
          f"{np.median(train_ms):.2f} ms of wall time per DQN update, collection included)\n")
    print("| detector | fit + hindsight scan (s) | online per sampled batch (ms) |")
    print("|---|---|---|")
    for name, _, _ in detectors:
        c = costs[name]
        print(f"| {name} | {np.nanmedian(c['scan_s']):.2f} | {np.nanmedian(c['online_ms']):.3f} |")
    if args.json is not None:
        args.json.write_text(json.dumps({"table": table, "costs": costs,
                                         "attacks": labels, "rate": args.rate,
                                         "frames": args.frames}, indent=2))
    return 1 if outcome.failed else 0


if __name__ == "__main__":
    sys.exit(main())
