"""Shared fixtures, and a fresh numba cache for the session.

numba's on-disk cache notices edits to a kernel's own file but not to the
files it calls into, so a test run could pass on stale compiled code. Each
session therefore compiles into a new folder (about 15 s), unless
NUMBA_CACHE_DIR is set already (the SocketCAN VM sets its own, which lives
only as long as the clone).
"""

from __future__ import annotations

import os
import tempfile

_FRESH_CACHE = None
if "NUMBA_CACHE_DIR" not in os.environ:
    _FRESH_CACHE = os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="hvsc-test-numba-")


def pytest_sessionfinish(session, exitstatus):  # noqa: ARG001
    """Remove the session's compiled kernels (xdist workers share the folder)."""
    import shutil

    if _FRESH_CACHE and not hasattr(session.config, "workerinput"):
        shutil.rmtree(_FRESH_CACHE, ignore_errors=True)


import numpy as np  # noqa: E402
import pytest  # noqa: E402

from plant.geometry import Geometry  # noqa: E402


@pytest.fixture(scope="session")
def geometry() -> Geometry:
    return Geometry()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261212)
