"""Other users as avatars in this peer's SLAM frame (paper eq. 5), and their latency bookkeeping.

A Pose arrives in the shared frame P'; this peer maps it into its own SLAM frame through
its own table frame and seat: T_S C_other = T_SP · R_y(θ_self)⁻¹ · T_P'C_other. An avatar
whose last pose is older than `STALE_S` is shown as lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.geometry import avatar_in_slam, from_pq

# A peer whose last pose is older than this is drawn as lost (PROTOCOL: poses every tracked frame).
STALE_S = 1.0


@dataclass(frozen=True)
class Avatar:
    peer: str
    T_SC: np.ndarray  # the other user's camera in this peer's SLAM frame
    t_sent: float  # sender's clock (Pose.t)
    t_recv: float  # this peer's clock when the avatar was computed
    seq: int
    seat: int | None
    scaled: bool

    def lost(self, now: float) -> bool:
        return now - self.t_recv > STALE_S


def avatar_from_pose(pose, T_SP_self: np.ndarray, theta_self: float, now: float) -> Avatar:
    """The avatar of `pose` (a protocol Pose in P') in this peer's SLAM frame."""
    T_PpC = from_pq(np.asarray(pose.p, dtype=float), np.asarray(pose.q, dtype=float))
    T_SC = avatar_in_slam(T_SP_self, theta_self, T_PpC)
    return Avatar(peer=pose.peer, T_SC=T_SC, t_sent=float(pose.t), t_recv=now, seq=int(pose.seq),
                  seat=pose.seat, scaled=bool(pose.scaled))


def percentiles_ms(samples_s: list[float]) -> dict[str, float | int]:
    """p50/p90/p99/max in milliseconds of a list of durations in seconds."""
    if not samples_s:
        return {"n": 0}
    a = np.asarray(samples_s, dtype=float) * 1e3
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


# --- drawing into the AR view -------------------------------------------------------------------

_NEAR = 0.05


def _project(K: np.ndarray, T_CS: np.ndarray, pts_S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pc = pts_S @ T_CS[:3, :3].T + T_CS[:3, 3]
    z = pc[:, 2]
    uv = (pc @ K.T)[:, :2] / np.where(z > _NEAR, z, 1.0)[:, None]
    return uv, z > _NEAR


def _table_to_S(T_SP: np.ndarray, xz: np.ndarray, y: float = 0.0) -> np.ndarray:
    local = np.column_stack([xz[:, 0], np.full(len(xz), y), xz[:, 1]])
    return local @ T_SP[:3, :3].T + T_SP[:3, 3]


def _polyline(img, K, T_CS, pts_S, color, thickness, closed=True) -> None:
    uv, ok = _project(K, T_CS, pts_S)
    n = len(pts_S)
    for i in range(n if closed else n - 1):
        j = (i + 1) % n
        if ok[i] and ok[j]:
            cv2.line(img, tuple(int(round(v)) for v in uv[i]), tuple(int(round(v)) for v in uv[j]),
                     color, thickness, cv2.LINE_AA)


def draw_overlay(image: np.ndarray, K: np.ndarray, T_SC: np.ndarray, T_SP: np.ndarray, hull_xz: np.ndarray,
                 inter_xz: np.ndarray, avatars: dict[str, Avatar], now: float, self_id: str) -> np.ndarray:
    """Own table outline, the shared area (filled) and the other users as camera frustums."""
    T_CS = np.linalg.inv(T_SC)
    out = image
    if len(inter_xz) >= 3:
        uv, ok = _project(K, T_CS, _table_to_S(T_SP, np.asarray(inter_xz, dtype=float)))
        if np.all(ok):
            layer = out.copy()
            cv2.fillPoly(layer, [np.round(uv).astype(np.int32)], (60, 200, 60), cv2.LINE_AA)
            out = cv2.addWeighted(layer, 0.4, out, 0.6, 0.0)
        _polyline(out, K, T_CS, _table_to_S(T_SP, np.asarray(inter_xz, dtype=float)), (60, 220, 60), 2)
    if len(hull_xz) >= 3:
        _polyline(out, K, T_CS, _table_to_S(T_SP, np.asarray(hull_xz, dtype=float)), (255, 255, 255), 1)
    # Table frame axes at the origin: x red, y (normal) green, z blue, 10 cm.
    axes = _table_to_S(T_SP, np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.0], [0.0, 0.1]]))
    axes[2] = (T_SP @ np.array([0.0, 0.1, 0.0, 1.0]))[:3]
    o = T_SP[:3, 3][None]
    for tip, color in ((axes[1], (0, 0, 255)), (axes[2], (0, 255, 0)), (axes[3], (255, 0, 0))):
        _polyline(out, K, T_CS, np.vstack([o, tip[None]]), color, 2, closed=False)
    y = 24
    for peer, av in sorted(avatars.items()):
        lost = av.lost(now)
        color = (128, 128, 128) if lost else (0, 180, 255)
        if not lost:
            s = 0.12
            corners_C = np.array([[0, 0, 0], [-s, -0.75 * s, s], [s, -0.75 * s, s], [s, 0.75 * s, s],
                                  [-s, 0.75 * s, s]], dtype=float)
            pts_S = corners_C @ av.T_SC[:3, :3].T + av.T_SC[:3, 3]
            for k in range(1, 5):
                _polyline(out, K, T_CS, pts_S[[0, k]], color, 2, closed=False)
            _polyline(out, K, T_CS, pts_S[1:], color, 2)
            uv, ok = _project(K, T_CS, pts_S[:1])
            if ok[0]:
                c = tuple(int(round(v)) for v in uv[0])
                cv2.circle(out, c, 6, color, -1, cv2.LINE_AA)
                cv2.putText(out, peer, (c[0] + 8, c[1] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
        cv2.putText(out, f"{peer}: {'lost' if lost else 'ok'}", (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1,
                    cv2.LINE_AA)
        y += 18
    cv2.putText(out, self_id, (10, out.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1,
                cv2.LINE_AA)
    return out
