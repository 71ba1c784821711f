"""Bellwether's test families, loaded only as a plugin: ``fake/corridor``,
``fake/entity-corridor``, ``fake/point-reach`` (continuous actions) and ``fake/faulty``
(injected faults).

They are fixtures of Bellwether's own tests, not user components: ``bellwether list`` does not
show them and a suite cannot use them unless this module is loaded, as ``tests/conftest.py``
does with ``BELLWETHER_PLUGINS=harness.envs.fixtures`` (which the processes it starts, and
their run workers, inherit). They are versioned with Bellwether, so their runs' ids hold no
plugin identity.
"""

# Imported for their side effect: each module registers its family in ENVS.
from harness.envs import fake, fake_continuous, fake_entities, fake_faulty  # noqa: F401

__all__ = ["fake", "fake_continuous", "fake_entities", "fake_faulty"]
