"""The benchmark's evaluation over exported real scenes (DeepVideoMVS folder layout, e.g. ScanNet, 7-Scenes).

Why: real data must be scored with the same keyframe selection and the same loop as the synthetic benchmark,
so this only turns scene folders into `EvalSample`s: frames from `benchmark.select_predictions` on the
scene's poses, pixels from `datasets.SceneDataset` (resized with exactly scaled K, depth nearest-resized),
capped round-robin over the scenes like the synthetic benchmark. Then `benchmark.evaluate_method` applies.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from riav_core.data import datasets
from riav_core.evaluation.benchmark import EvalSample, cap_round_robin, select_predictions
from riav_core.evaluation.metrics import MetricsConfig


@dataclass(frozen=True)
class DatasetEvalConfig:
    """Output resolution, selection and scored depth range for scene folders."""

    height: int = 256
    width: int = 320
    depth_range: tuple[float, float] = (0.25, 20.0)
    n_measurement_frames: int = 2
    max_predictions: int | None = None
    depth_units_per_metre: float = 1000.0  # depth PNG units (DVMVS exports: millimetres)


def scene_roots(folder: str | Path) -> list[Path]:
    """`folder` itself when it is a scene (has poses.txt), else its scene subfolders, sorted."""
    folder = Path(folder)
    if (folder / "poses.txt").exists():
        return [folder]
    roots = sorted(p for p in folder.iterdir() if (p / "poses.txt").exists()) if folder.is_dir() else []
    if not roots:
        raise FileNotFoundError(f"no scene folders (with poses.txt) at or under {folder}")
    return roots


class SceneBenchmark:
    """Keyframe predictions of DVMVS-layout scenes, loaded lazily one sample at a time."""

    def __init__(self, folder: str | Path, config: DatasetEvalConfig = DatasetEvalConfig()) -> None:
        self.config = config
        self.metrics_config = MetricsConfig(min_depth=config.depth_range[0], max_depth=config.depth_range[1])
        sample_config = datasets.SampleConfig(height=config.height, width=config.width, selection="keyframes",
                                              depth_units_per_metre=config.depth_units_per_metre)
        self.dataset = datasets.SceneDataset(scene_roots(folder), sample_config, samples=[])
        scenes = self.dataset.scenes
        without_depth = [s.name for s in scenes if s.depth_paths is None]
        if without_depth:
            raise FileNotFoundError(f"scenes without a depth/ folder cannot be scored: {without_depth}")
        selections = cap_round_robin(
            [select_predictions(s.cam_to_world, config.n_measurement_frames) for s in scenes], config.max_predictions)
        self.dataset.samples = [(k, ref, *meas) for k, rows in enumerate(selections) for ref, meas in rows]

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self) -> Iterator[EvalSample]:
        for index, (scene_index, reference, *measurements) in enumerate(self.dataset.samples):
            item = self.dataset[index]
            yield EvalSample(sequence=self.dataset.scenes[scene_index].name, reference=reference,
                             measurements=tuple(measurements), images=item["images"][None],
                             intrinsics=item["intrinsics"][None], cam_to_world=item["cam_to_world"][None],
                             depth=item["depth"][None])
