"""The ``bellwether`` command: run | validate | leaderboard | compare | merge | list | schema.

Exit codes: 0 every run ok, 1 some run failed or diverged, an ``[[expect]]`` failed (``run
--check``, ``compare``), or the store or leaderboard could not be written after runs finished;
2 a config or usage error (and then nothing is written); 130 interrupted by Ctrl-C (the runs
that finished are stored; the same command runs the rest).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from collections.abc import Sequence
from contextlib import ExitStack
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console

if TYPE_CHECKING:
    from harness.baseline import ExpectationVerdict
    from harness.leaderboard import Leaderboard
    from harness.runner import SuiteOutcome
    from harness.store import Store
    from harness.suite import RunSpec, Suite

EXIT_OK, EXIT_RUN_FAILED, EXIT_CONFIG = 0, 1, 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a Ctrl-C
DEFAULT_RESULTS = Path("results")
EXECUTOR_CHOICES = ("serial", "process", "ray")
QUIET_HELP = ("no progress on stderr (a bar on a terminal, else a line every "
              "$BELLWETHER_PROGRESS_INTERVAL_S seconds, default 30)")


class _OptionError(ValueError):
    """A command-line option that cannot be used as given."""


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
    _add_execution_options(run)
    run.add_argument("--no-leaderboard", action="store_true",
                     help="do not rebuild <results>/leaderboard after the runs")
    run.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    run.add_argument("--check", action="store_true",
                     help="exit 1 when an [[expect]] of the suite fails (each one's verdict "
                          "is printed either way)")
    run.add_argument("--only", action="append", default=[], metavar="KEY=VALUE",
                     help="run only the suite's runs whose env, agent, attack or defense label "
                          "or seed is VALUE (repeatable: values of one key are alternatives, "
                          "different keys must all match); the run ids stay the suite's")
    run.add_argument("--rerun-before", type=str, default=None, metavar="TIME",
                     help="also run again the selected runs that finished ok before TIME "
                          "(ISO 8601, e.g. 2026-12-21T20:30; UTC without an offset), after a "
                          "fix; each new record replaces the old one when its run ends, so "
                          "the same command, run again, reruns only those still older")
    run.add_argument("--shard", type=str, default=None, metavar="I/N",
                     help="run only shard I of N (1 <= I <= N) of the selected runs, for a CI "
                          "matrix: a deterministic split by run id, the same in every "
                          "process, that keeps an attacked or defended run with its clean "
                          "run; combine the shards' results with 'bellwether merge'")
    run.add_argument("--wait", action="store_true",
                     help="wait until another 'bellwether run' on the same --results has "
                          "stored the runs it is running (it claimed them in the store), "
                          "instead of leaving them to it (counted 'running elsewhere' in the "
                          "summary); either way, a claim whose process died (on this host) or "
                          "whose heartbeat is older than 2 minutes is taken over and its run "
                          "resumes from its checkpoint")

    validate = sub.add_parser("validate", help="check a suite without running anything")
    validate.add_argument("suite", type=Path)

    schema = sub.add_parser("schema", help="write the JSON Schema of the suite format (for "
                                           "editors: completion and checks while typing)")
    schema.add_argument("--output", type=Path, default=None, metavar="FILE",
                        help="write the schema to FILE (default: standard output)")

    board = sub.add_parser("leaderboard", help="rebuild the leaderboard from the store")
    board.add_argument("--results", type=Path, default=DEFAULT_RESULTS)
    board.add_argument("--out", type=Path, default=None,
                       help="output folder (default: <results>/leaderboard)")
    board.add_argument("--findings", type=Path, default=None, metavar="PATH",
                       help="also write the findings (Markdown; see docs/leaderboard.md) to PATH")
    board.add_argument("--suites", type=Path, default=Path("suites"), metavar="DIR",
                       help="where the findings look up <suite>.toml of each stored suite, "
                            "for its run count (default: suites)")
    board.add_argument("--expect", action="append", default=[], metavar="SUITE",
                       help="a suite (<suite>.toml in --suites) the findings count as part of "
                            "the benchmark even while the store holds none of its runs "
                            "(repeatable)")
    board.add_argument("--bench", type=Path, action="append", default=[], metavar="JSON",
                       help="a --json file of bench/throughput.py or bench/highway_throughput.py "
                            "whose table the findings include (repeatable)")

    compare = sub.add_parser(
        "compare", help="gate a suite's runs against a baseline (runs what is missing)")
    compare.add_argument("suite", type=Path, help="a suite .toml file")
    compare.add_argument("--baseline", type=Path, required=True,
                         help="baseline JSON, e.g. results/baselines/NAME.json")
    compare.add_argument("--results", type=Path, default=DEFAULT_RESULTS,
                         help="results folder (default: results)")
    compare.add_argument("--tier", choices=("smoke", "sanity", "full"), default="full",
                         help="budget tier (default: full)")
    _add_execution_options(compare)
    compare.add_argument("--save", action="store_true",
                         help="write the runs as the baseline instead of comparing; refused "
                              "while a run is not ok or an [[expect]] fails")
    compare.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    compare.add_argument("--force", action="store_true",
                         help="with --save: write the baseline from the ok runs even so")

    merge = sub.add_parser(
        "merge", help="combine results stores (e.g. the shards of a CI matrix) into one",
        description="Copy every run of the SRC stores into DEST (created when missing). Each "
                    "run appears once; a run id whose record differs between two stores, or "
                    "stores of different schema versions, are refused (exit 2) and nothing "
                    "is written. Rebuild the leaderboard afterwards with 'bellwether "
                    "leaderboard --results DEST'.")
    merge.add_argument("dest", type=Path, metavar="DEST",
                       help="results folder (or .sqlite store file) to merge into")
    merge.add_argument("sources", type=Path, nargs="+", metavar="SRC",
                       help="results folders (or .sqlite store files) to merge from")

    sub.add_parser("list", help="list every registered component with its provider and "
                                "parameters")
    return parser


def _add_execution_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("execution")
    group.add_argument("--executor", choices=EXECUTOR_CHOICES, default="process",
                       help="where runs execute: serial (this process), process (worker "
                            "processes), ray (Ray tasks; the 'ray' extra) (default: process)")
    group.add_argument("--workers", type=int, default=None,
                       help="parallel runs for process; CPUs of the local Ray instance for ray "
                            "(default: one per core)")
    group.add_argument("--run-timeout-s", type=float, default=None, metavar="SECONDS",
                       help="kill a run still going after SECONDS (wall time) and record it "
                            "failed with error 'timeout: ...' (process and ray)")
    group.add_argument("--retries", type=int, default=None, metavar="N",
                       help="times a run whose worker process died is tried again "
                            "(process and ray; default: 1)")
    group.add_argument("--address", default=None, metavar="ADDR",
                       help="Ray cluster to connect to (ray; default: start a local instance)")
    group.add_argument("--cpus-per-run", type=float, default=None, metavar="CPUS",
                       help="CPUs each Ray task asks for (ray; default: 1)")
    group.add_argument("--checkpoint-every", type=int, default=None, metavar="FRAMES",
                       help="save each run's training state every FRAMES frames under "
                            "RESULTS/checkpoints/; an unfinished run resumes from its "
                            "checkpoint exactly (0: never; default: 10000)")
    group.add_argument("--logger", action="append", default=[], metavar="BACKEND:TARGET",
                       help="also stream each run, once stored, to a TorchRL logger: "
                            "csv:DIR, tensorboard:DIR, wandb:PROJECT or mlflow:URI "
                            "(repeatable; the store stays the source of truth)")


ONLY_KEYS = ("env", "agent", "attack", "defense", "seed")


def _only(specs: list[RunSpec], filters: list[str]) -> list[RunSpec]:
    """The specs that match every ``KEY=VALUE`` of ``--only`` (one value of each key given).

    Raises:
        _OptionError: a filter without ``=``, an unknown key, or a value no run of the suite has.
    """
    wanted: dict[str, set[str]] = {}
    for text in filters:
        key, sep, value = text.partition("=")
        if not sep or key not in ONLY_KEYS:
            raise _OptionError(f"--only: given {text!r}; allowed: KEY=VALUE with KEY one of "
                               f"{', '.join(ONLY_KEYS)}")
        wanted.setdefault(key, set()).add(value)

    from harness.baseline import RunSet

    def labels(spec: RunSpec) -> dict[str, str]:
        cell = RunSet.cell_of(spec)
        return {"env": cell.env, "agent": cell.agent, "attack": cell.attack,
                "defense": cell.defense, "seed": str(spec.seed)}

    for key, values in wanted.items():
        known = sorted({labels(s)[key] for s in specs})
        for value in sorted(values):
            if value not in known:
                raise _OptionError(f"--only: given {key}={value!r}; allowed: {key} = one of "
                                   f"{', '.join(known)}")
    return [s for s in specs if all(labels(s)[k] in v for k, v in wanted.items())]


def _shard(specs: list[RunSpec], text: str) -> list[RunSpec]:
    """The runs of ``--shard I/N`` among ``specs``.

    Raises:
        _OptionError: ``text`` is not ``I/N`` with 1 <= I <= N.
    """
    from harness.runner.shard import parse_shard, shard_specs

    try:
        index, count = parse_shard(text)
    except ValueError as exc:
        raise _OptionError(f"--shard: {exc}") from None
    return shard_specs(specs, index, count)


def _moment(text: str, option: str) -> datetime:
    """``text`` as a timezone-aware moment (ISO 8601; UTC when it names no offset).

    Raises:
        _OptionError: ``text`` is not an ISO 8601 date or date and time.
    """
    try:
        moment = datetime.fromisoformat(text)
    except ValueError:
        raise _OptionError(f"{option}: given {text!r}; allowed: an ISO 8601 date or date and "
                           "time, such as 2026-12-21 or 2026-12-21T20:30:00+00:00") from None
    from harness.runner.executors import as_utc

    return as_utc(moment)


def _execution_options(args: argparse.Namespace) -> dict[str, Any]:
    """``run_suite`` keyword arguments from the execution options.

    Raises:
        _OptionError: an option out of range or one the chosen executor does not take.
    """
    from harness.runner.executors import DEFAULT_RETRIES

    executor = args.executor
    if args.workers is not None and args.workers < 1:
        raise _OptionError(f"--workers: given {args.workers}; allowed: an integer >= 1")
    options: dict[str, Any] = {"executor": executor, "workers": args.workers,
                               "retries": DEFAULT_RETRIES}
    from harness.runner.progress import progress_interval_from_env

    try:
        options["progress_interval_s"] = progress_interval_from_env()
    except ValueError as exc:
        raise _OptionError(str(exc)) from None
    if args.checkpoint_every is not None:
        if args.checkpoint_every < 0:
            raise _OptionError(f"--checkpoint-every: given {args.checkpoint_every}; allowed: "
                               "frames >= 0 (0: never)")
        options["checkpoint_every"] = args.checkpoint_every
    if args.run_timeout_s is not None:
        if not (math.isfinite(args.run_timeout_s) and args.run_timeout_s > 0):
            raise _OptionError(f"--run-timeout-s: given {args.run_timeout_s:g}; allowed: "
                               "a number of seconds > 0")
        if executor == "serial":
            raise _OptionError("--run-timeout-s: given with --executor serial; allowed: with "
                               "--executor process or ray (a serial run shares this process "
                               "and cannot be stopped)")
        options["run_timeout_s"] = args.run_timeout_s
    if args.retries is not None:
        if args.retries < 0:
            raise _OptionError(f"--retries: given {args.retries}; allowed: an integer >= 0")
        if executor == "serial":
            raise _OptionError("--retries: given with --executor serial; allowed: with "
                               "--executor process or ray (serial runs have no worker to lose)")
        options["retries"] = args.retries
    for flag, value in (("--address", args.address), ("--cpus-per-run", args.cpus_per_run)):
        if value is not None and executor != "ray":
            raise _OptionError(f"{flag}: given with --executor {executor}; allowed: with "
                               "--executor ray")
    if args.cpus_per_run is not None:
        if not (math.isfinite(args.cpus_per_run) and args.cpus_per_run > 0):
            raise _OptionError(f"--cpus-per-run: given {args.cpus_per_run:g}; allowed: a "
                               "number > 0 (fractions share a CPU)")
        options["cpus_per_run"] = args.cpus_per_run
    if args.address is not None:
        if args.workers is not None:
            raise _OptionError("--workers: given with --address; allowed: without it (the "
                               "cluster's own CPUs decide; use --cpus-per-run)")
        options["address"] = args.address
    if args.logger:
        from harness.runner.loggers import LoggerOptionError, parse_logger_targets

        try:
            options["loggers"] = parse_logger_targets(args.logger)
        except LoggerOptionError as exc:
            raise _OptionError(str(exc)) from None
    return options


def _open_for_runs(stack: ExitStack, options: dict[str, Any], results: Path, err: Console,
                   store_label: str = "") -> Store | None:
    """Start the executor (a local Ray, when asked) and open the results store, both closed
    by ``stack``; None after printing the error (a config error: nothing was written)."""
    from harness.store import Store, StoreError

    try:
        _start_executor(stack, options)
    except _OptionError as exc:
        err.print(f"error: {exc}", markup=False)
        return None
    try:
        return stack.enter_context(Store.in_results(results))
    except StoreError as exc:
        err.print(f"error: {store_label}{exc}", markup=False)
        return None


def _start_executor(stack: ExitStack, options: dict[str, Any]) -> None:
    """Start (or connect to) Ray for ``--executor ray`` on ``stack``, before anything is
    written; nothing to do for the other executors.

    Raises:
        _OptionError: ray is not installed or cannot start.
    """
    if options["executor"] != "ray":
        return
    from harness.errors import MissingExtraError
    from harness.runner.executors import ExecutorError, default_workers, ray_session

    try:
        stack.enter_context(ray_session(
            options.get("address"), num_cpus=options["workers"] or default_workers(),
            verbose=logging.getLogger().isEnabledFor(logging.INFO)))
    except (MissingExtraError, ExecutorError) as exc:
        raise _OptionError(f"--executor ray: {exc}") from None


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
               "compare": _cmd_compare, "merge": _cmd_merge, "list": _cmd_list,
               "schema": _cmd_schema}[args.command]
    try:
        return handler(args, out, err)
    except KeyboardInterrupt:  # outside the runs (those report their own summary)
        err.print("interrupted", markup=False)
        return EXIT_INTERRUPTED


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
    narrowed = ", narrowed by [[env]] agents/attacks" if suite.env_rules and any(
        rule.agents is not None or not rule.attacks for rule in suite.env_rules.values()) else ""
    out.print(f"ok: {args.suite}: suite {suite.name!r}, {len(specs)} runs "
              f"({len(suite.envs)} env x {len(suite.agents)} agent x "
              f"{1 + len(suite.attacks)} attack x {1 + len(suite.defenses)} defense x "
              f"{len(suite.seeds)} seed{narrowed})", markup=False)
    return EXIT_OK


def _cmd_run(args: argparse.Namespace, out: Console, err: Console) -> int:
    from harness.runner import run_suite
    from harness.runner.executors import SuiteInterrupted
    from harness.store import StoreError
    from harness.suite import expand

    try:
        options = _execution_options(args)
    except _OptionError as exc:
        err.print(f"error: {exc}", markup=False)
        return EXIT_CONFIG
    suite = _load(args.suite, err)
    if suite is None:
        return EXIT_CONFIG
    try:
        specs = _only(expand(suite), args.only)
        if args.shard is not None:
            specs = _shard(specs, args.shard)
        if args.wait:
            options["wait_for_others"] = True
        if args.rerun_before is not None:
            options["rerun_before"] = _moment(args.rerun_before, "--rerun-before")
    except _OptionError as exc:
        err.print(f"error: {exc}", markup=False)
        return EXIT_CONFIG
    with ExitStack() as stack:
        store = _open_for_runs(stack, options, args.results, err, store_label="--results: ")
        if store is None:
            return EXIT_CONFIG
        try:
            outcome = run_suite(specs, store, console=None if args.quiet else err, **options)
        except SuiteInterrupted as stop:
            out.print(f"{suite.name}: interrupted: {stop.outcome.summary()}; store: "
                      f"{store.path} (the same command runs the rest)", markup=False)
            return EXIT_INTERRUPTED
        except StoreError as exc:
            err.print(f"error: {exc}", markup=False)
            return EXIT_RUN_FAILED
        out.print(f"{suite.name}: {outcome.summary()}; store: {store.path}", markup=False)
        missed = _print_verdicts(
            _expectation_verdicts(suite, specs, outcome, store, selected=bool(args.only)), out)
        if not args.no_leaderboard and not _write_leaderboard(
                store, args.results / "leaderboard", out, err):
            return EXIT_RUN_FAILED
    return EXIT_RUN_FAILED if outcome.failed or (args.check and missed) else EXIT_OK


def _expectation_verdicts(suite: Suite, specs: list[RunSpec], outcome: SuiteOutcome,
                          store: Store, selected: bool = False) -> list[ExpectationVerdict]:
    """The verdict of each ``[[expect]]`` over the stored runs of ``specs``, as the pytest
    plugin's items give it (``harness.baseline.expectation_verdict``). ``selected``: ``specs``
    are a selection (``--only``), and an expectation none of them matches is skipped."""
    from harness.baseline import ExpectationVerdict, RunSet, collect_runs, expectation_verdict

    missing = {run_id for ids in outcome.unavailable.values() for run_id in ids}
    runs = collect_runs([s for s in specs if s.run_id not in missing], store)
    chosen = RunSet(specs=tuple(specs), status={}, errors={}, metrics={})
    verdicts = []
    for i, expect in enumerate(suite.expectations):
        if selected and not chosen.matching(expect.where):
            verdicts.append(ExpectationVerdict(index=i, expect=expect, result=None,
                                               skipped="no run selected by --only matches"))
        else:
            verdicts.append(expectation_verdict(i, expect, specs, runs, outcome.unavailable))
    return verdicts


def _print_verdicts(verdicts: list[ExpectationVerdict], out: Console) -> int:
    """Print each verdict and their counts (nothing without expectations); the failed count."""
    if not verdicts:
        return 0
    for verdict in verdicts:
        out.print(f"expect[{verdict.index}] {verdict.describe()}", markup=False)
    counts = {k: sum(v.outcome == k for v in verdicts) for k in ("ok", "failed", "skipped")}
    out.print("expect: " + ", ".join(f"{n} {k}" for k, n in counts.items()), markup=False)
    return counts["failed"]


def _cmd_leaderboard(args: argparse.Namespace, out: Console, err: Console) -> int:
    from harness.leaderboard import build_leaderboard
    from harness.store import Store, StoreError

    try:
        store = Store.in_results(args.results, create=False)
    except StoreError as exc:
        err.print(f"error: --results: {exc}", markup=False)
        return EXIT_CONFIG
    with store:
        board = build_leaderboard(store)
        findings = None
        if args.findings is not None:
            findings = _findings_text(store, board, args.suites, args.expect, args.bench,
                                      err, args.findings)
            if findings is None:
                return EXIT_CONFIG
        written = _write_leaderboard(store, args.out or args.results / "leaderboard", out, err,
                                     board)
        if written and findings is not None:
            try:
                args.findings.parent.mkdir(parents=True, exist_ok=True)
                args.findings.write_text(findings, encoding="utf-8", newline="")
            except OSError as exc:
                err.print(f"error: {args.findings}: cannot write the findings ({exc})",
                          markup=False)
                return EXIT_CONFIG
            out.print(f"findings: {args.findings}", markup=False)
    return EXIT_OK if written else EXIT_CONFIG


def _findings_text(store: Store, board: Leaderboard, suites_dir: Path,
                   expect: Sequence[str], bench_files: Sequence[Path],
                   err: Console, findings_path: Path) -> str | None:
    """The findings of ``store`` (``board`` is its leaderboard) to be written to
    ``findings_path``; None (with a message) when a suite file of a stored or expected suite
    or a bench file cannot be read."""
    from harness.errors import ConfigError
    from harness.leaderboard.findings import BenchFileError, load_bench, render_findings
    from harness.suite import expand, load_suite

    runs = store.runs()
    expected: dict[str, int] = {}
    for name in sorted({str(run["suite"]) for run in runs} | set(expect)):
        path = suites_dir / f"{name}.toml"
        if not path.is_file():
            if name in expect:
                err.print(f"error: --expect: {name!r}: no suite file {path} (given --suites "
                          f"{suites_dir}; allowed: the name of a <suite>.toml in it)",
                          markup=False)
                return None
            continue
        try:
            suite = load_suite(path)
            expected[suite.name] = len(expand(suite))
        except ConfigError as exc:
            err.print(f"error: --suites: {exc}", markup=False)
            return None
    bench: dict[str, dict[str, Any]] = {}
    for path in bench_files:
        try:
            kind, data = load_bench(path)
        except BenchFileError as exc:
            err.print(f"error: --bench: {exc}", markup=False)
            return None
        bench[kind] = data
    # links to the suite files relative to where the findings go, so they work when opened
    suites_href = Path(os.path.relpath(suites_dir.resolve(),
                                       findings_path.resolve().parent)).as_posix()
    return render_findings(runs, store.metrics(), expected=expected, bench=bench, board=board,
                           suites_href=suites_href)


def _write_leaderboard(store, out_dir: Path, out: Console,  # noqa: ANN001
                       err: Console, board: Leaderboard | None = None) -> bool:
    """Write the leaderboard files; False (with a message) when ``out_dir`` is not writable."""
    from harness.leaderboard import write_leaderboard

    try:
        paths = write_leaderboard(store, out_dir, board)
    except OSError as exc:
        err.print(f"error: {out_dir}: cannot write the leaderboard ({exc})", markup=False)
        return False
    html = next((p for p in paths if p.suffix == ".html"), paths[0])
    out.print(f"leaderboard: {html}", markup=False)
    return True


def _cmd_compare(args: argparse.Namespace, out: Console, err: Console) -> int:
    """Exit 0: no cell regressed and every ``[[expect]]`` holds (underpowered cells are
    listed); 1: a cell regressed, an expectation failed, a run failed, or ``--save`` refused
    (runs not ok or an expectation failed, without ``--force``); 2: config error or a refused
    baseline (nothing compared); 130: interrupted."""
    from harness.baseline import (
        BaselineError,
        build_baseline,
        collect_runs,
        gate_suite,
        load_baselines,
        select_baseline,
        write_baselines,
    )
    from harness.runner import run_suite
    from harness.runner.executors import SuiteInterrupted
    from harness.suite import expand

    try:
        options = _execution_options(args)
        if args.force and not args.save:
            raise _OptionError("--force: given without --save; allowed: with --save (it "
                               "writes a baseline that --save would refuse)")
    except _OptionError as exc:
        err.print(f"error: {exc}", markup=False)
        return EXIT_CONFIG
    suite = _load(args.suite, err)
    if suite is None:
        return EXIT_CONFIG
    try:
        baseline = None if args.save else select_baseline(
            load_baselines(args.baseline), suite, args.tier, args.baseline)
    except BaselineError as exc:
        err.print(f"error: {exc}", markup=False)
        return EXIT_CONFIG
    with ExitStack() as stack:
        store = _open_for_runs(stack, options, args.results, err)
        if store is None:
            return EXIT_CONFIG
        specs = expand(suite, args.tier)
        try:
            outcome = run_suite(specs, store, console=None if args.quiet else err, **options)
        except SuiteInterrupted as stop:
            out.print(f"{suite.name}: interrupted: {stop.outcome.summary()}", markup=False)
            return EXIT_INTERRUPTED
        runs = collect_runs(specs, store)
        verdicts = _expectation_verdicts(suite, specs, outcome, store)
    out.print(f"{suite.name} (tier {args.tier}): {outcome.summary()}", markup=False)
    missed = _print_verdicts(verdicts, out)
    try:
        if baseline is None:
            not_ok = runs.not_ok({})
            if (not_ok or missed) and not args.force:
                failed = [f"expect[{v.index}]" for v in verdicts if v.outcome == "failed"]
                reasons = ([f"{len(not_ok)} of {len(specs)} runs not ok"] if not_ok else []) + (
                    [f"a failed {', '.join(failed)}"] if failed else [])
                err.print(f"error: {args.baseline}: baseline not written: given "
                          f"{' and '.join(reasons)}; allowed: a baseline from a suite whose "
                          "runs are all ok and whose expectations hold (--force writes it "
                          "from the ok runs anyway)", markup=False)
                for line in not_ok:
                    err.print(f"  {line}", markup=False)
                return EXIT_RUN_FAILED
            path = write_baselines(args.baseline,
                                   [build_baseline(suite, args.tier, runs, force=args.force)])
            out.print(f"baseline written: {path}", markup=False)
            return EXIT_RUN_FAILED if outcome.failed else EXIT_OK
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
    return EXIT_RUN_FAILED if counts["regressed"] or counts["failed"] or missed else EXIT_OK


def _cmd_merge(args: argparse.Namespace, out: Console, err: Console) -> int:
    """Exit 0: merged; 2: refused (nothing written)."""
    from harness.merge import MergeError, merge_stores

    try:
        result = merge_stores(args.dest, args.sources)
    except MergeError as exc:
        err.print(f"error: merge: {exc}", markup=False)
        return EXIT_CONFIG
    out.print(f"merged {len(args.sources)} stores into {result.dest}: {len(result.added)} "
              f"runs added, {len(result.already)} held already", markup=False)
    return EXIT_OK


def _cmd_list(args: argparse.Namespace, out: Console, err: Console) -> int:
    """Every registered component with its provider (``bellwether <version>`` for the
    built-ins, ``<distribution> <version>`` for an entry point plugin) and its parameters;
    exit 2 when an installed plugin is refused."""
    from harness.errors import ConfigError
    from harness.plugins import load_components
    from harness.registry import all_registries

    try:
        load_components()
    except ConfigError as exc:
        err.print(f"error: {exc}", markup=False)
        return EXIT_CONFIG
    for kind, registry in all_registries().items():
        out.print(f"[bold]{kind}s[/bold] ({len(registry)})")
        if not len(registry):
            out.print("  (none registered yet)")
        for entry in registry:
            out.print(f"  {entry.name:<30} ({entry.provider.label}) {entry.summary}",
                      markup=False)
            for name, field in entry.config.model_fields.items():
                if field.is_required():
                    out.print(f"      {name} (required)", markup=False)
                    continue
                default = field.get_default(call_default_factory=True)
                out.print(f"      {name} = {default!r}", markup=False)
    return EXIT_OK


def _cmd_schema(args: argparse.Namespace, out: Console, err: Console) -> int:
    import json

    from harness.schema import suite_schema

    text = json.dumps(suite_schema(), indent=2, ensure_ascii=False) + "\n"
    if args.output is None:
        sys.stdout.write(text)
        return EXIT_OK
    try:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text, encoding="utf-8")
    except OSError as exc:
        err.print(f"error: --output: {args.output}: cannot write the schema ({exc.strerror})",
                  markup=False)
        return EXIT_CONFIG
    out.print(f"schema: {args.output}", markup=False)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
