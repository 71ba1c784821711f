"""pytest plugin (entry point ``pytest11``: ``bellwether``): suites become tests; baseline gate.

Suite files are collected only when asked for, so a plain ``pytest`` never trains a suite:
a ``.toml`` path given on the command line (``pytest suites/smoke.toml``) or matched by
``--bellwether-suites GLOB``. Each ``[[expect]]`` becomes an item ``<suite>::<metric>[<where>]``;
with ``--bellwether-baseline FILE`` each (expectation, cell) also becomes a gate item
``<suite>::<metric>[<where>]::gate[<env>/<agent>/<attack>/<defense>]``. A suite runs once per
session, when its first item is set up; runs already in the store are reused (run ids are
content hashes, so ``run_suite`` skips finished ones). Items of the ``full`` tier carry the
``benchmark`` marker, which the project's ``-m 'not benchmark'`` deselects by default.

Hand-written tests use the fixtures ``bellwether_run(spec_or_suite)`` (runs a RunSpec, a Suite
or a suite path at the session's tier and returns a :class:`harness.baseline.RunSet`) and
``bellwether_store`` (the session's :class:`harness.store.Store`). ``RunSet.values(metric,
where)`` returns :class:`harness.baseline.RunValue` objects (``.cell``, ``.seed``,
``.run_id``, ``.value``), not floats; ``RunSet.floats(metric, where)`` returns the floats::

    def test_dqn_learns(bellwether_run):
        runs = bellwether_run("suites/quickstart.toml", tier="smoke")
        assert min(runs.floats("success/train", {"agent": "dqn"})) > 0.5

With ``--bellwether-shard I/N`` each collected suite runs only shard I of N of its runs (as
``bellwether run --shard``, for a CI matrix), and its items fail when one of those runs failed
and are skipped otherwise: an expectation or a gate is decided over all of a suite's runs, by
a session without the option on the shards' stores merged (``bellwether merge``).
"""

from __future__ import annotations

import glob
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from harness.baseline import CellGate, RunSet, SuiteBaseline
    from harness.leaderboard.tables import CellKey
    from harness.runner import SuiteOutcome
    from harness.store import Store
    from harness.suite import RunSpec, Suite

log = logging.getLogger(__name__)

TIER_CHOICES = ("smoke", "sanity", "full")
EXECUTOR_CHOICES = ("serial", "process", "ray")
UNDERPOWERED_CHOICES = ("skip", "fail")


class BellwetherFailure(Exception):
    """An expectation or gate item failed; the message is the whole report."""


@dataclass
class _SuiteState:
    suite: Suite
    specs: list[RunSpec]
    baseline: SuiteBaseline | None = None
    runs: RunSet | None = None
    outcome: SuiteOutcome | None = None
    gates: list[CellGate] = field(default_factory=list)


