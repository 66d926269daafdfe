"""Other users as avatars in this peer's SLAM frame (paper eq. 5), and their latency bookkeeping.

A Pose arrives in the shared frame P'; this peer maps it into its own SLAM frame through
its own table frame and seat: T_S C_other = T_SP · R_y(θ_self)⁻¹ · T_P'C_other. An avatar
whose last pose is older than `STALE_S` is shown as lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coplanar.shared.geometry import avatar_in_slam, table_to_shared

# A peer whose last pose is older than this is drawn as lost (PROTOCOL: poses every tracked frame).
STALE_S = 1.0


@dataclass(frozen=True)
class Avatar:
    """Another user's camera as the network computed it from a Pose, with the pose's timing; the AR
    renderer (peer/render.py) draws it. The timing fields default for avatars made by hand (a test, a
    bench, the demo's from a report)."""

    peer: str
    T_SC: np.ndarray  # the other user's camera in this peer's SLAM frame
    t_sent: float = 0.0  # sender's clock (Pose.t)
    t_recv: float = 0.0  # this peer's clock when the avatar was computed
    seq: int = 0
    seat: int | None = None
    scaled: bool = True

    def lost(self, now: float) -> bool:
        return now - self.t_recv > STALE_S


class AvatarMapper:
    """eq. 5 for many poses under one table frame and seat: T_S C = (T_SP · R_y(θ)⁻¹) · T_P'C.

    The left factor is computed once (by shared.geometry) per table frame and seat; each
    pose then costs one quaternion and one 4×4 product. The general geometry functions
    validate every argument, which costs more than the network hop itself, and a Pose's
    fields were already validated by the protocol decoder (finite, unit quaternion).
    """

    def __init__(self, T_SP_self: np.ndarray, theta_self: float) -> None:
        self.M = avatar_in_slam(T_SP_self, theta_self, np.eye(4))

    def __call__(self, pose, now: float, theta_sender: float | None = None) -> Avatar:
        """The avatar of `pose`; `theta_sender` is the θ the current seats give the sender, when
        it differs from the θ the sender applied (protocol v2) the pose is re-expressed first."""
        x, y, z, w = pose.q
        px, py, pz = pose.p
        T = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), px],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), py],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), pz],
            [0.0, 0.0, 0.0, 1.0],
        ])
        if theta_sender is not None and theta_sender != pose.theta:
            T = table_to_shared(theta_sender - pose.theta) @ T
        return Avatar(peer=pose.peer, T_SC=self.M @ T, t_sent=float(pose.t), t_recv=now, seq=int(pose.seq),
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
