#!/usr/bin/env python3
"""Mutation pass: plausible one-line bugs, each applied to a temporary copy of the repository, and the tests
that should catch it run against that copy. The working tree is never modified.

    python scripts/mutants.py                 # every mutant; prints a table, the kill rate and the survivors
    python scripts/mutants.py --only w2c_poses confidence_mean --markdown
    python scripts/mutants.py --list
    python scripts/mutants.py --only w2c_poses --tests "test/test_known_answers.py -k replay_of"

A mutant is killed when its tests fail (or error, or time out); it survives when they pass. Each mutant
runs a small selection of tests, chosen to be the ones that ought to notice, so that the whole pass stays
affordable (about 15 minutes on 2 busy cores). Before the mutants, the union of the selections runs on the
unmutated copy: a selection that fails there would make every kill meaningless. A mutant that cannot
change behaviour carries an ``equivalent`` reason instead and is reported, not counted.

The copy holds the files git tracks or would track (``git ls-files -co --exclude-standard``); tests run
with the copy first on PYTHONPATH, so subprocesses such as the console scripts import the mutated code too.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

KNOWN = "test/test_known_answers.py"
PROMISES = "test/test_promises.py"
BAG_TIMES = ("test/test_bag.py", f"{KNOWN}::test_bag_times_window_and_metadata_are_the_ones_written")


@dataclasses.dataclass(frozen=True)
class Mutant:
    """One plausible bug: ``old`` (exactly once in ``path``) replaced by ``new``, caught by ``tests``."""

    name: str
    area: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]  # pytest arguments (paths, node ids, -k expressions)
    equivalent: str = ""  # why the mutant cannot change behaviour; such a mutant is not run


MUTANTS: tuple[Mutant, ...] = (
    # -- geometry reaching the model ------------------------------------------------------------------------
    Mutant("w2c_poses", "pipeline", "riav_ros/pipeline/depth_pipeline.py",
           "poses = torch.from_numpy(np.stack([v.cam_to_world for v in views])",
           "poses = torch.from_numpy(np.stack([np.linalg.inv(v.cam_to_world) for v in views])",
           (KNOWN, "-k", "odometry or replay_of")),
    Mutant("relative_pose_inverted", "geometry", "riav_core/geometry.py",
           "    return affine_inverse(cam_to_world[:, 1:]) @ cam_to_world[:, :1]",
           "    return affine_inverse(affine_inverse(cam_to_world[:, 1:]) @ cam_to_world[:, :1])",
           ("test/test_geometry.py", "test/test_plane_sweep.py")),
    Mutant("inverse_depth_bins_reversed", "geometry", "riav_core/geometry.py",
           "(1.0 - i / (num_bins - 1))", "(i / (num_bins - 1))", ("test/test_geometry.py",)),
    Mutant("grid_half_pixel", "geometry", "riav_core/geometry.py",
           "u = (pts[:, :, 0] / z - width / 2) / (width / 2)", "u = (pts[:, :, 0] / z - (width - 1) / 2) / (width / 2)",
           ("test/test_geometry.py", "test/test_plane_sweep.py", "test/test_model_parity.py")),
    Mutant("scale_factors_swapped", "geometry", "riav_core/geometry.py",
           "    sx, sy = dst_size[0] / src_size[0], dst_size[1] / src_size[1]",
           "    sy, sx = dst_size[0] / src_size[0], dst_size[1] / src_size[1]",
           (KNOWN, "-k", "non_uniform or replay_of")),
    Mutant("principal_point_no_half_pixel", "geometry", "riav_core/geometry.py",
           "out[0, 2] = (out[0, 2] + shift) * sx - shift", "out[0, 2] = out[0, 2] * sx", (KNOWN, "-k", "non_uniform")),
    Mutant("camera_from_pose_frame_inverted", "pipeline", "riav_ros/pipeline/depth_pipeline.py",
           "return None if np.allclose(T, np.eye(4)) else T",
           "return None if np.allclose(T, np.eye(4)) else np.linalg.inv(T)", (KNOWN, "-k", "odometry or camera_from")),
    Mutant("pose_frame_composed_on_the_left", "conversions", "riav_ros/messages/conversions.py",
           "T = T @ pose_from_camera", "T = pose_from_camera @ T", (KNOWN, "-k", "odometry or camera_from")),
    Mutant("undistort_sign_flipped", "pipeline", "riav_ros/pipeline/depth_pipeline.py",
           "cv2.initUndistortRectifyMap(camera.K, camera.D, None",
           "cv2.initUndistortRectifyMap(camera.K, -camera.D, None",
           (KNOWN, "-k", "undistortion or replay_of")),
    Mutant("fisheye_sign_flipped", "pipeline", "riav_ros/pipeline/depth_pipeline.py",
           "initUndistortRectifyMap(camera.K, camera.D, np.eye(3)", "initUndistortRectifyMap(camera.K, -camera.D, np.eye(3)",
           (KNOWN, "-k", "undistortion")),
    Mutant("camera_output_with_model_k", "pipeline", "riav_ros/pipeline/depth_pipeline.py",
           "K, rgb = reference.K, reference.rgb", "K, rgb = reference.K_small, reference.rgb",
           (KNOWN, "-k", "back_projected")),
    # -- outputs ---------------------------------------------------------------------------------------------
    Mutant("points_min_depth_ignored", "pipeline", "riav_ros/pipeline/depth_pipeline.py",
           "min_depth=params.points_min_depth,", "min_depth=0.0,", (KNOWN, "-k", "depth_band")),
    Mutant("cloud_x_uses_cy", "conversions", "riav_ros/messages/conversions.py",
           'points["x"] = ((cols[None, :] - cx) / fx)', 'points["x"] = ((cols[None, :] - cy) / fx)',
           (KNOWN, "-k", "back_projected")),
    Mutant("cloud_rgb_as_bgr", "conversions", "riav_ros/messages/conversions.py",
           "packed = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]",
           "packed = (rgb[..., 2] << 16) | (rgb[..., 1] << 8) | rgb[..., 0]", (KNOWN, "-k", "back_projected")),
    Mutant("bgr8_not_swapped", "conversions", "riav_ros/messages/conversions.py",
           "return np.ascontiguousarray(pixels[..., ::-1])", "return np.ascontiguousarray(pixels)",
           ("test/test_conversions.py",)),
    Mutant("confidence_mean", "model", "riav_core/model/depth_head.py",
           "    return total\n", "    return total / 4\n", (KNOWN, "-k", "confidence")),
    # -- sync ------------------------------------------------------------------------------------------------
    Mutant("interpolation_weights_swapped", "sync", "riav_ros/inputs/sync.py",
           "(1.0 - alpha) * T0[:3, 3] + alpha * T1[:3, 3]", "alpha * T0[:3, 3] + (1.0 - alpha) * T1[:3, 3]",
           ("test/test_sync.py",)),
    Mutant("small_backwards_jump_ignored", "sync", "riav_ros/inputs/sync.py",
           "if stamp < last - _SAME_STAMP_S:", "if stamp < last - 1.0:", ("test/test_sync.py",)),
    Mutant("max_pose_gap_not_updated", "node parameters", "riav_ros/pipeline/depth_pipeline.py",
           "self._sync.max_pose_gap = params.max_pose_gap", "self._sync.max_pose_gap = old.max_pose_gap",
           (PROMISES, "-k", "max_pose_gap")),
    Mutant("max_time_jump_not_updated", "node parameters", "riav_ros/pipeline/depth_pipeline.py",
           "self._sync.max_time_jump = params.max_time_jump", "self._sync.max_time_jump = old.max_time_jump",
           (PROMISES, "-k", "max_time_jump")),
    # -- keyframes -------------------------------------------------------------------------------------------
    Mutant("keyframe_distance_of_world_to_camera", "keyframes", "riav_core/keyframes.py",
           "relative = np.dot(np.linalg.inv(reference), measurement)",
           "relative = np.dot(reference, np.linalg.inv(measurement))", ("test/test_keyframes.py",)),
    Mutant("short_baseline_weight_on_long_baselines", "keyframes", "riav_core/keyframes.py",
           "    if t_diff < 0.0:", "    if t_diff > 0.0:", ("test/test_keyframes.py",)),
    Mutant("keyframe_threshold_strict", "keyframes", "riav_core/keyframes.py",
           "elif not _measures(pose, self._entries[-1].cam_to_world)[0] >= cfg.keyframe_pose_distance:",
           "elif not _measures(pose, self._entries[-1].cam_to_world)[0] > cfg.keyframe_pose_distance:",
           ("test/test_keyframes.py",)),
    Mutant("tracking_lost_timeout_0_not_off", "node parameters", "riav_ros/pipeline/depth_pipeline.py",
           "tracking_lost_timeout_s=params.tracking_lost_timeout or None",
           "tracking_lost_timeout_s=params.tracking_lost_timeout or 1.0", (PROMISES, "-k", "tracking_lost")),
    Mutant("keyframe_buffer_size_ignored", "node parameters", "riav_ros/pipeline/depth_pipeline.py",
           "buffer_size=params.keyframe_buffer_size,", "buffer_size=30,", (PROMISES, "-k", "keyframe_buffer_size")),
    Mutant("pose_buffer_size_ignored", "node parameters", "riav_ros/pipeline/depth_pipeline.py",
           "pose_buffer_size=params.pose_buffer_size,", "pose_buffer_size=400,", (PROMISES, "-k", "pose_buffer_size")),
    # -- node ------------------------------------------------------------------------------------------------
    Mutant("input_queue_depth_from_output", "node parameters", "riav_ros/node/cameras.py",
           "depth=params.input_queue_depth,", "depth=params.output_queue_depth,", (PROMISES, "-k", "qos")),
    Mutant("input_reliability_inverted", "node parameters", "riav_ros/node/cameras.py",
           'if params.input_reliability == "best_effort"', 'if params.input_reliability != "best_effort"',
           (PROMISES, "-k", "qos")),
    Mutant("outputs_without_subscribers_computed", "node", "riav_ros/node/cameras.py",
           "if pub.get_subscription_count() > 0)", "if pub.get_subscription_count() >= 0)",
           (PROMISES, "-k", "subscribed")),
    Mutant("preprocess_error_keeps_the_buffer", "pipeline", "riav_ros/pipeline/depth_pipeline.py",
           "                    continue\n            self.keyframes.commit(proposal, keyframe)",
           "                    self.keyframes.reset()\n                    continue\n"
           "            self.keyframes.commit(proposal, keyframe)",
           ("test/test_faults.py", "-k", "preprocess or cannot_be_prepared")),
    # -- bags ------------------------------------------------------------------------------------------------
    Mutant("writer_publish_time_as_log_time", "bag writer", "riav_ros/bag/writer.py",
           "publish_time=log_time if publish_time_ns is None else int(publish_time_ns)",
           "publish_time=log_time", BAG_TIMES),
    Mutant("writer_duration_off", "bag writer", "riav_ros/bag/writer.py",
           'duration = (self._t_max - self._t_min) if self._t_min is not None else 0',
           'duration = self._t_max if self._t_min is not None else 0', BAG_TIMES),
    Mutant("reader_end_inclusive", "bag reader", "riav_ros/bag/reader.py",
           "                        if lo <= t < hi:", "                        if lo <= t <= hi:", BAG_TIMES),
    Mutant("reader_topic_filter_ignored", "bag reader", "riav_ros/bag/reader.py",
           "if resolved is None or (wanted is not None and resolved[0] not in wanted):", "if resolved is None:",
           BAG_TIMES),
    # -- replay ----------------------------------------------------------------------------------------------
    Mutant("replay_namespace_ignored", "replay", "riav_ros/tools/replay.py",
           "namespace=args.namespace,", 'namespace="",', (PROMISES, "-k", "namespace")),
    Mutant("replay_gt_tolerance_ignored", "replay", "riav_ros/tools/replay.py",
           "tolerance_s=self.gt_tolerance_s,", "tolerance_s=1e-3,", (PROMISES, "-k", "gt_tolerance")),
    Mutant("replay_param_error_exit_1", "replay", "riav_ros/tools/replay.py",
           '        print(f"riav-replay: parameter error: {err}", file=sys.stderr)\n        return 2',
           '        print(f"riav-replay: parameter error: {err}", file=sys.stderr)\n        return 1',
           (PROMISES, "-k", "exits_2")),
    Mutant("replay_outputs_logged_at_zero", "replay", "riav_ros/tools/replay.py",
           "self.writer.write(topic, msg, self.log_time_ns)", "self.writer.write(topic, msg, 0)",
           ("test/test_replay.py", "-k", "stamped_like")),
    # -- fine-tuning ---------------------------------------------------------------------------------------
    Mutant("finetune_latest_ignores_the_start", "fine-tuning", "riav_core/train/finetune.py",
           "        return score <= start\n", "        return True\n",
           ("test/test_finetune.py", "-k", "best_or_the_latest or destructive_step")),
    Mutant("finetune_average_writes_the_last_weights", "fine-tuning", "riav_core/train/finetune.py",
           "            self._write_best(weights)\n", "            self._write_best(self.model)\n",
           ("test/test_finetune.py", "-k", "average_output")),
    Mutant("finetune_scale_augmented_by_default", "fine-tuning", "riav_core/train/finetune.py",
           "    scale_augment: bool = False\n", "    scale_augment: bool = True\n",
           ("test/test_finetune.py", "-k", "recorded_metric_scale")),
    # -- training runs and pose alignment ------------------------------------------------------------------
    Mutant("train_resumes_another_configuration", "training", "riav_core/train/trainer.py",
           "        if differences:\n            raise RunStateError", "        if False:\n            raise RunStateError",
           ("test/test_train_state.py", "-k", "another_configuration")),
    Mutant("pose_alignment_always_adopted", "pose alignment", "riav_core/pose_alignment.py",
           "    if ratio < config.accept_below:\n", "    if ratio < 10.0:\n",
           ("test/test_pose_alignment.py",)),
    Mutant("pose_alignment_step_uphill", "pose alignment", "riav_core/pose_alignment.py",
           "            update = -torch.linalg.solve(H, g)", "            update = torch.linalg.solve(H, g)",
           ("test/test_pose_alignment.py",)),
    Mutant("pose_correction_gate_ignored", "pose correction", "riav_core/pose_correction.py",
           "or gain < config.min_gain_per_match:", "or gain < -1e9:",
           ("test/test_pose_correction.py",)),
    Mutant("pose_correction_length_kept", "pose correction", "riav_core/pose_correction.py",
           "    length = max(float(direction @ centre_given), 0.25 * baseline)", "    length = baseline",
           ("test/test_pose_correction.py",)),
    Mutant("pose_correction_reference_moved", "pose correction", "riav_core/pose_correction.py",
           "    out = cam_to_world.detach().clone()", "    out = cam_to_world.detach().clone()\n    out[:, 0, :3, 3] += 1e-3",
           ("test/test_pose_correction.py",)),
)


def _copy_repo(target: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for name in filter(None, files):
        source = REPO / name
        if source.is_file():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target / name)


def _pytest(copy: Path, args: tuple[str, ...], timeout_s: float) -> tuple[str, float]:
    """Run pytest in the copy: 'passed', 'failed', 'error' (collection/usage) or 'timeout', and the seconds."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(copy), os.environ.get("PYTHONPATH")])),
               OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-o", "addopts=", *args]
    started = time.monotonic()
    try:
        code = subprocess.run(cmd, cwd=copy, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              timeout=timeout_s, start_new_session=True).returncode
    except subprocess.TimeoutExpired:
        return "timeout", time.monotonic() - started
    return {0: "passed", 1: "failed"}.get(code, "error"), time.monotonic() - started


