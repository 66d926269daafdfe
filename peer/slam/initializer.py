"""Map initialisation from two views (ORB-SLAM2's Initializer).

A homography and an essential matrix are fitted in parallel; the score ratio
R_H = S_H / (S_H + S_F) picks the model (a planar or low-parallax scene favours H), its
motion hypotheses are triangulated, and one wins only if it is clearly best, has enough
parallax and puts points in front of both cameras.

A plane seen from two views has two physically valid homography decompositions that
explain every point equally well (ORB-SLAM2 then waits for non-planar structure). A user
pointing the camera at a marker on a bare table sees nothing else, often until the marker
has left the view. The two solutions differ in the plane normal, though: the true normal
(in the reference camera) is the same for every later frame, while the false one follows
the direction of motion. So the initializer remembers the plausible normals of earlier
frames against the same reference and lets that history break the tie.

A motion that is mostly rotation (a user holding the camera on the marker, turning it a
little) leaves the winner's decomposition free to trade rotation for translation: on random
room 2409, with 1.7 cm of true baseline, the homography's best solution was 3° off in rotation
and 67° off in translation, with a parallax of 3.3° the true motion does not have, and the
two-view BA kept it. So once the BA has refined a start, its motion is checked against the
matches' epipolar (Sampson) error (`check_motion`): minimised from that motion and from the
best pure rotation with a spread of baselines, another motion that explains the matches
clearly better means the BA sits in a false minimum, and the start is made once more from that
motion with its own parallax (`from_motion`; on 2409 too little, so it waits for a later frame);
a BA motion from which the minimisation walks off is not one the matches hold, and waits too.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .optimizer import skew

CHI2_1DOF = 3.841
CHI2_2DOF = 5.991


@dataclass
class TwoViewResult:
    R: np.ndarray  # rotation of view 2 (T_C2C1)
    t: np.ndarray
    points: np.ndarray  # (N,3) in view-1 coordinates
    match_idx: np.ndarray  # indices into the match arrays of the triangulated points
    model: str  # "H" or "F"; "E" for a motion the matches favoured over the BA's (Initializer.from_motion)
    parallax_deg: float


def _score_h(H: np.ndarray, p1: np.ndarray, p2: np.ndarray,
             sigma: float = 1.0) -> tuple[float, np.ndarray, float]:
    """Score, inlier mask and the median transfer error (pixels, view 1 → 2) of a homography."""
    inv_s2 = 1.0 / (sigma * sigma)
    Hinv = np.linalg.inv(H)

    def transfer(M, a, b):
        ah = np.c_[a, np.ones(len(a))] @ M.T
        proj = ah[:, :2] / ah[:, 2:3]
        return np.sum((proj - b) ** 2, axis=1) * inv_s2

    c1 = transfer(H, p1, p2)
    c2 = transfer(Hinv, p2, p1)
    ok = (c1 < CHI2_2DOF) & (c2 < CHI2_2DOF)
    score = np.where(c1 < CHI2_2DOF, CHI2_2DOF - c1, 0).sum() + np.where(c2 < CHI2_2DOF, CHI2_2DOF - c2, 0).sum()
    return float(score), ok, float(np.sqrt(np.median(c1))) * sigma


def _score_f(F: np.ndarray, p1: np.ndarray, p2: np.ndarray, sigma: float = 1.0) -> tuple[float, np.ndarray]:
    inv_s2 = 1.0 / (sigma * sigma)
    h1 = np.c_[p1, np.ones(len(p1))]
    h2 = np.c_[p2, np.ones(len(p2))]
    l2 = h1 @ F.T  # epipolar lines in image 2
    l1 = h2 @ F  # epipolar lines in image 1
    d2 = np.sum(l2 * h2, axis=1) ** 2 / (l2[:, 0] ** 2 + l2[:, 1] ** 2) * inv_s2
    d1 = np.sum(l1 * h1, axis=1) ** 2 / (l1[:, 0] ** 2 + l1[:, 1] ** 2) * inv_s2
    ok = (d1 < CHI2_1DOF) & (d2 < CHI2_1DOF)
    # The F score uses the 2-dof threshold so it is comparable with the homography's.
    score = np.where(d1 < CHI2_1DOF, CHI2_2DOF - d1, 0).sum() + np.where(d2 < CHI2_1DOF, CHI2_2DOF - d2, 0).sum()
    return float(score), ok


def triangulate(P1: np.ndarray, P2: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    X = cv2.triangulatePoints(P1, P2, p1.T.astype(np.float64), p2.T.astype(np.float64))
    w = X[3]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return (X[:3] / w).T


def check_rt(R, t, p1, p2, inliers, K, th2: float = 4.0):
    """Triangulate the inliers for one motion.

    Returns (consistent mask, triangulated mask, points, parallax of the 50th best point).
    """
    P1 = K @ np.c_[np.eye(3), np.zeros(3)]
    P2 = K @ np.c_[R, t]
    X = triangulate(P1, P2, p1, p2)
    X2 = X @ R.T + t
    c2 = -R.T @ t
    v2 = X - c2
    with np.errstate(divide="ignore", invalid="ignore"):
        n1 = X / np.linalg.norm(X, axis=1, keepdims=True)
        n2 = v2 / np.linalg.norm(v2, axis=1, keepdims=True)
        cos_par = np.nan_to_num(np.sum(n1 * n2, axis=1), nan=1.0)
    finite = np.all(np.isfinite(X), axis=1)
    front = (X[:, 2] > 0) & (X2[:, 2] > 0)
    u1 = X @ K.T
    u2 = X2 @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = np.sum((u1[:, :2] / u1[:, 2:3] - p1) ** 2, axis=1)
        e2 = np.sum((u2[:, :2] / u2[:, 2:3] - p2) ** 2, axis=1)
    low_parallax = cos_par >= 0.99998
    # As in ORB-SLAM2: a point far away (almost no parallax) may triangulate behind a camera
    # and still count as consistent with the motion, but only points with parallax are kept.
    consistent = inliers & finite & (front | low_parallax) & (e1 < th2) & (e2 < th2)
    good_par = consistent & front & ~low_parallax
    if good_par.sum() == 0:
        return consistent, good_par, X, 0.0
    cs = np.sort(cos_par[good_par])
    idx = min(50, len(cs) - 1)
    return consistent, good_par, X, float(np.degrees(np.arccos(np.clip(cs[idx], -1, 1))))


# The motion check (`check_motion`): two motions this far apart are different explanations, and
# another explanation must cost less than this fraction of the least cost found near the BA's
# motion to replace it.
OTHER_BETTER = 0.6
DISTINCT_DEG = 1.0
DISTINCT_BASELINE_DEG = 15.0
# Huber's threshold of the Sampson error (pixels): about three standard deviations of keypoint
# noise at level 0, so the matches the homography or F explains count fully and mismatches little.
SAMPSON_HUBER_PX = 1.5
# Fewer matches than this are no basis for the check (a start needs init_min_matches, 100).
CHECK_MIN_MATCHES = 20
# Baselines the pure-rotation starts try (t and -t are the same essential matrix: a hemisphere).
START_BASELINES = np.array([(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1),
                            (0, 1, 1), (0, 1, -1), (1, 1, 1), (1, 1, -1), (1, -1, 1), (-1, 1, 1)], float)
START_BASELINES /= np.linalg.norm(START_BASELINES, axis=1, keepdims=True)


def sampson(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Signed Sampson distances of normalised matches (N,3) to the essential matrix [t]x R."""
    E = skew(t) @ R
    Ex1 = x1 @ E.T
    Etx2 = x2 @ E
    num = np.sum(x2 * Ex1, axis=1)
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return num / np.sqrt(np.maximum(den, 1e-30))


