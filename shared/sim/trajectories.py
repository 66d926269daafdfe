"""Camera paths of a person at a table: smooth (continuous velocity), human speeds.

Each trajectory is a camera centre C(t), a look-at target L(t) and a small roll r(t),
all built from sinusoids, exponential ease-ins and minimum-jerk blends, so velocity and
angular velocity are continuous. Poses are camera-to-world in the OpenCV convention
(x right, y down, z forward) with the world z axis up.
"""

from __future__ import annotations

import math

import numpy as np

from coplanar.shared.sim.scene import RoomSpec

TRAJECTORIES = ("orbit", "handheld", "walk-in")
# Paths of randomized rooms (`shared.sim.generator`); "orbit" is the preset one with drawn
# radius, speed, height and lean. Any of them also works on a preset room.
RANDOM_TRAJECTORIES = ("marker-first", "walk-up", "seated-sway", "orbit")
ALL_TRAJECTORIES = ("orbit", "handheld", "walk-in", "marker-first", "walk-up", "seated-sway")
EYE_ABOVE_TABLE = 0.42
MAX_SPEED = 0.25          # m/s while seated (orbit, handheld)
LEAN_BACK = 0.28          # horizontal distance from the marker when leaning over it, m
LEAN_UP = 0.40            # eye height above the table when leaning over the marker, m
LEAN_HOLD = 1.0           # s spent leaning over the marker before a seated trajectory moves on


def look_at(C: np.ndarray, L: np.ndarray, roll: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses (OpenCV axes) looking from C to L with `up` up (world z), plus roll."""
    f = L - C
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    right = np.cross(f, np.asarray(up, float))
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(f, right)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x = cr * right + sr * down
    y = -sr * right + cr * down
    T = np.tile(np.eye(4), (len(C), 1, 1))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3] = x, y, f, C
    return T


def pose_looking_at(C, L, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """One camera-to-world pose (OpenCV axes) at C looking at L with `up` up: `look_at` for one camera."""
    C = np.asarray(C, float).reshape(1, 3)
    return look_at(C, np.asarray(L, float).reshape(1, 3), np.zeros(1), up)[0]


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
    t = np.arange(spec.frames) / spec.fps
    if spec.trajectory in _NEW:
        params = dict(spec.trajectory_params) or dict(draw_params(
            spec.trajectory, spec, np.random.default_rng(np.random.SeedSequence([spec.seed, 0x7C]))))
        rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 0x7B]))
        C, L, roll = _NEW[spec.trajectory](spec, t, params, rng)
        return t, look_at(C, L, roll)
    params = dict(spec.trajectory_params)
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 0x7A]))
    W, D = spec.table
    H = spec.table_height
    marker = _marker_center(spec)
    centre = np.array([0.0, 0.0, H])
    eye_z = H + params.get("eye", EYE_ABOVE_TABLE)
    # The person starts on the marker's side of the table, so it is in view from frame 0.
    side = -1.0 if spec.marker_xy[1] <= 0 else 1.0

    if spec.trajectory == "orbit":
        margin = params.get("margin", 0.5)
        a, b = W / 2 + margin, D / 2 + margin
        omega = params.get("speed", MAX_SPEED) / max(a, b)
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
    k = params.get("lean", 1.0)
    lean_pos = marker + np.array([0.0, side * LEAN_BACK * k, LEAN_UP * k]) + np.stack(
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


# ------------------------------------------------------------------ randomized rooms' paths

_OUT = ((0.0, -1.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))   # outward normal of edge 0..3 (-y, +x, +y, -x)
WALK_ACCEL_S = 1.0        # walk-up: seconds to reach walking speed (and to stop)
LEAN_IN_S = 1.6           # walk-up: seconds to lean toward the marker (and back)


def nearest_edge(spec: RoomSpec) -> int:
    """The table edge (0: −y, 1: +x, 2: +y, 3: −x) closest to the marker: where a person
    who is about to calibrate on it sits."""
    W, D = spec.table
    m = _marker_center(spec)
    return int(np.argmin([m[1] + D / 2, W / 2 - m[0], D / 2 - m[1], m[0] + W / 2]))


def _edge(spec: RoomSpec, edge: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(outward unit vector, along-edge unit vector, distance of the edge from the centre)."""
    W, D = spec.table
    o = np.array([*_OUT[int(edge)], 0.0])
    along = np.array([-o[1], o[0], 0.0])
    return o, along, (D / 2 if int(edge) in (0, 2) else W / 2)


def _rot(v: np.ndarray, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], 0.0])


def _from_marker(m: np.ndarray, horiz: np.ndarray, dist: float, from_normal_deg: float) -> np.ndarray:
    """The point `dist` from the marker centre, `from_normal_deg` away from its normal (up),
    toward the horizontal unit vector `horiz`."""
    a = math.radians(from_normal_deg)
    return m + dist * (math.sin(a) * horiz + math.cos(a) * np.array([0.0, 0.0, 1.0]))


