"""Shared fixtures: the repository root and the packaged paper scenario (loaded once)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository's top folder (holds pyproject.toml)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def paper_scenario():
    """``load_scenario("paper")``: Section 5 of Huang et al. 2020 as validated data."""
    from flightstack.scenario import load_scenario

    return load_scenario("paper")
