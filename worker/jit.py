"""numba for the measurer's inner loops (worker.jointfit, worker.edgefit): where compiled
functions are cached, and how they are compiled."""

from __future__ import annotations

import hashlib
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


def _keyed(folder: str) -> str:
    """A folder of its own for this file's options: numba keys its cache by each compiled
    function's own source file, so compiled code would outlive a change made here."""
    if not folder:
        return folder
    with open(__file__, "rb") as fh:
        key = f"topside-{hashlib.sha256(fh.read()).hexdigest()[:12]}"
    if os.path.basename(os.path.normpath(folder)) == key:  # a child process: set here already
        return folder
    return os.path.join(folder, key)


os.environ["NUMBA_CACHE_DIR"] = _keyed(_cache_dir())

import numba  # noqa: E402  (reads NUMBA_CACHE_DIR when imported)

# Nowhere to keep them: compiled again in every process (a few seconds), not cached.
# error_model "numpy": a division by zero gives inf or nan, as in numpy, never an exception.
jit = numba.njit(cache=bool(os.environ["NUMBA_CACHE_DIR"]), nogil=True, error_model="numpy")


def cached() -> bool:
    """Whether compiled code is in the cache folder (of this file's options) already."""
    folder = os.environ["NUMBA_CACHE_DIR"]
    if not folder or not os.path.isdir(folder):
        return False
    return any(name.endswith(".nbi") for _, _, files in os.walk(folder) for name in files)
