"""The held-out benchmark: determinism, held-out seeds, keyframe-buffer selection, scoring, and riav-eval."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import riav_core
from riav_core import keyframes
from riav_core.data import synthetic
from riav_core.evaluation import benchmark as bm
from riav_core.evaluation import cli
from riav_core.evaluation.datasets_eval import DatasetEvalConfig, SceneBenchmark

TINY = bm.BenchmarkConfig(num_sequences=2, num_frames=90, height=64, width=96)
SMALL = dataclasses.replace(TINY, max_predictions=3)  # cheap to render twice


pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def tiny() -> bm.SyntheticBenchmark:
    return bm.build_benchmark(TINY)


def _median_abs_rel(rows) -> float:
    return float(np.median([row["metrics"]["abs_rel"] for row in rows]))


def _ground_truth_oracle(eval_set):
    """A method that returns each sample's ground truth (evaluate_method calls it in iteration order)."""
    truths = iter([sample.depth.clone() for sample in eval_set])
    return lambda images, intrinsics, cam_to_world: next(truths)


def _assert_same_sequences(a_sequences, b_sequences):
    for a, b in zip(a_sequences, b_sequences, strict=True):
        assert (a.name, a.predictions, a.frame_indices) == (b.name, b.predictions, b.frame_indices)
        for field in ("images", "depths", "cam_to_world", "cam_to_world_true", "K"):
            assert torch.equal(getattr(a, field), getattr(b, field)), field


def test_benchmark_is_deterministic_and_cached(tiny, tmp_path):
    fresh = bm.build_benchmark(SMALL)
    written = bm.build_benchmark(SMALL, cache_dir=tmp_path)  # renders again and writes the cache
    assert len(list(tmp_path.glob("benchmark_*.pt"))) == 1
    cached = bm.build_benchmark(SMALL, cache_dir=tmp_path)  # reads it back
    assert len(fresh) == 3 and [len(s.predictions) for s in fresh.sequences] == [2, 1]  # round-robin cap
    _assert_same_sequences(fresh.sequences, written.sequences)
    _assert_same_sequences(fresh.sequences, cached.sequences)
    # The capped benchmark is a subset of the full one: same predictions first, same pixels for shared frames.
    for small, full in zip(fresh.sequences, tiny.sequences):
        assert small.predictions == full.predictions[: len(small.predictions)]
        rows = [full.frame_indices.index(f) for f in small.frame_indices]
        assert torch.equal(small.images, full.images[rows]) and torch.equal(small.depths, full.depths[rows])
    assert TINY.frames_key() == dataclasses.replace(TINY, iters=3).frames_key()
    assert TINY.frames_key() != dataclasses.replace(TINY, pose_rotation_deg=1.0).frames_key()


def test_frames_key_follows_renderer_and_keyframe_sources(monkeypatch):
    """A cache must not outlive an edit to the renderer or to the buffer that chose its predictions."""
    key = TINY.frames_key()
    monkeypatch.setattr(bm, "selection_fingerprint", lambda: "edited")
    assert TINY.frames_key() != key
    monkeypatch.undo()
    monkeypatch.setattr(bm, "renderer_fingerprint", lambda: "edited")
    assert TINY.frames_key() != key


def test_renderer_fingerprint_covers_every_module_of_the_generator(tmp_path):
    """The generator is a package: an edit to any of its modules, not only its __init__, must change the key."""
    modules = sorted(Path(synthetic.__file__).parent.glob("*.py"))
    assert len(modules) > 1
    copy = tmp_path / "synthetic"
    copy.mkdir()
    for module in modules:
        (copy / module.name).write_bytes(module.read_bytes())
    key = bm.renderer_fingerprint(copy)
    assert key == bm.renderer_fingerprint()
    for module in modules:
        edited = copy / module.name
        original = edited.read_bytes()
        edited.write_bytes(original + b"\n# edited\n")
        assert bm.renderer_fingerprint(copy) != key, module.name
        edited.write_bytes(original)


