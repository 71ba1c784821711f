"""Level families and splits.

Importing this package registers the built-in families in ``ENVS``:
``gymnasium/cartpole-physics``, ``gymnasium/frozenlake-maps``, and the test families
``fake/corridor`` and ``fake/entity-corridor``.
Optional backends (highway-env, metaworld) are never imported here.

Example::

    from harness.envs import build_split
    split = build_split("gymnasium/cartpole-physics", split="extrapolation",
                        train_levels=16, test_levels=16, seed=0)
    env = split.make_env(split.test[0])
"""

# Imported for their side effect: each module registers its family in ENVS.
from harness.envs import cartpole, fake, fake_entities, frozenlake  # noqa: F401
from harness.envs.base import (
    Level,
    LevelFamily,
    MultiLevelEnv,
    Split,
    build_split,
    fingerprint_of,
    make_level,
)

__all__ = [
    "Level",
    "LevelFamily",
    "MultiLevelEnv",
    "Split",
    "build_split",
    "fingerprint_of",
    "make_level",
]
