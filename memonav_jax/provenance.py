"""Which code produced a result: the git commit recorded next to evaluation figures."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

COMMIT_ENV = "MEMONAV_COMMIT"  # set it where the code runs from a copy without its .git


def code_commit() -> str | None:
    """The commit of the running code: `$MEMONAV_COMMIT` when set, else `git rev-parse HEAD` of the
    checkout holding this package, with "-dirty" when tracked files differ from it; None when
    neither is available."""
    given = os.environ.get(COMMIT_ENV, "").strip()
    if given:
        return given
    root = Path(__file__).resolve().parent.parent
    try:
        head = _git(root, "rev-parse", "HEAD")
        dirty = _git(root, "status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError, subprocess.TimeoutExpired):
        return None
    return head + ("-dirty" if dirty else "")


def _git(root: Path, *args: str) -> str:
    done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, check=True, timeout=10)
    return done.stdout.strip()
