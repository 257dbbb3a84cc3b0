"""Every test session gets its own user cache directory (the Kalman tuning cache,
estimators/kalman.py): results never depend on what an earlier session left in ~/.cache,
and the tests write nothing there. Services the tests start inherit it."""

from __future__ import annotations

import os
import tempfile


def pytest_configure(config):
    os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="toatrack-test-cache-")