class BellwetherState:
    """Per-session state, kept in ``config.stash``: options, the store, suites run so far."""

    def __init__(self, config: pytest.Config) -> None:
        opt = config.option
        root = config.invocation_params.dir
        self.tier: str = opt.bellwether_tier
        self.results = root / opt.bellwether_results
        self.executor: str = opt.bellwether_executor
        self.workers: int | None = opt.bellwether_workers
        self.checkpoint_every: int | None = opt.bellwether_checkpoint_every
        self.underpowered: str = opt.bellwether_underpowered
        from harness.runner.loggers import LoggerOptionError, parse_logger_targets

        try:
            self.loggers = parse_logger_targets(opt.bellwether_logger, "--bellwether-logger",
                                                base=root)
        except LoggerOptionError as exc:
            raise pytest.UsageError(str(exc)) from None
        self.shard: tuple[int, int] | None = None
        if opt.bellwether_shard is not None:
            from harness.runner.shard import parse_shard

            try:
                self.shard = parse_shard(opt.bellwether_shard)
            except ValueError as exc:
                raise pytest.UsageError(f"--bellwether-shard: {exc}") from None
            if opt.bellwether_save_baseline:
                raise pytest.UsageError(
                    "--bellwether-save-baseline: given with --bellwether-shard; allowed: "
                    "without it (a baseline is built from all of a suite's runs: merge the "
                    "shards' results first)")
        self.baseline_path = root / opt.bellwether_baseline if opt.bellwether_baseline else None
        self.save_path = (root / opt.bellwether_save_baseline
                          if opt.bellwether_save_baseline else None)
        self.globbed = [Path(p).resolve() for pattern in opt.bellwether_suites
                        for p in sorted(glob.glob(str(root / pattern), recursive=True))
                        if p.endswith(".toml")]
        for pattern in opt.bellwether_suites:
            if not glob.glob(str(root / pattern), recursive=True):
                raise pytest.UsageError(f"--bellwether-suites: given {pattern!r}; allowed a glob "
                                        "(relative to the invocation folder) matching suite "
                                        ".toml files")
        if self.workers is not None and self.workers < 1:
            raise pytest.UsageError(f"--bellwether-workers: given {self.workers}; allowed an "
                                    "integer >= 1")
        explicit = [root / arg.split("::")[0] for arg in config.args]
        self.requested = {p.resolve() for p in explicit if p.suffix == ".toml"}
        self.requested.update(self.globbed)
        self.suites: dict[Path, _SuiteState] = {}
        self._store: Store | None = None
        self._baselines: dict[str, SuiteBaseline] | None = None

    @property
    def store(self) -> Store:
        """The results store at ``<--bellwether-results>/bellwether.sqlite``, opened once."""
        if self._store is None:
            from harness.store import Store

            self._store = Store.in_results(self.results)
        return self._store

    def close(self) -> None:
        if self._store is not None:
            self._store.close()
            self._store = None

    def baselines(self) -> dict[str, SuiteBaseline]:
        from harness.baseline import load_baselines

        if self._baselines is None:
            assert self.baseline_path is not None
            self._baselines = load_baselines(self.baseline_path)
        return self._baselines

    def run_specs(self, specs: list[RunSpec]) -> tuple[SuiteOutcome, RunSet]:
        """Run the unfinished ``specs`` into the store and read all of them back."""
        from harness.baseline import collect_runs
        from harness.runner import run_suite
        from harness.runner.executors import quiet_torchrl

        quiet_torchrl()
        extra = ({} if self.checkpoint_every is None
                 else {"checkpoint_every": self.checkpoint_every})
        outcome = run_suite(specs, self.store, executor=self.executor, workers=self.workers,
                            loggers=self.loggers, **extra)
        log.info("bellwether: %s", outcome.summary())
        missing = {run_id for ids in outcome.unavailable.values() for run_id in ids}
        return outcome, collect_runs([s for s in specs if s.run_id not in missing], self.store)

    def run_suite_once(self, path: Path) -> RunSet:
        """The runs of the collected suite at ``path``, running it on the first call."""
        state = self.suites[path]
        if state.runs is None:
            state.outcome, state.runs = self.run_specs(state.specs)
        return state.runs

    def run_target(self, target: RunSpec | Suite | str | Path, tier: str | None = None
                   ) -> RunSet:
        """The ``bellwether_run`` fixture: run a spec, a suite or a suite file."""
        from harness.suite import RunSpec, Suite, expand, load_suite

        if isinstance(target, RunSpec):
            specs = [target]
        else:
            suite = target if isinstance(target, Suite) else load_suite(target)
            specs = expand(suite, tier or self.tier)
        return self.run_specs(specs)[1]


_STATE = pytest.StashKey[BellwetherState]()


