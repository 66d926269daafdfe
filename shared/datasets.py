"""Where frames come from: TUM RGB-D folders, image folders, video files, live cameras, network streams.

One interface for all of them (`open_source` → iterable of `SourceFrame`, with `.intrinsics`),
so the same pipeline runs on a synthetic room, a real TUM sequence, a phone video or a
phone streaming its camera (MJPEG over HTTP, RTSP). Live sources stamp frames on arrival,
drop the ones the consumer was too late for, and reconnect by themselves (`LiveSource`).
Intrinsics come from an ORB-SLAM2 settings yaml (`Camera.fx` …) or an OpenCV calibration
yaml (`camera_matrix`, `distortion_coefficients`, `image_width`, `image_height`).
Every broken input is a `UserError` with one sentence naming the file and the fix.
"""

from __future__ import annotations

import abc
import dataclasses
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from coplanar.shared.errors import UserError
from coplanar.shared.geometry import camera_matrix
from coplanar.shared.metrics import associate

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
TUM_DEPTH_FACTOR = 5000.0
CAMERA_HINT = "pass an ORB-SLAM2 settings yaml or an OpenCV calibration yaml with --camera"
# Image files are decoded this many frames ahead of the consumer, on a thread of their own.
PREFETCH_FRAMES = 2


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
        return camera_matrix(self.fx, self.fy, self.cx, self.cy)


@dataclasses.dataclass
class SourceFrame:
    """One image (and depth, where the source has it) as a source delivers it, before any tracking."""

    index: int
    t: float
    image: np.ndarray                   # (H, W, 3) BGR uint8
    depth: np.ndarray | None = None     # (H, W) float32 metres, 0 = unknown


class DeferredSourceFrame(SourceFrame):
    """A frame of a file source whose colour image is decoded when it is first read (`image`).

    A ground-truth peer reads a frame's colour only now and then (a view for the table's mosaic),
    and decoding it is most of what a frame costs; its depth is decoded ahead as always. The file
    was there when the frame was listed; one that cannot be decoded raises the same UserError,
    when it is read."""

    def __init__(self, index: int, t: float, path: Path, depth: np.ndarray | None = None) -> None:
        self.index, self.t, self.depth = index, t, depth
        self._path = path
        self._image: np.ndarray | None = None

    @property
    def image(self) -> np.ndarray:
        if self._image is None:
            self._image = _imread(self._path)
        return self._image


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


def write_camera_yaml(path: str | Path, k: Intrinsics, depth_factor: float = TUM_DEPTH_FACTOR,
                      comment: str | None = None) -> None:
    """ORB-SLAM2 settings file for these intrinsics (readable by `load_camera` and ORB-SLAM2);
    `comment` (where they came from) goes under the header."""
    k1, k2, p1, p2, k3 = k.dist
    lines = [
        "%YAML:1.0",
        *([f"# {line}" for line in comment.splitlines()] if comment else []),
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
    """Iterable of `SourceFrame`s with `.intrinsics`; `len()` where the count is known."""

    intrinsics: Intrinsics
    name: str

    @abc.abstractmethod
    def __iter__(self) -> Iterator[SourceFrame]:
        """Frames in order, from the first each time for files."""

    def frames(self, stop: threading.Event | None = None, on_idle=None) -> Iterator[SourceFrame]:
        """The frames, ending early once `stop` is set. A live source that has no frame to give calls
        `on_idle(self.status())` now and then while it waits, in the consumer's thread (a recorded one never
        waits): a consumer can keep saying why nothing comes."""
        for frame in self:
            if stop is not None and stop.is_set():
                return
            yield frame

    def status(self) -> tuple[str, str] | None:
        """(reason, sentence) while the source cannot give frames (a live one that dropped), else None."""
        return None

    def stats(self) -> dict:
        """What the source counted (live sources: frames received, dropped late, outages)."""
        return {"kind": "recorded"}

    def close(self) -> None:
        """Release a device or file handle; file lists hold none."""
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Prefetch:
    """Frames of `decode()` decoded ahead on a thread of their own, at most `depth` waiting.

    Decoding a frame's PNGs costs the consumer ~12 ms a frame on its own thread (cv2.imread), but
    OpenCV releases the GIL while it decodes, so another thread can do it meanwhile. The frames come
    in order, none lost; an error (a missing or broken file) is raised to the consumer in its turn,
    after the frames before it, as the same UserError. `close()` stops the thread (it never blocks
    on a consumer that went away) and waits for it.
    """

    def __init__(self, decode: Callable[[], Iterator[SourceFrame]], name: str, depth: int = PREFETCH_FRAMES) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(decode,), name=f"prefetch {name}", daemon=True)
        self._thread.start()

    def _run(self, decode: Callable[[], Iterator[SourceFrame]]) -> None:
        try:
            for frame in decode():
                if not self._put(("frame", frame)):
                    return
            self._put(("end", None))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, raised there
            self._put(("error", exc))

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def __iter__(self) -> Iterator[SourceFrame]:
        try:
            while True:
                try:
                    kind, value = self._queue.get(timeout=0.1)
                except queue.Empty:
                    if self._stop.is_set():
                        return  # closed (from another thread) while this one waited
                    continue
                if kind == "frame":
                    yield value
                elif kind == "end":
                    return
                else:
                    raise value
        finally:
            self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join()
        while True:  # the frames decoded for nobody
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break


