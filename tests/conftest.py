"""Shared fixtures: the shipped model as a fresh spec (each test may edit its own copy).

Tests marked ``slow`` are skipped unless selected with ``-m slow`` (or any -m expression naming it),
so the default ``pytest -q`` stays fast.
"""

from __future__ import annotations

import mujoco
import pytest

from twin.model import DEFAULT_MODEL, load_spec


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if "slow" in (config.getoption("-m") or ""):
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def spec() -> mujoco.MjSpec:
    """A freshly parsed spec of model/rotpend.xml."""
    return load_spec(DEFAULT_MODEL)
