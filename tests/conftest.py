"""Shared fixtures: where the real Gazebo worlds are, and whether Debian's octomap-tools exist."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def worlds_dir() -> Path:
    """``$OCTOPILOT_WORLDS``, defaulting to ``../shared/worlds`` beside the repository."""
    return Path(os.environ.get("OCTOPILOT_WORLDS", REPO.parent / "shared" / "worlds")).resolve()


@pytest.fixture(scope="session")
def shared_worlds() -> Path:
    d = worlds_dir()
    if not d.is_dir():
        pytest.skip(f"real Gazebo worlds not found at {d} (set OCTOPILOT_WORLDS)")
    return d


@pytest.fixture(scope="session")
def octomap_tools() -> dict[str, str]:
    tools = {name: shutil.which(name) for name in ("convert_octree", "compare_octrees")}
    missing = [n for n, p in tools.items() if p is None]
    if missing:
        pytest.skip(f"Debian octomap-tools not installed ({', '.join(missing)} missing)")
    return tools  # type: ignore[return-value]
