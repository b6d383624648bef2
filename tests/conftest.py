"""Shared test fixtures. The hal.Arm contract suite's backend registry is in tests/contract/conftest.py."""

from __future__ import annotations

import pytest

from robots.catalogue import get_robot
from robots.description import RobotDescription


@pytest.fixture
def puma560() -> RobotDescription:
    """The Puma 560 description from the catalogue."""
    return get_robot("puma560")
