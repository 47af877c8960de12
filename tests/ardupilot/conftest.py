"""Tests against the real ArduPlane SITL (see tests/ardupilot/sitl.py and docs/ardupilot.md).

Tests marked ``arduplane`` fly the real autopilot; when its binary is not found they are skipped
with the reason. ``arduplanes`` is a factory fixture: ``arduplanes(homes, gcs_port=...)`` starts
instances (sysid 1..N) and every one it started is stopped, and its temp folder removed, at the end.
"""

import pytest

from .sitl import missing_reason, start_arduplanes

MARKER = "arduplane"


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        f"{MARKER}: flies the real ArduPlane SITL autopilot (skipped when its binary is absent)",
    )


def pytest_collection_modifyitems(config, items):
    reason = missing_reason()
    if reason is None:
        return
    skip = pytest.mark.skip(reason=reason)
    for item in items:
        if MARKER in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def arduplanes(tmp_path):
    """A factory: arduplanes(homes, *, gcs_port, speedup=10.0, **kw) -> ArduPlaneFleet (a list of
    started ArduPlaneSitl). Temp folders go under pytest's tmp_path; all are stopped at teardown."""
    reason = missing_reason()
    if reason is not None:
        pytest.skip(reason)
    fleets = []

    def start(homes, *, gcs_port, speedup=10.0, workdir_root=None, **kwargs):
        fleet = start_arduplanes(
            homes, gcs_port=gcs_port, speedup=speedup, workdir_root=workdir_root or tmp_path, **kwargs
        )
        fleets.append(fleet)
        return fleet

    yield start
    for fleet in fleets:
        fleet.stop()
