"""`coplanar peer` and `coplanar demo`: user mistakes are one sentence and exit status 2, not a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(60)


def coplanar(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "coplanar", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=50)


def test_bad_peer_id_is_one_sentence(tmp_path):
    r = coplanar("peer", "--id", "no spaces!", "--source", str(tmp_path), "--no-multicast")
    assert r.returncode == 2
    assert "peer id" in r.stderr and "Traceback" not in r.stderr


def test_missing_source_names_the_path(tmp_path):
    missing = tmp_path / "nowhere"
    r = coplanar("peer", "--id", "a", "--source", str(missing), "--no-multicast")
    assert r.returncode == 2
    assert str(missing) in r.stderr and "Traceback" not in r.stderr


def test_groundtruth_tracker_needs_groundtruth(tmp_path):
    (tmp_path / "rgb.txt").write_text("0.0 rgb/0.png\n")
    (tmp_path / "camera.yaml").write_text(
        "%YAML:1.0\nCamera.fx: 500.0\nCamera.fy: 500.0\nCamera.cx: 320.0\nCamera.cy: 240.0\n"
        "Camera.k1: 0.0\nCamera.k2: 0.0\nCamera.p1: 0.0\nCamera.p2: 0.0\nCamera.k3: 0.0\n"
        "Camera.width: 640\nCamera.height: 480\nCamera.fps: 30.0\n")
    r = coplanar("peer", "--id", "a", "--source", str(tmp_path), "--tracker", "groundtruth", "--no-multicast")
    assert r.returncode == 2
    assert "groundtruth.txt" in r.stderr and "Traceback" not in r.stderr


def test_demo_rejects_non_positive_duration(tmp_path):
    r = coplanar("demo", "--seconds", "0", "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache"))
    assert r.returncode == 2
    assert "--seconds" in r.stderr and "Traceback" not in r.stderr
