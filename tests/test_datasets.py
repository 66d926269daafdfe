"""Readers: one interface over TUM folders, image folders, videos; camera files; clear errors."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from coplanar.shared import datasets
from coplanar.shared.errors import UserError
from coplanar.shared.sim import render_room, room_spec


@pytest.fixture(scope="module")
def tum(tmp_path_factory):
    return render_room(room_spec("room-c", frames=5, trajectory="handheld"), tmp_path_factory.mktemp("tum"))


def test_tum_folder_frames_timestamps_depth_and_intrinsics(tum):
    src = datasets.open_source(tum)
    assert isinstance(src, datasets.TumSource) and len(src) == 5
    k = src.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height, k.fps) == (525.0, 525.0, 319.5, 239.5, 640, 480, 30.0)
    np.testing.assert_array_equal(k.K, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    frames = list(src)
    listed = [ln.split() for ln in (tum / "rgb.txt").read_text().splitlines() if not ln.startswith("#")]
    assert [f.index for f in frames] == list(range(5))
    assert [f.t for f in frames] == [float(t) for t, _ in listed]
    for f, (_, name) in zip(frames, listed, strict=True):
        assert f.image.dtype == np.uint8 and f.image.shape == (480, 640, 3)
        np.testing.assert_array_equal(f.image, cv2.imread(str(tum / name)))
        raw = cv2.imread(str(tum / name.replace("rgb", "depth")), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
        np.testing.assert_array_equal(f.depth, raw.astype(np.float32) / 5000.0)
        assert f.depth.dtype == np.float32 and 0.3 < np.median(f.depth) < 5.0
    # Reading twice gives the same frames (sources are re-iterable).
    np.testing.assert_array_equal(next(iter(src)).image, frames[0].image)


def test_image_folder_matches_tum_and_uses_numeric_names_as_timestamps(tum, tmp_path):
    folder = tmp_path / "imgs"
    shutil.copytree(tum / "rgb", folder)
    shutil.copy(tum / "camera.yaml", folder / "camera.yaml")
    a, b = list(datasets.open_source(tum)), list(datasets.open_source(folder))
    assert [f.t for f in a] == [f.t for f in b]
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa.image, fb.image)
        assert fb.depth is None
    # Non-numeric names: index / fps.
    named = tmp_path / "named"
    named.mkdir()
    for i, p in enumerate(sorted((tum / "rgb").glob("*.png"))):
        shutil.copy(p, named / f"frame_{i}.png")
    src = datasets.open_source(named, camera=tum / "camera.yaml")
    assert [f.t for f in src] == pytest.approx([i / 30 for i in range(5)])


@pytest.mark.parametrize("fourcc,min_psnr", [("FFV1", None), ("MJPG", 26.0)])
def test_video_gives_the_same_frames_as_the_tum_folder(tum, tmp_path, fourcc, min_psnr):
    frames = list(datasets.open_source(tum))
    video = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*fourcc), 30.0, (640, 480))
    assert w.isOpened()
    for f in frames:
        w.write(f.image)
    w.release()
    shutil.copy(tum / "camera.yaml", tmp_path / "clip.yaml")     # found beside the video
    src = datasets.open_source(video)
    assert isinstance(src, datasets.VideoSource)
    got = list(src)
    src.close()
    assert len(got) == len(frames)
    assert [g.t for g in got] == pytest.approx([f.t for f in frames], abs=1e-6)
    for g, f in zip(got, frames, strict=True):
        if min_psnr is None:
            np.testing.assert_array_equal(g.image, f.image)
        else:
            # Lossy (4:2:0 JPEG on dense print): the same picture within codec tolerance; the
            # lossless FFV1 case above pins frame identity and order exactly.
            assert cv2.PSNR(g.image, f.image) > min_psnr


def test_orbslam_and_opencv_calibration_files_agree(tmp_path):
    k = datasets.Intrinsics(612.5, 610.0, 321.0, 238.5, (-0.1, 0.02, 0.001, -0.002, 0.0), 640, 480, 25.0)
    datasets.write_camera_yaml(tmp_path / "orb.yaml", k)
    fs = cv2.FileStorage(str(tmp_path / "cv.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", k.K)
    fs.write("distortion_coefficients", np.array([k.dist]))
    fs.write("fps", 25.0)
    fs.release()
    a, b = datasets.load_camera(tmp_path / "orb.yaml"), datasets.load_camera(tmp_path / "cv.yaml")
    for x in (a, b):
        assert (x.fx, x.fy, x.cx, x.cy, x.width, x.height, x.fps) == (612.5, 610.0, 321.0, 238.5, 640, 480, 25.0)
        assert x.dist == pytest.approx(k.dist)
    # Hand-written files often lack the %YAML directive OpenCV insists on.
    bare = tmp_path / "bare.yaml"
    bare.write_text("\n".join((tmp_path / "orb.yaml").read_text().splitlines()[1:]))
    assert datasets.load_camera(bare) == a


def test_trajectory_files_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    T = np.tile(np.eye(4), (20, 1, 1))
    T[:, :3, :3] = Rotation.random(20, random_state=3).as_matrix()
    T[:, :3, 3] = rng.normal(size=(20, 3))
    t = np.arange(20) / 30 + 1305031102.175304
    datasets.write_tum(tmp_path / "t.txt", t, T)
    t2, T2 = datasets.read_groundtruth(tmp_path / "t.txt")
    np.testing.assert_allclose(t2, t, atol=1e-6)
    np.testing.assert_allclose(T2, T, atol=1e-8)
    for line in (tmp_path / "t.txt").read_text().splitlines()[1:]:
        assert float(line.split()[-1]) >= 0          # qw >= 0


def _err(fn, *args, **kw) -> str:
    with pytest.raises(UserError) as ei:
        fn(*args, **kw)
    msg = str(ei.value)
    assert "\n" not in msg and "Traceback" not in msg
    return msg


def test_broken_inputs_are_one_clear_sentence(tum, tmp_path):
    assert "does not exist" in _err(datasets.open_source, tmp_path / "nope")
    assert "single image" in _err(datasets.open_source, next((tum / "rgb").glob("*.png")))
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "has no images" in _err(datasets.open_source, empty)
    # TUM folder without camera file.
    nocam = tmp_path / "nocam"
    shutil.copytree(tum, nocam)
    (nocam / "camera.yaml").unlink()
    assert "--camera" in _err(datasets.open_source, nocam)
    # Broken list line and a missing image.
    bad = tmp_path / "bad"
    shutil.copytree(tum, bad)
    (bad / "rgb.txt").write_text("0.0\n")
    assert "rgb.txt line 1" in _err(datasets.open_source, bad)
    (bad / "rgb.txt").write_text("0.0 rgb/missing.png\n")
    assert "missing.png" in _err(lambda: list(datasets.open_source(bad)))
    # Camera files: missing, not YAML, missing a field, bad values.
    assert "does not exist" in _err(datasets.load_camera, tmp_path / "c.yaml")
    (tmp_path / "c.yaml").write_text("%YAML:1.0\nCamera.fx: [unclosed\n")
    assert "c.yaml" in _err(datasets.load_camera, tmp_path / "c.yaml")
    (tmp_path / "c.yaml").write_text("%YAML:1.0\nCamera.fx: 500.0\nCamera.fy: 500.0\nCamera.cx: 320\n")
    assert "Camera.cy" in _err(datasets.load_camera, tmp_path / "c.yaml")
    (tmp_path / "c.yaml").write_text("%YAML:1.0\nfocal: 3\n")
    assert "camera_matrix" in _err(datasets.load_camera, tmp_path / "c.yaml")
    text = (tum / "camera.yaml").read_text().replace("Camera.fx: 525.000000", "Camera.fx: -1.0")
    (tmp_path / "c.yaml").write_text(text)
    assert "non-positive" in _err(datasets.load_camera, tmp_path / "c.yaml")
    # A file that is not a video, and a video without intrinsics.
    fake = tmp_path / "fake.avi"
    fake.write_text("not a video")
    shutil.copy(tum / "camera.yaml", tmp_path / "fake.yaml")
    assert "could not be opened" in _err(datasets.open_source, fake)
    lonely = tmp_path / "v" / "clip.mp4"
    lonely.parent.mkdir()
    lonely.write_bytes(b"")
    assert "no camera intrinsics" in _err(datasets.open_source, lonely)
    # Trajectory files.
    (tmp_path / "g.txt").write_text("0 1 2 3 0 0 0 1\n1 x 2 3 0 0 0 1\n")
    assert "line 2" in _err(datasets.read_groundtruth, tmp_path / "g.txt")
    (tmp_path / "g.txt").write_text("0 1 2 3 0 0 0 0\n")
    assert "zero quaternion" in _err(datasets.read_groundtruth, tmp_path / "g.txt")
    (tmp_path / "g.txt").write_text("# only a comment\n")
    assert "no poses" in _err(datasets.read_groundtruth, tmp_path / "g.txt")
    # A live camera that is not there.
    assert "needs intrinsics" in _err(datasets.open_source, 7)
    assert "could not be opened" in _err(datasets.open_source, "97", camera=tum / "camera.yaml")


def test_numbered_image_names_are_frame_numbers_not_seconds(tum, tmp_path):
    """ffmpeg's default 0001.png, 0002.png, … count frames: t = index / fps, not 1 s, 2 s, …"""
    folder = tmp_path / "ffmpeg"
    folder.mkdir()
    for i, p in enumerate(sorted((tum / "rgb").glob("*.png")), start=1):
        shutil.copy(p, folder / f"{i:04d}.png")
    src = datasets.open_source(folder, camera=tum / "camera.yaml")
    assert [f.t for f in src] == pytest.approx([i / 30 for i in range(5)])


