"""`coplanar demo` end to end on short rooms with the groundtruth tracker (the SLAM run is the real demo)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(300)


def test_demo_writes_report_picture_and_videos(tmp_path):
    out = tmp_path / "demo"
    # The same cache as tests/test_network.py: 45-frame rooms are rendered once for both.
    cache = ROOT / ".cache" / "coplanar" / "test-rooms"
    r = subprocess.run([sys.executable, "-m", "coplanar", "demo", "--tracker", "groundtruth", "--seconds", "3",
                        "--shared-seconds", "3", "--max-seconds", "30", "--frames", "45", "--out", str(out),
                        "--cache", str(cache)],
                       cwd=ROOT, capture_output=True, text=True, timeout=280)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "avatar error of every other user" in r.stdout
    report = json.loads((out / "report.json").read_text())
    rows = report["rows"]
    assert set(rows) == {"alice", "bob", "carol"}
    for user, row in rows.items():
        assert row["normal_error_deg"] < 0.5
        assert row["hull_iou"] > 0.2
        assert row["intersection_members"] == ["alice", "bob", "carol"]
        assert row["intersection_iou"] > 0.2
        others = {"alice", "bob", "carol"} - {user}
        assert set(row["avatars"]) == others
        for err in row["avatars"].values():
            assert err["pos_cm_p95"] < 1.0 and err["rot_deg_p95"] < 1.0
    # One leader, one intersection: every user holds the same area.
    assert len({round(row["intersection_area"], 9) for row in rows.values()}) == 1
    assert (out / "topdown.png").stat().st_size > 10_000
    for user in rows:
        assert (out / f"{user}_ar.mp4").stat().st_size > 10_000
    assert "demo: [" in r.stderr  # progress lines while it runs
