"""Shared fixtures: the real OpenCV sample data in /work/shared/data/real."""

from pathlib import Path

import pytest

REAL_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The real-data folder; a missing folder is a failure, never a skip."""
    if not REAL_DATA.is_dir():
        pytest.fail(
            f"real test data not found: looked for the folder {REAL_DATA} "
            "(tests/../../shared/data/real); restore it, these tests must not be skipped"
        )
    return REAL_DATA