class _PrefetchedFiles(FrameSource):
    """A source of image files: its frames are decoded ahead (`Prefetch`), each pass with its own
    thread; `close()` stops those still running."""

    def __init__(self) -> None:
        self._passes: set[Prefetch] = set()
        self._passes_lock = threading.Lock()

    @abc.abstractmethod
    def _decode(self) -> Iterator[SourceFrame]:
        """The frames in order, decoded (on the prefetch thread)."""

    def __iter__(self) -> Iterator[SourceFrame]:
        ahead = Prefetch(self._decode, self.name)
        with self._passes_lock:
            self._passes.add(ahead)
        try:
            yield from ahead
        finally:
            ahead.close()
            with self._passes_lock:
                self._passes.discard(ahead)

    def close(self) -> None:
        with self._passes_lock:
            passes = list(self._passes)
        for ahead in passes:
            ahead.close()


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


class TumSource(_PrefetchedFiles):
    """A TUM RGB-D folder: rgb.txt (+ depth.txt associated within `max_difference` s)."""

    def __init__(self, root: Path, camera: Path | None, max_difference: float = 0.02, with_depth: bool = True,
                 deferred_image: bool = False):
        super().__init__()
        self.root = root
        # Decoding a 640x480 16-bit PNG costs ~15 ms a frame; a SLAM peer that uses no depth skips it.
        self.with_depth = with_depth
        # The colour PNG costs more still: a consumer that reads it only now and then decodes it then.
        self.deferred_image = deferred_image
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

    def _decode(self) -> Iterator[SourceFrame]:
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
            if self.deferred_image:
                path = self.root / name
                if not path.is_file():
                    raise UserError(f"image {path} is missing or not a readable image; re-export or remove it")
                yield DeferredSourceFrame(i, t, path, depth)
            else:
                yield SourceFrame(i, t, _imread(self.root / name), depth)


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


