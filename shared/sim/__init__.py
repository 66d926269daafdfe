"""Synthetic tabletop rooms with ground truth, written as TUM RGB-D sequences.

`render_room(room_spec("room-a", trajectory="orbit", frames=300), out_dir)` renders a
room (textured table, boxes on it, walls, floor, the calibration marker) along a camera
trajectory; `coplanar sim` is the command-line face of the same call.
"""

from shared.sim.scene import PRESETS, RoomSpec
from shared.sim.sequence import SequenceRenderer, render_room, room_spec
from shared.sim.trajectories import TRAJECTORIES

__all__ = ["PRESETS", "TRAJECTORIES", "RoomSpec", "SequenceRenderer", "render_room", "room_spec"]
