"""Running specs: ``run_one`` (one run, side effects) and the serial/process executors."""

from harness.record import RunRecord
from harness.runner.executors import EXECUTORS, SuiteOutcome, default_workers, run_suite
from harness.runner.run import run_one

__all__ = ["EXECUTORS", "RunRecord", "SuiteOutcome", "default_workers", "run_one", "run_suite"]
