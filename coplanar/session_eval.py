"""Scoring a multi-peer session against the rendered rooms' ground truth (the demo table, the tests).

Inputs are what each `coplanar peer --stats-json` wrote, as a `PeerReport` (its poses with seq
and frame time, its locked table frame T_SP and hull, the avatars it computed, its network
timings), and each room's `groundtruth.txt` + `scene.json`. Load one with `PeerReport.load(path)`.

Each peer's SLAM frame S is tied to the world by an alignment A_WS (a similarity): the
first camera pose for `--tracker groundtruth` (S is the first camera's frame), an Umeyama
Sim(3) fit of its tracked camera centres to the true ones for `--tracker slam`.

A table frame's origin and x axis are conventions each peer picks when it locks (the
inlier centroid, toward the camera), so only the plane itself has a truth: the *true*
table frame of a peer is its own frame moved onto the true table plane (origin projected
onto it, y = the true normal, x projected). Avatar truth then follows eq. 5 with true
camera poses and true table frames; the true intersection intersects the true table
rectangles mapped through each peer's (true) table frame and seat into P'.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coplanar.peer.report import PeerReport
from coplanar.shared.datasets import read_groundtruth
from coplanar.shared.geometry import (
    avatar_in_slam,
    camera_in_shared,
    convex_hull,
    convex_iou,
    hull_to_shared,
    intersect_convex,
    polygon_area,
)
from coplanar.shared.metrics import umeyama


@dataclass
class RoomTruth:
    t: np.ndarray  # (N,) groundtruth timestamps
    T_WC: np.ndarray  # (N,4,4)
    corners_W: np.ndarray  # (4,3) table top corners
    normal_W: np.ndarray  # (3,) table normal (up)
    offset_W: float  # plane: normal·x + offset = 0


def load_truth(room_dir: Path) -> RoomTruth:
    room_dir = Path(room_dir)
    t, T = read_groundtruth(room_dir / "groundtruth.txt")
    scene = json.loads((room_dir / "scene.json").read_text())
    table = scene["table"]
    n = np.asarray(table["plane"]["normal"], dtype=float)
    return RoomTruth(t=t, T_WC=T, corners_W=np.asarray(table["corners"], dtype=float),
                     normal_W=n / np.linalg.norm(n), offset_W=float(table["plane"]["offset"]))


def _gt_at(truth: RoomTruth, frame_t: float) -> np.ndarray | None:
    i = int(np.argmin(np.abs(truth.t - frame_t)))
    return truth.T_WC[i] if abs(truth.t[i] - frame_t) <= 0.02 else None


def alignment(report: PeerReport, truth: RoomTruth) -> tuple[np.ndarray, float] | None:
    """A_WS as (4x4 with rotation R and translation t, scale s): x_W = s·R·x_S + t."""
    if report.tracker == "groundtruth":
        return truth.T_WC[0].copy(), 1.0
    # Poses from before the scale calibration are in other units: align the metric ones.
    poses = [p for p in report.poses if p.T_SC is not None and p.scaled == report.scaled]
    est, ref = [], []
    for p in poses:
        gt = _gt_at(truth, p.frame_t)
        if gt is not None:
            est.append(p.T_SC_array[:3, 3])
            ref.append(gt[:3, 3])
    if len(est) < 10:
        return None
    R, t, s = umeyama(np.asarray(est), np.asarray(ref), with_scale=True)
    A = np.eye(4)
    A[:3, :3] = R
    A[:3, 3] = t
    return A, float(s)


def to_world(A: np.ndarray, s: float, T_S: np.ndarray) -> np.ndarray:
    """A pose in S as a rigid pose in W (the similarity's scale applies to the translation)."""
    out = np.eye(4)
    out[:3, :3] = A[:3, :3] @ T_S[:3, :3]
    out[:3, 3] = s * A[:3, :3] @ T_S[:3, 3] + A[:3, 3]
    return out


def true_table_frame(T_WP_est: np.ndarray, truth: RoomTruth) -> np.ndarray:
    """The peer's table frame moved onto the true plane (see the module docstring)."""
    y = truth.normal_W
    if y @ T_WP_est[:3, 1] < 0:
        y = -y
    o = T_WP_est[:3, 3]
    o = o - (truth.normal_W @ o + truth.offset_W) * truth.normal_W
    x = T_WP_est[:3, 0] - (T_WP_est[:3, 0] @ y) * y
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = o
    return T


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@dataclass
class PeerEval:
    id: str
    A_WS: np.ndarray | None
    s: float
    T_WP_est: np.ndarray | None
    T_WP_true: np.ndarray | None
    true_table_xz: np.ndarray  # true table in this peer's estimated table frame (x, z)
    theta: float
    truth: RoomTruth | None = None  # its room's truth (for the frames it had before `T_WP_est`)


def state_at(report: PeerReport, at: float | None) -> tuple[list | None, float]:
    """The table frame T_SP and seat angle θ the peer had at wall time `at` (None: at the end)."""
    T_SP = report.plane.T_SP
    theta = float(report.network.theta or 0.0)
    if at is None:
        return T_SP, theta
    history = [h for h in report.plane.history if h.t <= at]
    if history:
        T_SP = history[-1].T_SP
    before = [p for p in report.poses if p.t <= at]
    if before:
        theta = float(before[-1].theta)
    return T_SP, theta


def evaluate_peer(report: PeerReport, truth: RoomTruth, at: float | None = None) -> tuple[PeerEval, dict]:
    """Per-peer numbers: tracking, scale error, plane normal error, hull IoU vs the true table.

    `at` (wall time) picks the table frame and seat the peer had then, e.g. while everyone
    was still in the session; None takes the peer's final state.
    """
    frames = max(1, report.frames)
    row = {"id": report.id, "tracker": report.tracker, "frames": report.frames,
           "ok_fraction": report.states.get("ok", 0) / frames, "dropped": report.dropped,
           "fps": report.fps, "scaled": report.scaled, "scale": report.scale}
    al = alignment(report, truth)
    T_SP, theta = state_at(report, at)
    ev = PeerEval(report.id, None, 1.0, None, None, np.zeros((0, 2)), theta, truth)
    if al is None or T_SP is None:
        return ev, row
    A, s = al
    ev.A_WS, ev.s = A, s
    # With the map in metres, the Sim(3) alignment's scale is the remaining scale error.
    row["scale_error"] = abs(s - 1.0) if report.scaled else None
    T_WP = to_world(A, s, np.asarray(T_SP))
    ev.T_WP_est = T_WP
    ev.T_WP_true = true_table_frame(T_WP, truth)
    row["normal_error_deg"] = math.degrees(math.acos(float(np.clip(abs(T_WP[:3, 1] @ truth.normal_W), -1, 1))))
    inv = np.linalg.inv(T_WP)
    local = truth.corners_W @ inv[:3, :3].T + inv[:3, 3]
    ev.true_table_xz = local[:, [0, 2]]
    hull = report.plane.hull * s
    row["hull_iou"] = convex_iou(hull, ev.true_table_xz)
    row["hull_area"] = polygon_area(convex_hull(hull)) if len(hull) >= 3 else 0.0
    row["table_area"] = polygon_area(convex_hull(ev.true_table_xz))
    return ev, row


def true_intersection(evals: list[PeerEval]) -> np.ndarray:
    """The true tables in P' (each through its peer's table frame and seat), intersected."""
    tables = [hull_to_shared(ev.true_table_xz, ev.theta) for ev in evals if len(ev.true_table_xz) >= 3]
    if not tables:
        return np.zeros((0, 2))
    pts, area = intersect_convex(tables)
    return pts if area > 0 else np.zeros((0, 2))


def intersection_at(stats: PeerReport, at: float | None = None) -> dict | None:
    """The intersection the peer held at wall time `at` (None: its final one), as the peer recorded it
    (leader, epoch, members, pts, area; an event's also t and kind)."""
    network = stats.network
    if at is None:
        return None if network.intersection is None else network.intersection.to_dict()
    held = [e for e in network.events_of("intersection") if e["t"] <= at]
    return held[-1] if held else None


def intersection_iou(stats: PeerReport, truth_inter: np.ndarray, at: float | None = None) -> float | None:
    inter = intersection_at(stats, at)
    if not inter:
        return None
    return convex_iou(np.asarray(inter["pts"], dtype=float).reshape(-1, 2), truth_inter)


def frame_at(stats: PeerReport, t: float) -> list | None:
    """The table frame T_SP the peer had at wall time `t` (its plane history; its final frame when
    the history says nothing)."""
    plane = stats.plane
    before = [h for h in plane.history if h.t <= t]
    if before:
        return before[-1].T_SP
    return plane.T_SP if not plane.history else None


def _true_frame_at(report: PeerReport, ev: PeerEval, truth: RoomTruth, t: float, cache: dict) -> np.ndarray | None:
    T_SP = frame_at(report, t)
    if T_SP is None or ev.A_WS is None:
        return None
    key = id(T_SP)
    if key not in cache:
        cache[key] = true_table_frame(to_world(ev.A_WS, ev.s, np.asarray(T_SP)), truth)
    return cache[key]


def avatar_errors(receiver: PeerReport, rev: PeerEval,
                  senders: dict[str, tuple[PeerReport, PeerEval, RoomTruth]], skip_s: float = 0.0,
                  until: float | None = None) -> dict:
    """Position (cm) and rotation (°) error of every avatar `receiver` computed, per sender.

    Truth (in the receiver's world): T_WPr_true · R_y(θr)⁻¹ · R_y(θs) · T_WPs_true⁻¹ · T_WCs(true),
    with the θs the receiver used for that pose (its own, and the one its seats give the
    sender, into which it re-expressed the pose) and the table frames each had then (the sender's
    when it sent the pose, the receiver's when it computed the avatar); the estimate is the avatar
    mapped to the receiver's world through its alignment. Avatars in the first `skip_s` seconds after the
    receiver's session opened are skipped (seats still settling), and any after `until`.
    """
    out: dict[str, dict] = {}
    if rev.A_WS is None or rev.T_WP_true is None:
        return out
    t0 = receiver.network.t_open + skip_s
    rcache: dict = {}
    for peer, (sender, sev, struth) in senders.items():
        if sev.T_WP_true is None:
            continue
        by_seq = {p.seq: p for p in sender.poses}
        scache: dict = {}
        pos, rot = [], []
        for av in receiver.network.avatars:
            if av.peer != peer or av.t_recv < t0 or (until is not None and av.t_recv > until):
                continue
            sent = by_seq.get(av.seq)
            if sent is None or sent.state != "ok":
                continue
            gt = _gt_at(struth, sent.frame_t)
            if gt is None:
                continue
            T_s = _true_frame_at(sender, sev, struth, sent.t, scache)
            T_r = rev.T_WP_true if rev.truth is None else _true_frame_at(receiver, rev, rev.truth, av.t_recv, rcache)
            if T_s is None or T_r is None:
                continue
            # The receiver re-expresses a pose in the P' of its current seats (protocol v2); a file from
            # before that has no theta_sender: the sender's own θ.
            theta_s = sent.theta if av.theta_sender is None else av.theta_sender
            T_true = avatar_in_slam(T_r, av.theta, camera_in_shared(T_s, gt, theta_s))  # eq. 5, true poses
            T_est = to_world(rev.A_WS, rev.s, av.T_SC_array)
            pos.append(float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])))
            rot.append(_angle_deg(T_est[:3, :3].T @ T_true[:3, :3]))
        if pos:
            out[peer] = {"n": len(pos), "pos_cm_median": 100 * float(np.median(pos)),
                         "pos_cm_p95": 100 * float(np.percentile(pos, 95)),
                         "rot_deg_median": float(np.median(rot)), "rot_deg_p95": float(np.percentile(rot, 95))}
    return out


