"""Where a figure came from: the git revision (read from ``.git``, no git process) and the CPU.

Kept free of numpy so that :mod:`solenoid_bench._script` can use it before a benchmark script
sets its threading environment and imports numpy itself.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def git_revision(repo: Path = REPO) -> str:
    """HEAD's commit read from ``.git`` (works without a git binary and runs no process).

    In a linked worktree ``.git`` is a file naming the worktree's own git directory (which holds
    ``HEAD``); branches and ``packed-refs`` live in the main repository's, named by ``commondir``.
    """
    git = repo / ".git"
    try:
        if git.is_file():
            git = (repo / git.read_text().strip().removeprefix("gitdir:").strip()).resolve()
        common = git
        if (git / "commondir").exists():
            common = (git / (git / "commondir").read_text().strip()).resolve()
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        for loose in (git / ref, common / ref):
            if loose.exists():
                return loose.read_text().strip()
        packed = common / "packed-refs"
        if packed.exists():
            for line in packed.read_text().splitlines():
                if line.endswith(" " + ref):
                    return line.split()[0]
        return f"unborn ({ref})"
    except OSError:
        return "unknown"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def pin_to_one_core() -> int | None:
    """Run on a single CPU so a figure is per core; returns the CPU (None where affinity is not supported).

    Stays on the CPU the scheduler already chose (it picked a quiet one) rather than CPU 0.
    """
    if not hasattr(os, "sched_setaffinity"):
        return None
    try:
        cpu = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[36])
    except (OSError, IndexError, ValueError):
        cpu = min(os.sched_getaffinity(0))
    if cpu not in os.sched_getaffinity(0):
        cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu
