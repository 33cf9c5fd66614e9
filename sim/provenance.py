"""Which code made a result: the package's version and, when it runs from a git checkout, the
commit and a fingerprint of any uncommitted changes, so that results of two codes are never
mixed unawares (a sweep resumed after an edit, a report over runs of several commits)."""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import subprocess
from pathlib import Path

PACKAGE = "gbpswarm"
SOURCE_ROOT = Path(__file__).resolve().parent.parent


@functools.cache
def code_version() -> dict:
    """{"version", "commit", "uncommitted"}: the installed package's version; the checkout's
    commit, or None outside a git checkout; a short hash of the uncommitted changes to tracked
    files, or None when there are none (or no checkout)."""
    try:
        version = importlib.metadata.version(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        version = None
    commit = _git("rev-parse", "HEAD")
    uncommitted = None
    if commit is not None:
        diff = _git("diff", "HEAD", "--no-color", "--no-ext-diff", strip=False)
        if diff:
            uncommitted = hashlib.sha256(diff.encode()).hexdigest()[:12]
    return {"version": version, "commit": commit, "uncommitted": uncommitted}


def describe(code: dict | None) -> str:
    """One line for people: version, short commit, and whether the tree had changes."""
    if not code:
        return "code not recorded (made before runs recorded their code)"
    text = f"{PACKAGE} {code.get('version') or '(version unknown)'}"
    commit = code.get("commit")
    if commit:
        text += f" at commit {commit[:10]}"
        text += f" with uncommitted changes {code['uncommitted']}" if code.get("uncommitted") else ""
    else:
        text += ", not from a git checkout"
    return text


def _git(*arguments: str, strip: bool = True) -> str | None:
    """Output of a git command in the source tree, or None when it is not a checkout of its own
    (an installed package inside someone else's repository counts as none) or git is missing."""
    try:
        top = subprocess.run(
            ["git", "-C", str(SOURCE_ROOT), "rev-parse", "--show-toplevel"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()
        if Path(top).resolve() != SOURCE_ROOT:
            return None
        out = subprocess.run(
            ["git", "-C", str(SOURCE_ROOT), *arguments], capture_output=True, text=True, timeout=30, check=True
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return out.strip() if strip else out
