"""Shared fixtures: the shipped model as a fresh spec (each test may edit its own copy).

Tests marked ``slow`` are skipped unless selected with ``-m slow`` (or any -m expression naming it),
so the default ``pytest -q`` stays fast.

The tests run on the BLAS and numpy kernels the ``rotpend`` command pins (twin.reproducible), set
here before numpy loads; the subprocesses the tests start inherit them.
"""

from __future__ import annotations

from twin.reproducible import pin_kernels

pin_kernels()

import mujoco  # noqa: E402  (after pin_kernels: mujoco loads numpy)
import pytest  # noqa: E402

from twin.model import DEFAULT_MODEL, load_spec  # noqa: E402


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
