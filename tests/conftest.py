"""Shared fixtures: the shipped model as a fresh spec (each test may edit its own copy)."""

from __future__ import annotations

import mujoco
import pytest

from twin.model import DEFAULT_MODEL, load_spec


@pytest.fixture
def spec() -> mujoco.MjSpec:
    """A freshly parsed spec of model/rotpend.xml."""
    return load_spec(DEFAULT_MODEL)
