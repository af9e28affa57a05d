"""Stores for tests: copied whole."""

import sqlite3
from contextlib import closing
from pathlib import Path


def copy_store(source: Path, target: Path) -> Path:
    """A store copied whole, its WAL too (SQLite's backup): the file alone may lack the rows
    still in the WAL beside it."""
    with closing(sqlite3.connect(source)) as src, closing(sqlite3.connect(target)) as dst:
        src.backup(dst)
    return target
