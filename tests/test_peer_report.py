"""PeerReport: the --stats-json file a peer writes, read back by attribute, with the keys it always had."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from coplanar.peer.report import AvatarRecord, NetworkSummary, PeerReport, PlaneChange, PoseRecord
from coplanar.shared.net import free_ports
from coplanar.shared.sim import render_room, room_spec

ROOT = Path(__file__).resolve().parents[1]

# Every key `coplanar peer --stats-json` has written since the stages were added (d2df4c1).
TOP = {"id", "room", "mode", "tracker", "source", "intrinsics", "frames", "dropped", "states", "source_stats",
       "wall_s", "fps", "scaled", "scale", "status", "anchored_frame", "plane", "network", "stages", "depth",
       "poses"}
PLANE = {"locked", "T_SP", "hull_xz", "inliers", "rms", "estimates", "relocks", "refines", "t_lock", "history",
         "frame", "shape"}
NETWORK = {"t_open", "latency_ms", "latency_ms_all", "interval_ms", "rejected", "rejected_by_sender",
           "poses_received", "hulls_published", "inbox_coalesced", "inbox_dropped", "events", "avatars",
           "consistent", "leader", "live", "seat", "n", "theta", "seats", "intersection"}
POSE = {"seq", "t", "frame", "frame_t", "state", "seat", "n", "theta", "scaled", "T_SC"}

T = [[1.0, 0.0, 0.0, 0.1], [0.0, 1.0, 0.0, 0.2], [0.0, 0.0, 1.0, 0.3], [0.0, 0.0, 0.0, 1.0]]


def _today() -> dict:
    """A stats file as the peer writes it, every part filled."""
    return {
        "id": "a", "room": "r", "mode": "collaboration", "tracker": "groundtruth", "source": "/rooms/a",
        "intrinsics": {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480, "fps": 30.0},
        "frames": 2, "dropped": 0, "states": {"init": 0, "ok": 2, "lost": 0}, "source_stats": {"kind": "recorded"},
        "wall_s": 1.5, "fps": 1.33, "scaled": True, "scale": 1.0,
        "status": {"reason": "ok", "detail": "metric and on its table (1.00 m² seen)"}, "anchored_frame": None,
        "plane": {"locked": True, "T_SP": T, "hull_xz": [[0, 0], [1, 0], [1, 1]], "inliers": 300, "rms": 0.002,
                  "estimates": 4, "relocks": 0, "refines": 1, "t_lock": 10.5,
                  "history": [{"t": 10.5, "T_SP": T, "event": "locked on the nearest well-supported plane"},
                              {"t": 11.0, "T_SP": None}],
                  "frame": "edges", "shape": "rectangle"},
        "network": {"t_open": 9.0, "latency_ms": {"b": {"n": 2, "p50": 1.0, "p90": 1.2, "p99": 1.3, "max": 1.3,
                                                         "mean": 1.1}},
                    "latency_ms_all": {"n": 2, "p50": 1.0, "p90": 1.2, "p99": 1.3, "max": 1.3, "mean": 1.1},
                    "interval_ms": {"b": {"n": 0}}, "rejected": 0, "rejected_by_sender": {}, "poses_received": 2,
                    "hulls_published": 1, "inbox_coalesced": 0, "inbox_dropped": 0,
                    "events": [{"t": 9.1, "kind": "alive", "peer": "b"},
                               {"t": 9.5, "kind": "intersection", "leader": "a", "epoch": 1, "members": ["a", "b"],
                                "area": 0.5}],
                    "avatars": [{"peer": "b", "t_sent": 10.0, "t_cb": 10.001, "t_recv": 10.002, "seq": 7,
                                 "theta": 0.0, "theta_sender": 3.14, "T_SC": T}],
                    "consistent": True, "leader": "a", "live": ["a", "b"], "seat": 0, "n": 2, "theta": 0.0,
                    "seats": {"a": 0, "b": 1},
                    "intersection": {"leader": "a", "epoch": 1, "members": ["a", "b"],
                                     "pts": [[0, 0], [1, 0], [1, 1]], "area": 0.5}},
        "stages": {"frames": 2, "process_cpu_ms_per_frame": 3.0, "cpu_ms": {"read": {"median": 1.0}},
                   "wall_ms": {"read": {"median": 1.0}}, "cpu_ms_per_frame": {"read": [1.0, 1.0]}},
        "depth": {"model": "m", "submitted": 2, "sent": 2, "replies": 2, "superseded": 0, "timeouts": 0, "late": 0,
                  "errors": 0, "rejected": 0, "lost": 0, "resent": 0, "by_worker": {"w": 2}},
        "poses": [{"seq": 1, "t": 10.0, "frame": 0, "frame_t": 0.0, "state": "ok", "seat": 0, "n": 2, "theta": 0.0,
                   "scaled": True, "T_SC": T},
                  {"seq": 2, "t": 10.03, "frame": 1, "frame_t": 0.033, "state": "lost", "seat": 0, "n": 2,
                   "theta": 0.0, "scaled": True, "T_SC": None}],
    }


def test_round_trip_keeps_every_key_and_value(tmp_path):
    d = _today()
    report = PeerReport.from_dict(d)
    assert report.to_dict() == d
    report.write(tmp_path / "sub" / "a.json")
    assert json.loads((tmp_path / "sub" / "a.json").read_text()) == d
    assert PeerReport.load(tmp_path / "sub" / "a.json") == report


def test_parts_are_typed():
    r = PeerReport.from_dict(_today())
    assert isinstance(r.network, NetworkSummary)
    assert isinstance(r.network.avatars[0], AvatarRecord) and r.network.avatars[0].theta_sender == 3.14
    assert r.network.avatars[0].T_SC_array.shape == (4, 4)
    assert [e["kind"] for e in r.network.events_of("intersection")] == ["intersection"]
    assert r.network.latency_ms["b"]["p50"] == 1.0
    assert r.network.intersection.polygon.shape == (3, 2)
    assert isinstance(r.plane.history[0], PlaneChange) and r.plane.history[1].event is None
    assert r.plane.T_SP_array[0, 3] == 0.1 and r.plane.hull.shape == (3, 2)
    assert isinstance(r.poses[0], PoseRecord) and r.poses[1].T_SC_array is None
    assert r.intrinsics.width == 640 and r.status.reason == "ok" and r.depth.by_worker == {"w": 2}
    assert r.stages.cpu_ms["read"]["median"] == 1.0


def test_a_file_from_before_loads():
    """A stats file as the peer wrote it before the stages, the source's counts, the status, the table's
    shape and the inbox counts (fd19f83 .. d2df4c1): missing parts at their defaults."""
    d = _today()
    for key in ("stages", "source_stats", "status", "anchored_frame"):
        del d[key]
    for key in ("frame", "shape", "history"):
        del d["plane"][key]
    for key in ("inbox_coalesced", "inbox_dropped", "consistent", "intersection"):
        del d["network"][key]
    del d["network"]["avatars"][0]["theta_sender"]
    r = PeerReport.from_dict(d)
    assert r.plane.history == [] and r.plane.shape is None and r.stages.frames == 0
    assert r.network.intersection is None and r.network.avatars[0].theta_sender is None
    assert r.poses[0].T_SC == T


def test_a_key_it_does_not_know_is_kept():
    d = _today()
    d["network"]["newer"] = {"x": 1}
    d["newer_top"] = 2
    d["poses"][0]["newer_pose"] = True
    assert PeerReport.from_dict(d).to_dict() == d


@pytest.mark.timeout(180)
def test_the_peer_writes_a_report_with_the_keys_it_always_had(tmp_path):
    room = render_room(room_spec("room-a", frames=30), ROOT / ".cache" / "coplanar" / "test-rooms" / "room-a-30")
    stats = tmp_path / "a.json"
    (port,) = free_ports(1)
    subprocess.run([sys.executable, "-m", "coplanar", "peer", "--id", "a", "--room", "report", "--source", str(room),
                    "--tracker", "groundtruth", "--frames", "30", "--stats-json", str(stats), "--no-multicast",
                    "--listen", f"tcp/127.0.0.1:{port}"], cwd=ROOT, check=True, timeout=150,
                   stdout=subprocess.DEVNULL)
    d = json.loads(stats.read_text())
    # The network's summary is the coordination loop's: it may grow, never lose a key.
    assert set(d) == TOP and set(d["plane"]) == PLANE and NETWORK <= set(d["network"])
    assert d["frames"] == 30 and len(d["poses"]) == 30 and set(d["poses"][0]) == POSE
    assert d["plane"]["locked"] and d["plane"]["history"] and "event" in d["plane"]["history"][0]
    assert PeerReport.from_dict(d).to_dict() == d
