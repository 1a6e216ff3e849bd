"""Shared fixtures."""

from __future__ import annotations

import numpy as np
import pytest

from plant.geometry import Geometry


@pytest.fixture(scope="session")
def geometry() -> Geometry:
    return Geometry()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261212)
