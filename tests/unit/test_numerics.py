"""The runner's numeric mode (harness/runner/run.py): subnormal floats flushed to zero."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harness.runner.executors import failed_record
from harness.runner.run import _seed_everything, denormals_flushed, provenance
from harness.suite import expand, load_suite


@pytest.fixture
def restore_flush_mode():  # noqa: ANN201
    before = denormals_flushed()
    yield
    torch.set_flush_denormal(before)


@pytest.mark.usefixtures("restore_flush_mode")
def test_a_run_flushes_subnormals_and_the_check_sees_either_mode() -> None:
    torch.set_flush_denormal(False)
    assert not denormals_flushed()
    subnormal = torch.tensor([1e-39])
    assert (subnormal * 1.0).item() > 0.0
    _seed_everything(0)
    assert denormals_flushed()
    assert (subnormal * 1.0).item() == 0.0
    # a normal float is untouched
    assert (torch.tensor([1.5e-38]) * 1.0).item() == pytest.approx(1.5e-38)


@pytest.mark.usefixtures("restore_flush_mode")
def test_a_failed_record_by_the_driver_claims_no_numeric_mode(tiny_suite) -> None:  # noqa: ANN001
    torch.set_flush_denormal(False)   # as in a driver, which never trains
    spec = expand(load_suite(tiny_suite))[0]
    facts = failed_record(spec, "worker died").provenance
    assert facts["recorded_by"] == "driver"
    assert "flush_denormal" not in facts and "torch_threads" not in facts
    assert facts["versions"] and facts["python"] and facts["platform"]
    # the process that ran the run knows its mode
    assert provenance()["flush_denormal"] is False and "recorded_by" not in provenance()


def test_provenance_names_the_host_cpu_and_numpy() -> None:
    cpu = provenance()["cpu"]
    assert cpu["torch_capability"] == torch.backends.cpu.get_cpu_capability()
    assert cpu["torch_capability"] in {"DEFAULT", "AVX2", "AVX512", "NO AVX", "ZVECTOR",
                                       "VSX", "SVE256", "SVE128", "SVE512"}
    assert cpu["numpy"] == np.__version__
    assert cpu["model"] is None or (isinstance(cpu["model"], str) and cpu["model"])
