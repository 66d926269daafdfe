"""The synthetic rooms: ground truth that agrees with the pixels, sane trajectories, caching."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from coplanar import cli
from coplanar.shared import datasets
from coplanar.shared.sim import TRAJECTORIES, SequenceRenderer, render_room, room_spec
from coplanar.shared.sim import trajectories as traj
from coplanar.shared.sim.renderer import undistort_normalised


@pytest.fixture(scope="module")
def room_a(tmp_path_factory):
    out = tmp_path_factory.mktemp("room-a")
    return render_room(room_spec("room-a", frames=4), out)


def _table_plane_depth(T_wc, K, height, shape):
    """Depth of the table plane z = height along each pixel's ray, and the world hit point."""
    h, w = shape
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    rays_c = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu, float)], -1)
    rays_w = rays_c @ T_wc[:3, :3].T
    C = T_wc[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (height - C[2]) / rays_w[..., 2]          # camera z == ray scale because rays_c has z = 1
    hit = C + z[..., None] * rays_w
    return z, hit


def test_depth_and_pose_agree_with_the_table_plane(room_a):
    meta = json.loads((room_a / "scene.json").read_text())
    W, D = meta["table"]["size"]
    H = meta["table"]["height"]
    assert meta["table"]["plane"] == {"normal": [0.0, 0.0, 1.0], "offset": -H}
    stamps, poses = datasets.read_groundtruth(room_a / "groundtruth.txt")
    src = datasets.open_source(room_a)
    K = src.intrinsics.K
    frames = list(src)
    assert len(frames) == len(stamps) == 4
    for fr, T in zip(frames, poses, strict=True):
        assert fr.depth is not None and fr.image.shape == (480, 640, 3)
        z_plane, hit = _table_plane_depth(T, K, H, fr.depth.shape)
        on_top = (z_plane > 0) & (np.abs(hit[..., 0]) < W / 2 - 0.01) & (np.abs(hit[..., 1]) < D / 2 - 0.01)
        assert on_top.mean() > 0.2, "the table should fill a good part of the view"
        # Nothing can be seen through the table top: the depth is the plane's or in front of it.
        assert np.all(fr.depth[on_top] <= z_plane[on_top] + 1e-3)
        visible = on_top & (np.abs(fr.depth - z_plane) < 1e-3)
        assert visible.sum() > 0.8 * on_top.sum()
        # Reprojecting those pixels with the GT pose lands on the plane of scene.json within 1 mm.
        uu, vv = np.nonzero(visible.T)
        d = fr.depth[vv, uu]
        Xc = np.stack([(uu - K[0, 2]) / K[0, 0] * d, (vv - K[1, 2]) / K[1, 1] * d, d], 1)
        Xw = Xc @ T[:3, :3].T + T[:3, 3]
        n, off = np.array(meta["table"]["plane"]["normal"]), meta["table"]["plane"]["offset"]
        assert np.max(np.abs(Xw @ n + off)) < 1e-3


def test_marker_is_visible_where_its_corners_project(room_a):
    meta = json.loads((room_a / "scene.json").read_text())
    marker = cv2.imread(str(room_a / "marker.png"))
    assert marker.shape == (meta["marker"]["height_px"], meta["marker"]["width_px"], 3)
    corners_w = np.array(meta["marker"]["corners"])
    Twm = np.array(meta["marker"]["T_world_marker"])
    mw, mh = meta["marker"]["width_m"], meta["marker"]["height_m"]
    local = np.array([[-mw / 2, mh / 2, 0, 1], [mw / 2, mh / 2, 0, 1], [mw / 2, -mh / 2, 0, 1],
                      [-mw / 2, -mh / 2, 0, 1]])
    np.testing.assert_allclose((local @ Twm.T)[:, :3], corners_w, atol=1e-9)
    _, poses = datasets.read_groundtruth(room_a / "groundtruth.txt")
    K = datasets.load_camera(room_a / "camera.yaml").K
    img = cv2.imread(str(room_a / "rgb" / "0.000000.png"))
    Xc = (corners_w - poses[0][:3, 3]) @ poses[0][:3, :3]
    assert np.all(Xc[:, 2] > 0)
    px = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
    assert np.all((px > 0) & (px < [640, 480]))
    # The marker image warped by the corner homography matches the rendered pixels.
    src = np.array([[0, 0], [640, 0], [640, 480], [0, 480]], np.float32) - 0.5
    Hm = cv2.getPerspectiveTransform(src, px.astype(np.float32))
    expect = cv2.warpPerspective(cv2.GaussianBlur(marker, (0, 0), 2.0), Hm, (640, 480))
    inside = cv2.warpPerspective(np.full((480, 640), 255, np.uint8), Hm, (640, 480)) == 255
    inside = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    a = expect[inside].astype(float).ravel()
    b = img[inside].astype(float).ravel()
    assert np.corrcoef(a, b)[0, 1] > 0.8
    assert inside.sum() > 3000


def test_rendering_is_deterministic_and_cached(room_a, tmp_path):
    spec = room_spec("room-a", frames=4)
    seq = SequenceRenderer(spec)
    again = seq.render(2)
    marker_tex = next(q for q in seq.scene.quads if q.name == "marker").levels[0]
    assert np.array_equal(marker_tex, cv2.imread(str(room_a / "marker.png"))), "marker.png is the exact texture"
    on_disk = cv2.imread(str(room_a / "rgb" / f"{2 / 30:.6f}.png"))
    assert np.array_equal(again.image, on_disk)
    stamp = (room_a / "scene.json").stat().st_mtime_ns
    assert render_room(spec, room_a) == room_a
    assert (room_a / "scene.json").stat().st_mtime_ns == stamp
    # A different seed changes textures and the file set is rewritten consistently.
    other = render_room(room_spec("room-a", frames=2, seed=7), tmp_path / "o")
    img = cv2.imread(str(other / "rgb" / "0.000000.png"))
    assert not np.array_equal(img, cv2.imread(str(room_a / "rgb" / "0.000000.png")))
    assert len(list((other / "rgb").glob("*.png"))) == 2


@pytest.mark.parametrize("name", ["room-a", "room-b", "room-c"])
@pytest.mark.parametrize("trajectory", TRAJECTORIES)
def test_trajectories_are_smooth_human_and_see_the_marker(name, trajectory):
    spec = room_spec(name, trajectory=trajectory, frames=300)
    t, T = traj.poses(spec)
    dt = np.diff(t)
    v = np.diff(T[:, :3, 3], axis=0) / dt[:, None]
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() < (0.6 if trajectory == "walk-in" else 0.35)
    acc = np.linalg.norm(np.diff(v, axis=0), axis=1) / dt[1:]
    assert acc.max() < 3.0, "velocity must be continuous"
    dR = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))) / dt
    assert ang.max() < 30.0
    x0, x1, y0, y1 = spec.room
    C = T[:, :3, 3]
    assert np.all((C[:, 0] > x0 + 0.2) & (C[:, 0] < x1 - 0.2) & (C[:, 1] > y0 + 0.2) & (C[:, 1] < y1 - 0.2))
    assert np.all(C[:, 2] > spec.table_height + 0.2)
    W, D = spec.table
    marker = np.array([spec.marker_xy[0] * W / 2, spec.marker_xy[1] * D / 2, spec.table_height])
    for i in range(30):
        Xc = T[i, :3, :3].T @ (marker - C[i])
        u, v_ = spec.fx * Xc[0] / Xc[2] + 319.5, spec.fy * Xc[1] / Xc[2] + 239.5
        assert Xc[2] > 0 and 80 < u < 560 and 60 < v_ < 420


