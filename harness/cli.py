"""The ``bellwether`` command: run | validate | leaderboard | compare | list.

Exit codes: 0 every run ok, 1 some run failed or diverged, 2 a config or usage error (and
then nothing is written).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from rich.console import Console

EXIT_OK, EXIT_RUN_FAILED, EXIT_CONFIG = 0, 1, 2
DEFAULT_RESULTS = Path("results")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bellwether",
        description="Benchmark and robustness harness for value-based RL agents.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run a suite (skips finished runs, retries failed ones)")
    run.add_argument("suite", type=Path, help="a suite .toml file")
    run.add_argument("--results", type=Path, default=DEFAULT_RESULTS,
                     help="results folder; the store is <results>/bellwether.sqlite "
                          "(default: results)")
    run.add_argument("--workers", type=int, default=None,
                     help="parallel runs for the process executor (default: one per core)")
    run.add_argument("--executor", choices=("serial", "process"), default="process",
                     help="where runs execute (default: process)")
    run.add_argument("--no-leaderboard", action="store_true",
                     help="do not rebuild <results>/leaderboard after the runs")
    run.add_argument("--quiet", action="store_true", help="no progress bar")

    validate = sub.add_parser("validate", help="check a suite without running anything")
    validate.add_argument("suite", type=Path)

    board = sub.add_parser("leaderboard", help="rebuild the leaderboard from the store")
    board.add_argument("--results", type=Path, default=DEFAULT_RESULTS)
    board.add_argument("--out", type=Path, default=None,
                       help="output folder (default: <results>/leaderboard)")

    compare = sub.add_parser(
        "compare", help="gate a suite's runs against a baseline (runs what is missing)")
    compare.add_argument("suite", type=Path, help="a suite .toml file")
    compare.add_argument("--baseline", type=Path, required=True,
                         help="baseline JSON, e.g. results/baselines/NAME.json")
    compare.add_argument("--results", type=Path, default=DEFAULT_RESULTS,
                         help="results folder (default: results)")
    compare.add_argument("--tier", choices=("smoke", "sanity", "full"), default="full",
                         help="budget tier (default: full)")
    compare.add_argument("--executor", choices=("serial", "process"), default="process",
                         help="where missing runs execute (default: process)")
    compare.add_argument("--save", action="store_true",
                         help="write the runs as the baseline instead of comparing")

    sub.add_parser("list", help="list every registered component with its parameters")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits 2 on usage errors, 0 on --help
        return int(exc.code or 0)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from harness.runner.executors import quiet_torchrl

    quiet_torchrl(args.verbose)
    out = Console(highlight=False, soft_wrap=True)
    err = Console(stderr=True, highlight=False, soft_wrap=True)
    handler = {"run": _cmd_run, "validate": _cmd_validate, "leaderboard": _cmd_leaderboard,
               "compare": _cmd_compare, "list": _cmd_list}[args.command]
    return handler(args, out, err)


def _load(path: Path, err: Console):  # noqa: ANN202 - Suite | None
    from harness.errors import ConfigError
    from harness.suite import load_suite

    try:
        return load_suite(path)
    except ConfigError as exc:
        err.print(f"error: {exc}", markup=False)
        return None


def _cmd_validate(args: argparse.Namespace, out: Console, err: Console) -> int:
    from harness.suite import expand

    suite = _load(args.suite, err)
    if suite is None:
        return EXIT_CONFIG
    specs = expand(suite)
    out.print(f"ok: {args.suite}: suite {suite.name!r}, {len(specs)} runs "
              f"({len(suite.envs)} env x {len(suite.agents)} agent x "
              f"{1 + len(suite.attacks)} attack x {1 + len(suite.defenses)} defense x "
              f"{len(suite.seeds)} seed)", markup=False)
    return EXIT_OK


def _cmd_run(args: argparse.Namespace, out: Console, err: Console) -> int:
    from harness.runner import run_suite
    from harness.store import Store, StoreError
    from harness.suite import expand

    if args.workers is not None and args.workers < 1:
        err.print(f"error: --workers: given {args.workers}; allowed: an integer >= 1",
                  markup=False)
        return EXIT_CONFIG
    suite = _load(args.suite, err)
    if suite is None:
        return EXIT_CONFIG
    specs = expand(suite)
    try:
        store = Store.in_results(args.results)
    except StoreError as exc:
        err.print(f"error: --results: {exc}", markup=False)
        return EXIT_CONFIG
    with store:
        outcome = run_suite(specs, store, executor=args.executor, workers=args.workers,
                            console=None if args.quiet else err)
        out.print(f"{suite.name}: {outcome.summary()}; store: {store.path}", markup=False)
        if not args.no_leaderboard:
            _write_leaderboard(store, args.results / "leaderboard", out)
    return EXIT_RUN_FAILED if outcome.failed else EXIT_OK


def _cmd_leaderboard(args: argparse.Namespace, out: Console, err: Console) -> int:
    from harness.store import Store, StoreError

    try:
        store = Store.in_results(args.results, create=False)
    except StoreError as exc:
        err.print(f"error: --results: {exc}", markup=False)
        return EXIT_CONFIG
    with store:
        _write_leaderboard(store, args.out or args.results / "leaderboard", out)
    return EXIT_OK


def _write_leaderboard(store, out_dir: Path, out: Console) -> None:  # noqa: ANN001
    from harness.leaderboard import write_leaderboard

    paths = write_leaderboard(store, out_dir)
    html = next((p for p in paths if p.suffix == ".html"), paths[0])
    out.print(f"leaderboard: {html}", markup=False)


def _cmd_compare(args: argparse.Namespace, out: Console, err: Console) -> int:
    """Exit 0: no cell regressed (underpowered cells are listed); 1: a cell regressed or a run
    failed; 2: config error or a refused baseline (nothing compared)."""
    from harness.baseline import (
        BaselineError, build_baseline, collect_runs, gate_suite, load_baselines,
        select_baseline, write_baselines,
    )
    from harness.runner import run_suite
    from harness.store import Store, StoreError
    from harness.suite import expand

    suite = _load(args.suite, err)
    if suite is None:
        return EXIT_CONFIG
    try:
        baseline = None if args.save else select_baseline(
            load_baselines(args.baseline), suite, args.tier, args.baseline)
        store = Store.in_results(args.results)
    except (BaselineError, StoreError) as exc:
        err.print(f"error: {exc}", markup=False)
        return EXIT_CONFIG
    with store:
        specs = expand(suite, args.tier)
        outcome = run_suite(specs, store, executor=args.executor)
        runs = collect_runs(specs, store)
    out.print(f"{suite.name} (tier {args.tier}): {outcome.summary()}", markup=False)
    try:
        if baseline is None:
            path = write_baselines(args.baseline, [build_baseline(suite, args.tier, runs)])
            out.print(f"baseline written: {path}", markup=False)
            return EXIT_OK
        gates = gate_suite(suite, runs, baseline)
    except BaselineError as exc:
        err.print(f"error: {exc}", markup=False)
        return EXIT_RUN_FAILED if args.save else EXIT_CONFIG
    for gate in gates:
        text = gate.describe() if gate.outcome in ("regressed", "failed") else (
            f"{gate.label}: {gate.result.describe() if gate.result else gate.outcome}")
        out.print(text, markup=False)
    counts = {k: sum(g.outcome == k for g in gates)
              for k in ("ok", "regressed", "underpowered", "failed")}
    out.print("gate: " + ", ".join(f"{n} {k}" for k, n in counts.items()), markup=False)
    return EXIT_RUN_FAILED if counts["regressed"] or counts["failed"] else EXIT_OK


def _cmd_list(args: argparse.Namespace, out: Console, err: Console) -> int:
    from harness.registry import all_registries

    for kind, registry in all_registries().items():
        out.print(f"[bold]{kind}s[/bold] ({len(registry)})")
        if not len(registry):
            out.print("  (none registered yet)")
        for entry in registry:
            out.print(f"  {entry.name:<30} {entry.summary}", markup=False)
            for name, field in entry.config.model_fields.items():
                default = field.get_default(call_default_factory=True)
                out.print(f"      {name} = {default!r}", markup=False)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
