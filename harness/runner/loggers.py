"""Stream each stored run to TorchRL's loggers (``torchrl.record.loggers``).

``--logger BACKEND:TARGET`` (``bellwether run``, ``bellwether compare``; the pytest plugin's
``--bellwether-logger``) names where a copy of every run goes:

- ``csv:DIR``: :class:`~torchrl.record.loggers.CSVLogger`, one folder per run under DIR;
- ``tensorboard:DIR``: :class:`~torchrl.record.loggers.TensorboardLogger` (the
  ``tensorboard`` extra), one event folder per run under DIR;
- ``wandb:PROJECT``: :class:`~torchrl.record.loggers.WandbLogger` (the ``wandb`` extra), one
  W&B run per run in PROJECT (``WANDB_MODE=offline`` keeps it on disk);
- ``mlflow:URI``: :class:`~torchrl.record.loggers.MLFlowLogger` (the ``mlflow`` extra), one
  MLflow experiment per run at the tracking URI (e.g. ``sqlite:///mlflow.db``).

The driver streams a run once its record is in the store (:func:`stream_record`), so it works
alike for every executor. The store stays the source of truth: a logger that fails logs a
warning and the run is kept as stored.
"""

from __future__ import annotations

import difflib
import importlib.util
import json
import logging
import math
import re
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from harness.record import RunRecord

log = logging.getLogger(__name__)


def _open_csv(exp_name: str, target: str) -> Any:
    from torchrl.record.loggers import CSVLogger

    return CSVLogger(exp_name, log_dir=target)


def _open_tensorboard(exp_name: str, target: str) -> Any:
    from torchrl.record.loggers import TensorboardLogger

    return TensorboardLogger(exp_name, log_dir=target)


def _open_wandb(exp_name: str, target: str) -> Any:
    from torchrl.record.loggers import WandbLogger

    return WandbLogger(exp_name, project=target)


def _open_mlflow(exp_name: str, target: str) -> Any:
    from torchrl.record.loggers import MLFlowLogger

    return MLFlowLogger(exp_name, tracking_uri=target)


def _end_mlflow_run() -> None:
    # MLFlowLogger starts an active run and its shutdown does not end it; a second run
    # could not start while it is active.
    import mlflow

    mlflow.end_run()


@dataclass(frozen=True)
class LoggerBackend:
    """One ``--logger`` backend: what its TARGET is and what it needs installed."""

    name: str
    target: str
    """What TARGET names, for help and messages: DIR, PROJECT or URI."""
    modules: tuple[str, ...]
    """Importable packages the backend needs (beyond torchrl)."""
    extra: str | None
    """The bellwether extra that installs ``modules``."""
    open: Callable[[str, str], Any]
    """``open(exp_name, target)``: the TorchRL logger of one run."""
    local_dir: bool = False
    """TARGET is a local folder holding one folder per experiment (replaced on restream)."""
    after_close: Callable[[], None] | None = None
    """Called after each run's logger is shut down (or failed to open), for what
    ``shutdown`` leaves open."""


LOGGER_BACKENDS: dict[str, LoggerBackend] = {b.name: b for b in (
    LoggerBackend("csv", "DIR", (), None, _open_csv, local_dir=True),
    LoggerBackend("tensorboard", "DIR", ("tensorboard",), "tensorboard", _open_tensorboard,
                  local_dir=True),
    LoggerBackend("wandb", "PROJECT", ("wandb",), "wandb", _open_wandb),
    # torchrl's MLFlowLogger.log_hparams imports omegaconf
    LoggerBackend("mlflow", "URI", ("mlflow", "omegaconf"), "mlflow", _open_mlflow,
                  after_close=_end_mlflow_run),
)}

LOGGER_FORMS = ", ".join(f"{b.name}:{b.target}" for b in LOGGER_BACKENDS.values())
"""The allowed ``--logger`` values, for help texts."""


class LoggerOptionError(ValueError):
    """A ``--logger`` value that cannot be used (the message names the option and value)."""


