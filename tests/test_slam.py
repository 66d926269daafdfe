"""Monocular SLAM on short rendered sequences: initialisation, tracking, local BA,
relocalisation after a blackout, scale application, and the `track` command's errors."""

import argparse
import json
import shutil

import cv2
import numpy as np
import pytest

from coplanar.peer import track as track_cmd
from coplanar.peer.slam import Settings, System
from coplanar.shared.datasets import open_source, read_groundtruth
from coplanar.shared.errors import UserError
from coplanar.shared.metrics import evaluate
from coplanar.shared.sim import render_room, room_spec

N_BEFORE = 60  # frames tracked before the blackout
N_BLACK = 30  # one second of black frames
N_AFTER = 30  # frames after the picture returns (the camera kept moving meanwhile)


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "orbit"
    spec = room_spec("room-a", trajectory="orbit", frames=N_BEFORE + N_BLACK + N_AFTER, seed=1)
    return render_room(spec, out)


@pytest.fixture(scope="module")
def run(orbit):
    """One pass: 60 frames, 30 black frames, then the sequence resumes where the camera is."""
    src = open_source(orbit)
    frames = list(src)
    system = System(src.intrinsics, Settings(threaded_mapping=False))
    black = np.zeros_like(frames[0].image)
    results, stamps = [], []
    try:
        for i, fr in enumerate(frames):
            image = black if N_BEFORE <= i < N_BEFORE + N_BLACK else fr.image
            results.append(system.track(image, fr.t))
            stamps.append(fr.t)
    finally:
        system.close()
    gt_t, gt = read_groundtruth(orbit / "groundtruth.txt")
    return {"system": system, "results": results, "t": np.asarray(stamps), "gt_t": gt_t, "gt": gt,
            "frames": frames}


def tracked(run, lo, hi):
    res = run["results"][lo:hi]
    keep = [i for i, r in enumerate(res) if r.state == "ok"]
    return run["t"][lo:hi][keep], np.stack([res[i].T_SC for i in keep])


def test_initialises_quickly_and_never_loses_a_textured_orbit(run):
    states = [r.state for r in run["results"][:N_BEFORE]]
    first_ok = states.index("ok")
    assert first_ok < 50  # frames; the initialiser waits for 3° of parallax
    assert set(states[:first_ok]) == {"init"}
    assert all(s == "ok" for s in states[first_ok:])


def test_tracking_error_after_sim3_alignment(run):
    t, T = tracked(run, 0, N_BEFORE)
    ev = evaluate(run["gt_t"], run["gt"], t, T, align="sim3")
    assert ev.ate.rmse < 0.01  # metres, after Sim(3) alignment
    assert ev.rpe_rot.rmse < 0.3  # degrees per frame
    assert ev.rpe_trans.rmse < 0.003  # metres per frame


def test_local_mapping_adds_keyframes_and_runs_bundle_adjustment(run):
    system = run["system"]
    assert system.n_keyframes >= 4
    assert system.mapper.ba_runs >= 2
    assert system.n_points > 500


def test_track_result_pairs_points_with_their_keypoints(run, orbit):
    r = run["results"][N_BEFORE - 1]
    assert r.points_S.shape == (len(r.keypoints), 3) and len(r.keypoints) > 100
    assert r.descriptors.shape == (len(r.keypoints), 32)
    # Each map point projects onto its keypoint with the frame's pose.
    T_CS = np.linalg.inv(r.T_SC)
    Xc = r.points_S @ T_CS[:3, :3].T + T_CS[:3, 3]
    K = run["system"].K
    uv = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
    assert np.median(np.linalg.norm(uv - r.keypoints, axis=1)) < 1.5


