"""The benchmark's evaluation over real scenes: DeepVideoMVS exports (ScanNet, 7-Scenes) and frame-NNNNNN folders.

Why: real data must be scored with the same keyframe selection and the same loop as the synthetic benchmark,
so this only turns scene folders into `EvalSample`s: frames from `benchmark.select_predictions` on the
scene's poses, pixels from `datasets.SceneDataset` (resized with exactly scaled K, depth nearest-resized),
capped round-robin over the scenes like the synthetic benchmark. Then `benchmark.evaluate_method` applies.
A frame range (e.g. the held-out tail 800: of a sequence whose first 800 frames were trained on) limits the
frames before selection; sample rows carry the files' frame numbers.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from riav_core.data import datasets
from riav_core.data.rgbd_folder import CameraRegistration, FrameRange
from riav_core.evaluation.benchmark import EvalSample, cap_round_robin, select_predictions
from riav_core.evaluation.metrics import MetricsConfig


@dataclass(frozen=True)
class DatasetEvalConfig:
    """Output resolution, selection and scored depth range for scene folders."""

    height: int = 256
    width: int = 320
    score_range: tuple[float, float] = (0.25, 20.0)  # metres: ground truth scored
    n_measurement_frames: int = 2
    max_predictions: int | None = None
    depth_units_per_metre: float = 1000.0  # depth PNG units (DVMVS exports: millimetres)
    frames: FrameRange | None = None  # frame numbers to score (None = all)


class SceneBenchmark:
    """Keyframe predictions of DVMVS-layout scenes, loaded lazily one sample at a time."""

    def __init__(self, folder: str | Path, config: DatasetEvalConfig = DatasetEvalConfig(),
                 registration: CameraRegistration | None = None) -> None:
        self.config = config
        self.metrics_config = MetricsConfig(min_depth=config.score_range[0], max_depth=config.score_range[1])
        sample_config = datasets.SampleConfig(height=config.height, width=config.width, selection="keyframes",
                                              depth_units_per_metre=config.depth_units_per_metre)
        self.dataset = datasets.SceneDataset(datasets.read_scenes(folder, config.frames, registration), sample_config, samples=[])
        scenes = self.dataset.scenes
        without_depth = [s.name for s in scenes if s.depth_paths is None]
        if without_depth:
            raise FileNotFoundError(f"scenes without depth maps cannot be scored: {without_depth}")
        selections = cap_round_robin(
            [select_predictions(s.cam_to_world, config.n_measurement_frames) for s in scenes], config.max_predictions)
        self.dataset.samples = [(k, ref, *meas) for k, rows in enumerate(selections) for ref, meas in rows]

    @property
    def skipped_repeats(self) -> dict[str, int]:
        """Per scene, how many frames were left out as repeats."""
        return {s.name: len(s.skipped_repeats) for s in self.dataset.scenes}

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self) -> Iterator[EvalSample]:
        for index, (scene_index, reference, *measurements) in enumerate(self.dataset.samples):
            item = self.dataset[index]
            scene = self.dataset.scenes[scene_index]
            number = (lambda i: i) if scene.frame_numbers is None else scene.frame_numbers.__getitem__
            yield EvalSample(sequence=scene.name, reference=number(reference),
                             measurements=tuple(number(m) for m in measurements), images=item["images"][None],
                             intrinsics=item["intrinsics"][None], cam_to_world=item["cam_to_world"][None],
                             depth=item["depth"][None])
