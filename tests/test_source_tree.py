"""A second source tree first on the path brings all of its own code, not the installed checkout's.

The editable install maps `coplanar.peer` & co. to the checkout it was made from. A bench's
baseline revision (`bench_peer.py --baseline REV`: a copy of REV's tree on PYTHONPATH) or a
second clone must still run its own peer/ and shared/, not this checkout's with its own
coplanar/ on top: that mix measured this checkout against itself and said "baseline".
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_tree_on_the_path_imports_its_own_subpackages(tmp_path):
    tree = tmp_path / "tree"
    for folder in ("coplanar", "peer", "shared"):
        shutil.copytree(ROOT / folder, tree / folder, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tree / "pyproject.toml")
    code = ("import coplanar, coplanar.peer.marker, coplanar.peer.slam.tracking, coplanar.shared.geometry\n"
            "for m in (coplanar, coplanar.peer.marker, coplanar.peer.slam.tracking, coplanar.shared.geometry):\n"
            "    print(m.__file__)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env={"PYTHONPATH": str(tree)},
                         capture_output=True, text=True, timeout=120, check=True).stdout.split()
    assert len(out) == 4
    assert all(Path(f).resolve().is_relative_to(tree.resolve()) for f in out), out
    # And from this checkout, this checkout's.
    here = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          check=True).stdout.split()
    assert all(Path(f).resolve().is_relative_to(ROOT) for f in here), here