def package_installed(module: str) -> bool:
    """Whether ``module`` can be imported (without importing it)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package missing, or a broken __spec__
        return False


@dataclass(frozen=True)
class LoggerTarget:
    """A parsed ``--logger BACKEND:TARGET``; folders are absolute."""

    backend: LoggerBackend
    target: str

    def describe(self) -> str:
        return f"{self.backend.name}:{self.target}"


def parse_logger_target(text: str, option: str = "--logger",
                        base: Path | None = None) -> LoggerTarget:
    """Parse and check one ``BACKEND:TARGET`` value before any run starts; writes nothing.

    Args:
        text: the value as given.
        option: the option's name, for messages.
        base: folder that a relative DIR is relative to (default: the working directory).

    Raises:
        LoggerOptionError: no ``:``, an unknown backend, an empty TARGET, a DIR that is an
            existing file, or a backend whose package is not installed (naming the extra).
    """
    name, sep, target = text.partition(":")
    if not sep:
        raise LoggerOptionError(f"{option}: given {text!r}; allowed: BACKEND:TARGET, one of "
                                f"{LOGGER_FORMS}")
    backend = LOGGER_BACKENDS.get(name)
    if backend is None:
        close = difflib.get_close_matches(name, list(LOGGER_BACKENDS), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise LoggerOptionError(f"{option}: given {text!r}: unknown backend {name!r}{hint}; "
                                f"allowed: one of {LOGGER_FORMS}")
    if not target.strip():
        raise LoggerOptionError(f"{option}: given {text!r}: no {backend.target}; allowed: "
                                f"{backend.name}:{backend.target}")
    if backend.local_dir:
        folder = Path(target).expanduser()
        if not folder.is_absolute():
            folder = (base or Path.cwd()) / folder
        if folder.exists() and not folder.is_dir():
            raise LoggerOptionError(f"{option}: given {text!r}: {folder} is a file; allowed: "
                                    f"{backend.name}:{backend.target} with {backend.target} "
                                    "a folder (created when missing)")
        target = str(folder.absolute())
    missing = [m for m in backend.modules if not package_installed(m)]
    if missing:
        packages = " and ".join(f"'{m}'" for m in missing)
        plural = len(missing) > 1
        raise LoggerOptionError(
            f"{option} {backend.name}:{backend.target}: needs the {packages} "
            f"package{'s' if plural else ''}; install {'them' if plural else 'it'} with pip "
            f"install \"bellwether[{backend.extra}]\"")
    return LoggerTarget(backend, target)


def parse_logger_targets(texts: Sequence[str], option: str = "--logger",
                         base: Path | None = None) -> tuple[LoggerTarget, ...]:
    """Every value of a repeatable ``--logger`` (see :func:`parse_logger_target`)."""
    return tuple(parse_logger_target(t, option, base) for t in texts)


_UNSAFE = re.compile(r"[^A-Za-z0-9._=+,-]+")


def experiment_name(record: RunRecord) -> str:
    """The run's experiment name in every backend: its run id, then a readable label
    ``suite_env_agent_attack_defense_seed<N>`` (characters a folder name or a tracking
    service might refuse become ``-``)."""
    label = "_".join((record.suite, record.env, record.agent, record.attack, record.defense,
                      f"seed{record.seed}"))
    return f"{record.run_id}-{_UNSAFE.sub('-', label).strip('-')}"


def run_hparams(record: RunRecord) -> dict[str, bool | int | float | str]:
    """The run's labels, status and spec as flat scalars: ``spec.<dotted path>`` for each leaf
    of the spec (lists as JSON text; empty values left out), as TensorBoard's hparams and
    MLflow's params take them."""
    flat: dict[str, bool | int | float | str] = {
        "run_id": record.run_id, "suite": record.suite, "env": record.env,
        "agent": record.agent, "attack": record.attack, "defense": record.defense,
        "seed": record.seed, "status": record.status}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for key, item in value.items():
                walk(f"{prefix}.{key}", item)
        elif isinstance(value, list):
            flat[prefix] = json.dumps(value, sort_keys=True)
        elif value is not None:
            flat[prefix] = value

    walk("spec", json.loads(record.spec_json))
    return flat


def _as_stored(values: dict[str, float]) -> dict[str, float]:
    # the store keeps a non-finite value as NULL and reads it back as NaN: so do the loggers
    return {k: float(v) if v is not None and math.isfinite(v) else math.nan
            for k, v in sorted(values.items())}


def _stream(target: LoggerTarget, record: RunRecord) -> None:
    """Log ``record`` to a fresh experiment of ``target``: hparams, final metrics (no step),
    then each curve point at its step (frames)."""
    name = experiment_name(record)
    backend = target.backend
    if backend.local_dir:  # a rerun's record replaces the copy of the old one
        shutil.rmtree(Path(target.target) / name, ignore_errors=True)
    try:
        logger = backend.open(name, target.target)
        try:
            logger.log_hparams(run_hparams(record))
            if record.metrics:
                logger.log_metrics(_as_stored(record.metrics))
            by_step: dict[int, dict[str, float]] = {}
            for step, curve, value in record.curves:
                by_step.setdefault(int(step), {})[curve] = value
            for step in sorted(by_step):
                logger.log_metrics(_as_stored(by_step[step]), step=step)
        finally:
            logger.shutdown()
    finally:  # also when opening failed halfway, so that the next run can start
        if backend.after_close is not None:
            backend.after_close()


def stream_record(record: RunRecord, targets: Sequence[LoggerTarget]) -> None:
    """Stream a stored ``record`` to every target; a target that fails logs a warning (the
    store already has the run, and the other targets still get it)."""
    for target in targets:
        try:
            _stream(target, record)
        except Exception as exc:  # noqa: BLE001 - a logger must never fail or lose a run
            log.warning("--logger %s: run %s not streamed (%s: %s); the store has it",
                        target.describe(), record.run_id, type(exc).__name__, exc)
