"""Shared fixtures: the reference task geometry and a second, offset one.

Files are located relative to the repository root (this file's parent's parent), so the
tests do not depend on the working directory.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from pbd.task.geometry import TaskGeometry, load_task

ROOT = Path(__file__).resolve().parent.parent
TASK_DIR = ROOT / "config" / "tasks"
REFERENCE_TASK_FILE = TASK_DIR / "spindle.toml"
OFFSET_TASK_FILE = TASK_DIR / "spindle_offset.toml"


def load_raw(path: Path) -> dict:
    """The task file as plain TOML data (for oracles that must not go through the loader)."""
    with path.open("rb") as fh:
        return tomllib.load(fh)


@pytest.fixture(scope="session")
def task() -> TaskGeometry:
    """The reference geometry of ../shared/spec/task-geometry.md."""
    return load_task(REFERENCE_TASK_FILE)


@pytest.fixture(scope="session")
def offset_task() -> TaskGeometry:
    """A second geometry: top rebate offset, wider rebates, a wider spindle."""
    return load_task(OFFSET_TASK_FILE)


@pytest.fixture(scope="session")
def raw_task() -> dict:
    return load_raw(REFERENCE_TASK_FILE)


@pytest.fixture(scope="session")
def raw_offset_task() -> dict:
    return load_raw(OFFSET_TASK_FILE)
