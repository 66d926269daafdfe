"""Where frames come from: TUM RGB-D folders, image folders, video files, live cameras.

One interface for all of them (`open_source` → iterable of `Frame`, with `.intrinsics`),
so the same pipeline runs on a synthetic room, a real TUM sequence or a phone video.
Intrinsics come from an ORB-SLAM2 settings yaml (`Camera.fx` …) or an OpenCV calibration
yaml (`camera_matrix`, `distortion_coefficients`, `image_width`, `image_height`).
Every broken input is a `UserError` with one sentence naming the file and the fix.
"""

from __future__ import annotations

import abc
import dataclasses
import re
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from shared.errors import UserError
from shared.metrics import associate

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
TUM_DEPTH_FACTOR = 5000.0
CAMERA_HINT = "pass an ORB-SLAM2 settings yaml or an OpenCV calibration yaml with --camera"


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float]   # k1, k2, p1, p2, k3 (OpenCV order)
    width: int
    height: int
    fps: float = 30.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclasses.dataclass
class Frame:
    index: int
    t: float
    image: np.ndarray                   # (H, W, 3) BGR uint8
    depth: np.ndarray | None = None     # (H, W) float32 metres, 0 = unknown


# ---------------------------------------------------------------------------- camera files

def _read_storage(path: Path) -> cv2.FileStorage:
    text = path.read_text(errors="replace")
    if not text.lstrip().startswith("%YAML"):
        # OpenCV insists on the directive; plenty of hand-written calibration files lack it.
        text = "%YAML:1.0\n" + text
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as exc:
        # The OpenCV 5 binding reports parse errors as a SystemError chained to a cv2.error.
        cause = exc.__cause__ or exc.__context__ or exc
        raise UserError(f"camera file {path} is not valid OpenCV YAML ({_first_line(cause)}); {CAMERA_HINT}") \
            from None
    if not fs.isOpened():
        raise UserError(f"camera file {path} could not be parsed as YAML; {CAMERA_HINT}")
    return fs


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[-1] if lines else type(exc).__name__
    # "OpenCV(5.1.0) /path/persistence_yml.cpp:684: error: (-212:Parsing error) ..." → the part a user needs
    return text.split("error:", 1)[1].strip() if "error:" in text else text


def _real(fs: cv2.FileStorage, key: str) -> float | None:
    node = fs.getNode(key)
    if node.empty() or node.isNone():
        return None
    if not (node.isReal() or node.isInt()):
        return None
    return float(node.real())


