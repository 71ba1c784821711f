"""Level families and splits.

Importing this package registers the built-in families in ``ENVS``:
``gymnasium/cartpole-physics`` and ``gymnasium/frozenlake-maps``; ``gymnasium/seeds`` and
``gymnasium/params`` build levels over any registered gymnasium env. The Meta-World families
``metaworld/ml1-goals``, ``metaworld/ml1-hidden`` and ``metaworld/ml10``. The highway-env
families ``highway/highway``, ``highway/merge``, ``highway/roundabout`` and
``highway/intersection``. Optional backends (highway-env, metaworld) are never imported here.
The test families (``fake/*``) register only when ``harness.envs.fixtures`` is loaded as a
plugin.

Example::

    from harness.envs import build_split
    split = build_split("gymnasium/cartpole-physics", split="extrapolation",
                        train_levels=16, test_levels=16, seed=0)
    env = split.make_env(split.test[0])
"""

# Imported for their side effect: each module registers its family in ENVS.
from harness.envs import cartpole, frozenlake  # noqa: F401
from harness.envs import highway  # noqa: F401  (highway_env itself is imported lazily)
from harness.envs import metaworld  # noqa: F401
from harness.envs import registered  # noqa: F401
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
