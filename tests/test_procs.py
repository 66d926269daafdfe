"""shared/procs.py with real child processes."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from coplanar.shared.procs import stop_processes, wait_until

IGNORES_TERM = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); " \
    "time.sleep(60)"


def test_stop_processes_terminates_kills_one_ignoring_sigterm_and_skips_the_finished():
    polite = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    deaf = subprocess.Popen([sys.executable, "-c", IGNORES_TERM], stdout=subprocess.PIPE, text=True)
    done = subprocess.Popen([sys.executable, "-c", "pass"])
    done.wait(timeout=30)
    assert deaf.stdout.readline().strip() == "ready"  # its SIGTERM handler is in place
    t0 = time.monotonic()
    stop_processes([polite, deaf, done], timeout=1.0)
    assert polite.returncode == -signal.SIGTERM
    assert deaf.returncode == -signal.SIGKILL
    assert done.returncode == 0
    assert time.monotonic() - t0 < 10.0


def test_wait_until_returns_the_first_true_value_or_the_last_one():
    calls = []
    assert wait_until(lambda: calls.append(1) or (len(calls) >= 3 and "yes"), timeout=5.0, step=0.001) == "yes"
    assert len(calls) == 3
    assert wait_until(lambda: 0, timeout=0.05, step=0.01) == 0
