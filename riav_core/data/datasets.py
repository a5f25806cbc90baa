"""Multi-view training/evaluation samples: DeepVideoMVS-layout scene readers, sample selection, torch Datasets.

Why: RIAV-MVS trains on (reference, source, source) triplets chosen by the DeepVideoMVS crawler and is tested on
DeepVideoMVS keyframe selections. This module reproduces the crawler (``crawl_subprocess_long`` in
``dvmvs/dataset_loader.py`` of DeepVideoMVS, github.com/ardaduz/deep-video-mvs), reads scenes in
the layout the DVMVS / SimpleRecon exporters write (ScanNet, 7-Scenes), and serves samples as

    dict(images [V,3,H,W] in [0,1], depth [1,H,W] metres of the reference (0 = invalid),
         intrinsics [V,3,3] at the output resolution, cam_to_world [V,4,4], frame_indices [V])

with view 0 the reference. A ``SyntheticDataset`` gives the same dict from procedural sequences.

Scene folder layout::

    <scene>/images/*.png|*.jpg   colour frames, sorted by file name
    <scene>/depth/*.png          uint16 depth in millimetres, 0 = invalid, same stems as the images
    <scene>/poses.txt            one row-major 4x4 camera-to-world pose per line (metres)
    <scene>/K.txt                3x3 intrinsics of the colour frames as stored (pixels)

Folders in the ``frame-NNNNNN.{color.jpg,depth.png,pose.txt}`` layout (7-Scenes, 3DMatch, the tsdf-fusion
samples) are read by ``riav_core.data.rgbd_folder`` and served the same way (``read_scenes``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from functools import partial
from typing import Callable, Sequence

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from riav_core import keyframes
from riav_core.data import realism, rgbd_folder, synthetic
from riav_core.geometry import resize_intrinsics
from riav_core.text import clip_repr

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

# --------------------------------------------------------------------------------------------------------
# Pose measures (vectorised over candidates; same formulas as riav_core.keyframes.pose_distance)
# --------------------------------------------------------------------------------------------------------


def pose_measures(reference: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DVMVS (combined, rotation, translation) measures of one reference pose [4,4] against poses [M,4,4].

    rotation = sqrt(2 (1 - min(3, tr(R_ref^T R)) / 3)) (dimensionless, ~0.8165 x angle in rad), translation =
    distance between camera centres (metres), combined = sqrt(rotation^2 + translation^2). Non-finite poses
    give NaN, which fails every threshold comparison.
    """
    reference = np.asarray(reference, dtype=np.float64)
    candidates = np.asarray(candidates, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        trace = np.einsum("ij,mij->m", reference[:3, :3], candidates[:, :3, :3])  # tr(R_ref^T R_m)
        rotation = np.sqrt(np.maximum(2.0 * (1.0 - np.minimum(3.0, trace) / 3.0), 0.0))
        translation = np.linalg.norm(candidates[:, :3, 3] - reference[:3, 3], axis=-1)
        return np.sqrt(rotation**2 + translation**2), rotation, translation


class _PoseMeasureCache:
    """Row-wise memo of pose measures, so crawling a long scene costs O(N) vector ops per visited frame."""

    def __init__(self, cam_to_world: np.ndarray) -> None:
        self.poses = np.asarray(cam_to_world, dtype=np.float64)
        self._rows: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def row(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if index not in self._rows:
            if len(self._rows) > 64:
                self._rows.pop(next(iter(self._rows)))
            self._rows[index] = pose_measures(self.poses[index], self.poses)
        return self._rows[index]


# --------------------------------------------------------------------------------------------------------
# Training-sample crawler (DeepVideoMVS dataset_loader.crawl_subprocess_long)
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CrawlerConfig:
    """The DVMVS training crawler's constants (Config.train_* and the hard-coded pass schedule)."""

    min_pose_distance: float = 0.125  # combined measure window, lower end (before the pass multiplier)
    max_pose_distance: float = 0.325  # combined measure window, upper end
    translation_fraction: float = 0.5  # chain links also need t >= multiplier * min_pose_distance * this (m)
    crawl_step: int = 3  # start frames every crawl_step frames
    usage_threshold: int = 1  # a frame may appear in at most usage_threshold + 1 subsequences
    # (window multiplier, backward?) per pass; the pass offset is pass index mod crawl_step.
    passes: tuple[tuple[float, bool], ...] = (
        (1.0, False), (0.666, True), (1.5, False), (0.8, True), (1.25, False),
        (1.0, True), (0.666, False), (1.5, True), (0.8, False), (1.25, True),
    )


def crawl_subsequences(cam_to_world: np.ndarray, length: int = 3, config: CrawlerConfig = CrawlerConfig()) -> list[list[int]]:
    """Greedy chains of ``length`` frames where consecutive frames are a valid pair, in crawl order.

    Each pass starts chains every ``crawl_step`` frames (forward or backward); a chain grows by scanning
    j = i±1, i±2, … (no gap limit) and appending j if it is used <= usage_threshold times, the link
    (previous, j) is unused and valid: window·multiplier ∋ combined and t >= multiplier·min·fraction. Chains
    that run off the sequence are dropped. Frames with non-finite poses never form valid links.
    """
    poses = np.asarray(cam_to_world, dtype=np.float64)
    n = poses.shape[0]
    cache = _PoseMeasureCache(poses)
    used_pairs: set[tuple[int, int]] = set()
    usage = np.zeros(n, dtype=np.int64)
    samples: list[list[int]] = []
    for pass_index, (multiplier, backward) in enumerate(config.passes):
        offset = pass_index % config.crawl_step
        low, high = multiplier * config.min_pose_distance, multiplier * config.max_pose_distance
        min_translation = multiplier * config.min_pose_distance * config.translation_fraction
        if backward:
            starts = range(n - 1 - offset, length, -config.crawl_step)  # like DVMVS: start frames > length
        else:
            starts = range(offset, n - length + 1, config.crawl_step)
        step = -1 if backward else 1
        for start in starts:
            if usage[start] > config.usage_threshold:
                continue
            chain = [start]
            previous = start
            j = start + step
            while len(chain) < length and 0 <= j < n:
                combined, _, translation = cache.row(previous)
                valid = low <= combined[j] <= high and translation[j] >= min_translation
                if valid and usage[j] <= config.usage_threshold and (previous, j) not in used_pairs:
                    chain.append(j)
                    previous = j
                j += step
            if len(chain) < length:
                continue  # ran off the sequence end
            usage[chain] += 1
            for a, b in zip(chain[:-1], chain[1:]):
                used_pairs.add((a, b))
                used_pairs.add((b, a))
            samples.append(chain)
    return samples


def training_triplets(cam_to_world: np.ndarray, config: CrawlerConfig = CrawlerConfig()) -> list[tuple[int, int, int]]:
    """RIAV-MVS training samples: crawler chains [a, b, c] reordered to (reference b, source a, source c).

    The middle frame is the reference; both sources are within the pose window of it (one earlier and one
    later in crawl direction), as RIAV's ``scannet_npz.build_metas`` does with the crawler's files.
    """
    return [(b, a, c) for a, b, c in crawl_subsequences(cam_to_world, 3, config)]


def keyframe_samples(cam_to_world: np.ndarray, num_sources: int = 2) -> list[tuple[int, ...]]:
    """Test-time-like samples: DVMVS keyframe buffer + measurement penalty, keeping predictions that had
    exactly ``num_sources`` measurement frames (as RIAV's "key" evaluation does). Sources are all past frames."""
    rows = keyframes.simulate(np.asarray(cam_to_world, dtype=np.float64), num_sources)
    return [(ref, *sorted(sources)) for ref, sources in rows if len(sources) == num_sources]


def penalty_sources(
    cam_to_world: np.ndarray, reference: int, num_sources: int = 2, min_translation_m: float = 0.05
) -> list[int]:
    """The ``num_sources`` frames with the lowest DVMVS measurement penalty for ``reference`` (any time
    direction), among frames at least ``min_translation_m`` away. A fallback when the crawler finds nothing."""
    _, rotation, translation = pose_measures(np.asarray(cam_to_world)[reference], np.asarray(cam_to_world))
    penalty = np.array(
        [keyframes.measurement_penalty(r, t) if np.isfinite(r) and np.isfinite(t) else np.inf for r, t in zip(rotation, translation)]
    )
    penalty[reference] = np.inf
    penalty[~(translation >= min_translation_m)] = np.inf
    if not np.isfinite(penalty).any():  # e.g. a stationary camera: take the farthest frames
        penalty = -np.nan_to_num(translation, nan=-np.inf)
        penalty[reference] = np.inf
    return [int(i) for i in np.argsort(penalty, kind="stable")[:num_sources]]


# --------------------------------------------------------------------------------------------------------
# Resizing with consistent intrinsics
# --------------------------------------------------------------------------------------------------------


def resize_image(image: np.ndarray, to_hw: tuple[int, int]) -> np.ndarray:
    """Area averaging when shrinking (no aliasing), bilinear when enlarging; both keep pixel centres aligned."""
    if image.shape[:2] == tuple(to_hw):
        return image
    shrinking = to_hw[0] * to_hw[1] < image.shape[0] * image.shape[1]
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(image, (to_hw[1], to_hw[0]), interpolation=interpolation)


def resize_depth(depth: np.ndarray, to_hw: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour (centre-aligned) resize: never blends depths across edges or with invalid zeros."""
    if depth.shape[:2] == tuple(to_hw):
        return depth
    h, w = depth.shape[:2]
    rows = np.minimum(((np.arange(to_hw[0]) + 0.5) * h / to_hw[0]).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(to_hw[1]) + 0.5) * w / to_hw[1]).astype(np.int64), w - 1)
    return depth[rows[:, None], cols[None, :]]


# --------------------------------------------------------------------------------------------------------
# Scene folders
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneRecording:
    """File index of one exported scene; pixels are read lazily, poses and K eagerly (they are small)."""

    name: str
    root: Path
    image_paths: tuple[Path, ...]
    depth_paths: tuple[Path, ...] | None  # None when the scene has no depth folder
    cam_to_world: np.ndarray = field(repr=False)  # [N,4,4] metres
    K: np.ndarray = field(repr=False)  # [3,3] pixels, for the stored image size
    #: Applied to each depth map (metres) before resizing, e.g. rgbd_folder.register_depth into the colour camera.
    depth_transform: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)
    frame_numbers: tuple[int, ...] | None = None  # the files' frame numbers when they are not 0..N-1
    skipped_repeats: tuple[int, ...] = ()  # frame numbers left out as repeats of the frame before

    def __len__(self) -> int:
        return len(self.image_paths)


def read_scene(root: str | Path) -> SceneRecording:
    """Index a DVMVS-layout scene folder and check that images, depth maps and poses line up."""
    root = Path(root)
    images = tuple(sorted(p for p in (root / "images").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES))
    if not images:
        raise FileNotFoundError(f"no images in {root / 'images'}")
    depth_dir = root / "depth"
    depths = None
    if depth_dir.is_dir():
        by_stem = {p.stem: p for p in depth_dir.iterdir() if p.suffix.lower() == ".png"}
        missing = [p.name for p in images if p.stem not in by_stem]
        if missing:
            raise FileNotFoundError(f"{len(missing)} images without depth in {depth_dir}, e.g. {missing[0]}")
        depths = tuple(by_stem[p.stem] for p in images)
    poses = np.loadtxt(root / "poses.txt", dtype=np.float64, ndmin=2).reshape(-1, 4, 4)
    if poses.shape[0] != len(images):
        raise ValueError(f"{root}: {poses.shape[0]} poses for {len(images)} images")
    K = np.loadtxt(root / "K.txt", dtype=np.float64).reshape(3, 3)
    return SceneRecording(root.name, root, images, depths, poses, K)


def recording_from_rgbd(folder: rgbd_folder.RgbdFolder) -> SceneRecording:
    """The SceneRecording of a frame-NNNNNN folder (its registration, if any, becomes the depth transform)."""
    transform = None if folder.registration is None else partial(rgbd_folder.register_depth,
                                                                 registration=folder.registration)
    return SceneRecording(folder.name, folder.root, folder.color_paths, folder.depth_paths, folder.cam_to_world,
                          folder.K, depth_transform=transform, frame_numbers=folder.frame_numbers,
                          skipped_repeats=folder.skipped_repeats)


def _slice_scene(scene: SceneRecording, frames: rgbd_folder.FrameRange) -> SceneRecording:
    """The frames of a DVMVS-layout scene whose position (its frame number) lies in ``frames``."""
    keep = [i for i in range(len(scene)) if i in frames]
    if not keep:
        raise ValueError(f"{scene.root}: no frames in range {frames} (the scene has {len(scene)})")
    return replace(scene, image_paths=tuple(scene.image_paths[i] for i in keep),
                   depth_paths=None if scene.depth_paths is None else tuple(scene.depth_paths[i] for i in keep),
                   cam_to_world=scene.cam_to_world[keep], frame_numbers=tuple(keep))


def read_scenes(folder: str | Path, frames: rgbd_folder.FrameRange | None = None,
                registration: rgbd_folder.CameraRegistration | None = None) -> list[SceneRecording]:
    """Every scene at or under ``folder``: DVMVS-layout scenes (poses.txt) and frame-NNNNNN folders, sorted.

    ``frames`` keeps the frames with those numbers (file numbers of frame-NNNNNN folders, positions in a DVMVS
    scene); repeated frames of frame-NNNNNN folders are skipped (rgbd_folder.RepeatConfig). ``registration``
    applies to the frame-NNNNNN folders: registered depth, colour K and colour-camera poses.
    """
    folder = Path(folder)

    def read(root: Path) -> SceneRecording:
        if rgbd_folder.is_rgbd_folder(root):
            return recording_from_rgbd(rgbd_folder.read_rgbd_folder(root, frames, registration=registration))
        scene = read_scene(root)
        return scene if frames is None else _slice_scene(scene, frames)

    def is_scene(path: Path) -> bool:
        return (path / "poses.txt").is_file() or rgbd_folder.is_rgbd_folder(path)

    if is_scene(folder):
        return [read(folder)]
    roots = sorted(p for p in folder.iterdir() if is_scene(p)) if folder.is_dir() else []
    if not roots:
        raise FileNotFoundError(f"no scene folders (poses.txt, or camera-intrinsics.txt with frame-NNNNNN.pose.txt) "
                                f"at or under {folder}")
    return [read(root) for root in roots]


def load_rgb(path: str | Path) -> np.ndarray:
    """Colour image as float32 RGB [H,W,3] in [0,1] (8- or 16-bit files)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FileNotFoundError(path)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    scale = 65535.0 if image.dtype == np.uint16 else 255.0
    return cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2RGB).astype(np.float32) / scale


def load_depth_png(path: str | Path, units_per_metre: float = 1000.0) -> np.ndarray:
    """uint16 depth PNG (millimetres by default, 0 = invalid) as float32 metres [H,W]."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FileNotFoundError(path)
    return raw.astype(np.float32) / units_per_metre


# --------------------------------------------------------------------------------------------------------
# Datasets
# --------------------------------------------------------------------------------------------------------

#: ``data:`` of a training config that names frame-NNNNNN folders: ``rgbd_folder:PATH`` or
#: ``rgbd_folder:PATH@START:END`` (frame numbers; e.g. @0:800 keeps the tail 800: for evaluation).
RGBD_FOLDER_PREFIX = "rgbd_folder:"


def parse_rgbd_folder_spec(text: str) -> tuple[Path, rgbd_folder.FrameRange | None]:
    """``rgbd_folder:PATH[@START:END]`` -> (PATH, frame range); ValueError for anything else."""
    if not text.startswith(RGBD_FOLDER_PREFIX):
        raise ValueError(f"expected {RGBD_FOLDER_PREFIX}PATH[@START:END], got {clip_repr(text)}")
    body = text[len(RGBD_FOLDER_PREFIX):]
    path, at, frames = body.rpartition("@")
    if not at or ":" not in frames:
        path, frames = body, ""
    if not path:
        raise ValueError(f"{clip_repr(text)} names no folder")
    return Path(path), rgbd_folder.parse_frame_range(frames)



@dataclass(frozen=True)
class SampleConfig:
    """Output format and how frames are chosen."""

    height: int = 256  # output image height, pixels (the model wants multiples of 32)
    width: int = 320  # output image width, pixels
    selection: str = "triplets"  # "triplets" (DVMVS crawler, RIAV training) or "keyframes" (test-time-like)
    depth_units_per_metre: float = 1000.0  # depth PNG units (ScanNet / 7-Scenes exports: millimetres)
    exact_pixel_centres: bool = True  # K scaling convention, see geometry.resize_intrinsics
    crawler: CrawlerConfig = CrawlerConfig()


def _select(cam_to_world: np.ndarray, config: SampleConfig) -> list[tuple[int, ...]]:
    if config.selection == "triplets":
        return training_triplets(cam_to_world, config.crawler)
    if config.selection == "keyframes":
        return keyframe_samples(cam_to_world, 2)
    raise ValueError(f"unknown selection {clip_repr(config.selection)} (expected 'triplets' or 'keyframes')")


def _as_sample(images: Sequence[np.ndarray], depth: np.ndarray, K: Sequence[np.ndarray], poses: np.ndarray, frames: Sequence[int]) -> dict[str, Tensor]:
    return dict(
        images=torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous().float(),
        depth=torch.from_numpy(np.ascontiguousarray(depth))[None].float(),
        intrinsics=torch.from_numpy(np.stack(K)).float(),
        cam_to_world=torch.from_numpy(np.asarray(poses)).float(),
        frame_indices=torch.as_tensor(list(frames), dtype=torch.long),
    )


class SceneDataset(Dataset):
    """Samples from exported real scenes. ``samples`` may be given explicitly as (scene index, ref, src, …)."""

    def __init__(
        self,
        scene_roots: Sequence[str | Path | SceneRecording],
        config: SampleConfig = SampleConfig(),
        samples: Sequence[tuple[int, ...]] | None = None,
    ) -> None:
        self.config = config
        self.scenes = [root if isinstance(root, SceneRecording) else read_scene(root) for root in scene_roots]
        if samples is None:
            samples = [(s, *frames) for s, scene in enumerate(self.scenes) for frames in _select(scene.cam_to_world, config)]
        self.samples = [tuple(int(v) for v in sample) for sample in samples]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        scene_index, *frames = self.samples[index]
        scene = self.scenes[scene_index]
        out_hw = (self.config.height, self.config.width)
        images, intrinsics = [], []
        for frame in frames:
            image = load_rgb(scene.image_paths[frame])
            intrinsics.append(resize_intrinsics(scene.K, image.shape[1::-1], out_hw[::-1],
                                                pixel_centres=self.config.exact_pixel_centres))
            images.append(resize_image(image, out_hw))
        if scene.depth_paths is None:
            depth = np.zeros(out_hw, dtype=np.float32)
        else:
            depth = load_depth_png(scene.depth_paths[frames[0]], self.config.depth_units_per_metre)
            if scene.depth_transform is not None:
                depth = scene.depth_transform(depth)
            depth = resize_depth(depth, out_hw)
        sample = _as_sample(images, depth, intrinsics, scene.cam_to_world[frames], frames)
        sample["scene_index"] = torch.tensor(scene_index)
        return sample


@dataclass(frozen=True)
class SyntheticDatasetConfig:
    """Procedural training data: which sequences, how long, how they look, and how samples are chosen."""

    num_frames: int = 150  # trajectory length per seed (5 s at 30 fps)
    fps: float = 30.0
    samples_per_sequence: int = 8  # dataset items drawn from each seed's trajectory
    sample: SampleConfig = SampleConfig()
    scene: synthetic.SceneConfig = synthetic.SceneConfig()
    trajectory: synthetic.TrajectoryConfig = synthetic.TrajectoryConfig()
    noise: synthetic.NoiseConfig = synthetic.NoiseConfig()
    fov_x_deg: float = 58.0  # horizontal field of view of the square-pixel camera
    #: Share of seeds whose samples are chosen the way the node chooses them at test time (DVMVS keyframe
    #: buffer, past measurement frames, whatever their baseline, rotation-only keyframes included) instead of
    #: by ``sample.selection``. Why: the paper's crawler only yields pairs with real baseline, so a model
    #: trained on it never sees the little-baseline predictions a live camera produces.
    keyframe_share: float = 0.0
    #: Camera effects on the rendered images (sensor noise, blur, exposure, lens, JPEG); see realism.py.
    realism: realism.RealismConfig = realism.RealismConfig()

    def __post_init__(self) -> None:
        if not 0.0 <= self.keyframe_share <= 1.0:
            raise ValueError(f"keyframe_share is a fraction (0-1), got {self.keyframe_share}")


class SyntheticDataset(Dataset):
    """The SceneDataset dict from ``make_sequence`` seeds, rendering only the chosen views of each item.

    Item i uses seed ``seeds[i // samples_per_sequence]``; its frames come from the same crawler (or keyframe
    selection) as real data, in a seed-determined order, with the penalty rule as a fallback. The dict also
    carries ``cam_to_world_noisy`` (the poses a consumer would be given; equal to the truth without noise).
    """

    def __init__(self, seeds: Sequence[int], config: SyntheticDatasetConfig = SyntheticDatasetConfig(), device: str = "cpu") -> None:
        self.seeds = [int(s) for s in seeds]
        self.config = config
        self.device = device
        self._selection_cache: dict[int, list[tuple[int, ...]]] = {}

    def __len__(self) -> int:
        return len(self.seeds) * self.config.samples_per_sequence

    def frames_for(self, index: int) -> tuple[int, tuple[int, ...]]:
        """(seed, frame indices with the reference first) of item ``index``; cheap (no rendering)."""
        seed = self.seeds[index // self.config.samples_per_sequence]
        slot = index % self.config.samples_per_sequence
        if seed not in self._selection_cache:
            _, poses = synthetic.sequence_poses(seed, self.config.num_frames, self.config.fps, self.config.scene, self.config.trajectory)
            poses_np = poses.double().numpy()
            candidates = _select(poses_np, self._sample_config(seed))
            order = torch.randperm(len(candidates), generator=torch.Generator().manual_seed(seed)).tolist()
            candidates = [candidates[k] for k in order]
            if not candidates:
                reference = self.config.num_frames // 2
                candidates = [(reference, *penalty_sources(poses_np, reference))]
            self._selection_cache[seed] = candidates
        candidates = self._selection_cache[seed]
        return seed, candidates[slot % len(candidates)]

    def _sample_config(self, seed: int) -> SampleConfig:
        """The selection rule of this seed: test-time keyframes for a seeded ``keyframe_share`` of seeds."""
        share = self.config.keyframe_share
        if share and torch.rand((), generator=torch.Generator().manual_seed(seed)).item() < share:
            return replace(self.config.sample, selection="keyframes")
        return self.config.sample

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        seed, frames = self.frames_for(index)
        cfg = self.config
        K = synthetic.default_intrinsics(cfg.sample.height, cfg.sample.width, cfg.fov_x_deg)
        sequence = realism.render_realistic(
            seed, cfg.num_frames, cfg.sample.height, cfg.sample.width, cfg.fps, cfg.realism, frame_indices=frames,
            K=K, scene_config=cfg.scene, trajectory_config=cfg.trajectory, noise=cfg.noise, device=self.device,
        )
        return dict(
            images=sequence.images.cpu(),
            depth=sequence.depths[0].cpu(),
            intrinsics=sequence.K.cpu().expand(len(frames), 3, 3).clone(),
            cam_to_world=sequence.cam_to_world.cpu(),
            cam_to_world_noisy=sequence.cam_to_world_noisy.cpu(),
            frame_indices=torch.as_tensor(frames, dtype=torch.long),
        )