def _huber(r: np.ndarray, k: float) -> float:
    a = np.abs(r)
    return float(np.sum(np.where(a <= k, 0.5 * a * a, k * (a - 0.5 * k))))


def _tangent(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to the unit vector t and to each other (cross products as skew(t) @:
    np.cross's axis handling costs ten times the product on two 3-vectors)."""
    T = skew(t)
    u = T @ (np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    u /= np.linalg.norm(u)
    return u, T @ u


def refine_motion(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray, k: float,
                  iterations: int = 30) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt on the robust (Huber) Sampson cost over the 5 degrees of freedom of a
    relative motion (rotation, baseline direction); returns (R, unit t, cost)."""
    norm = float(np.linalg.norm(t))
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError("refine_motion needs a baseline direction (t is zero or not finite)")
    t = t / norm

    def moved(p):
        tn = t + p[3] * u + p[4] * v
        return cv2.Rodrigues(p[:3])[0] @ R, tn / np.linalg.norm(tn)

    cost = before = _huber(sampson(R, t, x1, x2), k)
    lam, h = 1e-3, 1e-6
    for _ in range(iterations):
        u, v = _tangent(t)
        r = sampson(R, t, x1, x2)
        a = np.abs(r)
        w = np.where(a <= k, 1.0, k / np.maximum(a, 1e-30))
        J = np.empty((len(r), 5))
        for j in range(5):
            step = np.zeros(5)
            step[j] = h
            J[:, j] = (sampson(*moved(step), x1, x2) - r) / h
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        for _ in range(8):
            try:
                dp = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            except np.linalg.LinAlgError:
                return R, t, cost
            Rn, tn = moved(dp)
            c = _huber(sampson(Rn, tn, x1, x2), k)
            if c < cost:
                R, t, lam = Rn, tn, lam * 0.3
                cost, before = c, cost
                break
            lam *= 10.0
        else:
            break
        if before - cost < 1e-5 * before:
            break
    return R, t, cost


def best_rotation(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """The rotation that best maps the rays of view 1 onto those of view 2 (no translation)."""
    b1 = x1 / np.linalg.norm(x1, axis=1, keepdims=True)
    b2 = x2 / np.linalg.norm(x2, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(b2.T @ b1)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


# Plane normals from fewer degrees of parallax than this are too noisy to vote.
NORMAL_MIN_PARALLAX_DEG = 1.0
# Two normals within this angle are the same plane.
NORMAL_MATCH_DEG = 8.0
# Earlier frames that must single out one of two ambiguous normals before it is believed.
NORMAL_MIN_VOTES = 3
NORMAL_HISTORY = 90
# The history may break the tie only where the views are a real plane: the homography clearly
# beats the epipolar geometry (ORB-SLAM2's model threshold) and transfers points at keypoint
# noise. A distant non-planar room at a few degrees of parallax (walk-in, R_H 0.42, 1.3 px)
# is also explained by a homography, but its decomposition is the wrong motion.
PLANE_MIN_RH = 0.45
PLANE_MAX_ERR_PX = 1.0


@dataclass
class _Hypothesis:
    n_good: int  # triangulated in front of both views with parallax
    parallax: float
    R: np.ndarray
    t: np.ndarray
    good: np.ndarray
    X: np.ndarray
    n_consistent: int
    normal: np.ndarray | None = None  # plane normal in view 1 (homography hypotheses only)


class Initializer:
    def __init__(self, K: np.ndarray, min_parallax_deg: float = 1.0, min_triangulated: int = 50):
        self.K = K
        self.min_parallax = min_parallax_deg
        self.min_triangulated = min_triangulated
        # Per earlier frame against the current reference: unit normals (k,3) of its plausible
        # homography hypotheses.
        self._normals: list[np.ndarray] = []
        self._matches: tuple[np.ndarray, np.ndarray] | None = None  # the last initialize call's (p1, p2)
        self._rays: tuple[np.ndarray, np.ndarray] | None = None  # ... as normalised rays, once asked for

    def reset(self) -> None:
        """Forget the normal history: the caller has moved on to another reference frame."""
        self._normals.clear()
        self._matches = self._rays = None

    def initialize(self, p1: np.ndarray, p2: np.ndarray) -> TwoViewResult | None:
        K = self.K
        self._matches, self._rays = (p1, p2), None
        if len(p1) < 8:
            return None
        # Without image motion there is nothing to triangulate (and the solvers degenerate).
        if np.median(np.linalg.norm(p2 - p1, axis=1)) < 1.0:
            return None
        try:
            H, _ = cv2.findHomography(p1, p2, cv2.RANSAC, 2.0, maxIters=500, confidence=0.99)
            E, _ = cv2.findEssentialMat(p1, p2, K, cv2.RANSAC, 0.999, 1.0)
        except cv2.error:
            return None
        sh, inl_h, err_h = _score_h(H, p1, p2) if H is not None else (0.0, None, np.inf)
        if E is not None and E.shape == (3, 3):
            Kinv = np.linalg.inv(K)
            F = Kinv.T @ E @ Kinv
            sf, inl_f = _score_f(F, p1, p2)
        else:
            sf, inl_f = 0.0, None
        if sh + sf <= 0:
            return None
        rh = sh / (sh + sf)
        if rh > 0.40 and H is not None:
            return self._from_h(H, p1, p2, inl_h, rh >= PLANE_MIN_RH and err_h <= PLANE_MAX_ERR_PX)
        if inl_f is not None:
            return self._from_e(E, p1, p2, inl_f)
        return None

    def _hypotheses(self, candidates, p1, p2, inliers) -> list[_Hypothesis]:
        out = []
        for R, t, normal in candidates:
            consistent, good, X, par = check_rt(R, t.ravel(), p1, p2, inliers, self.K)
            out.append(_Hypothesis(int(good.sum()), par, R, t.ravel(), good, X, int(consistent.sum()), normal))
        # The hypotheses compete on points triangulated in front with parallax.
        out.sort(key=lambda h: -h.n_good)
        return out

    def _accept(self, best: _Hypothesis, inliers, model) -> TwoViewResult | None:
        # The winner must also explain almost all inliers (far points counted, as ORB-SLAM2 does).
        min_good = max(int(0.9 * int(inliers.sum())), self.min_triangulated)
        if best.n_consistent < min_good or best.parallax < self.min_parallax or best.n_good < self.min_triangulated:
            return None
        idx = np.flatnonzero(best.good)
        return TwoViewResult(best.R, best.t, best.X[idx], idx, model, best.parallax)

    def check_motion(self, R: np.ndarray, t: np.ndarray) -> tuple[bool, tuple[np.ndarray, np.ndarray] | None]:
        """Whether the motion (R, t) of view 2, as the two-view BA left it, is what the last
        `initialize` call's matches say (see the module docstring): (True, None) when it is; else
        (False, a motion (R, unit t) that explains them clearly better, or None: wait for a frame).

        The matches' robust Sampson cost is minimised from (R, t) and from the best pure rotation
        with each of `START_BASELINES`. Two motions `DISTINCT_DEG` of rotation or
        `DISTINCT_BASELINE_DEG` of baseline direction apart are different explanations. (R, t) is
        refused when its own minimisation walks off to another motion (the epipolar cost does not
        hold the BA's motion: random room 2501's start, on 340 matches of a seated sway, slid 34° of
        baseline, and the map it made was 75 % off in scale and 58° off in its table), or when
        another motion costs under `OTHER_BETTER` of the least found at (R, t) (the BA sits in a
        false minimum: on 2409's start its motion cost 2-6 times the other's), which is then given.
        On a plane the matches fit a family of essential matrices, so motions elsewhere come
        within noise of the true one's cost; they are no reason to refuse it, hence the margin."""
        x1, x2 = self._last_rays()
        norm = float(np.linalg.norm(t))
        if not np.isfinite(norm) or norm < 1e-9 or not np.all(np.isfinite(R)):
            return False, None  # no baseline: nothing to triangulate from
        if len(x1) < CHECK_MIN_MATCHES:
            return True, None  # too few matches to judge by (a start needs 100)
        k = SAMPSON_HUBER_PX / self._focal_px
        t = t / norm

        def apart(m):
            turn = float(np.degrees(np.linalg.norm(cv2.Rodrigues(m[0].T @ R)[0])))
            swing = float(np.degrees(np.arccos(min(1.0, abs(float(m[1] @ t))))))
            return turn > DISTINCT_DEG or swing > DISTINCT_BASELINE_DEG

        near = _huber(sampson(R, t, x1, x2), k)  # the least cost of the motions at (R, t)
        far, best = np.inf, None  # ... and of the motions elsewhere
        own = refine_motion(R, t, x1, x2, k)
        settled = not apart(own)
        R0 = best_rotation(x1, x2)
        for m in [own] + [refine_motion(R0, d, x1, x2, k) for d in START_BASELINES]:
            if not apart(m):
                near = min(near, m[2])
            elif m[2] < far:
                far, best = m[2], (m[0], m[1])
        if far < OTHER_BETTER * near:
            return False, best
        return settled, None

    @property
    def _focal_px(self) -> float:
        """Pixels per unit of normalised image coordinates (the Sampson distances' scale)."""
        return 0.5 * float(self.K[0, 0] + self.K[1, 1])

    def _last_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """The last `initialize` call's matches as normalised rays (N,3) of views 1 and 2,
        computed once for the check and a start made again from its motion."""
        if self._matches is None:
            raise RuntimeError("the motion check needs the matches of an initialize call since the last reset")
        if self._rays is None:
            Kinv = np.linalg.inv(self.K)
            self._rays = tuple(np.c_[p, np.ones(len(p))] @ Kinv.T for p in self._matches)
        return self._rays

    def from_motion(self, R: np.ndarray, t: np.ndarray) -> TwoViewResult | None:
        """The last `initialize` call's matches triangulated for the motion [t]x R (its one
        physical decomposition), with the usual tests of a start (parallax, points in front)."""
        x1, x2 = self._last_rays()
        inliers = (sampson(R, t, x1, x2) * self._focal_px) ** 2 < CHI2_2DOF
        R1, R2, tt = cv2.decomposeEssentialMat(skew(t) @ R)
        hyps = self._hypotheses([(R1, tt, None), (R1, -tt, None), (R2, tt, None), (R2, -tt, None)], *self._matches,
                                inliers)
        if hyps[1].n_good > 0.7 * hyps[0].n_good:
            return None
        return self._accept(hyps[0], inliers, "E")

    def _from_h(self, H, p1, p2, inliers, planar: bool):
        n, Rs, ts, normals = cv2.decomposeHomographyMat(H, self.K)
        # A degenerate homography (no translation) can come with a zero normal; it then matches none.
        cands = [(Rs[i], ts[i], normals[i].ravel() / max(float(np.linalg.norm(normals[i])), 1e-12))
                 for i in range(n)]
        hyps = self._hypotheses(cands, p1, p2, inliers)
        top = hyps[0]
        if top.n_good < self.min_triangulated:
            return None
        plausible = [h for h in hyps if h.n_good > 0.75 * top.n_good]
        if len(plausible) == 1:
            best = top
        else:
            best = self._vote(plausible) if planar else None
        if planar and top.parallax >= NORMAL_MIN_PARALLAX_DEG:
            self._normals.append(np.stack([h.normal for h in plausible]))
            del self._normals[:-NORMAL_HISTORY]
        return None if best is None else self._accept(best, inliers, "H")

    def _vote(self, plausible: list[_Hypothesis]) -> _Hypothesis | None:
        """The one plausible hypothesis whose plane normal earlier frames single out, if any."""
        cos_match = np.cos(np.radians(NORMAL_MATCH_DEG))
        N = np.stack([h.normal for h in plausible])
        votes = np.zeros(len(plausible), int)
        for earlier in self._normals:
            near = (N @ earlier.T >= cos_match).any(axis=1)
            # A frame moving the same way as this one keeps both normals: it tells nothing.
            if near.sum() == 1:
                votes[near] += 1
        winner = int(np.argmax(votes))
        others = np.delete(votes, winner)
        if votes[winner] >= NORMAL_MIN_VOTES and others.max() * 4 <= votes[winner]:
            return plausible[winner]
        return None

    def _from_e(self, E, p1, p2, inliers):
        R1, R2, t = cv2.decomposeEssentialMat(E)
        cands = [(R1, t, None), (R1, -t, None), (R2, t, None), (R2, -t, None)]
        hyps = self._hypotheses(cands, p1, p2, inliers)
        if len(hyps) > 1 and hyps[1].n_good > 0.7 * hyps[0].n_good:
            return None
        return self._accept(hyps[0], inliers, "F")