# ---------------------------------------------------------------------------------------------
# the shared area against what the true tables allow


def table_extents(ev: PeerEval, truth: RoomTruth) -> tuple[float, float] | None:
    """(depth, width) of the true table as this peer's frame sees it: the table's side that P's x
    axis is nearer to perpendicular to is its depth, the other its width."""
    if ev.T_WP_est is None:
        return None
    c = truth.corners_W
    e1, e2 = c[1] - c[0], c[3] - c[0]
    x = ev.T_WP_est[:3, 0]
    a, b = float(np.linalg.norm(e1)), float(np.linalg.norm(e2))
    return (a, b) if abs(x @ e1) / a >= abs(x @ e2) / b else (b, a)


def best_shared_area(extents: list[tuple[float, float]], mode: str) -> dict[str, float]:
    """The largest area aligned, centred rectangles of these (depth, width) share in P'.

    `seated`: with the seats the leader may give (collaboration: up to four users on distinct edges,
    θ = 90° · seat, so at most two users with either parity; classroom: θ = 0 for all, tables
    lined up at the users' edges), `any`: each table turned either way, seats aside."""
    if not extents:
        return {"seated": 0.0, "any": 0.0}
    if mode == "classroom":
        a = min(d for d, _ in extents) * min(w for _, w in extents)
        return {"seated": a, "any": a}
    def area(turned):
        xs = [w if t else d for (d, w), t in zip(extents, turned, strict=True)]
        zs = [d if t else w for (d, w), t in zip(extents, turned, strict=True)]
        return min(xs) * min(zs)
    every = list(itertools.product((False, True), repeat=len(extents)))
    best_any = max(area(t) for t in every)
    if len(extents) > 4:
        seated = area([False] * len(extents))  # θ = 360°/N · i: not multiples of 90°, no rectangle bound
    else:
        seated = max(area(t) for t in every if sum(t) <= 2 and len(t) - sum(t) <= 2)
    return {"seated": seated, "any": best_any}