class ImageFolderSource(_PrefetchedFiles):
    """A folder of images; timestamps from TUM-style `seconds.fraction` names, else index / fps."""

    def __init__(self, root: Path, camera: Path | None, needs_camera: bool = True):
        super().__init__()
        self.root = root
        self.name = root.name
        self.files = sorted((p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
        if not self.files:
            raise UserError(f"folder {root} has no images ({', '.join(IMAGE_SUFFIXES)}) and no rgb.txt; "
                            f"point to a TUM folder, an image folder or a video")
        cam = camera or root / "camera.yaml"
        if not cam.is_file() and needs_camera:
            raise UserError(f"no camera intrinsics for {root} ({cam} not found); {CAMERA_HINT}")
        self.intrinsics = load_camera(cam) if cam.is_file() else None
        self.stamps = _stamps_from_names(self.files, self.intrinsics.fps if self.intrinsics else 30.0)

    def __len__(self) -> int:
        return len(self.files)

    def _decode(self) -> Iterator[SourceFrame]:
        for i, (t, p) in enumerate(zip(self.stamps, self.files, strict=True)):
            yield SourceFrame(i, t, _imread(p))


class VideoSource(FrameSource):
    """A video file through cv2.VideoCapture; timestamps are index / fps of the file."""

    def __init__(self, path: Path, camera: Path | None, needs_camera: bool = True):
        self.path = path
        self.name = path.stem
        cam = camera
        if cam is None:
            for c in (path.with_suffix(".yaml"), path.parent / "camera.yaml"):
                if c.is_file():
                    cam = c
                    break
        if (cam is None or not cam.is_file()) and needs_camera:
            raise UserError(f"no camera intrinsics for video {path} (looked for {path.with_suffix('.yaml').name} "
                            f"and camera.yaml beside it); {CAMERA_HINT}")
        self.intrinsics = load_camera(cam) if cam is not None and cam.is_file() else None
        self.cap = cv2.VideoCapture(str(path))
        if not self.cap.isOpened():
            raise UserError(f"video {path} could not be opened (unsupported codec or broken file); "
                            f"convert it, e.g. ffmpeg -i {path.name} -c:v mjpeg out.avi")
        fps = self.cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps if fps and fps > 0 else (self.intrinsics.fps if self.intrinsics else 30.0)
        n = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.count = n if n > 0 else None

    def __iter__(self) -> Iterator[SourceFrame]:
        self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        i = 0
        while True:
            ok, img = self.cap.read()
            if not ok:
                break
            yield SourceFrame(i, i / self.fps, img)
            i += 1

    def close(self) -> None:
        self.cap.release()


# ---------------------------------------------------------------------------- live sources

STREAM_SCHEMES = ("http://", "https://", "rtsp://", "rtsps://")
# A network camera: how long it may take to answer, and to send the next frame before it counts as lost.
STREAM_OPEN_TIMEOUT_S = 5.0
STREAM_READ_TIMEOUT_S = 2.0
# A lost live source is reopened after RETRY_FIRST_S, then at doubling intervals up to RETRY_MAX_S, for as
# long as the source is open: a phone that went to sleep or an app that was restarted comes back, and
# giving up would end the peer. A refused connection costs nothing, so the cap can be short.
RETRY_FIRST_S = 0.25
RETRY_MAX_S = 1.0
# While no frame comes, the iterator hands control back this often (to `on_idle`, and to see `stop`).
IDLE_EVERY_S = 0.25
CLOSE_WAIT_S = STREAM_OPEN_TIMEOUT_S + 1.0


def is_stream_url(source: object) -> bool:
    """An MJPEG-over-HTTP or RTSP address (`http://…/video.mjpg`, `rtsp://…`)."""
    return isinstance(source, str) and source.lower().startswith(STREAM_SCHEMES)


def redact_url(url: str) -> str:
    """The address without its password (rtsp://user:secret@host → rtsp://user:***@host): it goes into
    logs and into the peer's Status, which the whole room reads."""
    return re.sub(r"^([a-zA-Z][a-zA-Z0-9+.-]*://)([^/@:]*):[^/@]*@", r"\1\2:***@", url)


@dataclasses.dataclass
class Outage:
    """A time a live source sent nothing, on the source's clock (`SourceFrame.t`)."""

    start: float  # the last frame before it
    end: float | None = None  # the first frame after it; None while it lasts
    retries: int = 0

    def seconds(self, now: float) -> float:
        return (now if self.end is None else self.end) - self.start


class LiveSource(FrameSource):
    """A live camera: a reader thread takes its frames as they come and stamps each on arrival
    (`SourceFrame.t`: seconds since opening, monotonic clock; `SourceFrame.index` counts the frames received).

    The consumer always gets the newest frame: one that a newer frame replaced before it was
    taken is dropped and counted, since the camera has moved on and a queue would only add
    latency. When the camera stops sending it is reopened with back-off for as long as the
    source is open; meanwhile the iterator waits (handing control to `on_idle` now and then),
    `status()` says why no frame comes, and `stats()` counts the outages.
    """

    what: str  # "camera 0", "stream http://…": names it in sentences
    kind: str
    hint: str  # what to check when it cannot be opened or drops

    def _open(self) -> cv2.VideoCapture | None:
        """A capture that is opened, or None."""
        raise NotImplementedError

    def _start(self, intrinsics: Intrinsics | None, cannot_open: str) -> None:
        self.intrinsics = intrinsics
        self._cond = threading.Condition()
        self._closed = threading.Event()
        self._latest: SourceFrame | None = None
        self._error: str | None = None
        self._outages: list[Outage] = []
        self.received = self.delivered = self.dropped_late = 0
        self._t0 = time.monotonic()
        self._first_t: float | None = None
        self._last_t = 0.0
        cap = self._open()
        if cap is None:
            raise UserError(cannot_open)
        ok, image = cap.read()
        if not ok or image is None:
            cap.release()
            raise UserError(f"{self.what} opened but sent no frame; {self.hint}")
        error = self._size_error(image)
        if error is not None:
            cap.release()
            raise UserError(error)
        self.size = (image.shape[1], image.shape[0])
        self._put(image)
        self._reader = threading.Thread(target=self._read_loop, args=(cap,), name=f"source {self.what}",
                                        daemon=True)
        self._reader.start()

    def _size_error(self, image: np.ndarray) -> str | None:
        k = self.intrinsics
        h, w = image.shape[:2]
        if k is None or (w, h) == (k.width, k.height):
            return None
        return (f"{self.what} sends {w}x{h} frames but its camera file is for {k.width}x{k.height}; set the "
                f"camera (or its app) to {k.width}x{k.height}, or calibrate it at {w}x{h} (coplanar calibrate)")

    def _put(self, image: np.ndarray) -> None:
        with self._cond:
            t = time.monotonic() - self._t0
            if self._latest is not None:
                self.dropped_late += 1
            if self._outages and self._outages[-1].end is None:
                self._outages[-1].end = t
            self._latest = SourceFrame(self.received, t, image)
            self.received += 1
            self._first_t = t if self._first_t is None else self._first_t
            self._last_t = t
            self._cond.notify_all()

    def _read_loop(self, cap: cv2.VideoCapture | None) -> None:
        delay = RETRY_FIRST_S
        try:
            while not self._closed.is_set():
                if cap is None:
                    if self._closed.wait(delay):
                        return
                    delay = min(2 * delay, RETRY_MAX_S)
                    with self._cond:
                        self._outages[-1].retries += 1
                    cap = self._open()
                    continue
                ok, image = cap.read()
                if not ok or image is None:
                    cap.release()
                    cap = None
                    delay = RETRY_FIRST_S
                    with self._cond:
                        if not self._outages or self._outages[-1].end is not None:
                            self._outages.append(Outage(self._last_t))
                        self._cond.notify_all()
                    continue
                error = self._size_error(image)
                if error is not None:
                    with self._cond:
                        self._error = error
                        self._cond.notify_all()
                    return
                self._put(image)
        finally:
            if cap is not None:
                cap.release()

    def frames(self, stop: threading.Event | None = None, on_idle=None) -> Iterator[SourceFrame]:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._latest is not None or self._error is not None
                                    or self._closed.is_set(), timeout=IDLE_EVERY_S)
                frame, self._latest = self._latest, None
                error = self._error
            if error is not None:
                raise UserError(error)
            if self._closed.is_set() or (stop is not None and stop.is_set()):
                return
            if frame is not None:
                self.delivered += 1
                yield frame
            elif on_idle is not None:
                on_idle(self.status())

    def __iter__(self) -> Iterator[SourceFrame]:
        return self.frames()

    def status(self) -> tuple[str, str] | None:
        with self._cond:
            outage = self._outages[-1] if self._outages and self._outages[-1].end is None else None
            if outage is None:
                return None
            lost = time.monotonic() - self._t0 - outage.start
            tries = outage.retries
        return ("source_lost", f"{self.what} sent nothing for {lost:.1f} s; reconnecting every {RETRY_MAX_S:g} s "
                               f"(try {tries}): {self.hint}")

    def stats(self) -> dict:
        with self._cond:
            now = time.monotonic() - self._t0
            gaps = [{"start": o.start, "end": o.end, "s": o.seconds(now), "retries": o.retries}
                    for o in self._outages]
            # The camera's own rate: frames over the time they came in, outages left out.
            sending = self._last_t - (self._first_t or 0.0) - sum(g["s"] for g in gaps if g["end"] is not None)
            fps = (self.received - 1) / sending if self.received > 1 and sending > 0 else 0.0
            return {"kind": self.kind, "source": self.what, "received": self.received, "delivered": self.delivered,
                    "fps": fps,
                    "dropped_late": self.dropped_late, "outages": len(gaps),
                    "reconnects": sum(1 for g in gaps if g["end"] is not None),
                    "outage_s": sum(g["s"] for g in gaps), "longest_outage_s": max((g["s"] for g in gaps), default=0.0),
                    "lost_now": bool(gaps) and gaps[-1]["end"] is None, "gaps": gaps}

    def close(self) -> None:
        self._closed.set()
        with self._cond:
            self._cond.notify_all()
        # The reader owns the capture and releases it; it may be inside an open or a read (seconds).
        self._reader.join(timeout=CLOSE_WAIT_S)


class CameraSource(LiveSource):
    """A camera by index (V4L2 on Linux); captured at its camera file's size (or `size`)."""

    kind = "camera"
    hint = "check its cable and that no other program took it"

    def __init__(self, index: int, camera: Path | None, *, needs_camera: bool = True,
                 size: tuple[int, int] | None = None):
        self.index = index
        self.name = f"camera{index}"
        self.what = f"camera {index}"
        if camera is None and needs_camera:
            raise UserError(f"live camera {index} needs intrinsics; {CAMERA_HINT}")
        intrinsics = None if camera is None else load_camera(camera)
        self.capture_size = size if intrinsics is None else (intrinsics.width, intrinsics.height)
        self._start(intrinsics, f"camera {index} could not be opened; check that it is connected and not in use")

    def _open(self) -> cv2.VideoCapture | None:
        cap = cv2.VideoCapture(self.index)
        if not cap.isOpened():
            cap.release()
            return None
        if self.capture_size is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.capture_size[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.capture_size[1])
        return cap


class StreamSource(LiveSource):
    """A network camera (an IP-camera app's MJPEG over HTTP, or RTSP) through OpenCV's FFmpeg backend."""

    kind = "stream"
    hint = "check that the camera app is streaming and that this machine reaches it (open the address in a browser)"

    def __init__(self, url: str, camera: Path | None, *, needs_camera: bool = True):
        self.url = url
        self.what = f"stream {redact_url(url)}"
        self.name = re.sub(r"[^A-Za-z0-9_.-]+", "_", redact_url(url).split("://", 1)[-1]).strip("_")[:64] or "stream"
        if camera is None and needs_camera:
            raise UserError(f"{self.what} needs intrinsics; {CAMERA_HINT} (coplanar calibrate --source {url} "
                            f"makes one)")
        intrinsics = None if camera is None else load_camera(camera)
        # FFmpeg prints a line per failed reconnect; the source says it once, in its own words.
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        self._start(intrinsics, f"{self.what} could not be opened within {STREAM_OPEN_TIMEOUT_S:g} s; {self.hint}")

    def _open(self) -> cv2.VideoCapture | None:
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(STREAM_OPEN_TIMEOUT_S * 1000),
                  cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(STREAM_READ_TIMEOUT_S * 1000)]
        level = cv2.utils.logging.getLogLevel()
        # OpenCV warns on every open that fails ("can't be used to capture by name"): while the stream is down
        # that is one line every RETRY_MAX_S s saying what status() already says.
        cv2.utils.logging.setLogLevel(min(level, cv2.utils.logging.LOG_LEVEL_ERROR))
        try:
            cap = cv2.VideoCapture(self.url, cv2.CAP_FFMPEG, params)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not cap.isOpened():
            cap.release()
            return None
        return cap