def test_an_8_bit_depth_png_is_one_sentence(tum, tmp_path):
    shallow = tmp_path / "shallow"
    shutil.copytree(tum, shallow)
    first = (shallow / "depth.txt").read_text().split("\n")
    name = next(ln.split()[1] for ln in first if ln and not ln.startswith("#"))
    raw = cv2.imread(str(shallow / name), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(shallow / name), (raw // 256).astype(np.uint8))
    msg = _err(lambda: list(datasets.open_source(shallow)))
    assert name in msg and "8-bit" in msg and "16-bit" in msg


def test_a_tum_folder_without_rgb_txt_names_it(tum, tmp_path):
    nolist = tmp_path / "nolist"
    shutil.copytree(tum, nolist)
    (nolist / "rgb.txt").unlink()
    msg = _err(datasets.open_source, nolist)
    assert str(nolist / "rgb.txt") in msg and "missing" in msg


def test_a_folder_given_as_trajectory_file_says_it_is_a_folder(tmp_path, capsys):
    from coplanar import cli

    good = tmp_path / "g.txt"
    datasets.write_tum(good, np.arange(5) / 30, np.tile(np.eye(4), (5, 1, 1)))
    msg = _err(datasets.read_groundtruth, tmp_path)
    assert "is a folder" in msg and "does not exist" not in msg
    assert cli.main(["eval", str(tmp_path), str(good)]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_tum_depth_can_be_left_unread(tmp_path):
    from coplanar.shared.datasets import open_source as _open
    from coplanar.shared.sim import render_room, room_spec

    root = render_room(room_spec("room-a", frames=2), tmp_path / "r")
    with_depth = next(iter(_open(root)))
    without = next(iter(_open(root, with_depth=False)))
    assert with_depth.depth is not None and without.depth is None
    assert np.array_equal(with_depth.image, without.image)
