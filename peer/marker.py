"""Finding and tracking the marker in frames (paper, section "Localization Module").

The marker is any textured image of known physical width lying on the table. A person
expects it to be found as they would find it: small (down to about 80 px, the square root
of its area in the frame), oblique (up to about 60° from frontal), blurred and noisy. One
ORB descriptor set of the printed image finds it only near its own scale and near a
frontal view, so the finder keeps several:

* **views** — the marker image at a few scales (a pyramid: ORB's own 8 levels span only
  3.6×) and foreshortened as tilted views would show it (ASIFT's idea: simulate the
  affine part of the viewpoint instead of hoping the descriptor survives it);
* **verification and refinement** — a RANSAC homography from a handful of matches is only
  a hypothesis: the marker image is aligned to the frame by ECC (enhanced correlation,
  invariant to gain and bias, so exposure steps do not matter) from it, and accepted only
  when the aligned images correlate well. The result is sub-pixel and needs no more than a
  dozen correct matches to start from;
* **tracking** — once found, the next frame starts ECC from the last homography (coarse to
  fine), which keeps the marker long after a fresh detection would fail (smaller, more
  oblique, blurred). Detection runs again only when tracking loses it.

Everything is in undistorted pixels (the frame is undistorted once when the camera has
distortion), the convention of the SLAM frames' keypoints.

Marker frame M: origin at the image's top-left corner, x along the image width, y along
its height (down), z = x × y into the table; metres. `T_CM` maps M to the camera.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from coplanar.shared.geometry import polygon_area

# Views of the marker image: widths (px) of the scaled copies, and the simulated tilts
# (foreshortening factor, direction of the squeeze in degrees).
VIEW_WIDTHS = (640, 320, 200, 130)
TILTS = ((1.0, 0.0), (2.0, 0.0), (2.0, 90.0), (2.0, 45.0), (2.0, 135.0))
FRAME_FEATURES = 1500
VIEW_FEATURES = 350
MIN_MATCHES = 10  # RANSAC inliers before the (strict) ECC verification
MIN_CORRELATION = 0.65  # ECC correlation of an accepted alignment
MIN_SIZE_PX = 24.0  # smaller than this the marker is not worth aligning
ECC_ITERATIONS = 30
ECC_EDGE_BAND_PX = 2  # frame pixels each side of the outline left out when the size is measured again
ECC_EDGE_ITERATIONS = 10  # from a converged H
MAX_EDGE_RESIZE = 0.04  # a larger change is not the edge's blur: H is kept
OUTLINE_MIN_SCORE = 0.25  # correlation of the marker with a quadrilateral before ECC tries it
OUTLINE_TRIES = 3
OUTLINE_QUADS = 12  # the largest quadrilaterals scored, of the grey edges (and as many of the colour ones)
# A homography a real view of the marker can have through this camera (metric_consistency).
MAX_METRIC_RATIO = 0.06
MAX_METRIC_SKEW_DEG = 4.0
OUTLINE_MIN_CORRELATION = 0.85  # ECC correlation an outline detection needs (features: MIN_CORRELATION)
TEMPLATE_MAX_PX = 40000  # template pixels (e.g. 230 x 173)

# How often the marker is looked for (fresh detections cost tens of ms; tracking it from
# the last frame a few): while the scale is unknown, and once it is known (for the table).
DETECT_EVERY_UNCALIBRATED = 3
DETECT_EVERY_CALIBRATED = 15
# After this many fresh detections in a row found nothing (a second of looking, every third
# frame: the marker is far or out of view), look a third as often. A failed detection costs
# ~100 ms (features and the outline both tried, room-a's walk-in), three frames' time on a
# 2-core device; the first sighting comes at most 0.3 s later for it.
DETECT_BACKOFF_MISSES = 10
DETECT_BACKOFF_FACTOR = 3
# Once the scale is known and the table's plane came from a view this large, the marker is
# followed only now and then.
PRIOR_GOOD_PX = 140.0
# ... or once it has not come from a larger view for this many frames (2 s at 30 Hz).
PRIOR_FOLLOW_FRAMES = 60


@dataclass
class MarkerPlane:
    """The plane the marker lies on, in S: normal·x + offset = 0, normal toward the camera."""
    normal: np.ndarray
    offset: float
    centre: np.ndarray  # marker centre in S
    size_px: float  # of the sighting it came from
    frame: int
    corners: np.ndarray | None = None  # (4,3) the marker's corners in S: it lies on the table

    @classmethod
    def seen(cls, finder, sighting, T_SC: np.ndarray, frame: int) -> MarkerPlane:
        """The marker's plane in S from a sighting in a frame whose (metric) pose is T_SC."""
        T_SM = np.asarray(T_SC, np.float64) @ sighting.T_CM
        n = -T_SM[:3, 2]
        centre = T_SM[:3, :3] @ finder.centre_m + T_SM[:3, 3]
        w, h = 2.0 * finder.centre_m[0], 2.0 * finder.centre_m[1]
        corners_M = np.array([[0.0, 0.0, 0.0], [w, 0.0, 0.0], [w, h, 0.0], [0.0, h, 0.0]])
        corners = corners_M @ T_SM[:3, :3].T + T_SM[:3, 3]
        return cls(n, -float(n @ centre), centre, sighting.size_px, frame, corners)

    def scaled(self, factor: float) -> MarkerPlane:
        """The same plane after the map's units changed by `factor`."""
        return dataclasses.replace(self, offset=self.offset * factor, centre=self.centre * factor,
                                   corners=None if self.corners is None else self.corners * factor)

    def improved_by(self, sighting) -> bool:
        """A larger view of the marker than the one this plane came from."""
        return sighting.size_px >= self.size_px

    def worth_following(self, frame: int) -> bool:
        """Whether the marker is still followed on every frame for a better view of this plane:
        until it came from a large view, or has not improved for PRIOR_FOLLOW_FRAMES (a small
        marker never gets large on an orbit)."""
        return self.size_px < PRIOR_GOOD_PX and frame - self.frame < PRIOR_FOLLOW_FRAMES

    def homography_in(self, finder, T_SC: np.ndarray) -> np.ndarray | None:
        """Where the marker should be in a frame whose (metric) pose is T_SC (`MarkerFinder.predict`)."""
        return None if self.corners is None else finder.predict(self.corners, T_SC)


