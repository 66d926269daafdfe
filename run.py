#!/usr/bin/env python3
"""Quick start with nothing but Python >= 3.11: `python3 run.py demo` and `python3 run.py test`.

Creates `.venv/` beside this file on first use (and again when pyproject.toml changes),
installs the project with its test extra, then runs the demo, the tests, or any
`coplanar` subcommand (`python3 run.py peer --help`).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PY = BIN / ("python.exe" if os.name == "nt" else "python")
STAMP = VENV / ".coplanar-installed"


def _pyproject_hash() -> str:
    return hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()


def bootstrap() -> None:
    if sys.version_info < (3, 11):  # noqa: UP036 -- run.py runs under whatever python3 the user has
        sys.exit(f"coplanar needs Python >= 3.11; this is {sys.version.split()[0]}. Run it with python3.11 or newer.")
    if not PY.exists():
        print(f"[run.py] creating a virtual environment in {VENV}", file=sys.stderr)
        venv.EnvBuilder(with_pip=True).create(VENV)
    if not STAMP.exists() or STAMP.read_text() != _pyproject_hash():
        print("[run.py] installing coplanar and its test tools (first run only)", file=sys.stderr)
        subprocess.run([str(PY), "-m", "pip", "install", "-q", "--upgrade", "pip"], check=True)
        subprocess.run([str(PY), "-m", "pip", "install", "-q", "-e", f"{ROOT}[test]"], check=True)
        STAMP.write_text(_pyproject_hash())


def main(argv: list[str]) -> int:
    bootstrap()
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0
    if argv[0] == "setup":
        return 0
    if argv[0] == "test":
        # The README's test command: the whole pytest suite (extra args go to pytest).
        return subprocess.call([str(PY), "-m", "pytest", *argv[1:]], cwd=ROOT)
    if argv[0] == "lint":
        return subprocess.call([str(PY), "-m", "ruff", "check", "."], cwd=ROOT)
    return subprocess.call([str(BIN / "coplanar"), *argv], cwd=ROOT)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
