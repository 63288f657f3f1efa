"""A git that reads no user or system configuration, for the tests of the scripts that commit (shared helpers)."""
from __future__ import annotations

import subprocess
from pathlib import Path

GIT_ENV = {"PATH": "/usr/bin:/bin", "HOME": "/nonexistent", "GIT_CONFIG_NOSYSTEM": "1",
           "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.invalid",
           "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@example.invalid"}


def git(repo: Path, *args: str) -> str:
    """Run git in ``repo`` (raises on failure) and return its stdout."""
    return subprocess.run(["git", *args], cwd=repo, env=GIT_ENV, check=True, capture_output=True,
                          text=True).stdout


def commit_all(repo: Path, message: str = "start") -> None:
    """``repo`` becomes a git checkout on branch main whose one commit holds everything not ignored."""
    git(repo, "init", "-q", "-b", "main")
    git(repo, "add", "-A")
    git(repo, "commit", "-qm", message)