@dataclass
class MarkerSighting:
    """The marker in one frame."""

    H: np.ndarray  # (3,3) marker image pixels → undistorted frame pixels
    corners: np.ndarray  # (4,2) frame pixels of image corners (0,0) (W,0) (W,H) (0,H)
    size_px: float  # square root of the marker's area in the frame
    angle_deg: float  # between the marker's normal and the ray to the camera
    distance_m: float  # camera centre to marker centre
    T_CM: np.ndarray  # (4,4) marker → camera, metres
    ambiguous: bool  # the planar pose's two solutions explain the image about equally well
    correlation: float  # ECC correlation of the aligned marker
    tracked: bool  # from the last frame's homography (True) or a fresh detection

    @property
    def frontal_enough(self) -> bool:
        return self.angle_deg <= 60.0


_DILATE = np.ones((3, 3), np.uint8)


def _quadrilaterals(contours) -> list[np.ndarray]:
    """The contours whose convex hull is a quadrilateral (4x2 corners), largest first. The hull
    first: a mark on the table touching the sheet's edge adds a bump to its outline, not a corner
    to its hull."""
    quads = []
    for c in contours:
        area = cv2.contourArea(c)
        if area < MIN_SIZE_PX**2:
            continue
        hull = cv2.convexHull(c)
        approx = cv2.approxPolyDP(hull, 0.04 * cv2.arcLength(hull, True), True)
        if len(approx) == 4 and cv2.isContourConvex(approx):
            quads.append((area, approx.reshape(4, 2).astype(np.float64)))
    quads.sort(key=lambda q: -q[0])
    return [q for _, q in quads]


def _corner_variants(q: np.ndarray) -> list[np.ndarray]:
    """The quadrilateral with each corner in turn moved to where the other three make it a
    parallelogram, those that move it more than 2 px and stay convex."""
    out = []
    for k in range(4):
        v = q.copy()
        v[k] = q[(k - 1) % 4] + q[(k + 1) % 4] - q[(k + 2) % 4]
        # A corner that barely moves gives the outline again (a near-parallelogram's variants all
        # score as it does and would crowd ECC's few tries).
        if np.linalg.norm(v[k] - q[k]) > 2.0 and cv2.isContourConvex(v.astype(np.float32).reshape(-1, 1, 2)):
            out.append(v)
    return out


