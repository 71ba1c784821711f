"""An env family whose extra is not installed: its runs are skipped with the install command, the
rest of the suite runs, and the pytest plugin skips the items that only those runs decide.

The missing extra is simulated by patching the family's ``check_extra`` (the highway and
Meta-World families raise ``MissingExtraError`` there when their packages do not import).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from harness.cli import main
from harness.errors import MissingExtraError
from harness.registry import ENVS, load_builtin_components
from harness.runner import run_suite
from harness.store import Store
from harness.suite import expand, load_suite

pytest_plugins = ["pytester"]

REASON = "the fake/corridor family needs the 'corridor' extra: pip install 'bellwether[corridor]'"

SUITE = """
[suite]
name = "extras"
seeds = [0, 1]

[budget]
frames = 200
eval_episodes = 1

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 2
test_levels = 2

[[env]]
id = "fake/entity-corridor"
split = "iid"
train_levels = 2
test_levels = 2

[[agent]]
name = "dqn"
id = "dqn"
params = { learning_starts = 100, batch_size = 16, num_envs = 2 }
critic = { id = "mlp", params = { hidden = [16] } }

[[expect]]
metric = "return/test"
stat = "mean"
where = { env = "fake/corridor" }
min = -1000.0
margin = 1.0

[[expect]]
metric = "return/test"
stat = "mean"
where = { env = "fake/entity-corridor" }
min = -1000.0
margin = 1.0
"""


@pytest.fixture
def corridor_missing(monkeypatch: pytest.MonkeyPatch) -> None:
    load_builtin_components()

    def check_extra(cls: type) -> None:
        # fake/entity-corridor's family derives from this one and keeps its extra
        if cls.family_id == "fake/corridor":
            raise MissingExtraError("the fake/corridor family", "corridor")

    monkeypatch.setattr(ENVS.get("fake/corridor").cls, "check_extra", classmethod(check_extra))


@pytest.fixture
def suite(tmp_path: Path) -> Path:
    path = tmp_path / "extras.toml"
    path.write_text(SUITE)
    return path


def test_runs_of_a_family_without_its_extra_are_skipped_and_the_rest_run(
        corridor_missing, suite: Path, tmp_path: Path) -> None:  # noqa: ANN001
    specs = expand(load_suite(suite))
    with Store.in_results(tmp_path / "results") as store:
        outcome = run_suite(specs, store, executor="serial")
        stored = {r["env"]: r["status"] for r in store.runs()}
    missing = [s.run_id for s in specs if s.env.id == "fake/corridor"]
    assert outcome.unavailable == {REASON: missing}
    assert stored == {"fake/entity-corridor": "ok"}
    assert [r.status for r in outcome.records] == ["ok", "ok"]
    assert outcome.summary() == f"4 runs: 2 ok, 2 skipped ({REASON})"


def test_the_cli_says_which_extra_to_install_and_exits_0(
        corridor_missing, suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    code = main(["run", str(suite), "--results", str(tmp_path / "results"), "--executor",
                 "serial", "--quiet", "--no-leaderboard"])
    out = capsys.readouterr().out
    assert code == 0
    assert f"extras: 4 runs: 2 ok, 2 skipped ({REASON})" in out


def test_the_plugin_skips_the_items_only_missing_runs_decide(
        corridor_missing, suite: Path, pytester: pytest.Pytester,  # noqa: ANN001
        tmp_path: Path) -> None:
    outcome = pytester.runpytest("-p", "no:cacheprovider", "--bellwether-executor", "serial",
                                 "--bellwether-results", str(tmp_path / "results"),
                                 "--bellwether-tier", "smoke", str(suite), "-rs")
    outcome.assert_outcomes(passed=1, skipped=1)
    skipped = [line for line in outcome.stdout.lines if line.startswith("SKIPPED")]
    assert len(skipped) == 1 and skipped[0].endswith(f"not run: {REASON}")


@pytest.mark.parametrize(("family", "modules", "extra"), [
    ("highway/highway", ("highway_env",), "highway"),
    ("highway/merge", ("highway_env",), "highway"),
    ("metaworld/ml1-goals", ("metaworld", "metaworld.env_dict"), "metaworld"),
])
def test_the_extra_families_name_their_extra_when_it_does_not_import(
        family: str, modules: tuple[str, ...], extra: str,
        monkeypatch: pytest.MonkeyPatch) -> None:
    load_builtin_components()
    cls = ENVS.get(family).cls
    for module in modules:
        monkeypatch.setitem(sys.modules, module, None)  # import now raises ImportError
    with pytest.raises(MissingExtraError, match=rf"pip install 'bellwether\[{extra}\]'"):
        cls.check_extra()


def test_base_install_families_need_no_extra() -> None:
    load_builtin_components()
    for entry in ENVS:
        if not entry.name.startswith(("highway/", "metaworld/")):
            entry.cls.check_extra()
