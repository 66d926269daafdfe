"""Network camera streams as sources (issue 13), against an IP-camera app on 127.0.0.1.

`MjpegCamera` (tests/mjpeg_camera.py) serves a rendered room's frames as multipart JPEG in real
time, and can be stopped and restarted on its port. Against it: the source stamps frames on
arrival, drops the ones it was too late for and counts them, survives an outage and says so;
`coplanar track` reads a stream; and a real `coplanar peer` process keeps running through a 2 s
outage, reports it in its Status and log, resumes, and counts the gap in its stats.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from coplanar.shared import datasets
from coplanar.shared.errors import UserError
from coplanar.shared.net import free_ports, make_config, wait_listening
from coplanar.shared.procs import stop_processes, wait_until
from coplanar.shared.protocol import Status, key_status
from coplanar.shared.sim import render_room, room_spec
from tests.mjpeg_camera import MjpegCamera, jpegs

ROOT = Path(__file__).resolve().parents[1]
ROOM = "streamtest"

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def room():
    # The same render as test_network's room-a peer (cached, shared).
    return render_room(room_spec("room-a", frames=45), ROOT / ".cache" / "coplanar" / "test-rooms" / "room-a-45")


@pytest.fixture(scope="module")
def room_jpegs(room):
    return jpegs([f.image for f in datasets.open_source(room, with_depth=False)])


def test_stream_frames_are_stamped_on_arrival_and_late_ones_dropped_and_counted(room, room_jpegs):
    cam = MjpegCamera(room_jpegs, fps=20).start()
    try:
        with datasets.open_source(cam.url, room / "camera.yaml") as src:
            assert isinstance(src, datasets.StreamSource) and src.intrinsics.width == 640
            got = []
            for frame in src:
                got.append(frame)
                if len(got) == 3:
                    time.sleep(0.5)  # a consumer that is slow for a while: the camera has moved on
                if len(got) == 8:
                    break
            stats = src.stats()
    finally:
        cam.stop()
    assert all(f.image.shape == (480, 640, 3) for f in got)
    t = np.array([f.t for f in got])
    assert np.all(np.diff(t) > 0)
    # Frame 4 is the newest at the end of the pause, not the one after frame 3: about ten frames of
    # the pause were dropped, each counted, none queued (a queued one would be the next index, 0.05 s
    # on). The bounds leave two frame periods of slack: on a loaded box the camera's thread sends
    # fewer frames in the pause, and frame 3's stamp may fall a little after its arrival (0.449 s seen).
    assert got[3].index - got[2].index >= 4 and got[3].t - got[2].t >= 0.40
    assert stats["dropped_late"] >= 4
    assert stats["received"] - stats["delivered"] - stats["dropped_late"] in (0, 1)
    assert stats["outages"] == 0 and src.status() is None


def test_a_stream_that_drops_is_reconnected_and_the_outage_is_said_and_counted(room_jpegs):
    cam = MjpegCamera(room_jpegs, fps=20).start()
    idle: list[tuple[str, str] | None] = []
    stop = threading.Event()
    src = datasets.open_source(cam.url, needs_camera=False)
    try:
        frames = src.frames(stop, idle.append)
        before = [next(frames) for _ in range(5)]
        cam.stop()
        t_stop = time.monotonic()
        threading.Timer(2.0, cam.start).start()  # the same port, 2 s later
        last = before[-1]
        for after in frames:
            if after.t - last.t > 1.0:
                break
            last = after  # a frame that was on its way when the server stopped
        t_back = time.monotonic()
        stats = src.stats()
        stop.set()
        assert next(frames, None) is None, "the iterator ends once stop is set"
    finally:
        src.close()
        cam.stop()
    assert 1.9 <= t_back - t_stop <= 2.0 + datasets.RETRY_MAX_S + 1.0
    said = [w for w in idle if w is not None]
    assert said and all(reason == "source_lost" for reason, _ in said)
    assert f"stream {cam.url} sent nothing for" in said[-1][1] and "reconnecting" in said[-1][1]
    assert stats["outages"] == 1 and stats["reconnects"] == 1 and not stats["lost_now"]
    gap = stats["gaps"][0]
    assert gap["end"] == pytest.approx(after.t)
    assert 1.9 <= gap["s"] <= 2.0 + datasets.RETRY_MAX_S + 1.0 and gap["retries"] >= 2
    assert after.t - last.t == pytest.approx(gap["s"])
    assert cam.connections == 2


def test_stream_mistakes_are_one_sentence(room, room_jpegs, tmp_path):
    (port,) = free_ports(1)
    with pytest.raises(UserError, match=rf"stream http://127.0.0.1:{port}/video.mjpg could not be opened .*"
                                        r"check that the camera app is streaming"):
        datasets.open_source(f"http://127.0.0.1:{port}/video.mjpg", room / "camera.yaml")
    with pytest.raises(UserError, match="needs intrinsics.*coplanar calibrate"):
        datasets.open_source("rtsp://127.0.0.1:1/live", None)
    # A password in the address is never repeated (sentences go to logs and to the room's Status).
    with pytest.raises(UserError) as exc:
        datasets.open_source(f"rtsp://me:secret@127.0.0.1:{port}/live", room / "camera.yaml")
    assert "secret" not in str(exc.value) and "me:***@" in str(exc.value)
    # Frames of another size than the camera file's: its intrinsics are not this camera's.
    small = jpegs([cv2.resize(cv2.imdecode(np.frombuffer(room_jpegs[0], np.uint8), cv2.IMREAD_COLOR), (320, 240))])
    cam = MjpegCamera(small, fps=10).start()
    try:
        with pytest.raises(UserError, match="sends 320x240 frames but its camera file is for 640x480"):
            datasets.open_source(cam.url, room / "camera.yaml")
    finally:
        cam.stop()


def test_coplanar_track_reads_a_stream_until_ctrl_c_and_writes_the_run(room, room_jpegs, tmp_path):
    cam = MjpegCamera(room_jpegs, fps=15).start()
    out = tmp_path / "traj.txt"
    try:
        track = subprocess.Popen([sys.executable, "-m", "coplanar",
                                  "track", cam.url, "--camera", str(room / "camera.yaml"),
                                  "--no-calibration", "--out", str(out)],
                                 cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        assert wait_until(lambda: cam.connections >= 1, 30), "track never connected to the stream"
        time.sleep(3.0)
        track.send_signal(signal.SIGINT)
        _, err = track.communicate(timeout=60)
    finally:
        cam.stop()
    assert track.returncode == 0, err
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["frames"] >= 3 and out.is_file(), err
    assert f"{summary['frames']} frames" in err


def _subscribe_status(port: int):
    conf = make_config(mode="peer", connect=[f"tcp/127.0.0.1:{port}"], listen=[], multicast=False)
    session = zenoh.open(conf)
    got: list[tuple[float, Status]] = []
    lock = threading.Lock()

    def on_status(sample) -> None:
        status = Status.decode(sample.payload.to_bytes())
        with lock:
            got.append((time.monotonic(), status))

    sub = session.declare_subscriber(key_status(ROOM, "cam"), on_status)
    return session, sub, got, lock


def test_a_peer_on_a_stream_survives_a_2_s_outage_says_so_and_counts_it(room, room_jpegs, tmp_path):
    cam = MjpegCamera(room_jpegs, fps=15).start()
    (zport,) = free_ports(1)
    stats_path = tmp_path / "cam.json"
    peer = subprocess.Popen(
        [sys.executable, "-m", "coplanar", "peer", "--id", "cam", "--room", ROOM, "--source", cam.url,
         "--camera", str(room / "camera.yaml"), "--duration", "60", "--stats-json", str(stats_path),
         "--log-level", "INFO", "--no-multicast", "--listen", f"tcp/127.0.0.1:{zport}"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    session = sub = None
    try:
        assert wait_listening(zport, 30), "the peer never listened"
        session, sub, got, lock = _subscribe_status(zport)

        def reasons_since(t: float) -> list[str]:
            with lock:
                return [s.reason for when, s in got if when >= t]

        # Running on the stream: tracking-side reasons (never 'starting' or the source's) for 2 s.
        assert wait_until(lambda: any(r not in ("starting", "source_lost") for r in reasons_since(0)), 60), \
            f"no status from the running peer: {reasons_since(0)}"
        time.sleep(2.0)
        cam.stop()
        t_out = time.monotonic()
        assert wait_until(lambda: "source_lost" in reasons_since(t_out), 5.0), reasons_since(t_out)
        time.sleep(max(0.0, t_out + 2.0 - time.monotonic()))
        assert peer.poll() is None, "the peer ended during the outage"
        cam.start()
        t_back = time.monotonic()
        assert wait_until(lambda: any(r != "source_lost" for r in reasons_since(t_back)), 15.0), \
            "the peer never resumed after the stream came back"
        t_resumed = time.monotonic()
        time.sleep(1.5)
        peer.send_signal(signal.SIGTERM)
        _, err = peer.communicate(timeout=30)
    finally:
        if sub is not None:
            sub.undeclare()
        if session is not None:
            session.close()
        stop_processes([peer])
        cam.stop()
    assert peer.returncode == 0, err
    lost = [s for _, s in got if s.reason == "source_lost"]
    assert lost and all(s.state == "lost" and "sent nothing for" in s.detail for s in lost)
    # Logged once for the outage (the sentence's seconds change, the reason does not).
    assert err.count("sent nothing for") == 1, err
    assert "Traceback" not in err
    stats = json.loads(stats_path.read_text())
    src = stats["source_stats"]
    assert src["kind"] == "stream" and src["outages"] == 1 and src["reconnects"] == 1 and not src["lost_now"]
    gap = src["gaps"][0]
    assert 1.9 <= gap["s"] <= t_resumed - t_out + 0.5
    # Frames were tracked on both sides of the gap, and the peer took the newest ones, not a backlog.
    frame_t = np.array([r["frame_t"] for r in stats["poses"]])
    assert np.sum(frame_t <= gap["start"]) >= 5 and np.sum(frame_t >= gap["end"]) >= 5
    assert src["delivered"] == stats["frames"] or src["delivered"] == stats["frames"] + 1
    print(f"\noutage: stream stopped for 2 s; gap {gap['s']:.2f} s, {gap['retries']} retries, "
          f"status said source_lost {len(lost)} times, resumed {t_resumed - t_back:.2f} s after the restart; "
          f"{src['received']} frames received, {src['dropped_late']} dropped late, {stats['frames']} tracked")