def _wander(t: np.ndarray, rng: np.random.Generator, spec: RoomSpec, frac: float) -> np.ndarray:
    """A look target drifting slowly over the table top (±frac of each side)."""
    W, D = spec.table
    return np.stack([_wiggle(t, rng, frac * W, (0.03, 0.1)), _wiggle(t, rng, frac * D, (0.03, 0.1)),
                     np.zeros_like(t)], axis=1) + np.array([0.0, 0.0, spec.table_height])


def _sway(t: np.ndarray, rng: np.random.Generator, amp: tuple[float, float, float], freqs) -> np.ndarray:
    return np.stack([_wiggle(t, rng, a, freqs) for a in amp], axis=1)


def _integral_smoothstep(x: np.ndarray) -> np.ndarray:
    """∫₀ˣ smoothstep: 0 before 0, x − ½ after 1."""
    xc = np.clip(x, 0.0, 1.0)
    return np.where(x < 1.0, 2.5 * xc ** 4 - 3 * xc ** 5 + xc ** 6, x - 0.5)


def _marker_first(spec: RoomSpec, t: np.ndarray, p: dict, rng: np.random.Generator):
    """Looks at the marker from close by first (scale calibration), then backs off and
    looks around the table."""
    m = _marker_center(spec)
    out, _, _ = _edge(spec, p["edge"])
    C0 = _from_marker(m, _rot(out, p["az0"]), p["d0"], p["angle0"])
    C1 = _from_marker(m, _rot(out, p["az1"]), p["d1"], 90.0 - p["elev1"])
    hold, back = p["hold"], p["back"]
    s = _smoothstep((t - hold) / back)[:, None]
    near = _sway(t, rng, (0.03, 0.03, 0.015), (0.15, 0.3))
    far = _sway(t, rng, (0.08, 0.08, 0.04), (0.05, 0.15)) * _smoothstep((t - hold - 0.5 * back) / 2.0)[:, None]
    C = C0 + s * (C1 - C0) + (1 - s) * near + far
    w = _smoothstep((t - hold - 0.3 * back) / (back + 1.5))[:, None]
    L = (1 - w) * (m + _sway(t, rng, (0.01, 0.01, 0.0), (0.1, 0.3))) + w * _wander(t, rng, spec, 0.3)
    return C, L, _wiggle(t, rng, math.radians(3.0), (0.05, 0.2))


def _walk_up_timeline(spec: RoomSpec, p: dict) -> dict:
    out, along, half = _edge(spec, p["edge"])
    start = (half + p["start_dist"]) * out + p["start_lat"] * along
    seat = (half + p["seat_back"]) * out + p["seat_lat"] * along
    length = float(np.linalg.norm(seat - start))
    t1 = max(length / p["speed"], WALK_ACCEL_S)
    arrive = p["go"] + t1 + WALK_ACCEL_S
    lean = arrive + 1.0 + p["lean_wait"]
    return {"start": start, "seat": seat, "length": length, "t1": t1, "arrive": arrive, "lean": lean}


def _walk_up(spec: RoomSpec, t: np.ndarray, p: dict, rng: np.random.Generator):
    """Stands a few metres away looking at the table (the floor below it in view), walks up
    at a human pace, sits down at the edge, looks around, leans toward the marker."""
    H = spec.table_height
    m = _marker_center(spec)
    out, along, _ = _edge(spec, p["edge"])
    tl = _walk_up_timeline(spec, p)
    ta, go, t1, v = WALK_ACCEL_S, p["go"], tl["t1"], p["speed"]
    dist = v * ta * (_integral_smoothstep((t - go) / ta) - _integral_smoothstep((t - go - t1) / ta))
    moving = _smoothstep((t - go) / ta) - _smoothstep((t - go - t1) / ta)         # 0..1, speed / v
    u = (dist / tl["length"])[:, None]
    C = tl["start"] + u * (tl["seat"] - tl["start"])
    sit = _smoothstep((t - tl["arrive"] + 0.5) / 1.5)
    C[:, 2] = p["eye0"] + (H + p["seat_eye"] - p["eye0"]) * sit
    # Gait: a vertical bob at the step rate and a lateral sway at half of it, while walking.
    C[:, 2] += 0.01 * np.sin(2 * np.pi * 1.8 * t) * moving
    C += along * (0.012 * np.sin(2 * np.pi * 0.9 * t) * moving)[:, None]
    seated = _smoothstep((t - tl["arrive"] - 0.5) / 1.5)[:, None]
    C += _sway(t, rng, (0.06, 0.06, 0.02), (0.05, 0.15)) * seated
    table_pt = np.array([0.0, 0.0, H]) + 0.3 * (m - np.array([0.0, 0.0, H]))
    w = _smoothstep((t - tl["arrive"] + 0.5) / 2.0)[:, None]
    L = (1 - w) * (table_pt + _sway(t, rng, (0.05, 0.05, 0.0), (0.05, 0.15))) + w * _wander(t, rng, spec, 0.3)
    lean_pos = _from_marker(m, _rot(out, p["lean_az"]), p["lean_d"], p["lean_angle"]) + \
        _sway(t, rng, (0.02, 0.02, 0.01), (0.15, 0.3))
    lw = (_smoothstep((t - tl["lean"]) / LEAN_IN_S) - _smoothstep((t - tl["lean"] - LEAN_IN_S - p["lean_hold"])
                                                                  / LEAN_IN_S))[:, None]
    C = (1 - lw) * C + lw * lean_pos
    L = (1 - lw) * L + lw * m
    roll = _wiggle(t, rng, math.radians(2.5), (0.05, 0.3))
    return C, L, roll


