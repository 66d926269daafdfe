"""An older revision of this repository, for the benches' before/after runs (`--baseline REV`)."""

from __future__ import annotations

import io
import subprocess
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tree_at(rev: str, into: Path, *paths: str) -> None:
    """REV's files (all of them, or those under `paths`) extracted into `into`; one sentence if git
    cannot give them."""
    res = subprocess.run(["git", "-C", str(ROOT), "archive", rev, *paths], capture_output=True)
    if res.returncode != 0:
        msg = res.stderr.decode(errors="replace").strip().splitlines()[-1:] or ["git archive failed"]
        what = " and ".join(paths) or "the tree"
        raise SystemExit(f"cannot read {what} at {rev!r} ({msg[0]}); give a commit of this repository")
    with tarfile.open(fileobj=io.BytesIO(res.stdout)) as tar:
        tar.extractall(into, filter="data")


def short_rev(rev: str) -> str:
    """REV's short commit name (REV itself when git does not know it)."""
    out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], capture_output=True, text=True)
    return out.stdout.strip() or rev