def _same_quadrilateral(a: np.ndarray, b: np.ndarray, tol_px: float = 2.0) -> bool:
    """Whether two outlines have the same corners (in any order) to within `tol_px`."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return bool(np.all(d.min(axis=1) <= tol_px))


class MarkerFinder:
    """Finds a known planar image in frames and tracks it from frame to frame."""

    def __init__(self, marker_bgr: np.ndarray, width_m: float, K: np.ndarray, dist=None,
                 image_size: tuple[int, int] | None = None) -> None:
        if marker_bgr is None or getattr(marker_bgr, "size", 0) == 0:
            raise ValueError("the marker image is empty")
        if not np.isfinite(width_m) or width_m <= 0:
            raise ValueError(f"the marker width must be a positive number of metres, got {width_m}")
        gray = marker_bgr if marker_bgr.ndim == 2 else cv2.cvtColor(marker_bgr, cv2.COLOR_BGR2GRAY)
        self.gray = gray
        self.height_px, self.width_px = gray.shape
        self.width_m = float(width_m)
        self.m_per_px = self.width_m / self.width_px
        self.centre_m = np.array([self.width_m / 2, self.height_px * self.m_per_px / 2, 0.0])  # in M
        self.K = np.asarray(K, np.float64)
        self.dist = None if dist is None or not np.any(np.asarray(dist) != 0) else np.asarray(dist, np.float64)
        self._undistort_maps = None
        self._map_size = None
        if self.dist is not None and image_size is not None:
            self._make_maps(image_size)
        # Templates for ECC in steps of √2 (a factor 2 would leave ECC either twice the pixels
        # it needs or a template coarser than the frame's view, and corner errors of 2-3 px).
        self._templates = []
        self._template_scale = []  # marker pixels per template pixel
        f = 1.0
        while min(self.height_px, self.width_px) * f >= 24:
            size = (max(1, round(self.width_px * f)), max(1, round(self.height_px * f)))
            self._templates.append(cv2.resize(gray, size, interpolation=cv2.INTER_AREA).astype(np.float32))
            self._template_scale.append((self.width_px / size[0], self.height_px / size[1]))
            f /= math.sqrt(2.0)
        self.orb = cv2.ORB_create(nfeatures=FRAME_FEATURES, scaleFactor=1.2, nlevels=8, edgeThreshold=15,
                                  fastThreshold=10)
        self.kps, self.desc = self._views(gray)
        if self.desc is None or len(self.kps) < 30:
            raise ValueError("the marker image has too few ORB features to be recognised; use a textured image")
        # Locality-sensitive hashing: brute force over every view's descriptors costs ~15 ns a
        # pair here (100 ms a frame); LSH finds the same near neighbours in a fraction of it.
        self.matcher = cv2.FlannBasedMatcher(dict(algorithm=6, table_number=8, key_size=14, multi_probe_level=1),
                                             dict(checks=32))
        self.matcher.add([self.desc])
        # The LSH tables are drawn from OpenCV's random generator of this thread: seeded, a finder
        # of one marker has the same tables whatever ran before it. Unseeded, one bench process
        # found random room 1007's marker first on frame 99, 108 or 117 by the rooms run before it
        # (on the tuning rooms' frames the tables' draw moves the features' detections by ±4 %).
        # 0 is the state a fresh process starts with: a peer finds what it found before.
        cv2.setRNGSeed(0)
        self.matcher.train()
        self._same_place2 = (0.02 * self.width_px) ** 2
        self._last_gray: np.ndarray | None = None  # the frame of `last`, undistorted
        self.last: MarkerSighting | None = None
        self.best: MarkerSighting | None = None  # the largest frontal-enough sighting so far
        self.best_any: MarkerSighting | None = None  # the largest sighting so far, however oblique
        self.detections = 0
        self.misses = 0  # fresh detections in a row that found nothing (see detect_due)
        self.tracked_frames = 0

    # -- the marker database ---------------------------------------------------------------
    def _views(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints (marker pixels) and descriptors of the marker at several scales and tilts."""
        orb = cv2.ORB_create(nfeatures=VIEW_FEATURES, scaleFactor=1.2, nlevels=4, edgeThreshold=15, fastThreshold=8)
        all_kps, all_desc = [], []
        h, w = gray.shape
        pad = 24
        for width in VIEW_WIDTHS:
            s = min(1.0, width / w)
            for tilt, deg in TILTS:
                # A = R(-deg) · diag(1, 1/tilt) · R(deg) · diag(s, s): squeeze along direction deg.
                c, sn = math.cos(math.radians(deg)), math.sin(math.radians(deg))
                R = np.array([[c, -sn], [sn, c]])
                A = R.T @ np.diag([1.0, 1.0 / tilt]) @ R * s
                corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float) @ A.T
                lo = corners.min(0)
                M = np.c_[A, pad - lo]
                size = tuple(int(x) for x in np.ceil(corners.max(0) - lo + 2 * pad))
                if min(size) < 2 * pad + 24:
                    continue
                # The printed marker lies on some table: a neutral grey border, not a mirror.
                view = cv2.warpAffine(gray, M, size, flags=cv2.INTER_AREA, borderMode=cv2.BORDER_CONSTANT,
                                      borderValue=int(np.median(gray)))
                kps, desc = orb.detectAndCompute(view, None)
                if desc is None:
                    continue
                pts = cv2.KeyPoint.convert(kps).astype(np.float64)
                back = (pts - M[:, 2]) @ np.linalg.inv(A).T
                inside = (back[:, 0] >= 0) & (back[:, 0] < w) & (back[:, 1] >= 0) & (back[:, 1] < h)
                all_kps.append(back[inside])
                all_desc.append(desc[inside])
        if not all_desc:
            return np.zeros((0, 2)), None
        return np.vstack(all_kps), np.vstack(all_desc)

    # -- frames ----------------------------------------------------------------------------
    def _make_maps(self, size: tuple[int, int]) -> None:
        w, h = size
        self._undistort_maps = cv2.initUndistortRectifyMap(self.K, self.dist, None, self.K, (w, h), cv2.CV_16SC2)
        self._map_size = (w, h)

    def undistorted_gray(self, image: np.ndarray) -> np.ndarray:
        return self.undistorted(image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))

    def undistorted(self, image: np.ndarray) -> np.ndarray:
        """The frame (grey or colour) in undistorted pixels, as the SLAM keypoints are."""
        if self.dist is None:
            return image
        h, w = image.shape[:2]
        if self._map_size != (w, h):
            self._make_maps((w, h))
        return cv2.remap(image, *self._undistort_maps, cv2.INTER_LINEAR)

    def find(self, image: np.ndarray, detect: bool = True,
             predicted: np.ndarray | None = None) -> MarkerSighting | None:
        """The marker in this frame: tracked from the last sighting, else from the `predicted`
        homography (`predict`), else (with `detect`) detected."""
        gray = self.undistorted_gray(image)
        self._last_gray = gray
        sighting = None
        if self.last is not None:
            sighting = self._align(gray, self.last.H, tracked=True)
        if sighting is None and predicted is not None:
            sighting = self._align(gray, predicted, tracked=True)
        if sighting is not None:
            self.tracked_frames += 1
        if sighting is None and detect:
            sighting = self.detect_in(gray, image)
            if sighting is None:
                self.misses += 1
        if sighting is not None:
            self.misses = 0
        self.last = sighting
        if sighting is not None:
            if self.best_any is None or sighting.size_px > self.best_any.size_px:
                self.best_any = sighting
            if sighting.frontal_enough and (self.best is None or sighting.size_px > self.best.size_px):
                self.best = sighting
        return sighting

    def detect_due(self, frame: int, every: int) -> bool:
        """Whether frame `frame` gets a fresh detection when it is wanted every `every` frames
        (less often after DETECT_BACKOFF_MISSES misses in a row)."""
        if self.misses >= DETECT_BACKOFF_MISSES:
            every *= DETECT_BACKOFF_FACTOR
        return frame % every == 0

    def predict(self, corners_S: np.ndarray, T_SC: np.ndarray) -> np.ndarray | None:
        """The homography the marker has in a camera at T_SC, from its corners in S (the
        `MarkerPlane`'s): once the map is metric and the marker's place in it known, the SLAM
        pose says where to look, so ECC starts there instead of a fresh detection (tens of ms).
        None when a corner is behind the camera."""
        T_CS = np.linalg.inv(np.asarray(T_SC, np.float64))
        X = np.asarray(corners_S, np.float64) @ T_CS[:3, :3].T + T_CS[:3, 3]
        if np.any(X[:, 2] <= 1e-6):
            return None
        uv = (X @ self.K.T)[:, :2] / X[:, 2:3]
        w, h = self.width_px, self.height_px
        src = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32)
        return cv2.getPerspectiveTransform(src, uv.astype(np.float32)).astype(np.float64)

    def detect_in(self, gray: np.ndarray, image: np.ndarray | None = None) -> MarkerSighting | None:
        """A fresh detection in an undistorted grey frame (no tracking): by features, else by
        the printed sheet's outline (in colour too when `image`, the frame as it came, is)."""
        sighting = self._detect_by_features(gray)
        if sighting is None:
            sighting = self._detect_by_outline(gray, image if image is not None and image.ndim == 3 else None)
        if sighting is not None:
            self.detections += 1
        return sighting

    def _detect_by_features(self, gray: np.ndarray) -> MarkerSighting | None:
        kps, desc = self.orb.detectAndCompute(gray, None)
        if desc is None or len(kps) < MIN_MATCHES:
            return None
        pts = cv2.KeyPoint.convert(kps).astype(np.float64)
        a, b = self._match(desc)
        if len(a) < MIN_MATCHES:
            return None
        # PROSAC draws from the best matches first (they come sorted by distance): with the
        # marker a small part of the frame most matches are wrong, and plain RANSAC needs
        # thousands of draws (100 ms) where this needs tens.
        try:
            H, mask = cv2.findHomography(self.kps[a], pts[b], cv2.USAC_PROSAC, 4.0, maxIters=2000, confidence=0.999)
        except cv2.error:
            return None
        if H is None or mask is None or int(mask.sum()) < MIN_MATCHES or not self._plausible(H, gray.shape):
            return None
        return self._align(gray, H, tracked=False)

    def _detect_by_outline(self, gray: np.ndarray, image: np.ndarray | None = None) -> MarkerSighting | None:
        """The marker is a printed sheet: a convex quadrilateral of its own brightness on the
        table. A page of small text or a plain logo has too few features that survive being
        seen at 100 px, but its outline does; each quadrilateral (in its four rotations) is
        compared with the marker warped onto it, and the best one goes to ECC. `image`: the
        frame in colour as it came, for the colour edges (undistorted only if they are needed)."""
        # Outlines two ways: edges (a sheet darker or lighter than the table) and bright blobs
        # at a few levels (a white page on a busy table, whose edges run into the pattern's).
        smooth = cv2.GaussianBlur(gray, (5, 5), 0)
        edges = cv2.Canny(smooth, 40, 120)
        contours = list(cv2.findContours(cv2.dilate(edges, _DILATE), cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)[0])
        for q in np.percentile(smooth, (75, 88, 95)):
            _, mask = cv2.threshold(smooth, float(q), 255, cv2.THRESH_BINARY)
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _DILATE)
            contours += list(cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)[0])
        quads = _quadrilaterals(contours)[:OUTLINE_QUADS]
        sighting = self._outline_sighting(gray, quads)
        if sighting is None and image is not None:
            # A sheet as bright as the cloth it lies on has no outline in grey (random room 2309:
            # a green photograph on a red tablecloth, found by neither path, then by its colour
            # edges on every fresh try while it was 125 px or more, ECC 0.99). Tried only when the
            # grey outlines found nothing, so a frame the grey ones find gives what it gave (in one
            # edge map with them the colour edges crowded them out: tuning room 1016 lost a third).
            for channel in cv2.split(cv2.GaussianBlur(self.undistorted(image), (5, 5), 0)):
                edges |= cv2.Canny(channel, 40, 120)
            more = _quadrilaterals(cv2.findContours(cv2.dilate(edges, _DILATE), cv2.RETR_LIST,
                                                    cv2.CHAIN_APPROX_SIMPLE)[0])
            more = [q for q in more if not any(_same_quadrilateral(q, p) for p in quads)]
            sighting = self._outline_sighting(gray, more[:OUTLINE_QUADS])
        return sighting

    def _outline_sighting(self, gray: np.ndarray, quads: list[np.ndarray]) -> MarkerSighting | None:
        """The marker aligned from the best-scoring of these outlines, if ECC agrees strongly."""
        w, h = self.width_px, self.height_px
        src = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
        probe = self._templates[-1] if self._templates[-1].shape[1] >= 32 else self._templates[-2]
        ph, pw = probe.shape
        sx, sy = w / pw, h / ph
        S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
        scored = []

        def score(qk: np.ndarray) -> float | None:
            """The correlation of the frame seen through the marker put on corners `qk`, at the
            probe template's resolution (None for an implausible homography)."""
            H = cv2.getPerspectiveTransform(src.astype(np.float32), qk.astype(np.float32))
            if not self._plausible(H, gray.shape):
                return None
            patch = cv2.warpPerspective(gray, H @ S, (pw, ph), flags=cv2.INTER_AREA | cv2.WARP_INVERSE_MAP)
            c = float(cv2.matchTemplate(patch.astype(np.float32), probe, cv2.TM_CCOEFF_NORMED)[0, 0])
            if c > OUTLINE_MIN_SCORE:
                scored.append((c, H))
            return c

        for q in quads:
            # Outlines come in either orientation; the marker's corners go clockwise in the image.
            if polygon_area(q) < 0:
                q = q[::-1]
            # The outline found may be an inner block of the sheet (the text of a page, a
            # logo's frame): the quadrilateral grown by the usual margins is tried too.
            centre = q.mean(axis=0)
            best_k, best = 0, -np.inf
            for grow, k in itertools.product((1.0, 1.2, 1.4), range(4)):
                c = score(centre + grow * (np.roll(q, -k, axis=0) - centre))
                if grow == 1.0 and c is not None and c > best:
                    best_k, best = k, c
            # And a sheet's outline may run into something printed beside it (report room 2606: a
            # photograph's border into the lettering below it, one corner of the hull's
            # quadrilateral 60 px off): each corner is tried where the other three put it, the
            # parallelogram's fourth (at 100 px and 40° from frontal, a few px from the truth), in
            # the turn that fitted the outline best (three corners right are enough to tell it).
            for v in _corner_variants(q):
                score(np.roll(v, -best_k, axis=0))
        # ECC decides among the few best (an outline may be the sheet's or an inner block's:
        # ECC from either converges to the sheet when the marker is really there).
        scored.sort(key=lambda x: -x[0])
        for _, H in scored[:OUTLINE_TRIES]:
            sighting = self._align(gray, H, tracked=False)
            # No features vouch for an outline: ECC must agree strongly, and must not have
            # wandered off to something much smaller or larger than the outline it started from.
            size0 = math.sqrt(abs(polygon_area(self._corners(H))))
            if (sighting is not None and sighting.correlation >= OUTLINE_MIN_CORRELATION
                    and 0.7 < sighting.size_px / size0 < 1.4):
                return sighting
        return None

    def _match(self, desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frame→marker matches passing a ratio test against the best match elsewhere on the
        marker (the views hold each physical point several times, so the runner-up at the same
        place is no evidence of ambiguity)."""
        knn = self.matcher.knnMatch(desc, k=4)
        a, b, d = [], [], []
        for i, ms in enumerate(knn):
            if not ms or ms[0].distance > 64:
                continue
            best = ms[0]
            p = self.kps[best.trainIdx]
            second = None
            for m in ms[1:]:
                q = self.kps[m.trainIdx]
                if (q[0] - p[0]) ** 2 + (q[1] - p[1]) ** 2 > self._same_place2:
                    second = m
                    break
            if second is not None and best.distance > 0.85 * second.distance:
                continue
            a.append(best.trainIdx)
            b.append(i)
            d.append(best.distance)
        order = np.argsort(np.asarray(d), kind="stable")
        return np.asarray(a, np.int64)[order], np.asarray(b, np.int64)[order]

    def _corners(self, H: np.ndarray) -> np.ndarray:
        w, h = self.width_px, self.height_px
        c = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64).reshape(-1, 1, 2)
        return cv2.perspectiveTransform(c, H).reshape(-1, 2)

    def _plausible(self, H: np.ndarray, shape) -> bool:
        """A homography a flat printed image can have: convex, same orientation, not absurdly sized.

        On four corners in plain floats: an outline detection asks this of ~150 candidate
        homographies, and numpy's per-call cost on 4×2 arrays (0.26 ms each) came to a quarter
        of a failed detection."""
        if not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
            return False
        (a, b, c), (d, e, f), (g, h_, i) = H.tolist()
        w, h = float(self.width_px), float(self.height_px)
        xs, ys, dens = [], [], []
        for x, y in ((0.0, 0.0), (w, 0.0), (w, h), (0.0, h)):
            den = g * x + h_ * y + i
            dens.append(den)
            inv = 1.0 / den if den != 0.0 else 0.0
            xs.append((a * x + b * y + c) * inv)
            ys.append((d * x + e * y + f) * inv)
        # Every corner in front of the camera: the projective denominator keeps its sign.
        if any(den <= 0 for den in dens) and any(den >= 0 for den in dens):
            return False
        ex = [xs[(k + 1) % 4] - xs[k] for k in range(4)]
        ey = [ys[(k + 1) % 4] - ys[k] for k in range(4)]
        cross = [ex[k] * ey[(k + 1) % 4] - ey[k] * ex[(k + 1) % 4] for k in range(4)]
        if not (all(x > 0 for x in cross) or all(x < 0 for x in cross)):
            return False
        # Shoelace about the first corner (as shared.geometry.polygon_area).
        px = [x - xs[0] for x in xs]
        py = [y - ys[0] for y in ys]
        area = abs(0.5 * (sum(px[k] * py[k + 1] for k in range(3)) - sum(px[k + 1] * py[k] for k in range(3))))
        if area < MIN_SIZE_PX**2 or area > 4.0 * shape[0] * shape[1]:
            return False
        sides = [math.hypot(ex[k], ey[k]) for k in range(4)]
        return min(sides) > 0.08 * max(sides)

    def _level(self, size: float) -> int:
        """The template for a marker `size` px big: the finest no finer than it appears in the
        frame and no larger than TEMPLATE_MAX_PX (ECC costs the template's pixels per iteration)."""
        for lv, tmpl in enumerate(self._templates):
            if tmpl.size <= TEMPLATE_MAX_PX and math.sqrt(tmpl.size) <= 1.2 * size:
                return lv
        return len(self._templates) - 1

    def edge_free(self, sighting: MarkerSighting) -> MarkerSighting:
        """The last sighting with its size measured again without the marker's outline.

        The frame's pixels at the marker's edge are blurred into what it lies on: a template
        whose border is plain (a printed page's white margin) is pulled inwards by them, and the
        marker comes out smaller than it is (random room 1021's text page: 1.1-2 % at 70-100 px
        against its true corners, its plane as much too far; room 1009's 1-2.5 %). ECC from its
        H without a band of `ECC_EDGE_BAND_PX` along the outline finds the size free of that
        blur (1021: 0.4-1.1 %, 1009: 0.05-0.26 % at 77 px and more; a pattern marker's is the
        same to 0.1 %), but left to itself it also tilts a small near-frontal marker by several
        degrees (the outline is what holds its perspective), so only the size is taken: H scaled
        about the marker's centre. It costs an ECC run (~5-15 ms), so a scale measurement asks
        for it, not every frame. The sighting itself when it is not the last or ECC fails.
        """
        gray = self._last_gray
        if gray is None or sighting is not self.last:
            return sighting
        H = sighting.H
        outline = np.round(self._corners(H)).astype(np.int32)
        mask = np.zeros(gray.shape, np.uint8)
        cv2.fillConvexPoly(mask, outline, 255)
        cv2.polylines(mask, [outline], True, 0, thickness=2 * ECC_EDGE_BAND_PX + 1)
        aligned = self._ecc(self._level(sighting.size_px), gray.astype(np.float32), H, ECC_EDGE_ITERATIONS, mask)
        if aligned is None or aligned[0] < MIN_CORRELATION:
            return sighting
        H_free = aligned[1]
        k = math.sqrt(abs(polygon_area(self._corners(H_free))) / max(abs(polygon_area(self._corners(H))), 1e-12))
        if abs(k - 1.0) > MAX_EDGE_RESIZE:
            return sighting
        c = cv2.perspectiveTransform(np.array([[[self.width_px / 2, self.height_px / 2]]], np.float64), H)[0, 0]
        A = np.array([[k, 0.0, (1 - k) * c[0]], [0.0, k, (1 - k) * c[1]], [0.0, 0.0, 1.0]])
        resized = self._sighting(A @ H, sighting.correlation, sighting.tracked)
        return resized if resized is not None else sighting

    def _ecc(self, level: int, img: np.ndarray, H: np.ndarray, iterations: int,
             mask: np.ndarray | None = None) -> tuple[float, np.ndarray] | None:
        """ECC of template `level` onto `img` from H (marker pixels → img pixels): (correlation,
        the refined H), or None when it does not converge."""
        # Template pixel → marker pixel, pixel centres on pixel centres (OpenCV's resize).
        sx, sy = self._template_scale[level]
        S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
        warp = (H @ S).astype(np.float32)
        warp /= warp[2, 2]
        try:
            rho, warp = cv2.findTransformECC(self._templates[level], img, warp, cv2.MOTION_HOMOGRAPHY,
                                             (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, 1e-3),
                                             mask, 5)
        except cv2.error:
            return None
        H = warp.astype(np.float64) @ np.linalg.inv(S)
        return float(rho), H / H[2, 2]

    def _align(self, gray: np.ndarray, H0: np.ndarray, tracked: bool) -> MarkerSighting | None:
        """ECC from H0, coarse to fine; the sighting when it converges and correlates well."""
        if not self._plausible(H0, gray.shape):
            return None
        size = math.sqrt(abs(polygon_area(self._corners(H0))))
        # ECC costs the template's pixel count per iteration: the finest template level no
        # finer than the marker appears in the frame and no larger than TEMPLATE_MAX_PX.
        level = self._level(size)
        H = H0.astype(np.float64)
        rho = 0.0
        # A coarse pass on a half-size frame first when the marker is big enough for it (a wider
        # basin of convergence for a fresh detection's rough homography).
        passes = [(level + 2, 2)] if not tracked and level + 2 < len(self._templates) and size > 120 else []
        passes.append((level, 1))
        frame_f = gray.astype(np.float32)
        half = None
        for lv, shrink in passes:
            img = frame_f
            D = np.eye(3)
            if shrink == 2:
                half = cv2.pyrDown(frame_f) if half is None else half
                img = half
                D = np.diag([0.5, 0.5, 1.0])
            aligned = self._ecc(lv, img, D @ H, ECC_ITERATIONS)
            if aligned is None:
                return None
            rho, H = aligned[0], np.linalg.inv(D) @ aligned[1]
            H /= H[2, 2]
        if rho < MIN_CORRELATION or not self._plausible(H, gray.shape):
            return None
        return self._sighting(H, rho, tracked)

    def metric_consistency(self, H: np.ndarray) -> tuple[float, float]:
        """How far H is from a view of the marker through this camera: K⁻¹·H·diag(m, m, 1) is
        [s·r1, s·r2, t] for a real view, its first two columns equal in length and at right
        angles. Returns (length ratio − 1, angle from 90° in degrees); a quadrilateral that
        merely looks like the marker (another sheet, the wrong aspect) is far off."""
        A = np.linalg.solve(self.K, H) @ np.diag([self.m_per_px, self.m_per_px, 1.0])
        a, b = A[:, 0], A[:, 1]
        na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
        ratio = max(na, nb) / max(min(na, nb), 1e-12) - 1.0
        cos = abs(float(a @ b)) / max(na * nb, 1e-12)
        return ratio, 90.0 - math.degrees(math.acos(min(cos, 1.0)))

    def _sighting(self, H: np.ndarray, rho: float, tracked: bool) -> MarkerSighting | None:
        corners = self._corners(H)
        ratio, skew = self.metric_consistency(H)
        size = math.sqrt(abs(polygon_area(corners)))
        # A few pixels of corner noise on a small marker bend H more than on a large one.
        slack = 1.0 + max(0.0, (120.0 - size) / 60.0)
        if ratio > MAX_METRIC_RATIO * slack or skew > MAX_METRIC_SKEW_DEG * slack:
            return None
        # A grid of marker points (metres, z = 0) and where H puts them: the planar pose.
        g = np.linspace(0.05, 0.95, 5)
        uu, vv = np.meshgrid(g * self.width_px, g * self.height_px)
        uv_m = np.column_stack([uu.ravel(), vv.ravel()])
        img = cv2.perspectiveTransform(uv_m.reshape(-1, 1, 2), H).reshape(-1, 2)
        obj = np.column_stack([uv_m * self.m_per_px, np.zeros(len(uv_m))])
        try:
            n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, self.K, None, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            return None
        if n == 0:
            return None
        errs = np.asarray(errs).ravel()
        order = np.argsort(errs)
        sols = [(rvecs[i], tvecs[i]) for i in order]
        ambiguous = len(errs) > 1 and errs[order[1]] < 1.5 * errs[order[0]] + 0.05
        if ambiguous and self.last is not None:
            # Continuity breaks the tie: the solution nearer the last pose.
            ref = self.last.T_CM[:3, :3]
            sols.sort(key=lambda rt: -np.trace(cv2.Rodrigues(rt[0])[0] @ ref.T))
        R, _ = cv2.Rodrigues(sols[0][0])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, np.asarray(sols[0][1]).ravel()
        centre = T[:3, :3] @ self.centre_m + T[:3, 3]
        if centre[2] <= 0:
            return None
        normal = -T[:3, 2]  # toward the viewer
        cos_a = float(normal @ (-centre) / np.linalg.norm(centre))
        angle = math.degrees(math.acos(float(np.clip(cos_a, -1.0, 1.0))))
        return MarkerSighting(H, corners, math.sqrt(abs(polygon_area(corners))), angle, float(np.linalg.norm(centre)),
                              T, bool(ambiguous), float(rho), tracked)

    def points_on_marker(self, sighting: MarkerSighting, uv: np.ndarray, margin: float = 0.03):
        """Which of the undistorted pixels `uv` (N,2) lie on the marker, and their marker-frame
        coordinates (N,3, metres, z = 0)."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        if not len(uv):
            return np.zeros(0, bool), np.zeros((0, 3))
        back = cv2.perspectiveTransform(uv.reshape(-1, 1, 2), np.linalg.inv(sighting.H)).reshape(-1, 2)
        w, h = self.width_px, self.height_px
        inside = ((back[:, 0] > margin * w) & (back[:, 0] < (1 - margin) * w)
                  & (back[:, 1] > margin * h) & (back[:, 1] < (1 - margin) * h))
        return inside, np.column_stack([back * self.m_per_px, np.zeros(len(back))])

    def advice(self, fx: float) -> str:
        """What to do to get the marker found, as one sentence (for a peer's status)."""
        near = fx * self.width_m / 150.0
        seen = self.best_any
        if seen is None:
            return (f"waiting for the marker: not seen yet; point the camera at it from about {near:.1f} m, "
                    "not too slanted")
        if seen.angle_deg > 60.0 or (self.best is not None and self.best.size_px < 80.0 and seen.angle_deg > 45.0):
            return (f"waiting for the marker: best view {seen.size_px:.0f} px at {seen.angle_deg:.0f}°, "
                    f"look at it more from above, from about {near:.1f} m")
        return (f"waiting for the marker: best view {seen.size_px:.0f} px at {seen.angle_deg:.0f}°, "
                f"bring the camera within about {near:.1f} m of it")