def test_distortion_effects_and_table_override(tmp_path):
    spec = room_spec("room-c", frames=2, table=(1.4, 0.7), distortion=(-0.12, 0.02), noise=True, blur=True,
                     exposure_drift=True, trajectory="handheld")
    out = render_room(spec, tmp_path / "c")
    meta = json.loads((out / "scene.json").read_text())
    assert meta["table"]["size"] == [1.4, 0.7]
    assert np.allclose(np.array(meta["table"]["corners"])[:, :2], [[-0.7, -0.35], [0.7, -0.35], [0.7, 0.35],
                                                                   [-0.7, 0.35]])
    k = datasets.load_camera(out / "camera.yaml")
    assert k.dist[:2] == (-0.12, 0.02)
    fr = list(datasets.open_source(out))[1]
    assert fr.depth.min() > 0, "barrel distortion must not leave empty corners"
    # Undistort table pixels, then they land on the plane within 1 mm (quantisation and nearest lookup).
    _, poses = datasets.read_groundtruth(out / "groundtruth.txt")
    vv, uu = np.mgrid[0:480:7, 0:640:7]
    pts = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64).reshape(-1, 1, 2)
    norm = undistort_normalised(pts, k.K, np.array(k.dist))
    d = fr.depth[vv.ravel(), uu.ravel()]
    Xw = np.c_[norm * d[:, None], d] @ poses[1][:3, :3].T + poses[1][:3, 3]
    top = (np.abs(Xw[:, 0]) < 0.68) & (np.abs(Xw[:, 1]) < 0.33) & (np.abs(Xw[:, 2] - 0.75) < 0.02)
    for b in meta["boxes"]:   # the lowest centimetres of a box's sides are near the plane too
        c, s = np.cos(b["yaw"]), np.sin(b["yaw"])
        d_xy = Xw[:, :2] - b["center"][:2]
        local = np.c_[d_xy @ [c, s], d_xy @ [-s, c]]
        top &= ~np.all(np.abs(local) < np.array(b["size"][:2]) / 2 + 0.02, axis=1)
    assert top.sum() > 500
    assert np.percentile(np.abs(Xw[top, 2] - 0.75), 99) < 1e-3


