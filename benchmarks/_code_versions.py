"""Another commit's code beside today's: a git worktree of it, for the benchmarks that compare code versions
(``lineage_repro.py --reference-code``, ``step_speed.py --reference``). A script runs that code by putting the
worktree first on ``PYTHONPATH`` (same venv, same machine)."""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def reference_worktree(work: Path, rev: str) -> tuple[Path, str]:
    """A git worktree of ``rev`` under ``work`` (made once) and its full commit id."""
    full = subprocess.run(["git", "rev-parse", "--verify", f"{rev}^{{commit}}"], cwd=ROOT, capture_output=True,
                          text=True, check=False).stdout.strip()
    if not full:
        raise SystemExit(f"{rev!r} is not a commit of this repository: give a commit id, tag or branch")
    tree = work / f"code_{full[:12]}"
    if not (tree / "sb3_active").is_dir():
        subprocess.run(["git", "worktree", "add", "--detach", "--force", str(tree), full], cwd=ROOT, check=True,
                       capture_output=True)
    return tree, full
