"""The avatar hot path equals eq. 5 as shared.geometry states it, and stale avatars are lost."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from coplanar.peer.avatars import STALE_S, AvatarMapper, percentiles_ms
from coplanar.shared.geometry import avatar_in_slam, from_pq, rotation_about, se3, table_to_shared, to_pq
from coplanar.shared.protocol import Pose

unit = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(ax=st.tuples(unit, unit, unit), angle=st.floats(-3.1, 3.1), theta=st.floats(0.0, 6.28),
       p=st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3)),
       bx=st.tuples(unit, unit, unit), bangle=st.floats(-3.1, 3.1))
def test_mapper_equals_eq5(ax, angle, theta, p, bx, bangle):
    axis = np.array(ax) + np.array([0.0, 0.0, 1e-3])
    T_SP = se3(rotation_about(axis / np.linalg.norm(axis), angle), np.array([0.3, -0.1, 1.2]))
    baxis = np.array(bx) + np.array([1e-3, 0.0, 0.0])
    T_PpC = se3(rotation_about(baxis / np.linalg.norm(baxis), bangle), np.array(p))
    pp, qq = to_pq(T_PpC)
    pose = Pose(peer="b", seq=3, t=10.0, state="ok", p=tuple(pp), q=tuple(qq), scaled=True,
                mode="collaboration", seat=1)
    got = AvatarMapper(T_SP, theta)(pose, now=10.001)
    expected = avatar_in_slam(T_SP, theta, from_pq(pp, qq))
    np.testing.assert_allclose(got.T_SC, expected, atol=1e-12)
    assert got.peer == "b" and got.seq == 3 and got.seat == 1


def test_avatar_is_lost_after_one_second_without_a_pose():
    pose = Pose(peer="b", seq=1, t=0.0, state="ok", p=(0.0, 0.0, 1.0), q=(0.0, 0.0, 0.0, 1.0), scaled=True,
                mode="classroom", seat=None)
    av = AvatarMapper(np.eye(4), 0.0)(pose, now=100.0)
    assert not av.lost(100.0 + STALE_S - 0.01)
    assert av.lost(100.0 + STALE_S + 0.01)


def test_percentiles_in_ms():
    out = percentiles_ms([0.001] * 99 + [0.1])
    assert out["n"] == 100 and abs(out["p50"] - 1.0) < 1e-9 and out["max"] == 100.0
    assert percentiles_ms([]) == {"n": 0}


def test_pose_from_a_sender_lagging_a_seat_change_is_re_expressed():
    T_SP = se3(rotation_about(np.array([0.0, 1.0, 0.0]), 0.4), np.array([0.2, 0.0, 1.0]))
    T_P = se3(rotation_about(np.array([1.0, 0.0, 0.0]), 0.3), np.array([0.5, 0.6, -0.7]))  # sender's camera in P
    old, new = np.pi, 2 * np.pi / 3  # n went from 2 to 3: the sender still used its old seat angle
    pp, qq = to_pq(table_to_shared(old) @ T_P)
    pose = Pose(peer="b", seq=1, t=0.0, state="ok", p=tuple(pp), q=tuple(qq), scaled=True,
                mode="collaboration", seat=1, theta=old)
    got = AvatarMapper(T_SP, 0.0)(pose, now=0.0, theta_sender=new)
    expected = avatar_in_slam(T_SP, 0.0, table_to_shared(new) @ T_P)
    np.testing.assert_allclose(got.T_SC, expected, atol=1e-12)
