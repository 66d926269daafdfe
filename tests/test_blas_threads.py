"""coplanar starts numpy with one BLAS thread (coplanar/__init__.py): OpenBLAS's idle threads spin
between calls, and cost a 30 Hz ground-truth peer more CPU than its work (bench/bench_peer.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# A product big enough that OpenBLAS splits it over its threads when it has more than one; then
# the interpreter's threads are counted (Linux: one entry per thread in /proc/self/task).
PROBE = ("import os, sys; {first}import numpy as np; a = np.ones((600, 600)); a @ a; "
         "print(len(os.listdir('/proc/self/task')), os.environ.get('OPENBLAS_NUM_THREADS'))")


def _threads(first: str, env: dict) -> tuple[int, str]:
    out = subprocess.run([sys.executable, "-c", PROBE.format(first=first)], cwd=ROOT, env=env, check=True,
                         capture_output=True, text=True, timeout=60).stdout.split()
    return int(out[0]), out[1]


@pytest.mark.skipif(not Path("/proc/self/task").is_dir() or (os.cpu_count() or 1) < 2,
                    reason="counts threads in /proc; a 1-core machine runs OpenBLAS on one thread anyway")
def test_coplanar_first_means_one_blas_thread_and_the_users_choice_wins():
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    plain, _ = _threads("", env)
    assert plain > 1  # numpy alone starts OpenBLAS threads here: the check below can fail
    threads, value = _threads("import coplanar; ", env)
    assert (threads, value) == (1, "1")
    threads, value = _threads("import coplanar; ", {**env, "OPENBLAS_NUM_THREADS": "2"})
    assert value == "2" and threads == 2
