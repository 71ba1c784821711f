"""Components from the user's own code (``harness.plugins``): ``[suite] plugins`` files and
modules, entry points of the group ``bellwether.components``, their identity in run ids,
provenance and baselines, the refusals, and plugin faults at run time.

The plugins here are small files written into ``tmp_path``; the entry point plugin is a
package with its own ``.dist-info`` put on ``sys.path``, as ``pip install`` would leave it.
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

import harness.plugins as plugins
from harness.baseline import BaselineError, SuiteBaseline, check_provenance
from harness.cli import main
from harness.registry import CRITICS, all_registries
from harness.store import STORE_FILENAME
from harness.suite import PluginSpec, RunSpec, expand, load_suite, package_versions

ROOT = Path(__file__).resolve().parents[2]

SUITE = """
[suite]
name = "mine"
seeds = [0]
{plugins}

[budget]
frames = 400
eval_episodes = 1

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 2
test_levels = 2

[[agent]]
name = "dqn"
id = "dqn"
params = {{ learning_starts = 100, batch_size = 16, num_envs = 4 }}
critic = {{ id = "{critic}", params = {{ hidden = [16] }} }}
"""

# A critic Bellwether does not have: the MLP body with a ``scale`` on its features, and an
# ``explode`` switch that makes its forward pass raise (a plugin bug at run time).
CRITIC_PLUGIN = '''
from typing import ClassVar

from pydantic import Field

from harness.critics.mlp import MLPCritic, MLPCriticConfig
from harness.registry import CRITICS


class ScaledCriticConfig(MLPCriticConfig):
    scale: float = Field(1.0, gt=0.0)
    explode: bool = False


@CRITICS.register("scaled_mlp", config=ScaledCriticConfig)
class ScaledCritic(MLPCritic):
    """The MLP critic with its features scaled (a plugin component)."""

    def __init__(self, config, observation_shape):
        super().__init__(config, observation_shape)
        self.scale, self.explode = config.scale, config.explode

    def forward(self, observation):
        if self.explode:
            raise RuntimeError("scaled_mlp exploded on purpose")
        return super().forward(observation) * self.scale
'''


@pytest.fixture(autouse=True)
def _isolated_plugins(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Each test starts from the registries and plugin caches it found, and leaves them so:
    what its plugins registered is dropped afterwards."""
    registries = {kind: dict(r._entries) for kind, r in all_registries().items()}
    modules, files = dict(plugins._modules), dict(plugins._files)
    before = set(sys.modules)
    yield
    for kind, registry in all_registries().items():
        registry._entries.clear()
        registry._entries.update(registries[kind])
    plugins._modules.clear()
    plugins._modules.update(modules)
    plugins._files.clear()
    plugins._files.update(files)
    for name in set(sys.modules) - before:
        if name.startswith(("_bellwether_plugin_", "bw_demo")):
            del sys.modules[name]


def suite_with(tmp_path: Path, plugin_list: list[str] | None = None,
               critic: str = "scaled_mlp", name: str = "mine.toml", **files: str) -> Path:
    """A one-run suite in ``tmp_path`` with ``[suite] plugins`` and the given plugin files."""
    for file, text in files.items():
        (tmp_path / file).write_text(text)
    plugins_line = f"plugins = {json.dumps(plugin_list)}" if plugin_list is not None else ""
    path = tmp_path / name
    path.write_text(SUITE.format(plugins=plugins_line, critic=critic))
    return path


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, " ".join(err.split())