def _state(config: pytest.Config) -> BellwetherState:
    return config.stash[_STATE]


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("bellwether", "Bellwether benchmark suites and baseline gate")
    group.addoption("--bellwether-suites", action="append", default=[], metavar="GLOB",
                    help="collect the suite files matching GLOB (repeatable); suite files "
                         "given as paths are collected too, nothing else is")
    group.addoption("--bellwether-tier", choices=TIER_CHOICES, default="full",
                    help="budget tier: [budget.tiers.<tier>] overrides of the suite, else its "
                         "[budget]; items of 'full' are marked benchmark (default: full)")
    group.addoption("--bellwether-results", default="results", metavar="DIR",
                    help="results folder holding bellwether.sqlite (default: results)")
    group.addoption("--bellwether-baseline", default=None, metavar="FILE",
                    help="gate every (expectation, cell) against this baseline JSON")
    group.addoption("--bellwether-save-baseline", default=None, metavar="FILE",
                    help="after the session, write the collected suites' runs as a baseline")
    group.addoption("--bellwether-executor", choices=EXECUTOR_CHOICES, default="serial",
                    help="where runs execute (default: serial, in the pytest process)")
    group.addoption("--bellwether-workers", type=int, default=None, metavar="N",
                    help="parallel runs for --bellwether-executor process; CPUs of the local "
                         "Ray instance for ray")
    group.addoption("--bellwether-checkpoint-every", type=int, default=None, metavar="FRAMES",
                    help="frames between a run's checkpoints; an unfinished run resumes from "
                         "its checkpoint (0: never; default: bellwether run's, 10000)")
    group.addoption("--bellwether-shard", default=None, metavar="I/N",
                    help="run only shard I of N (1 <= I <= N) of each collected suite's runs, "
                         "split as 'bellwether run --shard' splits them; the suite's items "
                         "fail if one of those runs failed and are skipped otherwise (decide "
                         "them without this option on the shards' results merged with "
                         "'bellwether merge')")
    group.addoption("--bellwether-logger", action="append", default=[],
                    metavar="BACKEND:TARGET",
                    help="also stream each run, once stored, to a TorchRL logger: csv:DIR, "
                         "tensorboard:DIR, wandb:PROJECT or mlflow:URI (repeatable; DIR "
                         "relative to the invocation folder)")
    group.addoption("--bellwether-underpowered", choices=UNDERPOWERED_CHOICES, default="skip",
                    help="an underpowered gate cell is skipped with its reason, or fails "
                         "(default: skip)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "benchmark: real budgets, never in the default run")
    config.stash[_STATE] = BellwetherState(config)


def pytest_unconfigure(config: pytest.Config) -> None:
    if _STATE in config.stash:
        _state(config).close()


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    if file_path.suffix == ".toml" and file_path.resolve() in _state(parent.config).requested:
        return SuiteFile.from_parent(parent, path=file_path)
    return None


@pytest.hookimpl(tryfirst=True)
def pytest_collection(session: pytest.Session) -> None:
    # Globbed suites outside the given paths still need collecting: add them as arguments.
    state = _state(session.config)
    given = {(session.config.invocation_params.dir / a.split("::")[0]).resolve()
             for a in session.config.args}
    session.config.args.extend(str(p) for p in state.globbed if p not in given)


class SuiteFile(pytest.File):
    """A suite file: one item per ``[[expect]]``, plus gate items with a baseline."""

    def collect(self) -> Iterator[pytest.Item]:
        from harness.baseline import (
            BaselineError, RunSet, expectation_label, gate_cells, select_baseline,
        )
        from harness.errors import ConfigError
        from harness.suite import expand, load_suite

        state = _state(self.config)
        try:
            suite = load_suite(self.path)
        except ConfigError as exc:
            raise self.CollectError(str(exc)) from None
        specs = expand(suite, state.tier)
        if state.shard is not None:
            from harness.runner.shard import shard_specs

            specs = shard_specs(specs, *state.shard)
        entry = _SuiteState(suite=suite, specs=specs)
        if state.baseline_path is not None:
            try:
                entry.baseline = select_baseline(state.baselines(), suite, state.tier,
                                                 state.baseline_path)
            except BaselineError as exc:
                raise self.CollectError(str(exc)) from None
        state.suites[self.path] = entry
        names: set[str] = set()

        def unique(name: str) -> str:
            n, out = 1, name
            while out in names:
                n += 1
                out = f"{name}#{n}"
            names.add(out)
            return out

        for i, expect in enumerate(suite.expectations):
            label = f"{suite.name}::{expectation_label(expect)}"
            yield self._marked(ExpectationItem.from_parent(self, name=unique(label), index=i))
        if entry.baseline is not None:
            skeleton = RunSet(specs=tuple(specs), status={}, errors={}, metrics={})
            for i, cell in gate_cells(suite, skeleton):
                label = (f"{suite.name}::{expectation_label(suite.expectations[i])}::gate["
                         f"{cell.env}/{cell.agent}/{cell.attack}/{cell.defense}]")
                yield self._marked(GateItem.from_parent(self, name=unique(label), index=i,
                                                        cell=cell))

    def _marked(self, item: pytest.Item) -> pytest.Item:
        if _state(self.config).tier == "full":
            item.add_marker("benchmark")
        return item

    def setup(self) -> None:
        _state(self.config).run_suite_once(self.path)


class _BellwetherItem(pytest.Item):
    def __init__(self, *, index: int, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.index = index

    @property
    def suite_state(self) -> _SuiteState:
        return _state(self.config).suites[self.path]

    def runs(self) -> RunSet:
        return _state(self.config).run_suite_once(self.path)

    def skip_if_unavailable(self, where: dict[str, str]) -> None:
        """Skip, with the install command, an item whose matching runs all belong to env
        families whose extra is not installed (they were not run)."""
        from harness.baseline import unavailable_reason

        reason = unavailable_reason(self.suite_state.specs, self.runs(), self.unavailable, where)
        if reason is not None:
            pytest.skip(reason)

    @property
    def unavailable(self) -> dict[str, list[str]]:
        """``SuiteOutcome.unavailable`` of the suite's run (empty before it ran)."""
        outcome = self.suite_state.outcome
        return outcome.unavailable if outcome is not None else {}

    def skip_if_sharded(self) -> None:
        """Under ``--bellwether-shard``: fail when a run of the shard failed, else skip (the
        item is decided over all of the suite's runs, which this session does not hold)."""
        state = _state(self.config)
        if state.shard is None:
            return
        self.runs()
        outcome = self.suite_state.outcome
        assert outcome is not None
        shard = f"shard {state.shard[0]}/{state.shard[1]}"
        if outcome.failed:
            raise BellwetherFailure(f"{shard}: {outcome.summary()}\n" + "\n".join(
                f"  {r.run_id} ({r.env} / {r.agent} / {r.attack} / {r.defense}, seed "
                f"{r.seed}): {r.status}: {r.error}" for r in outcome.failed))
        pytest.skip(f"{shard}: {outcome.summary()}; decided over all of the suite's runs "
                    "(merge the shards' results, then run without --bellwether-shard)")

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException],
                     style: Any = None) -> str:
        if isinstance(excinfo.value, BellwetherFailure):
            return str(excinfo.value)
        return super().repr_failure(excinfo, style=style)

    def reportinfo(self) -> tuple[Path, int | None, str]:
        return self.path, None, self.name


