"""GroundTruthIntake: the ground-truth topic reading that riav-replay's scoring and riav-finetune share."""
from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from std_msgs.msg import Header

from riav_ros.messages import conversions as cv
from riav_ros.tools.evaluate import GroundTruthIntake


def _depth(metres: float, stamp_ns: int, encoding: str = "32FC1"):
    sec, nanosec = divmod(stamp_ns, 10**9)
    values = np.full((4, 6), metres, np.float32)
    if encoding == "16UC1":
        values = (values * 1000).astype(np.uint16)
    return cv.numpy_to_image(values, encoding, Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id="cam"))


def test_reads_metres_and_counts_what_it_cannot_decode():
    intake = GroundTruthIntake(tolerance_s=1e-3)
    stamp, depth = intake.read(_depth(2.5, 3 * 10**9 + 7, "16UC1"))
    assert stamp == 3 * 10**9 + 7 and depth.dtype == np.float32 and np.allclose(depth, 2.5)
    assert intake.read(cv.numpy_to_image(np.zeros((4, 6, 3), np.uint8), "rgb8", Header())) is None
    assert (intake.messages, intake.errors) == (2, 1)


def test_claims_the_nearest_held_map_within_the_tolerance_once():
    intake = GroundTruthIntake(tolerance_s=1e-3)
    intake.hold(10**9, "a")
    intake.hold(10**9 + 400_000, "b")
    assert intake.claim(10**9 + 2_000_000) is None      # 1.6 ms from the nearest: beyond 1 ms
    assert intake.claim(10**9 + 300_000) == "b"         # 0.1 ms from b, 0.3 ms from a
    assert intake.claim(10**9 + 300_000) == "a"         # b was taken; a is 0.3 ms away
    assert intake.claim(10**9) is None
    assert intake.nearest({5: "x", 10**6 + 5: "y"}, 10**6) == 10**6 + 5


def test_holds_at_most_limit_maps_evicting_the_oldest():
    intake = GroundTruthIntake(tolerance_s=0.0, limit=3)
    for stamp in (40, 10, 30, 20):
        intake.hold(stamp, stamp)
    assert intake.claim(40) is None                      # held first, evicted by the fourth
    assert [intake.claim(s) for s in (10, 30, 20)] == [10, 30, 20]
