"""A camera that loses the picture every few frames keeps mapping new ground.

ORB-SLAM2 takes no keyframe for a second after a relocalisation once the map holds a second's
worth of keyframes. With the picture gone every fifth of a second (noise frames: a hand over
the lens, a flickering source), every frame is within a second of one, so the map stopped
growing at 31 keyframes, and the camera, orbiting on into ground the map never saw, was lost
for good. A keyframe is still taken then when the map is about to be lost.
"""

import numpy as np
import pytest

from coplanar.peer.slam import Settings, System
from coplanar.shared.datasets import open_source
from coplanar.shared.sim import random_room, render_room

START = 40  # frames tracked undisturbed before the picture starts dropping out
EVERY = 6  # then one frame in six is sensor noise


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    # A tuning-half room of bench_generalize (an orbit over a 1.2 m table); every second frame.
    return render_room(random_room(1009, frames=300), tmp_path_factory.mktemp("sim") / "orbit")


def test_relocalised_every_fifth_of_a_second_the_map_still_grows_and_tracking_holds(orbit):
    src = open_source(orbit, with_depth=False)
    frames = list(src)[::2]
    noise = np.random.default_rng(3).integers(0, 256, frames[0].image.shape, dtype=np.uint8)
    system = System(src.intrinsics, Settings(threaded_mapping=False))
    states = []
    try:
        for i, fr in enumerate(frames):
            hostile = i >= START and i % EVERY == 0
            states.append((hostile, system.track(noise if hostile else fr.image, fr.t).state))
        keyframes = system.n_keyframes
    finally:
        system.close()
    assert "ok" in [s for _, s in states[:START]]
    assert all(s != "ok" for hostile, s in states if hostile)
    real = [s for hostile, s in states[START:] if not hostile]
    assert keyframes > round(src.intrinsics.fps) + 1  # grew past the post-relocalisation bound
    # Every real frame after the first dropout relocalises at once (the code before lost the
    # last stretch: 4 of the last 12 tracked, 84 of 92 in all).
    assert real[-12:] == ["ok"] * 12, real
    assert real.count("ok") >= 0.95 * len(real)
