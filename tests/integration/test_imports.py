"""docs/design.md "Layout": importing harness (and every built-in component) never imports
the optional backends; they are loaded lazily by their adapters."""

from __future__ import annotations

import subprocess
import sys

# Bellwether's own optional backends. ray and mujoco are not listed: torchrl 0.15 itself imports
# them whenever they are installed (torchrl.data's Ray replay buffer, torchrl.envs.custom's
# MuJoCo envs), so their presence says nothing about Bellwether's imports.
OPTIONAL = ("highway_env", "metaworld", "tensorboard", "wandb", "mlflow")


def test_importing_harness_does_not_import_optional_backends() -> None:
    code = (
        "import sys, harness, harness.cli, harness.pytest_plugin\n"
        "from harness.registry import all_registries\n"
        "all_registries()\n"
        f"print(','.join(m for m in {OPTIONAL!r} if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.strip() == ""
