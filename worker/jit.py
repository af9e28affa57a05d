"""numba for the measurer's inner loops (worker.jointfit, worker.edgefit): where compiled
functions are cached, and how they are compiled."""

from __future__ import annotations

import os
import tempfile


def _cache_dir() -> str:
    """Where the compiled functions are kept: NUMBA_CACHE_DIR (the systemd units give their state
    directory: the installed tree is read-only there), else beside this file, else the user's
    cache or the temporary directory, whichever can be written."""
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given:
        return given
    home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    for place in (
        os.path.join(os.path.dirname(os.path.abspath(__file__)), "__pycache__"),
        os.path.join(home, "topside", "numba"),
        os.path.join(tempfile.gettempdir(), f"topside-numba-{os.getuid()}"),
    ):
        try:
            os.makedirs(place, exist_ok=True)
        except OSError:
            continue
        if os.access(place, os.W_OK):
            return place
    return ""


os.environ["NUMBA_CACHE_DIR"] = _cache_dir()

import numba  # noqa: E402  (reads NUMBA_CACHE_DIR when imported)

# Nowhere to keep them: compiled again in every process (a few seconds), not cached.
jit = numba.njit(cache=bool(os.environ["NUMBA_CACHE_DIR"]), nogil=True)
