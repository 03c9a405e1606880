"""Which code made a file: the git commit of the source tree, and whether the folders that decide the numbers held
uncommitted changes then (``results/`` and the docs decide none, so their changes do not count); and on what: the
libraries' versions and the CPU (:func:`machine_state`)."""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Sequence

__all__ = ["CODE_PATHS", "LIBRARIES", "SOURCE_REPO", "code_state", "continued_code_state", "git", "machine_state"]

#: The folders whose code decides a result: the env, the algorithms and the loop.
CODE_PATHS = ("envs", "modules", "platform")
#: The installed distributions whose versions :func:`machine_state` records: the ones that decide a run's numbers.
LIBRARIES = ("torch", "torchrl", "tensordict", "pybullet", "numpy", "gymnasium")
#: The repository this package was loaded from.
SOURCE_REPO = Path(__file__).resolve().parents[1]


def git(repo: str | os.PathLike, *args: str) -> subprocess.CompletedProcess:
    """``git -C repo args``; a missing ``git`` command or a hung call reads as a failed call (return code 127)."""
    try:
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=30,
                              check=False)
    except (OSError, subprocess.TimeoutExpired):
        return subprocess.CompletedProcess(["git", *args], 127, "", "")


def code_state(repo: str | os.PathLike = SOURCE_REPO, paths: Sequence[str] = CODE_PATHS) -> dict:
    """``{"commit": HEAD or None, "dirty": bool or None}`` of ``repo`` (``None``\\s outside a git checkout).
    ``dirty``: changed or new (not ignored) files under ``paths``, relative to the repository root."""
    head = git(repo, "rev-parse", "HEAD")
    if head.returncode != 0:
        return {"commit": None, "dirty": None}
    status = git(repo, "status", "--porcelain", "--", *paths)
    return {"commit": head.stdout.strip(), "dirty": bool(status.stdout.strip()) if status.returncode == 0 else None}


def continued_code_state(recorded: dict | None, repo: str | os.PathLike = SOURCE_REPO,
                         paths: Sequence[str] = CODE_PATHS) -> dict:
    """The code state of a run that started under ``recorded`` (empty: it starts now) and goes on in ``repo`` now:
    ``recorded`` itself while ``repo``'s code under ``paths`` is still that commit's, else ``recorded`` marked
    dirty (a run resumed on other code is not what its commit reproduces)."""
    now = code_state(repo, paths)
    if not recorded:
        return now
    if not recorded.get("commit") or recorded.get("dirty"):
        return dict(recorded)
    same = (now["commit"] is not None and not now["dirty"]
            and git(repo, "diff", "--quiet", recorded["commit"], "HEAD", "--", *paths).returncode == 0)
    return dict(recorded) if same else {**recorded, "dirty": True}


def machine_state(threads: int | None = None) -> dict:
    """``{"python", <library>: version, "cpu", "cpu_count", "threads"}``: what ran a file's numbers besides the code
    (a library missing from the environment reads ``None``)."""
    versions = {}
    for name in LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"python": platform.python_version(), **versions, "cpu": _cpu_model(), "cpu_count": os.cpu_count(),
            "threads": threads}


def _cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else what :func:`platform.processor` says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
