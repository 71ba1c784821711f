"""``--variant LABEL ID PARAMS`` of ``bench/detector_cost.py`` and ``bench/detector_quality.py``:
a detector with parameters, or a refusal that names the variant, the key, what was given and
what is allowed, before anything runs or is written."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

from harness.errors import ConfigError
from harness.registry import load_builtin_components

BENCH = Path(__file__).resolve().parents[2] / "bench"


@pytest.fixture(scope="module")
def detector_cost():  # noqa: ANN201
    load_builtin_components()
    sys.path.insert(0, str(BENCH))
    try:
        yield importlib.import_module("detector_cost")
    finally:
        sys.path.remove(str(BENCH))


def test_a_variant_is_the_detector_with_its_params_and_the_other_defaults(detector_cost) -> None:
    spec = detector_cost.component("model_consistency", "mc_small",
                                   'members = 1, hidden = [16], parts = ["reward"]')
    assert (spec.id, spec.label) == ("model_consistency", "mc_small")
    assert spec.params["members"] == 1 and spec.params["hidden"] == [16]
    assert spec.params["parts"] == ["reward"]
    assert spec.params["train_every"] == detector_cost.component("model_consistency").params[
        "train_every"]
    default = detector_cost.component("td_residual")
    assert (default.id, default.label) == ("td_residual", "td_residual")


@pytest.mark.parametrize(("label", "params", "expected"), [
    ("mc", "memberz = 1", ["--variant mc model_consistency", "memberz", "did you mean 'members'"]),
    ("mc", "members = 99", ["--variant mc model_consistency", "members", "99",
                            "less than or equal to 16"]),
    ("mc", "hidden = [", ["--variant mc model_consistency", "params", "TOML inline table"]),
    ("bad/label", "", ["--variant bad/label model_consistency", "LABEL", "'bad/label'",
                       "detector name"]),
], ids=["unknown-key", "out-of-range", "malformed-toml", "bad-label"])
def test_a_bad_variant_is_refused_with_where_what_and_what_is_allowed(
        detector_cost, label: str, params: str, expected: list[str]) -> None:
    with pytest.raises(ConfigError) as caught:
        detector_cost.component("model_consistency", label, params)
    message = str(caught.value)
    for part in expected:
        assert part in message, (part, message)


@pytest.mark.parametrize(("argv", "expected"), [
    (["--variant", "x", "nope", ""], ["--variant x", "'nope'", "allowed", "td_residual"]),
    (["--variant", "td_residual", "td_residual", ""], ["--variant", "must differ",
                                                       "['td_residual']"]),
    (["--variant", "x", "ensemble", "members = 1"], ["--variant x ensemble", "members",
                                                     "greater than or equal to 2"]),
], ids=["unknown-id", "label-of-a-default", "bad-value"])
def test_detector_quality_refuses_a_bad_variant_before_writing_the_suite(
        detector_cost, argv: list[str], expected: list[str], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    quality = importlib.import_module("detector_quality")
    results = tmp_path / "results"
    with pytest.raises(SystemExit) as caught:
        quality.main([*argv, "--results", str(results)])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    for part in expected:
        assert part in err, (part, err)
    assert not results.exists()