def test_cli_rejects_bad_input_in_one_sentence(tmp_path, capsys):
    assert cli.main(["sim", "room-z", str(tmp_path / "x")]) == 2
    assert "unknown room 'room-z'" in capsys.readouterr().err
    assert cli.main(["sim", "room-a", str(tmp_path / "x"), "--table", "1.2by0.8"]) == 2
    assert "--table" in capsys.readouterr().err
    assert cli.main(["sim", "room-a", str(tmp_path / "x"), "--marker-width", "2"]) == 2
    assert "does not fit" in capsys.readouterr().err
    assert cli.main(["sim", "room-a", str(tmp_path / "x"), "--table", "3x2.5", "--trajectory", "walk-in"]) == 2
    assert "would leave the room" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_marker_is_found_by_orb_in_the_first_frame(room_a):
    """Scale calibration matches ORB features of marker.png against the frame: the rendered
    marker must be found with many homography inliers, at the right place."""
    meta = json.loads((room_a / "scene.json").read_text())
    marker = cv2.imread(str(room_a / "marker.png"), cv2.IMREAD_GRAYSCALE)
    frame = cv2.imread(str(room_a / "rgb" / "0.000000.png"), cv2.IMREAD_GRAYSCALE)
    small = cv2.resize(marker, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    kpm, dm = cv2.ORB_create(500).detectAndCompute(small, None)
    kpf, df = cv2.ORB_create(1500).detectAndCompute(frame, None)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(dm, df, k=2)
    good = [p[0] for p in knn if len(p) == 2 and p[0].distance < 0.8 * p[1].distance]
    src = np.float32([kpm[m.queryIdx].pt for m in good]) * 2.0
    dst = np.float32([kpf[m.trainIdx].pt for m in good])
    H, inl = cv2.findHomography(src, dst, cv2.RANSAC, 4.0)
    assert H is not None and int(inl.sum()) >= 40
    _, poses = datasets.read_groundtruth(room_a / "groundtruth.txt")
    K = datasets.load_camera(room_a / "camera.yaml").K
    Xc = (np.array(meta["marker"]["corners"]) - poses[0][:3, 3]) @ poses[0][:3, :3]
    expect = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
    corners = np.float32([[0, 0], [640, 0], [640, 480], [0, 480]]).reshape(-1, 1, 2)
    found = cv2.perspectiveTransform(corners, H).reshape(-1, 2)
    assert np.max(np.linalg.norm(found - expect, axis=1)) < 6.0