def test_seeds_are_disjoint_from_training():
    from riav_core.train.trainer import TrainConfig, build_dataset

    assert min(bm.BenchmarkConfig().seeds) >= bm.TRAINING_SEED_LIMIT
    assert max(build_dataset(TrainConfig()).seeds) < bm.TRAINING_SEED_LIMIT
    with pytest.raises(ValueError, match="seeds"):
        bm.BenchmarkConfig(first_seed=bm.TRAINING_SEED_LIMIT - 1)
    last_safe = TrainConfig(steps=80, synthetic_seed_offset=bm.TRAINING_SEED_LIMIT - 11)   # 80 // 8 + 1 = 11 scenes
    assert max(build_dataset(last_safe).seeds) == bm.TRAINING_SEED_LIMIT - 1
    for offset in (bm.TRAINING_SEED_LIMIT - 10, bm.TRAINING_SEED_LIMIT + 100, -1):
        with pytest.raises(ValueError, match="training seeds"):
            build_dataset(TrainConfig(steps=80, synthetic_seed_offset=offset))


def test_selection_is_the_keyframe_buffer(tiny):
    for seed, seq in zip(TINY.seeds, tiny.sequences):
        _, poses = synthetic.sequence_poses(seed, TINY.num_frames, TINY.fps)
        buffer = keyframes.KeyframeBuffer(min_measurement_frames=2)
        expected = []
        for index, pose in enumerate(poses.double().numpy()):
            if buffer.try_new_keyframe(pose, frame=index) is keyframes.KeyframeDecision.KEYFRAME:
                expected.append((index, tuple(buffer.get_best_measurement_frames(2))))
        assert seq.predictions == expected and len(expected) > 0
        assert all(all(m < ref for m in meas) for ref, meas in expected)  # buffered (past) keyframes
        assert torch.allclose(seq.cam_to_world_true, poses[seq.frame_indices])
    sample = next(iter(tiny))
    frames = [sample.reference, *sample.measurements]
    direct = synthetic.make_sequence(TINY.first_seed, TINY.num_frames, TINY.height, TINY.width, frame_indices=frames)
    assert torch.allclose(sample.images[0], direct.images, atol=0.5 / 255 + 1e-6)
    assert torch.equal(sample.depth[0], direct.depths[0])
    assert torch.equal(sample.cam_to_world[0], direct.cam_to_world_noisy)


