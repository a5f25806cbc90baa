"""Online adaptation (riav_core.adapt): the bounded buffer, the learner's real self-supervised step, the swap
rule, faults, the atomic checkpoint, pause/reset, yielding, threads and determinism.

Most tests replace the optimiser step by one that adds 1 to a single trained weight, so the weights the
predictor gets say exactly which step produced them; the scores come from an injected scorer with known values.
The real objective is exercised on the packaged weights and on the tiny model.
"""
from __future__ import annotations

import copy
import math
import random
import threading
import time

import numpy as np
import pytest
import torch

import riav_core
from riav_core import atomic_file
from riav_core.adapt import (AdaptationBuffer, AdaptConfig, OnlineLearner, adopts, is_adaptation_checkpoint,
                             make_sample, photometric_scorer, save_adaptation_checkpoint)
from riav_core.adapt import learner as learner_module
from riav_core.data import synthetic

FROZEN = ("depth.feature_extractor.", "depth.feature_shrinker.")  # trainable="no_features": F-Net


def _trained_name(model: torch.nn.Module) -> str:
    return next(n for n, _ in model.named_parameters() if not n.startswith(FROZEN))


def _weight(model: torch.nn.Module, name: str) -> torch.Tensor:
    return dict(model.named_parameters())[name].detach()


def _random_sample(rng: np.random.Generator, views: int = 3, height: int = 64, width: int = 96):
    K = np.array([[80.0, 0, (width - 1) / 2], [0, 80.0, (height - 1) / 2], [0, 0, 1]])
    poses = np.stack([np.eye(4)] * views)
    poses[:, 0, 3] = np.arange(views) * 0.1
    return rng.integers(0, 256, (views, height, width, 3), dtype=np.uint8), np.stack([K] * views), poses


@pytest.fixture
def counting_step(monkeypatch):
    """The optimiser step replaced by `weight += 1` on one trained weight; `calls` counts, `fail_at` raises,
    `during` is called inside the step."""
    state = {"calls": 0, "fail_at": set(), "during": None}

    def fake_step(self, batch):
        state["calls"] += 1
        if state["during"] is not None:
            state["during"]()
        if state["calls"] in state["fail_at"]:
            raise RuntimeError("injected failure " + "x" * 5000)
        with torch.no_grad():
            dict(self.model.named_parameters())[_trained_name(self.model)].add_(1.0)
        return {"loss": 0.0}

    monkeypatch.setattr(learner_module._StepEngine, "train_step", fake_step)
    return state


class QueueScorer:
    """Every sample of a call scores the next value of `values` (the start weights are scored first)."""

    def __init__(self, values):
        self.values = list(values)
        self.calls = 0

    def __call__(self, model, samples):
        self.calls += 1
        value = self.values.pop(0)
        return [value] * len(samples)


def _offset(model, learner) -> float:
    """How many fake steps the weights of `model` carry (0 = the start weights)."""
    name = _trained_name(model)
    start = learner._start_state[name]
    return float((_weight(model, name).cpu() - start).mean())


def test_config_refuses_values_it_cannot_run_and_clips_the_echo():
    for bad, message in ((dict(holdout_every=1), "holdout_every must be an integer >= 2"),
                         (dict(threads=-1), "threads must be an integer >= 0"),
                         (dict(buffer_count=True), "buffer_count must be an integer >= 1"),
                         (dict(lr=float("nan")), "lr must be a positive number"),
                         (dict(trainable="x" * 10_000), "trainable must be one of")):
        with pytest.raises(ValueError, match=message) as error:
            AdaptConfig(**bad)
        assert len(str(error.value)) < 200
    assert AdaptConfig().lr == 1e-4 and AdaptConfig().trainable == "no_features"  # riav-finetune's recipe


# -- buffer ----------------------------------------------------------------------------------------------

def _small(value: int):
    """A 2-view sample of 4x5 images: 120 image bytes + 72 intrinsics + 128 pose bytes = 320 bytes."""
    images = np.full((2, 4, 5, 3), value, dtype=np.uint8)
    return make_sample(images, np.stack([np.eye(3)] * 2), np.stack([np.eye(4)] * 2))


