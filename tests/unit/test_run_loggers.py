"""``harness.runner.loggers``: parsing ``--logger`` values, experiment names, hparams."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from harness.record import RunRecord
from harness.runner.loggers import (
    LoggerOptionError,
    experiment_name,
    package_installed,
    parse_logger_target,
    run_hparams,
)


def record(**changes: object) -> RunRecord:
    fields = dict(run_id="0123456789abcdef0123", suite="tiny", env="fake/corridor[iid]",
                  agent="dqn", attack="action_flip[rate=0.01]", defense="none", seed=3,
                  spec_json=json.dumps({"budget": {"frames": 400, "tiers": {}},
                                        "seeds": [0, 1], "note": None, "ok": True}),
                  status="ok", error=None, started_at="t0", finished_at="t1", provenance={})
    fields.update(changes)
    return RunRecord(**fields)  # type: ignore[arg-type]


def test_experiment_name_is_the_run_id_then_a_folder_safe_label() -> None:
    name = experiment_name(record())
    assert name == ("0123456789abcdef0123-tiny_fake-corridor-iid-_dqn_action_flip-rate=0.01-_"
                    "none_seed3")
    assert "/" not in name and "[" not in name


def test_hparams_are_flat_scalars_with_the_labels_and_status() -> None:
    hparams = run_hparams(record(status="failed"))
    assert hparams["run_id"] == "0123456789abcdef0123"
    assert hparams["status"] == "failed" and hparams["seed"] == 3
    assert hparams["attack"] == "action_flip[rate=0.01]"
    assert hparams["spec.budget.frames"] == 400
    assert hparams["spec.seeds"] == "[0, 1]"
    assert hparams["spec.ok"] is True
    assert "spec.note" not in hparams and "spec.budget.tiers" not in hparams
    assert all(isinstance(v, (bool, int, float, str)) for v in hparams.values())


def test_a_relative_dir_is_made_absolute_against_the_base(tmp_path: Path) -> None:
    target = parse_logger_target("csv:logs/csv", base=tmp_path)
    assert target.backend.name == "csv"
    assert target.target == str(tmp_path / "logs" / "csv")
    assert not (tmp_path / "logs").exists()  # checking writes nothing


def test_project_and_uri_targets_are_kept_as_given(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("harness.runner.loggers.package_installed", lambda module: True)
    assert parse_logger_target("wandb:my-project").target == "my-project"
    assert parse_logger_target("mlflow:sqlite:///m.db").target == "sqlite:///m.db"


@pytest.mark.parametrize(("value", "message"), [
    ("csv", "--logger: given 'csv'; allowed: BACKEND:TARGET, one of csv:DIR, "
            "tensorboard:DIR, wandb:PROJECT, mlflow:URI"),
    ("tensorbord:runs", "--logger: given 'tensorbord:runs': unknown backend 'tensorbord' "
                        "(did you mean 'tensorboard'?); allowed: one of csv:DIR,"),
    ("csv:", "--logger: given 'csv:': no DIR; allowed: csv:DIR"),
    ("wandb: ", "--logger: given 'wandb: ': no PROJECT; allowed: wandb:PROJECT"),
])
def test_bad_values_name_the_option_value_and_forms(value: str, message: str) -> None:
    with pytest.raises(LoggerOptionError) as info:
        parse_logger_target(value)
    assert str(info.value).startswith(message)


def test_a_dir_that_is_a_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "taken").write_text("x")
    with pytest.raises(LoggerOptionError, match="taken is a file; allowed: csv:DIR with DIR "
                                                "a folder"):
        parse_logger_target("csv:taken", base=tmp_path)


@pytest.mark.parametrize(("value", "message"), [
    ("tensorboard:runs", "--logger tensorboard:DIR: needs the 'tensorboard' package; install "
                         "it with pip install \"bellwether[tensorboard]\""),
    ("wandb:proj", "--logger wandb:PROJECT: needs the 'wandb' package; install it with pip "
                   "install \"bellwether[wandb]\""),
    ("mlflow:sqlite:///m.db", "--logger mlflow:URI: needs the 'mlflow' and 'omegaconf' "
                              "packages; install them with pip install \"bellwether[mlflow]\""),
])
def test_a_missing_package_names_the_extra(value: str, message: str,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    for module in ("tensorboard", "wandb", "mlflow", "omegaconf"):
        monkeypatch.setitem(sys.modules, module, None)  # as if not installed: no spec
    with pytest.raises(LoggerOptionError) as info:
        parse_logger_target(value)
    assert str(info.value) == message


def test_only_the_missing_packages_are_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("harness.runner.loggers.package_installed",
                        lambda module: module != "mlflow")
    with pytest.raises(LoggerOptionError, match="needs the 'mlflow' package; install it with"):
        parse_logger_target("mlflow:sqlite:///m.db")


def test_package_installed_sees_an_installed_and_a_blocked_package(
        monkeypatch: pytest.MonkeyPatch) -> None:
    assert package_installed("torchrl")
    assert not package_installed("no_such_package_for_bellwether")
    monkeypatch.setitem(sys.modules, "torchrl", None)
    assert not package_installed("torchrl")