def test_black_frames_are_lost_then_relocalised_into_the_same_map(run):
    res = run["results"]
    assert all(r.state == "lost" and r.T_SC is None for r in res[N_BEFORE:N_BEFORE + N_BLACK])
    after = [r.state for r in res[N_BEFORE + N_BLACK:]]
    assert "ok" in after[:10], after[:10]
    back = N_BEFORE + N_BLACK + after.index("ok")
    assert all(s == "ok" for s in after[after.index("ok"):])
    # Same map, same frame: one similarity aligns the poses from before and after the blackout.
    t0, T0 = tracked(run, 0, N_BEFORE)
    t1, T1 = tracked(run, back, len(res))
    ev = evaluate(run["gt_t"], run["gt"], np.r_[t0, t1], np.concatenate([T0, T1]), align="sim3")
    assert ev.ate.rmse < 0.01


def test_hostile_frames_never_crash_the_tracker(orbit):
    """Sensor noise (a covered lens in the dark), a flat grey frame, a magnified crop (a sudden
    zoom) and an upside-down view, at the two-view start and while tracking: each is a state,
    never an exception, and the real frames are tracked again after them. Noise right after the
    first frame raised IndexError in the brute-force matching (no descriptor under its
    threshold), and a peer's tracker with it."""
    src = open_source(orbit)
    frames = list(src)
    first = frames[0].image
    h, w = first.shape[:2]
    # Seed 3: no descriptor of it within 50 bits of the first frame's (the nearest is 60).
    noise = np.random.default_rng(3).integers(0, 256, first.shape, dtype=np.uint8)
    flat = np.full_like(first, 128)

    def zoomed(i):
        return cv2.resize(frames[i].image[: h // 8, : w // 8], (w, h))

    hostile = {1: noise, 2: flat, 3: zoomed(3), 4: frames[4].image[::-1].copy(),
               75: noise, 76: zoomed(76), 77: flat, 78: frames[78].image[::-1].copy(), 79: noise}
    system = System(src.intrinsics, Settings(threaded_mapping=False))
    try:
        states = [system.track(hostile.get(i, fr.image), fr.t).state for i, fr in enumerate(frames)]
    finally:
        system.close()
    assert states[:5] == ["init"] * 5
    assert "ok" in states[5:60]
    assert "ok" not in states[75:80], states[75:80]  # no pose from a picture of nothing in the map
    assert states[-20:] == ["ok"] * 20, states[70:]


def test_apply_scale_rescales_map_and_later_poses(orbit):
    src = open_source(orbit)
    frames = list(src)[:61]
    system = System(src.intrinsics, Settings(threaded_mapping=False))
    try:
        for fr in frames[:60]:
            before = system.track(fr.image, fr.t)
        assert before.state == "ok"
        ids = set(before.point_ids.tolist())
        system.apply_scale(2.5)
        after = system.track(frames[60].image, frames[60].t)
        assert after.state == "ok" and after.scaled
        common = [i for i, p in enumerate(after.point_ids) if p in ids]
        assert len(common) > 50
        pos_before = {p: x for p, x in zip(before.point_ids, before.points_S, strict=True)}
        ratio = [np.linalg.norm(after.points_S[i]) / np.linalg.norm(pos_before[after.point_ids[i]])
                 for i in common]
        assert abs(np.median(ratio) - 2.5) < 0.05
        # The camera moved one frame (millimetres in SLAM units): its position scaled too.
        assert np.linalg.norm(after.T_SC[:3, 3] / 2.5 - before.T_SC[:3, 3]) < 0.01
        # A later correction composes with the first (a refined calibration).
        system.apply_scale(1.1)
        assert system.scale == pytest.approx(2.75)
        with pytest.raises(ValueError):
            system.apply_scale(-1.0)
    finally:
        system.close()


class _HeldMapping:
    """Holds the mapping thread inside its next keyframe until released (a real thread,
    stopped at a real step), so a test can act while a keyframe is in hand."""

    def __init__(self, mapper):
        import threading

        self.mapper = mapper
        self.entered = threading.Event()
        self.release = threading.Event()
        self._orig = mapper._process_new_keyframe

        def held(kf, kp_idx, pids):
            self.entered.set()
            self.release.wait(30)
            return self._orig(kf, kp_idx, pids)

        mapper._process_new_keyframe = held


def test_idle_is_never_reported_with_a_keyframe_in_hand(orbit):
    src = open_source(orbit)
    system = System(src.intrinsics)
    try:
        for fr in list(src)[:60]:
            system.track(fr.image, fr.t)
        assert system.mapper.wait_idle(30) and system.map.keyframes
        hold = _HeldMapping(system.mapper)
        kf = system.map.keyframes[max(system.map.keyframes)]
        system.mapper.insert(kf, np.zeros(0, np.int64), np.zeros(0, np.int64))
        assert hold.entered.wait(10)
        # Taken off the queue (empty) but not processed: not idle.
        assert system.mapper.queue.empty()
        assert not system.mapper.idle() and system.mapper.busy
        hold.release.set()
        assert system.mapper.wait_idle(30) and system.mapper.idle()
    finally:
        system.close()


def test_scale_applied_with_keyframes_queued_and_in_hand_lands_in_one_scale(orbit):
    """Issue 18.1: a keyframe queued or in hand when the scale changes must not join the map
    in the old units; every keyframe pose and map point ends in one scale."""
    import threading

    src = open_source(orbit)
    frames = list(src)[:90]
    system = System(src.intrinsics)
    try:
        for fr in frames[:60]:
            system.track(fr.image, fr.t)
        assert system.mapper.wait_idle(30)
        hold = _HeldMapping(system.mapper)
        # Keep tracking until mapping holds one keyframe in hand and another waits in the queue.
        i = 60
        while i < len(frames) and not (hold.entered.is_set() and system.mapper.queue_size() >= 1):
            system.tracker._need_keyframe = lambda F: system.mapper.queue_size() < 1
            system.track(frames[i].image, frames[i].t)
            i += 1
        assert hold.entered.is_set() and system.mapper.queue_size() >= 1, "no keyframe in hand and queued"
        with system.map.lock:
            before = {k: kf.center.copy() for k, kf in system.map.keyframes.items()}
            queued = [kf.center.copy() for kf in system.mapper.pending_keyframes()]
        # apply_scale drains mapping: let the held keyframe go once the call is under way.
        threading.Timer(0.3, hold.release.set).start()
        system.apply_scale(2.0)
        assert system.mapper.wait_idle(30)
        with system.map.lock:
            for k, c in before.items():
                if k in system.map.keyframes:
                    assert np.allclose(system.map.keyframes[k].center, 2.0 * c, atol=0.05 * np.linalg.norm(c) + 1e-3)
            # The keyframes that were still on their way are in the map, in the new units.
            ids = sorted(system.map.keyframes)
            newest = [system.map.keyframes[k].center for k in ids[-len(queued) - 1:]]
        # Local BA still refines them afterwards (a few % of their distance from S's origin);
        # unscaled, they would be a whole |q| off.
        for q in queued:
            assert min(np.linalg.norm(n - 2.0 * q) for n in newest) < 0.25 * np.linalg.norm(q)
        # The points seen from the newest keyframe are in front of it at the new scale: their
        # depths are those of a map in one unit (a half-scaled map would put them near 0.5×).
        r = system.track(frames[i].image, frames[i].t)
        assert r.state == "ok"
        T_CS = np.linalg.inv(r.T_SC)
        z = r.points_S @ T_CS[2, :3] + T_CS[2, 3]
        assert np.all(z > 0)
    finally:
        system.close()


def test_threaded_mapping_tracks_and_closes(orbit):
    src = open_source(orbit)
    system = System(src.intrinsics)
    states = []
    for i, fr in enumerate(src):
        if i >= 70:
            break
        states.append(system.track(fr.image, fr.t).state)
    system.close()
    assert not system.mapper._thread.is_alive()
    assert states[-1] == "ok" and "lost" not in states


def test_mapping_gives_way_to_a_tracked_frame_within_its_budget():
    import threading
    import time

    from coplanar.peer.slam.map import Map
    from coplanar.peer.slam.mapping import LocalMapping

    mapper = LocalMapping(Map(1.2, 8), np.eye(3), 1.2 ** np.arange(8), Settings(mapping_yield_ms=300.0), True)
    try:
        done = threading.Event()
        took = []

        def mapping_step():
            t0 = time.perf_counter()
            mapper.checkpoint()
            took.append(time.perf_counter() - t0)
            done.set()

        # Tracking inside a frame: a mapping checkpoint waits until the frame ends.
        mapper.tracking_begin()
        threading.Thread(target=mapping_step).start()
        assert not done.wait(0.1)
        mapper.tracking_end()
        assert done.wait(1.0)
        assert 0.1 <= took[0] < 0.3
        # A frame that outlasts the budget: mapping waits no more than the budget, then goes on.
        done.clear()
        mapper.tracking_begin()
        threading.Thread(target=mapping_step).start()
        assert done.wait(1.0)
        assert 0.25 <= took[1] < 0.6
        # The budget is per frame: it is spent, so a second checkpoint in this frame does not wait.
        again = threading.Thread(target=mapper.checkpoint)
        again.start()
        again.join(0.1)
        assert not again.is_alive()
        t0 = time.perf_counter()
        mapper._frame_yielded = 0.0  # a fresh budget: still, the tracking thread's own call never waits
        mapper.checkpoint()
        assert time.perf_counter() - t0 < 0.05
        mapper.tracking_end()
    finally:
        mapper.close()


# ---------------------------------------------------------------------------- the CLI


def parse(argv):
    p = argparse.ArgumentParser()
    track_cmd.add_arguments(p)
    return p.parse_args(argv)


def small_copy(orbit, dst, n=25):
    shutil.copytree(orbit, dst)
    lines = (dst / "rgb.txt").read_text().splitlines()
    (dst / "rgb.txt").write_text("\n".join(lines[: n + 3]) + "\n")
    return dst


def test_track_command_writes_trajectory_and_summary(orbit, tmp_path):
    out = tmp_path / "traj.txt"
    assert track_cmd.run(parse([str(orbit), "--frames", "70", "--out", str(out), "--inline-mapping"])) == 0
    t, T = read_groundtruth(out)
    assert len(t) > 15
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["frames"] == 70
    assert summary["tracked_fraction"] == len(t) / 70
    assert summary["median_ms"] > 0 and summary["peak_rss_mib"] > 0


def test_track_says_why_it_ended_uncalibrated(orbit, tmp_path, capsys):
    """A marker that is not in the room: the run ends in SLAM units and says why, in words and JSON."""
    rng = np.random.default_rng(5)
    other = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 2.0)
    cv2.imwrite(str(tmp_path / "other.png"), other)
    out = tmp_path / "traj.txt"
    args = parse([str(orbit), "--frames", "60", "--out", str(out), "--inline-mapping",
                  "--marker", str(tmp_path / "other.png"), "--marker-width", "0.2"])
    assert track_cmd.run(args) == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["scale"] is None and summary["anchored_frame"] is None
    assert summary["calibration_reason"] == "waiting_for_marker"
    assert "not seen yet" in summary["calibration_detail"]
    assert "scale not calibrated: waiting for the marker" in capsys.readouterr().err


@pytest.mark.parametrize("damage", ["broken", "missing"])
def test_a_broken_frame_mid_way_is_said_after_the_frames_before_it_are_written(orbit, tmp_path, damage):
    """One unreadable PNG in a long run: the frames before it are tracked and written (trajectory
    and summary, which says what ended the run), then the one sentence, with what was kept."""
    ds = small_copy(orbit, tmp_path / "ds", n=60)
    name = (ds / "rgb.txt").read_text().splitlines()[3 + 40].split()[1]  # frame 40, after the header
    if damage == "broken":
        (ds / name).write_bytes(b"\x89PNG truncated")
    else:
        (ds / name).unlink()
    out = tmp_path / "traj.txt"
    with pytest.raises(UserError) as err:
        track_cmd.run(parse([str(ds), "--out", str(out), "--inline-mapping"]))
    t, _T = read_groundtruth(out)
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["frames"] == 40 and len(t) == round(summary["tracked_fraction"] * 40) > 0
    assert summary["ended_by"] == f"image {ds / name} is missing or not a readable image; re-export or remove it"
    assert str(err.value) == f"{summary['ended_by']} (the 40 frames before it were tracked: {len(t)} poses " \
                             f"written to {out})"


def test_a_broken_first_frame_is_its_sentence_and_writes_nothing(orbit, tmp_path):
    ds = small_copy(orbit, tmp_path / "ds")
    name = (ds / "rgb.txt").read_text().splitlines()[3].split()[1]
    (ds / name).write_bytes(b"not a png")
    out = tmp_path / "traj.txt"
    with pytest.raises(UserError, match="is missing or not a readable image; re-export or remove it$"):
        track_cmd.run(parse([str(ds), "--out", str(out)]))
    assert not out.exists()


def test_missing_camera_file_is_a_user_error(orbit, tmp_path):
    with pytest.raises(UserError, match="camera"):
        track_cmd.run(parse([str(orbit), "--camera", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "t.txt")]))


