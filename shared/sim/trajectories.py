"""Camera paths of a person at a table: smooth (continuous velocity), human speeds.

Each trajectory is a camera centre C(t), a look-at target L(t) and a small roll r(t),
all built from sinusoids, exponential ease-ins and minimum-jerk blends, so velocity and
angular velocity are continuous. Poses are camera-to-world in the OpenCV convention
(x right, y down, z forward) with the world z axis up.
"""

from __future__ import annotations

import math

import numpy as np

from shared.sim.scene import RoomSpec

TRAJECTORIES = ("orbit", "handheld", "walk-in")
EYE_ABOVE_TABLE = 0.42
MAX_SPEED = 0.25          # m/s while seated (orbit, handheld)
LEAN_BACK = 0.28          # horizontal distance from the marker when leaning over it, m
LEAN_UP = 0.40            # eye height above the table when leaning over the marker, m
LEAN_HOLD = 1.0           # s spent leaning over the marker before a seated trajectory moves on


def look_at(C: np.ndarray, L: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses looking from C to L with world z up, plus roll."""
    f = L - C
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(f, up)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(f, right)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x = cr * right + sr * down
    y = -sr * right + cr * down
    T = np.tile(np.eye(4), (len(C), 1, 1))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3] = x, y, f, C
    return T


def _wiggle(t: np.ndarray, rng: np.random.Generator, amp: float, freqs: tuple[float, float], n: int = 3):
    """Sum of `n` sinusoids with random frequencies in `freqs` Hz and phases; peak ≤ amp."""
    out = np.zeros_like(t)
    for _ in range(n):
        f = rng.uniform(*freqs)
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out * amp / n


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend 0 → 1 on x ∈ [0, 1] (zero velocity and acceleration at both ends)."""
    x = np.clip(x, 0.0, 1.0)
    return x ** 3 * (10 - 15 * x + 6 * x ** 2)


def _ease(t: np.ndarray, tau: float) -> np.ndarray:
    """∫ (1 − e^{−t/τ}) dt: a path parameter that starts at rest and reaches unit speed."""
    return t - tau * (1.0 - np.exp(-t / tau))


def _marker_center(spec: RoomSpec) -> np.ndarray:
    W, D = spec.table
    return np.array([spec.marker_xy[0] * W / 2, spec.marker_xy[1] * D / 2, spec.table_height])


def poses(spec: RoomSpec) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (N,), T_wc (N, 4, 4)) for `spec.trajectory`."""
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 0x7A]))
    t = np.arange(spec.frames) / spec.fps
    W, D = spec.table
    H = spec.table_height
    marker = _marker_center(spec)
    centre = np.array([0.0, 0.0, H])
    eye_z = H + EYE_ABOVE_TABLE
    # The person starts on the marker's side of the table, so it is in view from frame 0.
    side = -1.0 if spec.marker_xy[1] <= 0 else 1.0

    if spec.trajectory == "orbit":
        a, b = W / 2 + 0.5, D / 2 + 0.5
        omega = MAX_SPEED / max(a, b)
        # Start on the ellipse behind the marker, so leaning over it is a short move.
        phi0 = math.atan2(marker[1] / b, marker[0] / a)
        # The orbit begins when the lean over the marker (below) starts to end.
        phi = phi0 + omega * _ease(np.maximum(t - LEAN_HOLD, 0.0), 3.0)
        r = 1.0 + _wiggle(t, rng, 0.04, (0.05, 0.15))
        C = np.stack([a * r * np.cos(phi), b * r * np.sin(phi),
                      eye_z + _wiggle(t, rng, 0.05, (0.05, 0.2))], axis=1)
        # Look at the marker first (scale calibration), then drift to the table centre.
        w = _smoothstep((t - 1.5) / 5.0)[:, None]
        L = (1 - w) * marker + w * centre
        L = L + np.stack([_wiggle(t, rng, 0.08 * W, (0.03, 0.1)), _wiggle(t, rng, 0.08 * D, (0.03, 0.1)),
                          np.zeros_like(t)], axis=1) * w
        roll = _wiggle(t, rng, math.radians(3.0), (0.05, 0.2))
    elif spec.trajectory == "handheld":
        C = np.stack([
            0.3 * W / 2 * np.sin(2 * np.pi * 0.04 * t) * _smoothstep(t / 2.0) + _wiggle(t, rng, 0.12, (0.05, 0.15)),
            side * (D / 2 + 0.45) + _wiggle(t, rng, 0.08, (0.05, 0.15)),
            eye_z + _wiggle(t, rng, 0.05, (0.05, 0.2)),
        ], axis=1)
        # Hand tremor: millimetres at a few hertz.
        C += np.stack([_wiggle(t, rng, 0.003, (2.0, 5.0)) for _ in range(3)], axis=1)
        w = _smoothstep((t - 1.5) / 5.0)[:, None]
        wander = np.stack([_wiggle(t, rng, 0.3 * W, (0.03, 0.08)), _wiggle(t, rng, 0.25 * D, (0.03, 0.08)),
                           np.zeros_like(t)], axis=1)
        L = (1 - w) * marker + w * (centre + wander)
        L = L + np.stack([_wiggle(t, rng, 0.004, (2.0, 5.0)) for _ in range(3)], axis=1)
        roll = _wiggle(t, rng, math.radians(4.0), (0.05, 0.3)) + _wiggle(t, rng, math.radians(0.2), (2.0, 5.0))
    elif spec.trajectory == "walk-in":
        T_walk = 8.0
        start = np.array([0.5 * W, side * (D / 2 + 2.0), 1.6])
        seat = np.array([0.0, side * (D / 2 + 0.5), eye_z])
        s = _smoothstep(t / T_walk)[:, None]
        C = (1 - s) * start + s * seat
        # Gait bob while walking, fading out as the person sits down.
        gait = np.sin(2 * np.pi * 1.8 * t) * 0.015 * np.sin(np.pi * np.clip(t / T_walk, 0, 1))
        C[:, 2] += gait
        seated = _smoothstep((t - T_walk) / 2.0)
        C += np.stack([_wiggle(t, rng, 0.08, (0.05, 0.15)) * seated, _wiggle(t, rng, 0.05, (0.05, 0.15)) * seated,
                       _wiggle(t, rng, 0.03, (0.05, 0.15)) * seated], axis=1)
        wl = _smoothstep((t - T_walk + 1.0) / 4.0)[:, None]
        L = (1 - wl) * marker + wl * centre
        roll = _wiggle(t, rng, math.radians(3.0), (0.05, 0.3))
    else:
        raise ValueError(f"unknown trajectory {spec.trajectory!r}; choose one of {', '.join(TRAJECTORIES)}")
    # Scale calibration: the person leans over the marker (about half a metre away, looking
    # well down) at the start — seated trajectories — or once seated after walking in.
    # A slow sway while leaning gives the monocular initialiser its parallax.
    lean_pos = marker + np.array([0.0, side * LEAN_BACK, LEAN_UP]) + np.stack(
        [_wiggle(t, rng, 0.04, (0.15, 0.3)), _wiggle(t, rng, 0.02, (0.15, 0.3)), _wiggle(t, rng, 0.02, (0.1, 0.3))],
        axis=1)
    if spec.trajectory == "walk-in":
        lean = _smoothstep((t - T_walk + 1.0) / 2.5) - _smoothstep((t - T_walk - 3.0) / 2.5)
    else:
        lean = 1.0 - _smoothstep((t - LEAN_HOLD) / 5.0)
    lean = lean[:, None]
    C = (1 - lean) * C + lean * lean_pos
    L = (1 - lean) * L + lean * marker
    return t, look_at(C, L, roll)
