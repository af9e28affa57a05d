"""Running the real `topside` command line in a subprocess, as a user would."""

import os
import subprocess
import sys
from pathlib import Path


def topside(*args, cwd: Path | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
    """`topside ARGS...` (python -m console.cli), output captured as text."""
    return subprocess.run(
        [sys.executable, "-m", "console.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        env={**os.environ, **env} if env else None,
    )