def write_distribution(site: Path, version: str, body: str = CRITIC_PLUGIN.replace(
        "scaled_mlp", "demo_mlp")) -> None:
    """An installed distribution ``bw-demo-plugin`` whose entry point (group
    ``bellwether.components``) names its module ``bw_demo_plugin``."""
    package = site / "bw_demo_plugin"
    package.mkdir(parents=True, exist_ok=True)
    (package / "__init__.py").write_text(body)
    info = site / "bw_demo_plugin-1.0.dist-info"
    info.mkdir(exist_ok=True)
    (info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: bw-demo-plugin\nVersion: {version}\n")
    (info / "top_level.txt").write_text("bw_demo_plugin\n")
    (info / "entry_points.txt").write_text(
        "[bellwether.components]\ndemo = bw_demo_plugin\n")


# -- a file plugin ------------------------------------------------------------------------------


def test_a_file_plugin_registers_its_components_and_its_hash_enters_the_run_ids(
        tmp_path: Path) -> None:
    suite = load_suite(suite_with(tmp_path, ["./components.py"], **{
        "components.py": CRITIC_PLUGIN}))
    entry = CRITICS.get("scaled_mlp")
    assert entry.provider.label.startswith("file components.py sha256:")
    [spec] = expand(suite)
    # the test families' plugin is versioned with Bellwether: it enters no run id
    assert [p.source for p in spec.plugins if p.identity is None] == ["harness.envs.fixtures"]
    [plugin] = [p for p in spec.plugins if p.identity is not None]
    assert plugin.source == str((tmp_path / "components.py").resolve())
    assert plugin.identity.startswith("file sha256:")
    # the same suite with the same source: the same run id; a changed source: a new one
    assert [s.run_id for s in expand(load_suite(suite.file))] == [spec.run_id]
    (tmp_path / "components.py").write_text(CRITIC_PLUGIN + "\n# changed\n")
    [changed] = expand(load_suite(suite.file))
    assert changed.run_id != spec.run_id
    assert changed.canonical_json() == spec.canonical_json()  # only the plugin differs


def test_plugin_identities_change_run_ids_and_builtin_runs_keep_theirs(tmp_path: Path) -> None:
    [builtin] = expand(load_suite(suite_with(tmp_path, critic="mlp")))
    [declared] = expand(load_suite(suite_with(tmp_path, [], critic="mlp", name="b.toml")))
    assert declared.run_id == builtin.run_id  # an empty plugins list is no plugin

    def with_plugin(identity: str | None) -> RunSpec:
        plugin = PluginSpec(source="mypkg.components", identity=identity, label="mypkg")
        return RunSpec.model_validate({**builtin.model_dump(), "plugins": [plugin]})

    versions = [with_plugin(f"mypkg {v}") for v in ("1.0", "1.1")]
    assert len({builtin.run_id, *(s.run_id for s in versions)}) == 3
    # Bellwether's own modules loaded as plugins (the test families) are versioned with it
    assert with_plugin(None).run_id == builtin.run_id


def test_the_committed_baselines_keep_their_run_ids() -> None:
    # runs of built-in components (and of Bellwether's test families) keep their ids
    baselines = json.loads((ROOT / "results" / "baselines" / "smoke.json").read_text())
    for name, entry in baselines["suites"].items():
        suite = load_suite(ROOT / "suites" / f"{name}.toml")
        assert suite.suite_hash() == entry["suite_hash"], name
        ids = {s.run_id for s in expand(suite, entry["tier"])}
        assert {r for cell in entry["cells"] for r in cell["run_ids"]} <= ids, name


def test_a_plugin_component_config_gets_located_errors(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    path = suite_with(tmp_path, ["components.py"], **{"components.py": CRITIC_PLUGIN})
    path.write_text(path.read_text().replace("hidden = [16]", "hidden = [16], scael = 2.0"))
    code, out, err = run_cli(capsys, "validate", path)
    assert code == 2 and out == ""
    assert f"{path}: agent[0].critic.params.scael: given unknown key 'scael'" in err
    assert "did you mean 'scale'" in err and "explode" in err
    path.write_text(path.read_text().replace("scael = 2.0", "scale = -1.0"))
    code, _, err = run_cli(capsys, "validate", path)
    assert code == 2 and f"{path}: agent[0].critic.params.scale: given -1.0" in err


def test_a_file_plugin_run_is_ok_with_the_plugin_in_its_provenance_and_the_baseline_gate_refuses_another_version(  # noqa: E501
        tmp_path: Path, capsys) -> None:  # noqa: ANN001
    path = suite_with(tmp_path, ["components.py"], **{"components.py": CRITIC_PLUGIN})
    results, baseline = tmp_path / "results", tmp_path / "baseline.json"
    path.write_text(path.read_text() + "\n[[expect]]\nmetric = \"return/test\"\nmin = 0.0\n")
    code, out, err = run_cli(capsys, "compare", path, "--results", results, "--baseline",
                             baseline, "--executor", "serial", "--save")
    assert code == 0, err
    saved = json.loads(baseline.read_text())["suites"]["mine"]
    assert list(saved["plugins"]) == ["components.py"]  # by its path from the suite file
    assert saved["plugins"]["components.py"].startswith("file sha256:")
    con = sqlite3.connect(results / STORE_FILENAME)
    [(status, provenance)] = con.execute("select status, provenance_json from runs").fetchall()
    con.close()
    assert status == "ok"
    stored = json.loads(provenance)["plugins"]
    assert stored.pop("harness.envs.fixtures").startswith("bellwether ")
    [(source, label)] = stored.items()
    assert source.endswith("components.py") and label.startswith("file components.py sha256:")
    # another version of the plugin: the gate refuses the baseline, naming the plugin
    (tmp_path / "components.py").write_text(CRITIC_PLUGIN + "\n# version 2\n")
    code, _, err = run_cli(capsys, "compare", path, "--results", results, "--baseline",
                           baseline, "--executor", "serial")
    assert code == 2
    assert "refused" in err and "suites.mine.plugins.components.py: baseline has 'file sha256:" \
        in err


def test_the_gate_refuses_a_baseline_made_without_the_plugin(tmp_path: Path) -> None:
    suite = load_suite(suite_with(tmp_path, ["components.py"], **{
        "components.py": CRITIC_PLUGIN}))
    without = SuiteBaseline(suite="mine", suite_hash=suite.suite_hash(), tier="full",
                            versions=package_versions(), cells=())
    with pytest.raises(BaselineError, match=r"plugins\.components\.py: baseline has None, now "
                                            r"'file sha256:"):
        check_provenance(without, suite, "full", "b.json")
    same = SuiteBaseline(suite="mine", suite_hash=suite.suite_hash(), tier="full",
                         versions=package_versions(), cells=(),
                         plugins={"components.py": expand(suite)[0].plugins[0].identity})
    check_provenance(same, suite, "full", "b.json")


# -- refusals: exit 2, the plugin named, nothing written ------------------------------------------


def refused(capsys, path: Path, tmp_path: Path) -> str:  # noqa: ANN001
    """Run the suite; assert exit 2 with nothing written; return the error, one line."""
    results = tmp_path / "results"
    code, out, err = run_cli(capsys, "run", path, "--results", results, "--executor", "serial")
    assert code == 2, err
    assert out == "" and not results.exists()
    return err


def test_a_plugin_that_fails_to_import_is_refused_with_its_error(tmp_path: Path,
                                                                 capsys) -> None:  # noqa: ANN001
    path = suite_with(tmp_path, ["./broken.py"], **{
        "broken.py": "import harness\n\nimport no_such_package_for_bellwether\n"})
    err = refused(capsys, path, tmp_path)
    assert f"{path}: suite.plugins[0]: given './broken.py' (file plugin)" in err
    assert "ModuleNotFoundError: No module named 'no_such_package_for_bellwether'" in err
    assert "broken.py, line 3" in err and "a plugin that imports without error" in err
    path = suite_with(tmp_path, ["no_such_module_for_bellwether"], critic="mlp")
    err = refused(capsys, path, tmp_path)
    assert "suite.plugins[0]: given 'no_such_module_for_bellwether' (module plugin)" in err
    assert "No module named 'no_such_module_for_bellwether'" in err
    path = suite_with(tmp_path, ["./missing.py"], critic="mlp")
    err = refused(capsys, path, tmp_path)
    assert "suite.plugins[0]: given './missing.py' (file plugin)" in err
    assert "missing.py does not exist, relative to the suite file" in err


def test_a_name_clash_names_both_providers(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    clash = CRITIC_PLUGIN.replace('"scaled_mlp"', '"mlp"')
    err = refused(capsys, suite_with(tmp_path, ["clash.py"], critic="mlp",
                                     **{"clash.py": clash}), tmp_path)
    assert "suite.plugins[0]: given 'clash.py' (file plugin), whose critic 'mlp' is registered " \
        "by bellwether " in err
    assert CRITICS.get("mlp").provider.source is None  # the built-in is untouched
    # two plugins: the second is refused, naming the first
    err = refused(capsys, suite_with(tmp_path, ["one.py", "two.py"], **{
        "one.py": CRITIC_PLUGIN, "two.py": CRITIC_PLUGIN}), tmp_path)
    assert "suite.plugins[1]: given 'two.py' (file plugin), whose critic 'scaled_mlp' is " \
        "registered by file one.py sha256:" in err


def test_a_component_that_breaks_its_contract_is_refused_naming_what_is_missing(
        tmp_path: Path, capsys) -> None:  # noqa: ANN001
    plugin = '''
from pydantic import BaseModel

from harness.registry import CRITICS, ComponentConfig


class HalfConfig(ComponentConfig):
    pass


@CRITICS.register("half", config=HalfConfig)
class HalfCritic:
    """No observation_kinds, no forward."""
'''
    err = refused(capsys, suite_with(tmp_path, ["half.py"], critic="half",
                                     **{"half.py": plugin}), tmp_path)
    assert "suite.plugins[0]: given 'half.py' (file plugin), whose critic 'half' breaks the " \
        "contract of a critic: HalfCritic lacks observation_kinds, forward" in err
    assert "half" not in CRITICS
    loose = plugin.replace("class HalfConfig(ComponentConfig)", "class HalfConfig(BaseModel)")
    loose = loose.replace('"""No observation_kinds, no forward."""',
                          "observation_kinds = frozenset({'flat'})\n    def forward(self): ...")
    err = refused(capsys, suite_with(tmp_path, ["loose.py"], critic="half",
                                     **{"loose.py": loose}), tmp_path)
    assert "config HalfConfig is not a pydantic model subclassing " \
        "harness.registry.ComponentConfig" in err


# -- entry points -------------------------------------------------------------------------------


def test_an_entry_point_plugin_is_loaded_with_its_distribution_and_version(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:  # noqa: ANN001
    site = tmp_path / "site"
    write_distribution(site, "1.0")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setattr(plugins, "_entry_points_loaded", False)
    [builtin] = expand(load_suite(suite_with(tmp_path, critic="mlp", name="builtin.toml")))
    path = suite_with(tmp_path, critic="demo_mlp")
    [spec] = expand(load_suite(path))
    assert CRITICS.get("demo_mlp").provider.label == "bw-demo-plugin 1.0"
    assert [(p.source, p.identity) for p in spec.plugins] == [
        ("bw_demo_plugin", "bw-demo-plugin 1.0"), ("harness.envs.fixtures", None)]
    code, out, _ = run_cli(capsys, "list")
    assert code == 0
    assert any("demo_mlp" in line and "(bw-demo-plugin 1.0)" in line
               for line in out.splitlines())
    assert any(" mlp " in line and "(bellwether " in line for line in out.splitlines())
    # another installed version: new run ids for the runs that use it, none for the others
    installed = CRITICS.get("demo_mlp").provider
    for registry in all_registries().values():
        registry.reassign(installed, None)
    plugins._modules.pop("bw_demo_plugin")
    del sys.modules["bw_demo_plugin"]
    write_distribution(site, "1.1")
    monkeypatch.setattr(plugins, "_entry_points_loaded", False)
    [upgraded] = expand(load_suite(path))
    assert upgraded.plugin_identities == ["bw-demo-plugin 1.1"]
    assert upgraded.run_id != spec.run_id
    assert [s.run_id for s in expand(load_suite(tmp_path / "builtin.toml"))] == [builtin.run_id]


def test_a_broken_entry_point_is_refused_by_list_and_validate(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:  # noqa: ANN001
    site = tmp_path / "site"
    write_distribution(site, "2.0", body="raise ValueError('the plugin is broken')\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setattr(plugins, "_entry_points_loaded", False)
    for argv in (["list"], ["validate", suite_with(tmp_path, critic="mlp")]):
        code, out, err = run_cli(capsys, *argv)
        assert code == 2 and out == ""
        assert "entry point 'demo' (group bellwether.components, distribution " \
            "bw-demo-plugin 2.0): given 'bw_demo_plugin' (module plugin), which fails to " \
            "import: ValueError: the plugin is broken" in err


def test_list_shows_providers_and_no_test_family_outside_the_tests(tmp_path: Path) -> None:
    # a fresh process without the test plugin, with one installed entry point plugin
    site = tmp_path / "site"
    write_distribution(site, "1.0")
    env = {k: v for k, v in os.environ.items() if k not in (plugins.PLUGINS_ENV, "COLUMNS")}
    env["PYTHONPATH"] = os.pathsep.join([str(site), *filter(None, [env.get("PYTHONPATH")])])
    env["COLUMNS"] = "200"
    done = subprocess.run([sys.executable, "-m", "harness", "list"], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    assert "fake/" not in done.stdout
    lines = done.stdout.splitlines()
    assert any("gymnasium/cartpole-physics" in line and "(bellwether " in line for line in lines)
    assert any("demo_mlp" in line and "(bw-demo-plugin 1.0)" in line for line in lines)
    # nor does a suite accept one
    suite = suite_with(tmp_path, critic="mlp")
    done = subprocess.run([sys.executable, "-m", "harness", "validate", str(suite)], env=env,
                          cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 2
    assert f"{suite}: env[0].id: given 'fake/corridor'" in " ".join(done.stderr.split())


# -- faults at run time -------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_plugin_that_raises_at_run_time_fails_its_run_in_a_spawned_worker_and_the_others_finish(  # noqa: E501
        tmp_path: Path, capsys) -> None:  # noqa: ANN001
    path = suite_with(tmp_path, ["components.py"], **{"components.py": CRITIC_PLUGIN})
    text = path.read_text()
    agent = text[text.index("[[agent]]"):]
    path.write_text(text + agent.replace('name = "dqn"', 'name = "exploding"')
                    .replace("hidden = [16]", "hidden = [16], explode = true"))
    results = tmp_path / "results"
    # two spawn-started workers, which import the plugin themselves
    code, out, err = run_cli(capsys, "run", path, "--results", results, "--executor",
                             "process", "--workers", "2", "--quiet", "--no-leaderboard")
    assert code == 1, err
    con = sqlite3.connect(results / STORE_FILENAME)
    rows = dict((agent, (status, error)) for agent, status, error in
                con.execute("select agent, status, error from runs"))
    con.close()
    assert rows["dqn"] == ("ok", None)
    status, error = rows["exploding"]
    assert status == "failed"
    assert error.startswith("RuntimeError: scaled_mlp exploded on purpose")
    # the traceback reaches the plugin's own line
    assert "components.py" in error and 'raise RuntimeError("scaled_mlp exploded' in error
    assert "2 runs: 1 failed, 1 ok" in out