def open_source(path_or_index: str | int | Path, camera: str | Path | None = None, *,
                with_depth: bool = True, needs_camera: bool = True,
                size: tuple[int, int] | None = None, deferred_image: bool = False) -> FrameSource:
    """Open a TUM RGB-D folder, an image folder, a video file, a camera index (int or digits) or a
    stream URL (`http://…`, `rtsp://…`).

    `with_depth=False` leaves a TUM folder's depth images unread (`SourceFrame.depth` is None);
    `deferred_image=True` decodes a TUM folder's colour images only when read (`DeferredSourceFrame`).
    `needs_camera=False` opens a source without intrinsics (`.intrinsics` is None then), for
    calibrating it; `size` is the (width, height) a camera index is asked for then.
    """
    cam = Path(camera) if camera is not None else None
    if isinstance(path_or_index, int) or (isinstance(path_or_index, str) and path_or_index.isdigit()):
        return CameraSource(int(path_or_index), cam, needs_camera=needs_camera, size=size)
    if is_stream_url(path_or_index):
        return StreamSource(str(path_or_index), cam, needs_camera=needs_camera)
    path = Path(path_or_index)
    if not path.exists():
        raise UserError(f"input {path} does not exist; give a TUM RGB-D folder, an image folder, "
                        f"a video file, a camera index or a stream URL (http://…, rtsp://…)")
    if path.is_dir():
        if (path / "rgb.txt").is_file():
            return TumSource(path, cam, with_depth=with_depth, deferred_image=deferred_image)
        if (path / "rgb").is_dir():
            raise UserError(f"{path} looks like a TUM RGB-D folder (it has rgb/) but {path / 'rgb.txt'} is missing; "
                            f"restore it ('timestamp rgb/NAME.png' per line) or give {path / 'rgb'} as an image folder")
        return ImageFolderSource(path, cam, needs_camera)
    if path.suffix.lower() in IMAGE_SUFFIXES:
        raise UserError(f"input {path} is a single image; give the folder that holds the sequence")
    return VideoSource(path, cam, needs_camera)
