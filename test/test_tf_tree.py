"""riav_ros.tf_tree: chains, static and dynamic links, interpolation and the gap rule, with hand-made answers."""
from __future__ import annotations

import math

import numpy as np
import pytest

from riav_ros.tf_tree import TransformLookupError, TransformTree


def _T(x=0.0, y=0.0, z=0.0, yaw_deg=0.0) -> np.ndarray:
    """Translation (x, y, z) and a rotation about z."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = (x, y, z)
    return T


@pytest.fixture
def robot() -> TransformTree:
    """map -(static)-> odom -(dynamic)-> base_link -(static)-> camera; plus a side branch base_link -> lidar."""
    tree = TransformTree()
    tree.add("map", "odom", _T(x=10.0), static=True)
    tree.add("base_link", "camera", _T(z=1.0), static=True)
    tree.add("base_link", "lidar", _T(y=0.5), static=True)
    tree.add("odom", "base_link", _T(x=0.0), 100.0)
    tree.add("odom", "base_link", _T(x=2.0, yaw_deg=90.0), 101.0)  # added out of order on purpose
    tree.add("odom", "base_link", _T(x=1.0), 100.5)
    return tree


def test_chain_composes_static_and_dynamic_links(robot):
    # at 100.5 s the base is at odom x=1: camera = map(10) + 1 forward, 1 up
    np.testing.assert_allclose(robot.lookup("map", "camera", 100.5), _T(x=11.0, z=1.0), atol=1e-12)
    # the reverse lookup is the inverse
    np.testing.assert_allclose(robot.lookup("camera", "map", 100.5), np.linalg.inv(_T(x=11.0, z=1.0)), atol=1e-12)
    # siblings through their common parent: lidar seen from the camera, independent of time
    np.testing.assert_allclose(robot.lookup("camera", "lidar", 100.2), _T(y=0.5, z=-1.0), atol=1e-12)
    np.testing.assert_allclose(robot.lookup("camera", "camera", 3.0), np.eye(4))
    assert robot.frames == ["base_link", "camera", "lidar", "map", "odom"]


def test_interpolation_lerps_translation_and_slerps_rotation(robot):
    # half-way from (x=1, yaw 0) at 100.5 to (x=2, yaw 90) at 101.0: x=1.5, yaw 45 degrees
    got = robot.lookup("odom", "base_link", 100.75, max_gap=1.0)
    np.testing.assert_allclose(got, _T(x=1.5, yaw_deg=45.0), atol=1e-9)
    # a quarter of the way: yaw 22.5 (slerp is uniform in angle, a matrix lerp would not be a rotation)
    got = robot.lookup("map", "camera", 100.625, max_gap=1.0)
    np.testing.assert_allclose(got, _T(x=10.0 + 1.25, yaw_deg=22.5) @ _T(z=1.0), atol=1e-9)


def test_gap_and_range_rules(robot):
    with pytest.raises(TransformLookupError) as err:
        robot.lookup("map", "camera", 100.75, max_gap=0.4)  # bracketing transforms 0.5 s apart
    assert err.value.reason == "pose_gap" and "odom -> base_link" in err.value.detail
    for stamp, reason in ((99.0, "pose_too_old"), (101.5, "pose_timeout")):
        with pytest.raises(TransformLookupError) as err:
            robot.lookup("map", "camera", stamp)
        assert err.value.reason == reason
    # an exact stamp needs no bracket, whatever the gap
    np.testing.assert_allclose(robot.lookup("odom", "base_link", 101.0, max_gap=1e-3), _T(x=2.0, yaw_deg=90.0),
                               atol=1e-12)


def test_a_missing_link_lists_the_frames_seen(robot):
    with pytest.raises(TransformLookupError) as err:
        robot.lookup("map", "camera_optical_frame", 100.0)
    assert err.value.reason == "no_path"
    assert "frames seen: base_link, camera, lidar, map, odom" in str(err.value)
    assert not robot.path_exists("map", "camera_optical_frame") and robot.path_exists("lidar", "map")


def test_replacing_transforms():
    tree = TransformTree()
    tree.add("a", "b", _T(x=1.0), 5.0)
    tree.add("a", "b", _T(x=3.0), 5.0)  # same stamp: replaced
    np.testing.assert_allclose(tree.lookup("a", "b", 5.0), _T(x=3.0))
    tree.add("c", "b", _T(y=1.0), static=True)  # a new parent replaces the edge
    with pytest.raises(TransformLookupError, match="no_path"):
        tree.lookup("a", "b", 5.0)
    np.testing.assert_allclose(tree.lookup("c", "b", 0.0), _T(y=1.0))
    with pytest.raises(ValueError):
        tree.add("a", "a", np.eye(4), static=True)