def test_buffer_caps_by_count_and_holds_every_kth_out():
    buffer = AdaptationBuffer(count=3, max_bytes=10 * 320, holdout_every=4, holdout_count=2)
    held = [buffer.add(_small(i)) for i in range(12)]
    assert held == [False, False, False, True] * 3
    assert [int(s.images[0, 0, 0, 0]) for s in buffer.training()] == [8, 9, 10]
    assert [int(s.images[0, 0, 0, 0]) for s in buffer.holdout()] == [7, 11]
    assert buffer.sizes() == {"buffer": 3, "holdout": 2, "bytes": 5 * 320, "added": 12, "evicted": 7}


def test_buffer_caps_by_bytes_oldest_of_either_kind_first():
    buffer = AdaptationBuffer(count=100, max_bytes=4 * 320 + 100, holdout_every=3, holdout_count=10)
    for i in range(9):  # held out: 2, 5, 8; room for the newest 4 samples
        buffer.add(_small(i))
    assert [int(s.images[0, 0, 0, 0]) for s in buffer.training()] == [6, 7]
    assert [int(s.images[0, 0, 0, 0]) for s in buffer.holdout()] == [5, 8]
    assert buffer.sizes()["bytes"] == 4 * 320 and buffer.sizes()["evicted"] == 5
    for i in range(9, 12):  # held out: 11
        buffer.add(_small(i))
    assert [int(s.images[0, 0, 0, 0]) for s in buffer.training()] == [9, 10]
    assert [int(s.images[0, 0, 0, 0]) for s in buffer.holdout()] == [8, 11]
    assert buffer.sizes()["evicted"] == 8
    with pytest.raises(ValueError, match="exceeds the buffer's cap"):
        AdaptationBuffer(count=5, max_bytes=319, holdout_every=3, holdout_count=2).add(_small(0))


