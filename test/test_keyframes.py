"""DeepVideoMVS keyframe selection: the measures on hand-computed cases, the buffer rules, measurement-frame
choice and order, and whole trajectories (walk, pan, jump, dropout) with expected rows.

Trajectory conventions: camera-to-world 4x4 poses, metres; `walk` moves 0.4 m/s along world x at 30 Hz
(1/75 m per frame), so 7 frames are 0.093 m (< 0.1) and 8 frames 0.107 m: a keyframe every 8th frame.
"""
from __future__ import annotations

import dataclasses
import inspect
import math

import numpy as np
import pytest

from riav_core.keyframes import (
                                 KeyframeBuffer,
                                 KeyframeConfig,
                                 KeyframeDecision,
                                 is_pose_valid,
                                 measurement_penalty,
                                 pose_distance,
                                 simulate,
                                 )

D = KeyframeDecision
WALK_STEP = 0.4 / 30.0  # metres per frame


def rot(axis: str, degrees: float) -> np.ndarray:
    """Rotation about a coordinate axis, right-handed."""
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def pose(R: np.ndarray | None = None, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = centre
    return T


def walk(n: int, start: float = 0.0) -> list[np.ndarray]:
    return [pose(centre=(start + i * WALK_STEP, 0.0, 0.0)) for i in range(n)]


NAN = np.full((4, 4), np.nan)


def feed(buffer, poses) -> list[KeyframeDecision]:
    return [buffer.try_new_keyframe(p, frame=i) for i, p in enumerate(poses)]


# ------------------------------------------------------------------------------------------------ measures

@pytest.mark.parametrize("degrees, expected", [(1.0, 0.0143), (5.0, 0.0712), (7.02, 0.100), (10.0, 0.142),
                                               (45.0, 0.625), (90.0, 1.155)])
def test_rotation_measure_table(degrees, expected):
    combined, r_measure, t_measure = pose_distance(pose(), pose(rot("y", degrees)))
    assert r_measure == pytest.approx(expected, abs=5e-4)
    assert r_measure == pytest.approx(math.sqrt(8.0 / 3.0) * math.sin(math.radians(degrees) / 2), rel=1e-9)
    assert t_measure == pytest.approx(0.0, abs=1e-15)
    assert combined == pytest.approx(r_measure, rel=1e-12)


def test_rotation_measure_is_frobenius_distance_over_sqrt3():
    R = rot("x", 30.0) @ rot("z", -50.0)
    _, r_measure, _ = pose_distance(pose(), pose(R))
    assert r_measure == pytest.approx(np.linalg.norm(R - np.eye(3)) / math.sqrt(3.0), rel=1e-12)


def test_translation_is_centre_distance_and_combined_adds_in_quadrature():
    # Reference rotated 90 deg about z at (1, 2, 3); measurement unrotated, 0.5 m away (3-4-5).
    # Relative rotation is 90 deg: R = sqrt(2 (1 - 1/3)) = sqrt(4/3); combined = sqrt(0.25 + 4/3) = 1.2583.
    combined, r_measure, t_measure = pose_distance(pose(rot("z", 90.0), (1, 2, 3)), pose(None, (1.3, 2.4, 3)))
    assert t_measure == pytest.approx(0.5, abs=1e-12)
    assert r_measure == pytest.approx(math.sqrt(4.0 / 3.0), abs=1e-12)
    assert combined == pytest.approx(math.sqrt(0.25 + 4.0 / 3.0), abs=1e-12)
    assert combined == pytest.approx(1.2583, abs=1e-4)


def test_measures_symmetric_and_world_frame_invariant():
    a = pose(rot("x", 12.0) @ rot("y", -7.0), (0.3, -1.2, 2.0))
    b = pose(rot("z", 25.0), (0.1, -1.0, 2.4))
    world = pose(rot("y", 71.0) @ rot("x", -33.0), (5.0, -3.0, 10.0))
    optical = pose(rot("x", -90.0) @ rot("z", 90.0))  # a fixed change of camera axes (cancels out)
    ab = pose_distance(a, b)
    np.testing.assert_allclose(pose_distance(b, a), ab, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(pose_distance(world @ a, world @ b), ab, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(pose_distance(a @ optical, b @ optical), ab, rtol=1e-12, atol=1e-14)
    assert ab[2] == pytest.approx(np.linalg.norm(b[:3, 3] - a[:3, 3]), rel=1e-12)


def test_extrinsics_instead_of_cam_to_world_change_translation_measure():
    # A: rotated 90 deg about z at (0, 1, 0); B: unrotated at the same centre. Camera-to-world: t = 0.
    # As world-to-camera matrices the translation measure is ||(1, 1, 0)|| = sqrt(2) (world-origin dependent).
    a, b = pose(rot("z", 90.0), (0, 1, 0)), pose(None, (0, 1, 0))
    _, r_c2w, t_c2w = pose_distance(a, b)
    _, r_w2c, t_w2c = pose_distance(np.linalg.inv(a), np.linalg.inv(b))
    assert t_c2w == pytest.approx(0.0, abs=1e-15)
    assert t_w2c == pytest.approx(math.sqrt(2.0), abs=1e-12)
    assert r_w2c == pytest.approx(r_c2w, abs=1e-12)


def test_penalty_formula():
    assert measurement_penalty(0.0, 0.15) == 0.0
    assert measurement_penalty(0.0, 0.20) == pytest.approx(0.0025, abs=1e-15)        # long by 5 cm: x1
    assert measurement_penalty(0.0, 0.10) == pytest.approx(0.0125, abs=1e-15)        # short by 5 cm: x5
    assert measurement_penalty(0.1, 0.0) == pytest.approx(0.01 + 0.1125, abs=1e-15)  # pure rotation
    assert measurement_penalty(0.2, 0.25, optimal_t_score=0.3, optimal_R_score=0.1,
                               short_baseline_weight=2.0, exponent=1.0) == pytest.approx(0.1 + 2 * 0.05)


def test_pose_validity():
    assert is_pose_valid(np.eye(4))
    assert not is_pose_valid(np.full((4, 4), -np.inf))  # ScanNet's marker
    for value in (np.nan, np.inf, -np.inf):
        bad = np.eye(4)
        bad[2, 1] = value
        assert not is_pose_valid(bad)


# ------------------------------------------------------------------------------------------ keyframe rules

def test_threshold_translation_and_rotation():
    buf = KeyframeBuffer()
    assert buf.try_new_keyframe(pose(), "a") is D.FIRST
    assert buf.try_new_keyframe(pose(centre=(0.0999, 0, 0)), "b") is D.SKIPPED
    assert buf.try_new_keyframe(pose(centre=(0.1, 0, 0)), "c") is D.KEYFRAME  # exactly 0.1 m: >= threshold
    # 7.02 deg gives 0.09997 < 0.1 (the threshold angle is 7.0218 deg); 7.03 deg crosses it.
    buf = KeyframeBuffer()
    buf.try_new_keyframe(pose(), 0)
    assert buf.try_new_keyframe(pose(rot("x", 7.02)), 1) is D.SKIPPED
    assert buf.try_new_keyframe(pose(rot("x", 7.03)), 2) is D.KEYFRAME
    # combined: 0.06 m and a 0.0801 rotation measure are each below 0.1, sqrt(0.06^2 + 0.0801^2) = 0.10008
    angle = math.degrees(2 * math.asin(0.0801 / math.sqrt(8.0 / 3.0)))
    buf = KeyframeBuffer()
    buf.try_new_keyframe(pose(), 0)
    assert buf.try_new_keyframe(pose(rot("y", angle), (0.06, 0, 0)), 1) is D.KEYFRAME


def test_stationary_camera_never_makes_keyframes():
    rng = np.random.default_rng(3)
    poses = [pose(rot("y", rng.normal(0, 0.05)), rng.normal(0, 1e-3, 3) + (1, 2, 3)) for _ in range(200)]
    buf = KeyframeBuffer()
    decisions = feed(buf, poses)
    assert decisions[0] is D.FIRST and set(decisions[1:]) == {D.SKIPPED}
    assert len(buf) == 1 and buf.frames == (0,)
    assert simulate(np.array(poses)) == []


def test_drift_is_measured_from_last_keyframe_not_previous_frame():
    decisions = feed(KeyframeBuffer(), walk(41))
    assert [i for i, d in enumerate(decisions) if d is D.KEYFRAME] == [8, 16, 24, 32, 40]


def test_fifo_eviction_keeps_newest_30():
    buf = KeyframeBuffer()
    for i in range(45):
        buf.try_new_keyframe(pose(centre=(0.2 * i, 0, 0)), i)
    assert len(buf) == 30 and buf.frames == tuple(range(15, 45))
    small = KeyframeBuffer(buffer_size=3)
    for i in range(5):
        small.try_new_keyframe(pose(centre=(0.2 * i, 0, 0)), i)
    assert small.frames == (2, 3, 4)


def test_30_invalid_poses_keep_buffer_and_31st_resets():
    buf = KeyframeBuffer()
    feed(buf, walk(17))  # keyframes 0, 8, 16
    assert len(buf) == 3
    for k in range(1, 31):
        assert buf.try_new_keyframe(NAN, "nan") is D.INVALID
        assert buf.invalid_count == k
    assert len(buf) == 3
    assert buf.try_new_keyframe(NAN, "nan") is D.TRACKING_LOST  # the 31st
    assert len(buf) == 0 and buf.tracking_lost_count == 1
    assert buf.try_new_keyframe(NAN, "nan") is D.STILL_LOST and buf.invalid_count == 32
    assert buf.try_new_keyframe(pose(centre=(9, 9, 9)), "x") is D.FIRST and buf.invalid_count == 0
    assert buf.try_new_keyframe(pose(centre=(9.2, 9, 9)), "y") is D.KEYFRAME
    assert buf.get_best_measurement_frames(2) == ["x"]  # first prediction after a restart: one frame


def test_invalid_run_at_start_is_still_lost_not_lost_again():
    buf = KeyframeBuffer()
    decisions = [buf.try_new_keyframe(np.full((4, 4), -np.inf)) for _ in range(35)]
    assert decisions == [D.INVALID] * 30 + [D.STILL_LOST] * 5
    assert buf.tracking_lost_count == 0


def test_valid_pose_resets_invalid_counter():
    buf = KeyframeBuffer()
    buf.try_new_keyframe(pose(), 0)
    for _ in range(3):
        for _ in range(30):
            assert buf.try_new_keyframe(NAN) is D.INVALID
        assert buf.try_new_keyframe(pose()) is D.SKIPPED
    assert len(buf) == 1 and buf.invalid_count == 0


def test_payload_is_opaque_and_pose_is_copied():
    payload = {"image": np.zeros((2, 2)), "id": 7}
    p = pose()
    buf = KeyframeBuffer()
    buf.try_new_keyframe(p, payload)
    p[0, 3] = 5.0  # a caller reusing its array must not move the stored keyframe
    assert buf.try_new_keyframe(pose(centre=(0.05, 0, 0)), "near") is D.SKIPPED
    assert buf.try_new_keyframe(pose(centre=(0.2, 0, 0)), "far") is D.KEYFRAME
    assert buf.get_best_measurement_frames(1)[0] is payload
    np.testing.assert_array_equal(buf.last_keyframe_pose, pose(centre=(0.2, 0, 0)))


def test_reset_and_bad_input():
    buf = KeyframeBuffer()
    feed(buf, walk(20))
    buf.reset()
    assert len(buf) == 0 and buf.last_keyframe_pose is None and buf.get_best_measurement_frames(2) == []
    assert buf.try_new_keyframe(pose(), 0) is D.FIRST
    with pytest.raises(ValueError):
        buf.try_new_keyframe(np.eye(3))
    with pytest.raises(ValueError):
        buf.get_best_measurement_frames(-1)


def test_decide_changes_nothing_until_commit():
    """An uncommitted frame is as if it never came: the next frame is measured from the last committed one."""
    buf = KeyframeBuffer()
    buf.try_new_keyframe(pose(), "origin")
    proposal = buf.decide(pose(centre=(0.2, 0, 0)))
    assert proposal.decision is D.KEYFRAME and len(buf) == 1
    assert buf.decide(pose(centre=(0.2, 0, 0))).decision is D.KEYFRAME  # asking twice gives the same answer
    # 0.05 m from the committed keyframe at 0: too close (with 0.2 committed it would be 0.15 m: a keyframe).
    assert buf.try_new_keyframe(pose(centre=(0.05, 0, 0)), "near") is D.SKIPPED
    committed = KeyframeBuffer()
    committed.try_new_keyframe(pose(), "origin")
    committed.commit(committed.decide(pose(centre=(0.2, 0, 0))), "far")
    assert committed.try_new_keyframe(pose(centre=(0.05, 0, 0)), "near") is D.KEYFRAME
    assert committed.frames == ("origin", "far", "near")


def test_uncommitted_invalid_poses_never_count_towards_tracking_loss():
    buf = KeyframeBuffer()
    buf.try_new_keyframe(pose(), 0)
    for _ in range(40):
        assert buf.decide(NAN).decision is D.INVALID
    assert buf.invalid_count == 0 and len(buf) == 1
    for _ in range(30):
        buf.commit(buf.decide(NAN))
    proposal = buf.decide(NAN)
    assert proposal.decision is D.TRACKING_LOST and len(buf) == 1  # the 31st clears, once committed
    buf.commit(proposal)
    assert len(buf) == 0 and buf.tracking_lost_count == 1


def test_a_stale_proposal_is_refused():
    buf = KeyframeBuffer()
    first = buf.decide(pose())
    buf.commit(buf.decide(pose()), "a")
    with pytest.raises(RuntimeError, match="stale"):
        buf.commit(first, "b")
    proposal = buf.decide(pose(centre=(0.2, 0, 0)))
    buf.reset()
    with pytest.raises(RuntimeError, match="stale"):
        buf.commit(proposal, "c")
    assert len(buf) == 0


# ------------------------------------------------------------------------------------- measurement frames

def buffer_at(xs, **options) -> KeyframeBuffer:
    buf = KeyframeBuffer(**options)
    for i, x in enumerate(xs):
        assert buf.try_new_keyframe(pose(centre=(x, 0, 0)), "abcdefgh"[i]).stored
    return buf


def test_measurement_order_and_clipping():
    # Keyframes at x = 0, .11, .22, .33, reference at .48: baselines .48 .37 .26 .15 m,
    # penalties .33^2 = .1089, .22^2 = .0484, .11^2 = .0121, 0.
    buf = buffer_at([0.0, 0.11, 0.22, 0.33, 0.48])
    best = buf.get_best_measurements(10)
    assert [m.frame for m in best] == ["d", "c", "b", "a"]  # n clipped to len(buffer) - 1 = 4
    np.testing.assert_allclose([m.penalty for m in best], [0.0, 0.0121, 0.0484, 0.1089], atol=1e-12)
    np.testing.assert_allclose([m.translation_measure for m in best], [0.15, 0.26, 0.37, 0.48], atol=1e-12)
    assert buf.get_best_measurement_frames(2) == ["d", "c"]
    assert buf.get_best_measurement_frames(1) == ["d"]
    assert buf.get_best_measurement_frames(0) == []
    # the chosen set is DeepVideoMVS's np.argpartition set (upstream index files list it in that order)
    penalties = [0.1089, 0.0484, 0.0121, 0.0]
    for n in (1, 2, 3, 4):
        upstream = {"abcd"[k] for k in np.argpartition(penalties, n - 1)[:n]}
        assert set(buf.get_best_measurement_frames(n)) == upstream


def test_short_baseline_costs_five_times_more():
    buf = buffer_at([0.0, 0.1, 0.2])  # candidates 0.2 m (long by .05) and 0.1 m (short by .05) from the reference
    best = buf.get_best_measurements(2)
    assert [m.frame for m in best] == ["a", "b"]
    np.testing.assert_allclose([m.penalty for m in best], [0.0025, 0.0125], atol=1e-15)


def test_pure_rotation_penalty():
    buf = KeyframeBuffer()
    buf.try_new_keyframe(pose(), "a")
    assert buf.try_new_keyframe(pose(rot("y", 20.0)), "b") is D.KEYFRAME
    (m,) = buf.get_best_measurements(2)
    assert m.frame == "a"
    assert m.penalty == pytest.approx(8.0 / 3.0 * math.sin(math.radians(10.0)) ** 2 + 0.1125, abs=1e-12)
    assert m.penalty == pytest.approx(0.192910, abs=1e-6)


def test_ties_select_a_lowest_set_and_sort_older_first():
    a, b = pose(), pose(centre=(0.2, 0, 0))
    buf = KeyframeBuffer()
    assert [buf.try_new_keyframe(p, i) for i, p in enumerate([a, b] * 4)] == [D.FIRST] + [D.KEYFRAME] * 7
    # reference is frame 7 (b): the a-frames 0, 2, 4, 6 tie at 0.0025, the b-frames at 0.1125
    assert buf.get_best_measurement_frames(4) == [0, 2, 4, 6]
    three = buf.get_best_measurement_frames(3)
    assert set(three) < {0, 2, 4, 6} and three == sorted(three)
    assert buf.get_best_measurement_frames(7)[4:] == [1, 3, 5]


def test_measurement_frames_come_from_buffer_only():
    buf = KeyframeBuffer(buffer_size=4)
    for i in range(10):
        buf.try_new_keyframe(pose(centre=(0.12 * i, 0, 0)), i)
    assert sorted(buf.get_best_measurement_frames(10)) == [6, 7, 8]


# ------------------------------------------------------------------------------------------- trajectories

def check_rows_follow_rules(poses: np.ndarray, rows, n: int, buffer_size: int = 30) -> None:
    """Independent check of every row: refs are exactly the frames >= 0.1 from the previous keyframe, and each
    measurement set holds the n lowest penalties among the previous buffer_size - 1 keyframes, best first."""
    keyframes: list[int] = []
    expected_refs = []
    found = dict(rows)
    for i, p in enumerate(poses):
        if not is_pose_valid(p):
            continue
        if keyframes and pose_distance(p, poses[keyframes[-1]])[0] < 0.1:
            continue
        keyframes.append(i)
        if len(keyframes) == 1:
            continue
        expected_refs.append(i)
        window = keyframes[-buffer_size:-1]
        penalty = {k: measurement_penalty(*pose_distance(p, poses[k])[1:]) for k in window}
        row = found.get(i, [])
        assert len(row) == min(n, len(window))
        assert [penalty[k] for k in row] == sorted(penalty[k] for k in row)
        assert max(penalty[k] for k in row) <= min([penalty[k] for k in window if k not in row], default=math.inf)
    assert [r for r, _ in rows] == expected_refs


def test_slow_walk_rows():
    poses = np.array(walk(50))
    rows = simulate(poses, 2)
    # baselines 8 and 16 frames (0.107, 0.213 m): penalties 5 * 0.0433^2 = 0.0094 and 0.0634^2 = 0.0040
    assert rows == [(8, [0]), (16, [0, 8]), (24, [8, 16]), (32, [16, 24]), (40, [24, 32]), (48, [32, 40])]
    assert simulate(poses, 1) == [(8, [0]), (16, [0]), (24, [8]), (32, [16]), (40, [24]), (48, [32])]
    assert [len(m) for _, m in simulate(poses, 3)] == [1, 2, 3, 3, 3, 3]


def test_curved_walk_follows_rules_and_is_frame_invariant():
    t = np.arange(600) / 30.0  # 20 s at 0.5 m/s on a 3 m radius circle, camera looking along the path, bobbing
    poses = np.array([pose(rot("y", math.degrees(s / 6.0)) @ rot("x", 3.0 * math.sin(2 * s)),
                           (3 * math.sin(s / 6.0), 0.02 * math.sin(9 * s), 3 * math.cos(s / 6.0))) for s in t])
    rows = simulate(poses, 2)
    assert 90 < len(rows) < 110  # ~0.1 m of combined motion per keyframe: 99 rows
    check_rows_follow_rules(poses, rows, 2)
    world = pose(rot("z", 40.0) @ rot("x", 20.0), (10.0, -4.0, 2.5))
    optical = pose(rot("x", -90.0) @ rot("z", -90.0))
    assert simulate(world @ poses @ optical, 2) == rows


def test_fast_pan_rows():
    # 90 deg/s at 30 Hz: 3 deg per frame; 6 deg = 0.085 < 0.1 <= 9 deg = 0.128, so a keyframe every 3rd frame.
    # Pure rotation: penalty 0.1125 + R^2 prefers the smallest rotation, i.e. the newest keyframes.
    poses = np.array([pose(rot("y", 3.0 * i), (1.0, 2.0, 0.5)) for i in range(120)])
    rows = simulate(poses, 2)
    assert [r for r, _ in rows] == list(range(3, 120, 3))
    assert rows[0] == (3, [0])
    assert all(m == [r - 3, r - 6] for r, m in rows[1:])


def test_jump_default_is_predicted_from_before_the_jump():
    poses = walk(40) + walk(20, start=40 * WALK_STEP + 5.0)  # teleport 5 m at frame 40
    poses = np.array(poses)
    rows = dict(simulate(poses, 2))
    assert rows[40] == [32, 24]  # no cap: 5.1 m baselines (penalty ~24.6) are still used
    buf = KeyframeBuffer()
    feed(buf, poses[:41])
    assert buf.get_best_measurements(1)[0].penalty == pytest.approx((5.0 + 8 * WALK_STEP - 0.15) ** 2, rel=1e-9)
    check_rows_follow_rules(poses, simulate(poses, 2), 2)


def test_short_dropout_keeps_buffer():
    poses = np.array(walk(60))
    poses[20:40] = np.nan  # 20 invalid frames (<= 30): ignored, next pose compared with keyframe 16
    rows = simulate(poses, 2)
    # at 40: baselines to 16, 8, 0 are .32, .43, .53 m -> 16, 8; at 48: 40 (.107 m) then 16 (.43 m)
    assert rows == [(8, [0]), (16, [0, 8]), (40, [16, 8]), (48, [40, 16]), (56, [40, 48])]
    check_rows_follow_rules(poses, rows, 2)


def test_long_dropout_resets_on_31st():
    poses = np.array(walk(80))
    poses[20:60] = np.nan
    decisions = feed(KeyframeBuffer(), poses)
    assert decisions[20:50] == [D.INVALID] * 30
    assert decisions[50] is D.TRACKING_LOST and decisions[50].resets_state
    assert decisions[51:60] == [D.STILL_LOST] * 9
    assert decisions[60] is D.FIRST and not decisions[60].predicts
    assert simulate(poses, 2) == [(8, [0]), (16, [0, 8]), (68, [60]), (76, [60, 68])]


def test_time_based_tracking_loss():
    stamps = np.arange(40) * 0.125  # 8 Hz: 30 frames would be 3.75 s, far more than "over a second"
    poses = np.array(walk(40))
    poses[10:30] = np.nan  # last valid pose at 1.125 s
    assert D.TRACKING_LOST not in feed(KeyframeBuffer(), poses)  # frame rule: 20 invalid frames are ignored
    buf = KeyframeBuffer(tracking_lost_frames=None, tracking_lost_timeout_s=1.0)
    decisions = [buf.try_new_keyframe(p, i, stamp=s) for i, (p, s) in enumerate(zip(poses, stamps))]
    assert decisions[10:18] == [D.INVALID] * 8  # frame 17 at 2.125 s: exactly 1.0 s, not more
    assert decisions[18] is D.TRACKING_LOST  # 1.125 s without a valid pose
    assert decisions[19:30] == [D.STILL_LOST] * 11 and decisions[30] is D.FIRST
    rows = simulate(poses, 2, stamps=stamps, tracking_lost_frames=None, tracking_lost_timeout_s=1.0)
    assert rows == [(8, [0]), (38, [30])]
    with pytest.raises(ValueError):
        KeyframeBuffer(tracking_lost_timeout_s=1.0).try_new_keyframe(pose(), 0)


def test_time_based_silent_topic_restarts():
    buf = KeyframeBuffer(tracking_lost_timeout_s=1.0)
    for i, p in enumerate(walk(10)):
        buf.try_new_keyframe(p, i, stamp=0.1 * i)
    decision = buf.try_new_keyframe(pose(centre=(0.3, 0, 0)), "late", stamp=2.5)  # 1.6 s of silence
    assert decision is D.RESTARTED and buf.frames == ("late",)


def test_min_measurement_frames_reproduces_riav_key_rows():
    poses = np.array(walk(120))
    poses[30:70] = np.nan  # one tracking loss: two (re)starts
    full = simulate(poses, 2)
    riav = simulate(poses, 2, min_measurement_frames=2)
    assert riav == [row for row in full if len(row[1]) == 2]
    assert len(full) - len(riav) == 2
    decisions = feed(KeyframeBuffer(min_measurement_frames=2), poses)
    assert decisions[8] is D.KEYFRAME_NO_PREDICTION and decisions[8].stored and not decisions[8].predicts


# ------------------------------------------------------------------------------------------ configuration

def test_reference_codes_and_defaults():
    assert [int(d) for d in (D.FIRST, D.KEYFRAME, D.SKIPPED, D.TRACKING_LOST, D.STILL_LOST, D.INVALID)] == \
        [0, 1, 2, 3, 4, 5]
    assert [d for d in D if d.predicts] == [D.KEYFRAME]
    cfg = KeyframeConfig()
    assert (cfg.buffer_size, cfg.keyframe_pose_distance, cfg.optimal_t_score, cfg.optimal_R_score,
            cfg.short_baseline_weight, cfg.penalty_exponent, cfg.tracking_lost_frames) == (30, 0.1, 0.15, 0.0,
                                                                                          5.0, 2.0, 30)
    assert (cfg.tracking_lost_timeout_s, cfg.min_measurement_frames) == (None, 1)
    signature = inspect.signature(KeyframeBuffer)
    for name in ("buffer_size", "keyframe_pose_distance", "optimal_t_score", "optimal_R_score"):
        assert signature.parameters[name].default == getattr(cfg, name)
    assert KeyframeBuffer().config == cfg
    assert KeyframeBuffer.from_config(KeyframeConfig(buffer_size=5)).config.buffer_size == 5
    assert KeyframeBuffer(12, 0.2).config == KeyframeConfig(buffer_size=12, keyframe_pose_distance=0.2)


@pytest.mark.parametrize("options", [dict(buffer_size=0), dict(keyframe_pose_distance=-0.1),
                                     dict(min_measurement_frames=30), dict(tracking_lost_timeout_s=0.0)])
def test_invalid_options_rejected(options):
    with pytest.raises(ValueError):
        KeyframeBuffer(**options)


def test_unknown_option_and_frozen_config():
    with pytest.raises(TypeError):
        KeyframeBuffer(tracking_lost_seconds=1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        KeyframeConfig().buffer_size = 3  # type: ignore[misc]
