"""Shared fixtures. Tests that need ../shared/data use ``shared_data`` and skip with a
reason when it is absent; ``RIDE_VO_SHARED_DATA`` points elsewhere (CI sets it)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    return Path(os.environ.get("RIDE_VO_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    d = shared_data_dir()
    if not d.is_dir():
        pytest.skip(f"real data folder {d} is absent (set RIDE_VO_SHARED_DATA)")
    return d


@pytest.fixture(scope="session")
def scared_d9(shared_data: Path) -> Path:
    d = shared_data / "scared_d9_640"
    if not (d / "left").is_dir():
        pytest.skip(f"{d} is absent")
    return d