def test_largest_baseline_is_the_farthest_measurement_camera():
    poses = torch.eye(4).repeat(1, 3, 1, 1)                          # [1,3,4,4]: reference + 2 measurements
    poses[0, 0, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
    poses[0, 1, :3, 3] = torch.tensor([1.03, 2.04, 3.0])              # 5 cm away
    poses[0, 2, :3, 3] = torch.tensor([1.0, 2.0, 3.12])               # 12 cm away
    poses[0, 2, :3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # rotation: no effect
    assert bm.largest_baseline(poses) == pytest.approx(0.12)
    assert bm.largest_baseline(poses[:, :1]) == 0.0


def test_baseline_band_keeps_exactly_the_predictions_in_it(tiny):
    """The filtered set is the full one minus the predictions outside [lo, hi), in the same order."""
    band = (0.0, 0.08)
    filtered = bm.build_benchmark(dataclasses.replace(TINY, baseline_band_m=band))
    kept_total = 0
    for seed, full, part in zip(TINY.seeds, tiny.sequences, filtered.sequences, strict=True):
        _, poses = synthetic.sequence_poses(seed, TINY.num_frames, TINY.fps)
        poses = poses.double().numpy()
        baselines = [max(keyframes.pose_distance(poses[r], poses[m])[2] for m in meas) for r, meas in full.predictions]
        assert part.predictions == [p for p, b in zip(full.predictions, baselines) if band[0] <= b < band[1]]
        kept_total += len(part.predictions)
    assert 0 < kept_total < len(tiny)       # the band is neither empty nor everything on these sequences
    for sample in filtered:
        assert bm.largest_baseline(sample.cam_to_world) < band[1]   # given = true poses here
    # An unfiltered config keeps the key it had before the field existed (so old caches stay valid); a band
    # makes a new one; a reversed band is refused.
    old_fields = {k: v for k, v in dataclasses.asdict(TINY).items() if k not in ("iters", "baseline_band_m")}
    old_fields.update(version=bm.CACHE_VERSION, renderer=bm.renderer_fingerprint(),
                      selection=bm.selection_fingerprint())
    assert TINY.frames_key() == hashlib.sha256(json.dumps(old_fields, sort_keys=True).encode()).hexdigest()[:16]
    assert dataclasses.replace(TINY, baseline_band_m=band).frames_key() != TINY.frames_key()
    with pytest.raises(ValueError, match="baseline_band_m"):
        bm.BenchmarkConfig(baseline_band_m=(0.08, 0.03))


def test_metrics_by_baseline_bands_and_means():
    def row(baseline, abs_rel, a1):
        return {"baseline_m": baseline, "metrics": dict.fromkeys(bm.METRIC_NAMES, 0.0) | {"abs_rel": abs_rel, "a1": a1}}

    rows = [row(0.01, 0.9, 0.2), row(0.029, 0.5, 0.4), row(0.03, 0.3, 0.6), row(0.2, 0.1, 0.9), row(0.5, 0.3, 0.7),
            {"baseline_m": 0.1, "metrics": None}, {"metrics": {"abs_rel": 9.0}}]   # skipped frame; a bag row
    bands = bm.metrics_by_baseline(rows, (0.03, 0.08))
    assert [b["band"] for b in bands] == ["< 3 cm", "3-8 cm", ">= 8 cm"]
    assert [b["predictions"] for b in bands] == [2, 1, 2]
    assert [b["abs_rel"] for b in bands] == pytest.approx([0.7, 0.3, 0.2])
    assert [b["a1"] for b in bands] == pytest.approx([0.3, 0.6, 0.8])
    empty = bm.metrics_by_baseline([], (0.03,))
    assert [b["predictions"] for b in empty] == [0, 0] and math.isnan(empty[0]["abs_rel"])


def test_round_robin_cap():
    assert bm.cap_round_robin([[1, 2, 3], [4], [5, 6]], 4) == [[1, 2], [4], [5]]
    assert bm.cap_round_robin([[1, 2], [3]], None) == [[1, 2], [3]]
    assert bm.cap_round_robin([[1], []], 5) == [[1], []]


def test_oracle_is_perfect_and_constant_loses_to_plane_sweep(tiny):
    rows, oracle, latency = bm.evaluate_method(_ground_truth_oracle(tiny), tiny)
    assert oracle["abs_rel"] == 0.0 and oracle["a1"] == 1.0 and oracle["predictions"] == len(tiny) == len(rows)
    assert latency["count"] == len(tiny) and latency["median_s"] >= 0
    constant_rows, constant, _ = bm.evaluate_method(lambda i, k, p: torch.full((1, 1, TINY.height, TINY.width), 2.5),
                                                    tiny)
    sweep_rows, sweep, _ = bm.evaluate_method(bm.plane_sweep_method(TINY.score_range), tiny)
    # Per prediction (median) and in δ<1.25: the mean abs-rel of so few predictions is dominated by the
    # rotation-only keyframes (no baseline to triangulate), where any matcher's depth is arbitrary.
    assert _median_abs_rel(sweep_rows) < 0.6 * _median_abs_rel(constant_rows)
    assert sweep["a1"] > constant["a1"] + 0.2
    assert bm.relative_improvement(0.1, 0.2) == pytest.approx(0.5)


def test_scene_folders_use_the_same_path(tiny, tmp_path, capsys):
    """Export a benchmark sequence in the DVMVS layout; the folder evaluation selects with the same buffer."""
    seq = tiny.sequences[0]
    scene = tmp_path / "scenes" / "scene0"
    (scene / "images").mkdir(parents=True)
    (scene / "depth").mkdir()
    for row, frame in enumerate(seq.frame_indices):
        rgb = seq.images[row].permute(1, 2, 0).numpy()
        cv2.imwrite(str(scene / "images" / f"{frame:05d}.png"), rgb[..., ::-1])
        depth_mm = (seq.depths[row, 0].numpy() * 1000).round().astype(np.uint16)
        cv2.imwrite(str(scene / "depth" / f"{frame:05d}.png"), depth_mm)
    np.savetxt(scene / "poses.txt", seq.cam_to_world.reshape(-1, 16).double().numpy())
    np.savetxt(scene / "K.txt", seq.K.double().numpy())
    eval_set = SceneBenchmark(tmp_path / "scenes", DatasetEvalConfig(height=64, width=96))
    expected = bm.select_predictions(seq.cam_to_world.double().numpy(), 2)
    assert [(s.reference, s.measurements) for s in eval_set] == expected and expected
    overall = bm.evaluate_method(_ground_truth_oracle(eval_set), eval_set)[1]
    assert overall["abs_rel"] == 0.0 and overall["predictions"] == len(expected)
    assert cli.main(["--data", str(scene), "--methods", "plane_sweep", "--size", "96x64", "--quiet"]) == 0
    lines = capsys.readouterr().out.strip().split("\n\n")[0].splitlines()
    assert len(lines) == 3 and lines[2].startswith("| plane_sweep |") and f"| {len(expected)} |" in lines[2]


def test_cli_prints_one_table_for_both_methods(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "eval.json"
    code = cli.main(["--checkpoint", str(tiny_checkpoint), "--size", "96x64", "--sequences", "1", "--frames", "60",
                     "--max-predictions", "2", "--gru-iters", "1", "--no-cache", "--quiet", "--json", str(out)])
    assert code == 0
    table, by_baseline = capsys.readouterr().out.strip().split("\n\n")
    lines = table.splitlines()
    assert len(lines) == 4 and all(line.startswith("|") for line in lines)
    band_lines = by_baseline.splitlines()       # header, rule, 3 bands per method
    assert "largest baseline" in band_lines[0] and len(band_lines) == 2 + 2 * (len(bm.BASELINE_BANDS_M) + 1)
    assert "abs-rel" in lines[0] and "δ<1.25³" in lines[0] and "latency" in lines[0] and "gain" in lines[0]
    assert lines[2].startswith("| model |") and lines[2].endswith(" % |")
    assert lines[3].startswith("| plane_sweep |")
    report = json.loads(out.read_text())
    assert set(report) == {"model", "plane_sweep"}
    assert report["model"]["overall"]["predictions"] == 2 == len(report["plane_sweep"]["rows"])
    assert sum(b["predictions"] for b in report["model"]["by_baseline"]) == 2
    assert all(row["baseline_m"] >= 0 for row in report["model"]["rows"])
    assert report["model"]["setup"]["plane_range"] == [0.25, 20.0]  # the tiny checkpoint's trained range


def test_cli_sweeps_the_checkpoints_planes_for_both_methods(tmp_path, capsys):
    torch.manual_seed(0)
    checkpoint = tmp_path / "narrow.pt"
    riav_core.save_checkpoint(riav_core.build_model("base", min_depth=0.5, max_depth=8.0), checkpoint)
    common = ["--checkpoint", str(checkpoint), "--size", "96x64", "--sequences", "1", "--frames", "60",
              "--max-predictions", "1", "--gru-iters", "1", "--no-cache", "--quiet"]
    out = tmp_path / "sweep.json"
    assert cli.main([*common, "--methods", "plane_sweep", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["plane_sweep"]["setup"]["plane_range"] == [0.5, 8.0]
    assert cli.main([*common, "--methods", "plane_sweep", "--plane-range", "0.3", "12", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["plane_sweep"]["setup"]["plane_range"] == [0.3, 12.0]
    with pytest.raises(SystemExit, match="0 < MIN < MAX"):
        cli.main([*common, "--plane-range", "5", "2"])
    capsys.readouterr()


def test_cli_bag_delegates_to_the_replay(tiny_checkpoint, tmp_path, capsys, monkeypatch):
    demo = pytest.importorskip("riav_ros.tools.demo")
    from riav_ros.tools import eval_cli

    bag = demo.make_demo_bag(tmp_path / "demo.mcap", frames=4, width=96, height=64, fps=5.0).path
    args = ["--bag", str(bag), "--gt-depth", demo.DEMO_TOPICS.gt_depth, "--checkpoint", str(tiny_checkpoint),
            "--size", "96x64", "--gru-iters", "1", "--quiet", "--json", str(tmp_path / "bag.json")]
    assert eval_cli.main(args) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and lines[2].startswith("| model |")
    report = json.loads((tmp_path / "bag.json").read_text())["model"]
    assert report["overall"]["predictions"] >= 1 and report["setup"]["params"]["gru_iters"] == 1
    monkeypatch.setitem(sys.modules, "riav_ros.tools.replay", None)  # as if the ROS layer were not installed
    with pytest.raises(SystemExit, match="riav_ros.tools.replay"):
        eval_cli.main(args)


def test_the_ros_free_cli_has_no_bag_source():
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["--bag", "x.mcap"])