def _check_imports_from(copy: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(copy))
    out = subprocess.run([sys.executable, "-c", "import riav_core, riav_ros; print(riav_core.__file__); "
                          "print(riav_ros.__file__)"], cwd=copy, env=env, capture_output=True, text=True, check=True)
    if not all(Path(line).resolve().is_relative_to(copy.resolve()) for line in out.stdout.split()):
        raise SystemExit(f"the copy does not shadow the installed package:\n{out.stdout}")


def _apply(copy: Path, mutant: Mutant) -> str:
    """Write the mutated file into the copy; returns the original text to restore."""
    path = copy / mutant.path
    text = path.read_text(encoding="utf-8")
    if text.count(mutant.old) != 1:
        raise SystemExit(f"{mutant.name}: expected exactly one occurrence of {mutant.old!r} in {mutant.path}, "
                         f"found {text.count(mutant.old)} (the source changed: update the mutant)")
    path.write_text(text.replace(mutant.old, mutant.new), encoding="utf-8")
    return text


def _selection_union(mutants: list[Mutant]) -> list[tuple[str, ...]]:
    """One baseline run per distinct selection (pytest -k cannot be merged across files)."""
    seen: dict[tuple[str, ...], None] = {}
    for m in mutants:
        seen.setdefault(m.tests, None)
    return list(seen)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these mutants")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per pytest run (default 600)")
    ap.add_argument("--skip-baseline", action="store_true", help="do not run the selections unmutated first")
    ap.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    ap.add_argument("--tests", help="pytest arguments to run for every mutant instead of its own selection")
    args = ap.parse_args(argv)
    mutants = [m for m in MUTANTS if not args.only or m.name in args.only]
    if args.tests:
        mutants = [dataclasses.replace(m, tests=tuple(shlex.split(args.tests))) for m in mutants]
    if args.only and len(mutants) != len(set(args.only)):
        ap.error(f"unknown mutant in {args.only}; --list shows the names")
    if args.list:
        for m in mutants:
            print(f"{m.name:42s} {m.area:16s} {m.path}")
        return 0
    with tempfile.TemporaryDirectory(prefix="riav_mutants_") as tmp:
        copy = Path(tmp)
        _copy_repo(copy)
        _check_imports_from(copy)
        runnable = [m for m in mutants if not m.equivalent]
        if not args.skip_baseline:
            for selection in _selection_union(runnable):
                status, seconds = _pytest(copy, selection, args.timeout)
                print(f"baseline {' '.join(selection)}: {status} ({seconds:.0f} s)", flush=True)
                if status != "passed":
                    print("a selection fails without any mutant: fix the tests first", file=sys.stderr)
                    return 2
        rows = []
        for m in mutants:
            if m.equivalent:
                rows.append((m, "equivalent", 0.0))
                continue
            original = _apply(copy, m)
            try:
                status, seconds = _pytest(copy, m.tests, args.timeout)
            finally:
                (copy / m.path).write_text(original, encoding="utf-8")
            rows.append((m, "survived" if status == "passed" else f"killed ({status})", seconds))
            print(f"{m.name}: {rows[-1][1]} in {seconds:.0f} s", flush=True)
    _report(rows, args.markdown)
    return 0 if all(not status.startswith("survived") for _, status, _ in rows) else 1


def _report(rows: list[tuple[Mutant, str, float]], markdown: bool) -> None:
    counted = [r for r in rows if r[1] != "equivalent"]
    killed = sum(r[1].startswith("killed") for r in counted)
    if markdown:
        print("\n| mutant | area | file | result | tests | s |\n|---|---|---|---|---|---|")
        for m, status, seconds in rows:
            print(f"| `{m.name}` | {m.area} | `{m.path}` | {status} | `{' '.join(m.tests)}` | {seconds:.0f} |")
    else:
        print()
        for m, status, seconds in rows:
            print(f"{m.name:42s} {m.area:16s} {status:18s} {seconds:5.0f} s")
    rate = 100.0 * killed / len(counted) if counted else 100.0
    print(f"\nkilled {killed} of {len(counted)} ({rate:.0f} %), equivalent {len(rows) - len(counted)}")
    for m, status, _ in rows:
        if status == "survived":
            print(f"SURVIVED {m.name}: {m.path}: {m.old!r} -> {m.new!r}")
        elif status == "equivalent":
            print(f"equivalent {m.name}: {m.equivalent}")


if __name__ == "__main__":
    sys.exit(main())