def shared_area_scores(stats: dict[str, PeerReport], evals: dict[str, PeerEval], truths: dict[str, RoomTruth],
                       truth_inter: np.ndarray, mode: str, at: float | None) -> dict:
    """The leader's shared area at `at` against the true tables: its area, the part of it on every
    true table, the true intersection's IoU, the smallest table and the best achievable areas."""
    inter = None
    for st in stats.values():
        inter = intersection_at(st, at)
        if inter:
            break
    pts = np.asarray(inter["pts"], dtype=float).reshape(-1, 2) if inter else np.zeros((0, 2))
    area = float(inter["area"]) if inter else 0.0
    valid = 0.0
    if len(pts) >= 3 and len(truth_inter) >= 3:
        valid = float(intersect_convex([pts, truth_inter])[1])
    extents = [table_extents(evals[u], truths[u]) for u in stats]
    sizes = [e for e in extents if e is not None]
    best = best_shared_area(sizes, mode) if len(sizes) == len(stats) else {"seated": None, "any": None}
    smallest = min(d * w for d, w in sizes) if sizes else None
    out = {"area": area, "valid_area": valid, "true_area": float(polygon_area(truth_inter)) if len(truth_inter) >= 3
           else 0.0, "iou": convex_iou(pts, truth_inter) if len(pts) >= 3 else None,
           "members": list(inter["members"]) if inter else [], "smallest_table": smallest,
           "best_seated": best["seated"], "best_any": best["any"]}
    for key, den in (("of_smallest", smallest), ("of_best", best["seated"]), ("of_best_any", best["any"])):
        out[key] = area / den if den else None
        out["valid_" + key] = valid / den if den else None
    return out