def load_camera(path: str | Path) -> Intrinsics:
    """Intrinsics from an ORB-SLAM2 settings yaml or an OpenCV calibration yaml."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"camera file {path} does not exist; {CAMERA_HINT}")
    fs = _read_storage(path)
    try:
        if not fs.getNode("Camera.fx").empty():
            vals = {}
            for key in ("fx", "fy", "cx", "cy", "width", "height"):
                v = _real(fs, f"Camera.{key}")
                if v is None:
                    raise UserError(f"camera file {path} has no numeric Camera.{key}; "
                                    f"add it (ORB-SLAM2 settings format)")
                vals[key] = v
            dist = tuple(_real(fs, f"Camera.{k}") or 0.0 for k in ("k1", "k2", "p1", "p2", "k3"))
            fps = _real(fs, "Camera.fps") or 30.0
            return _checked(path, Intrinsics(vals["fx"], vals["fy"], vals["cx"], vals["cy"], dist,
                                             int(vals["width"]), int(vals["height"]), fps))
        km = fs.getNode("camera_matrix")
        if km.empty():
            raise UserError(f"camera file {path} has neither Camera.fx (ORB-SLAM2) nor camera_matrix "
                            f"(OpenCV calibration); {CAMERA_HINT}")
        K = km.mat()
        if K is None or K.shape != (3, 3):
            raise UserError(f"camera file {path}: camera_matrix must be a 3x3 opencv-matrix")
        dn = fs.getNode("distortion_coefficients")
        d = np.zeros(5) if dn.empty() or dn.mat() is None else dn.mat().ravel()
        d = np.concatenate([d, np.zeros(5)])[:5]
        w, h = _real(fs, "image_width"), _real(fs, "image_height")
        if w is None or h is None:
            raise UserError(f"camera file {path} has no image_width/image_height; add the calibrated "
                            f"image size")
        fps = _real(fs, "fps") or 30.0
        return _checked(path, Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                                         tuple(float(x) for x in d), int(w), int(h), fps))
    finally:
        fs.release()


def _checked(path: Path, k: Intrinsics) -> Intrinsics:
    if not (k.fx > 0 and k.fy > 0 and k.width > 0 and k.height > 0 and k.fps > 0):
        raise UserError(f"camera file {path} has a non-positive focal length, image size or fps; fix the file")
    return k


def write_camera_yaml(path: str | Path, k: Intrinsics, depth_factor: float = TUM_DEPTH_FACTOR) -> None:
    """ORB-SLAM2 settings file for these intrinsics (readable by `load_camera` and ORB-SLAM2)."""
    k1, k2, p1, p2, k3 = k.dist
    lines = [
        "%YAML:1.0",
        "",
        "# Camera calibration and distortion parameters (OpenCV)",
        f"Camera.fx: {k.fx:.6f}", f"Camera.fy: {k.fy:.6f}", f"Camera.cx: {k.cx:.6f}", f"Camera.cy: {k.cy:.6f}",
        "",
        f"Camera.k1: {k1:.6f}", f"Camera.k2: {k2:.6f}", f"Camera.p1: {p1:.6f}", f"Camera.p2: {p2:.6f}",
        f"Camera.k3: {k3:.6f}",
        "",
        f"Camera.width: {k.width}", f"Camera.height: {k.height}",
        "",
        "# Camera frames per second",
        f"Camera.fps: {k.fps:.1f}",
        "",
        "# Color order of the images (0: BGR, 1: RGB. It is ignored if images are grayscale)",
        "Camera.RGB: 1",
        "",
        "# Depth map values factor",
        f"DepthMapFactor: {depth_factor:.1f}",
        "",
    ]
    Path(path).write_text("\n".join(lines))


# ---------------------------------------------------------------------------- trajectories

def read_groundtruth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory file (`t tx ty tz qx qy qz qw` per line) → (timestamps (N,), T (N, 4, 4))."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"trajectory file {path} is a folder; give a TUM file (t tx ty tz qx qy qz qw) in it, "
                        f"e.g. {path / 'groundtruth.txt'}")
    if not path.is_file():
        raise UserError(f"trajectory file {path} does not exist; give a TUM file (t tx ty tz qx qy qz qw)")
    rows = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise UserError(f"trajectory file {path} line {lineno} is not numbers; expected "
                            f"'t tx ty tz qx qy qz qw'") from None
        if len(vals) != 8:
            raise UserError(f"trajectory file {path} line {lineno} has {len(vals)} values, not 8 "
                            f"(t tx ty tz qx qy qz qw)")
        rows.append(vals)
    if not rows:
        raise UserError(f"trajectory file {path} has no poses")
    a = np.array(rows)
    if not np.all(np.isfinite(a)):
        raise UserError(f"trajectory file {path} contains NaN or infinite values")
    qn = np.linalg.norm(a[:, 4:8], axis=1)
    if np.any(qn < 1e-9):
        raise UserError(f"trajectory file {path} has a zero quaternion")
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(a[:, 4:8] / qn[:, None]).as_matrix()
    T[:, :3, 3] = a[:, 1:4]
    order = np.argsort(a[:, 0], kind="stable")
    return a[order, 0], T[order]


def write_tum(path: str | Path, timestamps: np.ndarray, T: np.ndarray) -> None:
    """Write poses (N, 4, 4) as a TUM trajectory file, quaternions with qw ≥ 0."""
    q = Rotation.from_matrix(np.asarray(T)[:, :3, :3]).as_quat()
    q[q[:, 3] < 0] *= -1
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, Ti, qi in zip(timestamps, T, q, strict=True):
            p = Ti[:3, 3]
            f.write(f"{t:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {qi[0]:.9f} {qi[1]:.9f} {qi[2]:.9f} {qi[3]:.9f}\n")


# ---------------------------------------------------------------------------- frame sources

class FrameSource(abc.ABC):
    """Iterable of `Frame`s with `.intrinsics`; `len()` where the count is known."""

    intrinsics: Intrinsics
    name: str

    @abc.abstractmethod
    def __iter__(self) -> Iterator[Frame]:
        """Frames in order, from the first each time for files."""

    def close(self) -> None:
        """Release a device or file handle; file lists hold none."""
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _imread(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise UserError(f"image {path} is missing or not a readable image; re-export or remove it")
    return img


def _read_list(path: Path, what: str) -> list[tuple[float, str]]:
    if not path.is_file():
        raise UserError(f"{path} does not exist; a TUM RGB-D folder needs {what}")
    out = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError):
            raise UserError(f"{path} line {lineno} is not 'timestamp filename'; fix or regenerate the list") \
                from None
    if not out:
        raise UserError(f"{path} lists no images")
    return out


def _depth_factor(camera: Path | None) -> float:
    if camera is None or not camera.is_file():
        return TUM_DEPTH_FACTOR
    fs = _read_storage(camera)
    try:
        return _real(fs, "DepthMapFactor") or TUM_DEPTH_FACTOR
    finally:
        fs.release()


class TumSource(FrameSource):
    """A TUM RGB-D folder: rgb.txt (+ depth.txt associated within `max_difference` s)."""

    def __init__(self, root: Path, camera: Path | None, max_difference: float = 0.02, with_depth: bool = True):
        self.root = root
        # Decoding a 640x480 16-bit PNG costs ~15 ms a frame; a SLAM peer that uses no depth skips it.
        self.with_depth = with_depth
        self.name = root.name
        self.rgb = _read_list(root / "rgb.txt", "rgb.txt")
        cam = camera or root / "camera.yaml"
        if not cam.is_file():
            raise UserError(f"no camera intrinsics for {root} ({cam} not found); {CAMERA_HINT}")
        self.intrinsics = load_camera(cam)
        self.depth_factor = _depth_factor(cam)
        self.depth_for: dict[int, str] = {}
        if (root / "depth.txt").is_file():
            depth = _read_list(root / "depth.txt", "depth.txt")
            pairs = associate(np.array([t for t, _ in self.rgb]), np.array([t for t, _ in depth]),
                              max_difference=max_difference)
            self.depth_for = {int(i): depth[j][1] for i, j in pairs}

    def __len__(self) -> int:
        return len(self.rgb)

    def __iter__(self) -> Iterator[Frame]:
        for i, (t, name) in enumerate(self.rgb):
            depth = None
            if self.with_depth and i in self.depth_for:
                p = self.root / self.depth_for[i]
                raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                if raw is None or raw.ndim != 2:
                    raise UserError(f"depth image {p} is missing or not a 16-bit single-channel PNG")
                if raw.dtype != np.uint16:
                    # An 8-bit PNG cannot hold metres x 5000; scaling it would give a depth that looks valid.
                    bits = 8 * raw.dtype.itemsize
                    raise UserError(f"depth image {p} is a {bits}-bit PNG, but TUM depth is 16-bit (metres x "
                                    f"{self.depth_factor:g}); re-export the depth images as 16-bit PNGs")
                depth = raw.astype(np.float32) / self.depth_factor
            yield Frame(i, t, _imread(self.root / name), depth)


def _natural_key(p: Path):
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]


def _stamps_from_names(files: list[Path], fps: float) -> list[float]:
    """Stems like TUM's `1305031102.175304` are seconds; anything else (`0001`, `frame_7`) gives index / fps.

    A name without a '.' is a frame number (ffmpeg's default `%04d.png`), not seconds.
    """
    stems = [p.stem for p in files]
    if all(re.fullmatch(r"\d+\.\d+", s) for s in stems):
        return [float(s) for s in stems]
    return [i / fps for i in range(len(files))]


class ImageFolderSource(FrameSource):
    """A folder of images; timestamps from TUM-style `seconds.fraction` names, else index / fps."""

    def __init__(self, root: Path, camera: Path | None):
        self.root = root
        self.name = root.name
        self.files = sorted((p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
        if not self.files:
            raise UserError(f"folder {root} has no images ({', '.join(IMAGE_SUFFIXES)}) and no rgb.txt; "
                            f"point to a TUM folder, an image folder or a video")
        cam = camera or root / "camera.yaml"
        if not cam.is_file():
            raise UserError(f"no camera intrinsics for {root} ({cam} not found); {CAMERA_HINT}")
        self.intrinsics = load_camera(cam)
        self.stamps = _stamps_from_names(self.files, self.intrinsics.fps)

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[Frame]:
        for i, (t, p) in enumerate(zip(self.stamps, self.files, strict=True)):
            yield Frame(i, t, _imread(p))


class VideoSource(FrameSource):
    """A video file through cv2.VideoCapture; timestamps are index / fps of the file."""

    def __init__(self, path: Path, camera: Path | None):
        self.path = path
        self.name = path.stem
        cam = camera
        if cam is None:
            for c in (path.with_suffix(".yaml"), path.parent / "camera.yaml"):
                if c.is_file():
                    cam = c
                    break
        if cam is None or not cam.is_file():
            raise UserError(f"no camera intrinsics for video {path} (looked for {path.with_suffix('.yaml').name} "
                            f"and camera.yaml beside it); {CAMERA_HINT}")
        self.intrinsics = load_camera(cam)
        self.cap = cv2.VideoCapture(str(path))
        if not self.cap.isOpened():
            raise UserError(f"video {path} could not be opened (unsupported codec or broken file); "
                            f"convert it, e.g. ffmpeg -i {path.name} -c:v mjpeg out.avi")
        fps = self.cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps if fps and fps > 0 else self.intrinsics.fps
        n = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.count = n if n > 0 else None

    def __iter__(self) -> Iterator[Frame]:
        self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        i = 0
        while True:
            ok, img = self.cap.read()
            if not ok:
                break
            yield Frame(i, i / self.fps, img)
            i += 1

    def close(self) -> None:
        self.cap.release()


class CameraSource(FrameSource):
    """A live camera by index; timestamps from the monotonic clock since opening."""

    def __init__(self, index: int, camera: Path | None):
        self.name = f"camera{index}"
        if camera is None:
            raise UserError(f"live camera {index} needs intrinsics; {CAMERA_HINT}")
        self.intrinsics = load_camera(camera)
        self.cap = cv2.VideoCapture(index)
        if not self.cap.isOpened():
            raise UserError(f"camera {index} could not be opened; check that it is connected and not in use")
        self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.intrinsics.width)
        self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.intrinsics.height)

    def __iter__(self) -> Iterator[Frame]:
        t0 = time.monotonic()
        i = 0
        while True:
            ok, img = self.cap.read()
            if not ok:
                return
            yield Frame(i, time.monotonic() - t0, img)
            i += 1

    def close(self) -> None:
        self.cap.release()


def open_source(path_or_index: str | int | Path, camera: str | Path | None = None, *,
                with_depth: bool = True) -> FrameSource:
    """Open a TUM RGB-D folder, an image folder, a video file or a camera index (int or digits).

    `with_depth=False` leaves a TUM folder's depth images unread (`Frame.depth` is None).
    """
    cam = Path(camera) if camera is not None else None
    if isinstance(path_or_index, int) or (isinstance(path_or_index, str) and path_or_index.isdigit()):
        return CameraSource(int(path_or_index), cam)
    path = Path(path_or_index)
    if not path.exists():
        raise UserError(f"input {path} does not exist; give a TUM RGB-D folder, an image folder, "
                        f"a video file or a camera index")
    if path.is_dir():
        if (path / "rgb.txt").is_file():
            return TumSource(path, cam, with_depth=with_depth)
        if (path / "rgb").is_dir():
            raise UserError(f"{path} looks like a TUM RGB-D folder (it has rgb/) but {path / 'rgb.txt'} is missing; "
                            f"restore it ('timestamp rgb/NAME.png' per line) or give {path / 'rgb'} as an image folder")
        return ImageFolderSource(path, cam)
    if path.suffix.lower() in IMAGE_SUFFIXES:
        raise UserError(f"input {path} is a single image; give the folder that holds the sequence")
    return VideoSource(path, cam)