def test_wrong_image_size_is_a_user_error(orbit, tmp_path):
    ds = small_copy(orbit, tmp_path / "ds")
    cam = (ds / "camera.yaml").read_text().replace("Camera.width: 640", "Camera.width: 800")
    (ds / "camera.yaml").write_text(cam.replace("Camera.cx: 319.5", "Camera.cx: 399.5"))
    with pytest.raises(UserError, match="640x480"):
        track_cmd.run(parse([str(ds), "--out", str(tmp_path / "t.txt")]))


def test_unreadable_marker_is_a_user_error(orbit, tmp_path):
    bad = tmp_path / "marker.png"
    bad.write_bytes(b"not an image")
    with pytest.raises(UserError, match="marker"):
        track_cmd.run(parse([str(orbit), "--marker", str(bad), "--marker-width", "0.2",
                             "--out", str(tmp_path / "t.txt")]))
    flat = tmp_path / "flat.png"
    cv2.imwrite(str(flat), np.full((200, 300, 3), 128, np.uint8))
    with pytest.raises(UserError, match="features"):
        track_cmd.run(parse([str(orbit), "--marker", str(flat), "--marker-width", "0.2",
                             "--out", str(tmp_path / "t.txt")]))


@pytest.mark.parametrize("anchor", [True, False], ids=["anchored", "two-view-then-calibrated"])
def test_the_peers_slam_tracker_is_metric_and_tracks_in_metres(orbit, anchor):
    """The marker is in view from the start: the map starts from it (metric from frame 0, no
    rescale); without the anchored start the map is calibrated once (one rescale)."""
    from coplanar.peer.trackers import SlamTracker, Tracker, TrackState

    src = open_source(orbit)
    width = json.loads((orbit / "scene.json").read_text())["marker"]["width_m"]
    tracker = SlamTracker(src.intrinsics, orbit / "marker.png", width, anchor=anchor)
    assert isinstance(tracker, Tracker)
    states, stamps, poses, rescaled_on = [], [], [], []
    # The hook says on which frame the map changed units, and by how much.
    tracker.on_rescale(lambda factor: rescaled_on.append((len(states), factor)))
    try:
        for fr in src:
            out = tracker.track(fr)
            states.append(out.state)
            if tracker.scaled and out.state is TrackState.OK:
                stamps.append(fr.t)
                poses.append(out.T_SC)
    finally:
        tracker.close()
    assert tracker.scaled
    if anchor:
        assert rescaled_on == [] and tracker.anchored_frame == 0 and states[0] is TrackState.OK
    else:
        # Once, with the calibration's factor; the frame it happened on was tracked in the old units.
        assert len(rescaled_on) == 1 and tracker.anchored_frame is None
        frame, factor = rescaled_on[0]
        assert factor == tracker.scale and states[frame] is TrackState.INIT
    assert TrackState.LOST not in states and len(poses) > 15
    gt_t, gt = read_groundtruth(orbit / "groundtruth.txt")
    ev = evaluate(gt_t, gt, np.asarray(stamps), np.stack(poses), align="sim3")
    assert abs(ev.scale - 1.0) < 0.02  # metres: what the paper's calibration is for