def _seated_sway(spec: RoomSpec, t: np.ndarray, p: dict, rng: np.random.Generator):
    """Seated at an edge, eye low over the table (a grazing view), swaying side to side and
    forward and back, looking over the table."""
    H = spec.table_height
    out, along, half = _edge(spec, p["edge"])
    P = (half + p["back"]) * out + p["lat"] * along
    z = H + float(np.linalg.norm(P[:2])) * math.tan(math.radians(p["elev"]))
    side = _wiggle(t, rng, p["sway"], (0.04, 0.12))
    fwd = _wiggle(t, rng, p["sway"] * 0.8, (0.04, 0.12))
    C = P + side[:, None] * along + fwd[:, None] * out
    C[:, 2] = z + _wiggle(t, rng, 0.03, (0.05, 0.2))
    m = _marker_center(spec)
    w = _smoothstep((t - 1.0) / 4.0)[:, None]
    L = (1 - w) * (0.5 * m + 0.5 * np.array([0.0, 0.0, H])) + w * _wander(t, rng, spec, 0.25)
    return C, L, _wiggle(t, rng, math.radians(3.0), (0.05, 0.2))


_NEW = {"marker-first": _marker_first, "walk-up": _walk_up, "seated-sway": _seated_sway}


def draw_params(kind: str, spec: RoomSpec, rng: np.random.Generator) -> tuple[tuple[str, float], ...]:
    """Random parameters of a path of `kind` for the room of `spec` (in the ranges the
    generalization suite asks for), as the (name, value) pairs `trajectory_params` holds."""
    edge = nearest_edge(spec)
    W, D = spec.table
    half_along = W / 2 if edge in (0, 2) else D / 2
    _, along, _ = _edge(spec, edge)
    m_lat = float(_marker_center(spec) @ along)

    def u(lo, hi, nd=3):
        return round(float(rng.uniform(lo, hi)), nd)

    if kind == "marker-first":
        p = {"edge": edge, "d0": u(0.4, 0.6), "angle0": u(30, 50, 1), "az0": u(-35, 35, 1), "hold": u(1.0, 2.0, 2),
             "back": u(2.0, 3.0, 2), "d1": u(1.0, 1.3), "elev1": u(30, 45, 1), "az1": u(-30, 30, 1)}
    elif kind == "walk-up":
        p = {"edge": edge, "start_dist": u(2.5, 3.2), "start_lat": u(-0.7, 0.7), "eye0": u(1.5, 1.7),
             "speed": u(0.75, 0.95), "go": u(0.2, 0.6, 2), "seat_back": u(0.35, 0.5),
             "seat_lat": round(float(np.clip(m_lat + rng.uniform(-0.25, 0.25), -0.8 * half_along,
                                             0.8 * half_along)), 3),
             "seat_eye": u(0.35, 0.5), "lean_wait": u(0.2, 0.8, 2), "lean_d": u(0.4, 0.6), "lean_angle": u(25, 45, 1),
             "lean_az": u(-25, 25, 1), "lean_hold": u(1.0, 1.6, 2)}
    elif kind == "seated-sway":
        p = {"edge": edge, "back": u(0.3, 0.5), "lat": round(float(rng.uniform(-0.4, 0.4) * half_along), 3),
             "elev": u(20, 30, 1), "sway": u(0.1, 0.15)}
    elif kind in ("handheld", "walk-in"):
        return ()
    elif kind == "orbit":
        p = {"margin": u(0.4, 0.8), "speed": u(0.15, 0.3), "eye": u(0.35, 0.55), "lean": u(0.75, 1.1)}
    else:
        raise ValueError(f"no random parameters for trajectory {kind!r}")
    return tuple((k, float(v)) for k, v in p.items())