class ExpectationItem(_BellwetherItem):
    """One ``[[expect]]``: the statistic over the matching runs lies within its bounds."""

    def runtest(self) -> None:
        from harness.baseline import expectation_verdict

        self.skip_if_sharded()
        entry = self.suite_state
        verdict = expectation_verdict(self.index, entry.suite.expectations[self.index],
                                      entry.specs, self.runs(), self.unavailable)
        if verdict.outcome == "skipped":
            pytest.skip(verdict.skipped)
        if verdict.outcome == "failed":
            raise BellwetherFailure(verdict.describe())


class GateItem(_BellwetherItem):
    """One (expectation, cell) against the baseline: fails on a regression."""

    def __init__(self, *, cell: CellKey, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.cell = cell

    def runtest(self) -> None:
        from harness.baseline import gate_one

        self.skip_if_sharded()
        entry = self.suite_state
        assert entry.baseline is not None
        self.skip_if_unavailable({"env": self.cell.env, "agent": self.cell.agent,
                                  "attack": self.cell.attack, "defense": self.cell.defense})
        gate = gate_one(entry.suite, self.runs(), entry.baseline, self.index, self.cell)
        entry.gates.append(gate)
        if gate.outcome in ("regressed", "failed"):
            raise BellwetherFailure(gate.describe())
        if gate.outcome == "underpowered":
            if _state(self.config).underpowered == "fail":
                raise BellwetherFailure(gate.describe())
            assert gate.result is not None
            pytest.skip(f"{gate.label}: {gate.result.describe()}")


@pytest.fixture(scope="session")
def bellwether_store(pytestconfig: pytest.Config) -> Store:
    """The session's results store (``--bellwether-results``, default ``results/``): a
    :class:`harness.store.Store`, e.g. ``runs()`` (list of row dicts) and ``metrics()`` (run id
    -> metric -> float)."""
    return _state(pytestconfig).store


@pytest.fixture(scope="session")
def bellwether_run(pytestconfig: pytest.Config
                   ) -> Callable[..., RunSet]:
    """``bellwether_run(spec_or_suite, tier=None) -> RunSet``: run a RunSpec, a Suite or a suite
    file (at ``--bellwether-tier`` unless ``tier`` is given) into the session's store, reusing
    finished runs, and return their stored status and metrics.

    The fixture's value is that function. Its :class:`harness.baseline.RunSet` has
    ``status`` (run id -> ``ok`` | ``failed`` | ``diverged``), ``errors``, ``metrics`` (run id
    -> metric -> float), ``values(metric, where=None)`` -> list of
    :class:`harness.baseline.RunValue` (``cell``, ``seed``, ``run_id``, ``value``) of the ok
    runs, and ``floats(metric, where=None, finite=False)`` -> list of float in the same order.
    ``where`` maps ``env``/``agent``/``attack``/``defense`` to labels.
    """
    return _state(pytestconfig).run_target


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    state = _state(session.config)
    if state.save_path is None:
        return
    from harness.baseline import BaselineError, build_baseline, write_baselines

    ran = [(s.suite, s.runs) for s in state.suites.values() if s.runs is not None]
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if not ran:
        session.exitstatus = pytest.ExitCode.USAGE_ERROR
        if reporter is not None:
            reporter.write_line("bellwether: baseline not written: no suite ran in this session "
                                "(give suite files as paths or --bellwether-suites)", red=True)
        return
    try:
        baselines = [build_baseline(suite, state.tier, runs) for suite, runs in ran]
        path = write_baselines(state.save_path, baselines)
    except BaselineError as exc:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
        if reporter is not None:
            reporter.write_line(f"bellwether: baseline not written: {exc}", red=True)
        return
    if reporter is not None:
        reporter.write_line(f"bellwether: baseline written: {path} "
                            f"({', '.join(b.suite for b in baselines)}, tier {state.tier})")


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int,
                            config: pytest.Config) -> None:
    state = _state(config)
    ran = [s for s in state.suites.values() if s.outcome is not None]
    if not ran:
        return
    terminalreporter.section("bellwether")
    for entry in ran:
        assert entry.outcome is not None
        line = f"{entry.suite.name} (tier {state.tier}): {entry.outcome.summary()}"
        if entry.gates:
            counts: dict[str, int] = {}
            for gate in entry.gates:
                counts[gate.outcome] = counts.get(gate.outcome, 0) + 1
            line += "; gate: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items()))
        terminalreporter.write_line(line)
    terminalreporter.write_line(f"store: {state.store.path}")
