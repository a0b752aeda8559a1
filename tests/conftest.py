from __future__ import annotations

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("ci", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("ci")


@pytest.fixture
def pg(tmp_path):
    """The children of an integration test: stopped and reaped in ``finally``, and none left behind."""
    from deploy.procs import ProcessGroup

    from .zharness import leftovers

    group = ProcessGroup(tmp_path / "logs")
    try:
        yield group
    finally:
        group.stop_all(grace=3)
        assert leftovers(str(tmp_path)) == [], "a child process was left behind"
