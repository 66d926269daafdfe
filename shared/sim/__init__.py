"""Synthetic tabletop rooms with ground truth, written as TUM RGB-D sequences.

`render_room(room_spec("room-a", trajectory="orbit", frames=300), out_dir)` renders a
room (textured table, boxes on it, walls, floor, the calibration marker) along a camera
trajectory; `render_room(random_room(seed), out_dir)` renders a randomized room (table,
marker kind and size, furniture, camera, effects and path drawn from the seed);
`marker_visibility(spec)` says per frame how well the marker is seen, without rendering.
`coplanar sim` is the command-line face of the same calls.
"""

from coplanar.shared.sim.generator import random_room
from coplanar.shared.sim.scene import PRESETS, RoomSpec
from coplanar.shared.sim.sequence import SequenceRenderer, render_room, room_spec
from coplanar.shared.sim.trajectories import RANDOM_TRAJECTORIES, TRAJECTORIES
from coplanar.shared.sim.visibility import best_frame, marker_visibility

__all__ = ["PRESETS", "RANDOM_TRAJECTORIES", "TRAJECTORIES", "RoomSpec", "SequenceRenderer", "best_frame",
           "marker_visibility", "random_room", "render_room", "room_spec"]