def test_buffer_stays_consistent_under_concurrent_adds():
    buffer = AdaptationBuffer(count=7, max_bytes=9 * 320, holdout_every=3, holdout_count=3)
    threads = [threading.Thread(target=lambda: [buffer.add(_small(1)) for _ in range(200)]) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    sizes = buffer.sizes()
    assert sizes["added"] == 800 and sizes["holdout"] == 3 and sizes["buffer"] == 6  # 9 samples fit the bytes
    assert sizes["bytes"] == 9 * 320 and sizes["evicted"] == 800 - 9
    assert sorted(s.serial for s in buffer.holdout()) == [791, 794, 797]


def test_bad_keyframes_are_counted_and_reported_briefly(tiny_model):
    logged = []
    learner = OnlineLearner(tiny_model, AdaptConfig(enabled=True), log=logged.append)
    images, K, poses = _random_sample(np.random.default_rng(0))
    bad_pose = poses.copy()
    bad_pose[1, 0, 3] = np.nan
    assert not learner.observe(images[:1], K[:1], poses[:1])             # one view: no measurement frame
    assert not learner.observe(images, K[:2], poses)                      # intrinsics for 2 of 3 views
    assert not learner.observe(images, K, bad_pose)                       # NaN pose
    assert not learner.observe(np.zeros((3, 8, 8, 3), np.int64), K, poses)  # neither uint8 nor float
    assert learner.observe(images.astype(np.float32) / 255.0, K, poses)   # floats in [0, 1] are kept
    assert learner.snapshot()["rejected"] == 4 and learner.snapshot()["buffer"] == 1
    np.testing.assert_array_equal(learner.buffer.training()[0].images, images)
    assert len(logged) == 4 and all(len(line) < 300 for line in logged)


# -- the real objective ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def synthetic_views():
    """(images, K, cam_to_world) of 30 rendered 96x64 frames of one synthetic sequence, rendered once."""
    seq = synthetic.make_sequence(1, 30, height=64, width=96)
    images = (seq.images.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return images, seq.K.numpy(), seq.cam_to_world.numpy()


def test_real_steps_lower_the_photometric_error_and_keep_f_net_frozen(synthetic_views):
    model = riav_core.load_model()  # the packaged weights
    images, K, poses = synthetic_views
    learner = OnlineLearner(model, AdaptConfig(enabled=True, iters=1, validate_every=1000))
    views = [12, 6, 0]
    assert learner.observe(images[views], np.stack([K] * 3), poses[views])
    score = photometric_scorer(1, (model.config.min_depth, model.config.max_depth))
    sample = learner.buffer.training()
    before = score(copy.deepcopy(learner.model).eval(), sample)[0]
    start = {k: v.clone() for k, v in learner.model.state_dict().items()}
    assert learner.step_now(3) == 3
    after = score(copy.deepcopy(learner.model).eval(), sample)[0]
    assert after < 0.97 * before  # measured: 0.0577 -> 0.0526
    state = learner.model.state_dict()
    assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())
    frozen = [k for k in state if k.startswith(FROZEN)]
    assert frozen and all(torch.equal(state[k], start[k]) for k in frozen)  # weights and BatchNorm statistics
    changed = {k.split(".")[0] + "." + k.split(".")[1] for k in state
               if state[k].is_floating_point() and not torch.equal(state[k], start[k])}
    assert {"depth.update_block", "pose.pose_2", "pose_encoder.encoder"} <= changed  # the GRU and the pose net learn
    assert learner.slot.version == 0  # nothing validated, nothing adopted: the predictor keeps its weights


def test_synchronous_mode_is_bit_identical_for_a_seed(tiny_model, synthetic_views):
    images, K, poses = synthetic_views

    def run(seed: int) -> dict[str, torch.Tensor]:
        learner = OnlineLearner(tiny_model, AdaptConfig(enabled=True, iters=1, seed=seed, validate_every=1000))
        for reference in (12, 18, 24):
            views = [reference, reference - 6, reference - 12]
            learner.observe(images[views], np.stack([K] * 3), poses[views])
        python_rng = random.getstate()
        torch_rng = torch.get_rng_state()
        learner.step_now(2)
        assert random.getstate() == python_rng and torch.equal(torch.get_rng_state(), torch_rng)  # put back
        return learner.model.state_dict()

    first, second = run(7), run(7)
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert any(not torch.equal(first[k], tiny_model.state_dict()[k]) for k in first)


# -- swap rule ------------------------------------------------------------------------------------------

def test_adopts_only_no_worse_than_in_use_and_start():
    assert adopts(0.9, 1.0, 1.0) and adopts(0.8, 0.8, 0.8)
    assert not adopts(0.9, 1.0, 0.85)          # better than in use, worse than the start
    assert not adopts(0.9, 0.85, 1.0)          # worse than in use
    assert not adopts(math.nan, 1.0, 1.0) and not adopts(0.5, math.nan, 1.0) and not adopts(0.5, 1.0, math.inf)


def test_adopted_weights_follow_the_validation_scores(tiny_model, counting_step):
    rng = np.random.default_rng(1)
    candidates = [1.2, 0.9, 0.95, 0.9, 0.7, math.nan, 0.75, 0.7]
    scorer = QueueScorer([1.0] + candidates)    # the start weights score 1.0
    clock = [100.0]
    learner = OnlineLearner(tiny_model, AdaptConfig(enabled=True, validate_every=1, holdout_every=2),
                            scorer=scorer, clock=lambda: clock[0])
    for _ in range(4):                          # 2 training, 2 held-out samples
        learner.observe(*_random_sample(rng))
    consumer = copy.deepcopy(tiny_model)
    versions, offsets, now = [], [], []
    for _ in candidates:
        clock[0] += 1.0
        learner.step_now()
        learner.slot.apply_if_newer(consumer)
        versions.append(learner.slot.version)
        offsets.append(_offset(consumer, learner))
        now.append(learner.snapshot()["validation_now"])
    assert versions == [0, 1, 1, 2, 3, 3, 3, 4]
    assert offsets == [0, 2, 2, 4, 5, 5, 5, 8]  # the step whose weights the predictor runs
    assert now == [1.0, 0.9, 0.9, 0.9, 0.7, 0.7, 0.7, 0.7]
    assert scorer.calls == 1 + len(candidates)  # the start and each adopted set scored once per sample
    clock[0] += 2.5
    status = learner.snapshot()
    assert status["swaps"] == 4 and status["validation_start"] == 1.0 and status["last_swap_age_s"] == 2.5
    assert status["validations"] == 8 and status["holdout"] == 2 and status["buffer"] == 2


def test_new_held_out_samples_score_the_start_and_in_use_weights(tiny_model, counting_step):
    rng = np.random.default_rng(2)
    # start 1.0, candidate 0.5: adopted. A new held-out sample: the start scores 0.55 and the weights in use
    # 0.4 on it (the first sample's scores are cached), the candidate 0.6 on both: 0.6 against in use
    # (0.5 + 0.4) / 2 = 0.45 and start (1.0 + 0.55) / 2 = 0.775: rejected.
    scorer = QueueScorer([1.0, 0.5, 0.55, 0.4, 0.6])
    learner = OnlineLearner(tiny_model, AdaptConfig(enabled=True, validate_every=1, holdout_every=2),
                            scorer=scorer)
    for _ in range(2):
        learner.observe(*_random_sample(rng))
    learner.step_now()
    assert learner.slot.version == 1
    for _ in range(2):
        learner.observe(*_random_sample(rng))
    learner.step_now()
    status = learner.snapshot()
    assert learner.slot.version == 1 and status["validation_candidate"] == pytest.approx(0.6)
    assert status["validation_start"] == pytest.approx(0.775) and status["validation_now"] == pytest.approx(0.45)


# -- faults -----------------------------------------------------------------------------------------------

def test_a_failing_step_is_counted_and_learning_restarts(tiny_model, counting_step):
    logged = []
    learner = OnlineLearner(tiny_model, AdaptConfig(enabled=True, validate_every=1000), log=logged.append)
    learner.observe(*_random_sample(np.random.default_rng(3)))
    counting_step["fail_at"] = {2}
    assert learner.step_now() == 1 and _offset(learner.model, learner) == 1
    assert learner.step_now() == 0                       # fails: counted, no exception
    status = learner.snapshot()
    assert status["errors"] == 1 and "injected failure" in status["last_error"]
    assert len(logged) == 1 and "RuntimeError" in logged[0] and len(logged[0]) < 400
    assert _offset(learner.model, learner) == 0          # back to the weights in use (the start)
    assert learner.step_now() == 1 and learner.snapshot()["steps"] == 2


def test_the_learner_thread_survives_failures(tiny_model, counting_step):
    learner = OnlineLearner(tiny_model, AdaptConfig(enabled=True, validate_every=1000), log=lambda text: None)
    learner.observe(*_random_sample(np.random.default_rng(4)))
    counting_step["fail_at"] = {2, 3}
    yields = iter([False, RuntimeError("should_yield broke")])

    def should_yield() -> bool:
        value = next(yields, False)
        if isinstance(value, Exception):
            raise value
        return value

    learner.start(should_yield)
    deadline = time.monotonic() + 60
    while learner.snapshot()["steps"] < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    status = learner.snapshot()
    assert status["steps"] >= 4 and status["errors"] == 3 and status["running"]
    assert learner.close() and not learner.running


def test_the_learner_thread_trains_only_while_inference_is_idle(tiny_model, counting_step):
    learner = OnlineLearner(tiny_model, AdaptConfig(enabled=True, validate_every=1000))
    learner.observe(*_random_sample(np.random.default_rng(5)))
    asked = {"count": 0}
    at_first_step = []

    def busy_for_five_checks() -> bool:
        asked["count"] += 1
        if counting_step["calls"] and not at_first_step:
            at_first_step.append(asked["count"])
        return asked["count"] <= 5

    learner.start(busy_for_five_checks)
    deadline = time.monotonic() + 60
    while learner.snapshot()["steps"] < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert learner.close()
    assert at_first_step == [7]  # five busy answers, the idle one that let it step, then the next check


def test_a_background_step_is_abandoned_when_a_keyframe_arrives_during_it(tiny_model, synthetic_views):
    images, K, poses = synthetic_views
    learner = OnlineLearner(tiny_model, AdaptConfig(enabled=True, iters=1, validate_every=1000))
    learner.observe(images[[12, 6, 0]], np.stack([K] * 3), poses[[12, 6, 0]])
    start = {k: v.clone() for k, v in learner.model.state_dict().items()}
    answers = iter([False, True])       # idle before the step; busy at the first block of its forward pass
    weights_after_abandoning = []

    def should_yield() -> bool:
        answer = next(answers, False)
        if learner.yielded and not weights_after_abandoning:
            weights_after_abandoning.append({k: v.clone() for k, v in learner.model.state_dict().items()})
        return answer

    learner.start(should_yield)
    deadline = time.monotonic() + 120
    while learner.snapshot()["steps"] < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert learner.close()
    status = learner.snapshot()
    assert status["yielded"] == 1 and status["steps"] >= 1 and status["errors"] == 0
    assert all(torch.equal(v, start[k]) for k, v in weights_after_abandoning[0].items())  # nothing applied
    copy.deepcopy(learner.model)  # the yield hook does not stop the learner's model from being copied


@pytest.mark.skipif("OpenMP" not in torch.__config__.parallel_info(), reason="per-thread counts need OpenMP")
def test_adapt_threads_caps_the_learner_thread_only(tiny_model):
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        learner = OnlineLearner(tiny_model, AdaptConfig(enabled=True, threads=1))
        learner.start()
        deadline = time.monotonic() + 60
        while learner.learner_threads == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert learner.close()
        later = []
        thread = threading.Thread(target=lambda: later.append(torch.get_num_threads()))
        thread.start()
        thread.join()
        assert learner.learner_threads == 1 and torch.get_num_threads() == 2 and later == [2]
    finally:
        torch.set_num_threads(previous)


# -- checkpoint -------------------------------------------------------------------------------------------

def _learner_on_two_samples(model, scores, seed: int, **config) -> OnlineLearner:
    """A learner that validates after every step, holding one training and one held-out random sample;
    `scores` are its scorer's values in order (the start weights' first)."""
    settings = dict(enabled=True, validate_every=1, holdout_every=2) | config
    learner = OnlineLearner(model, AdaptConfig(**settings), scorer=QueueScorer(scores), log=lambda text: None)
    rng = np.random.default_rng(seed)
    for _ in range(2):
        learner.observe(*_random_sample(rng))
    return learner


def _adopting_learner(model, path, scores, **config):
    return _learner_on_two_samples(model, scores, 6, checkpoint=str(path), **config)


def test_adopted_weights_are_saved_loadable_and_resumed(tiny_model, tmp_path, counting_step):
    path = tmp_path / "adapted.pt"
    learner = _adopting_learner(tiny_model, path, [1.0, 0.9, 2.0, 0.8])
    learner.step_now()                                     # adopted (0.9) and saved
    saved = riav_core.load_model(str(path))
    assert _offset(saved, learner) == 1 and is_adaptation_checkpoint(path)
    learner.step_now()                                     # rejected (2.0): nothing new to save
    assert _offset(riav_core.load_model(str(path)), learner) == 1
    learner.step_now()                                     # adopted (0.8) after 3 steps
    assert learner.close() and _offset(riav_core.load_model(str(path)), learner) == 3
    assert not list(tmp_path.glob(".adapted.pt.*"))        # no temporary file left behind

    resumed = OnlineLearner(tiny_model, AdaptConfig(enabled=True, checkpoint=str(path)))
    consumer = copy.deepcopy(tiny_model)
    assert resumed.slot.apply_if_newer(consumer) and _offset(consumer, resumed) == 3
    assert _offset(resumed.model, resumed) == 3 and resumed.snapshot()["resumed_from"] == str(path)
    resumed.reset()                                        # back to the start; the checkpoint follows at close
    assert resumed.slot.apply_if_newer(consumer) and _offset(consumer, resumed) == 0
    assert _offset(resumed.model, resumed) == 0 and resumed.snapshot()["resets"] == 1
    assert resumed.close() and _offset(riav_core.load_model(str(path)), resumed) == 0


def test_a_planted_symlink_is_replaced_not_followed(tiny_model, tmp_path, counting_step):
    victim = tmp_path / "victim.pt"
    save_adaptation_checkpoint(tiny_model.state_dict(), tiny_model.config, victim, {"steps": 0})
    victim_bytes = victim.read_bytes()
    path = tmp_path / "adapted.pt"
    path.symlink_to(victim)
    learner = _adopting_learner(tiny_model, path, [1.0, 0.9], resume=False)
    learner.step_now()
    assert not path.is_symlink() and victim.read_bytes() == victim_bytes
    assert _offset(riav_core.load_model(str(path)), learner) == 1


def test_a_foreign_file_is_neither_resumed_nor_replaced(tiny_model, tmp_path, counting_step):
    path = tmp_path / "adapted.pt"
    riav_core.save_checkpoint(tiny_model, path)            # a user's model: no adaptation entry
    original = path.read_bytes()
    logged = []
    learner = OnlineLearner(tiny_model, AdaptConfig(enabled=True, validate_every=1, holdout_every=2,
                                                    checkpoint=str(path)),
                            scorer=QueueScorer([1.0, 0.9]), log=logged.append)
    assert learner.slot.version == 0 and "not resuming" in logged[0]
    rng = np.random.default_rng(7)
    for _ in range(2):
        learner.observe(*_random_sample(rng))
    learner.step_now()                                     # adopted, but the save is refused
    assert learner.slot.version == 1 and learner.snapshot()["save_errors"] == 1
    assert path.read_bytes() == original and "did not write" in logged[-1]


def test_a_kill_before_the_rename_leaves_the_last_checkpoint(tiny_model, tmp_path, counting_step, monkeypatch):
    path = tmp_path / "adapted.pt"
    learner = _adopting_learner(tiny_model, path, [1.0, 0.9, 0.8])
    learner.step_now()
    assert _offset(riav_core.load_model(str(path)), learner) == 1

    def killed(src, dst):
        raise OSError("killed between the temporary file and the rename")

    with monkeypatch.context() as patched:
        patched.setattr(atomic_file.os, "replace", killed)
        learner.step_now()                                 # adopted (0.8); its save dies before the rename
    assert learner.slot.version == 2 and learner.snapshot()["save_errors"] == 1
    assert _offset(riav_core.load_model(str(path)), learner) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["adapted.pt"]
    assert learner.close() and _offset(riav_core.load_model(str(path)), learner) == 2  # saved at shutdown


# -- pause and reset ---------------------------------------------------------------------------------------

def test_pause_keeps_the_adopted_weights_and_reset_returns_to_the_start(tiny_model, counting_step):
    learner = _learner_on_two_samples(tiny_model, [1.0, 0.9, 0.8], 8, enabled=False)
    assert learner.snapshot()["paused"] and learner.step_now() == 0 and learner.snapshot()["steps"] == 0
    learner.set_paused(False)
    assert learner.step_now() == 1 and learner.slot.version == 1
    learner.set_paused(True)
    consumer = copy.deepcopy(tiny_model)
    assert learner.step_now() == 0 and learner.slot.apply_if_newer(consumer) and _offset(consumer, learner) == 1
    learner.reset()
    assert learner.slot.apply_if_newer(consumer) and not learner.slot.apply_if_newer(consumer)
    expected = tiny_model.state_dict()
    assert all(torch.equal(v, expected[k]) for k, v in consumer.state_dict().items())
    assert all(torch.equal(v, expected[k]) for k, v in learner.model.state_dict().items())
    learner.set_paused(False)
    learner.step_now()                                     # 0.8 against the start's 1.0: adopted again
    assert learner.slot.version == 3 and learner.slot.apply_if_newer(consumer) and _offset(consumer, learner) == 1


def test_a_reset_during_a_step_is_not_undone_by_that_step(tiny_model, counting_step):
    learner = _learner_on_two_samples(tiny_model, [1.0, 0.5, 0.5], 9)
    counting_step["during"] = learner.reset               # adapt_reset arrives while a step runs
    learner.step_now()                                     # validates better (0.5) but began before the reset
    consumer = copy.deepcopy(tiny_model)
    assert learner.slot.version == 1 and learner.snapshot()["swaps"] == 0
    assert learner.slot.apply_if_newer(consumer) and _offset(consumer, learner) == 0
    counting_step["during"] = None
    learner.step_now()                                     # from the start weights again: one step, adopted
    assert learner.slot.version == 2 and learner.slot.apply_if_newer(consumer) and _offset(consumer, learner) == 1
