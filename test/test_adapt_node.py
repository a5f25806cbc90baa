"""Online adaptation in the node's DepthPipeline, in riav-replay --adapt and in the node over DDS.

The pipeline tests run the real learner (riav_core.adapt, the real self-supervised step at one GRU iteration) on
a private copy of the tiny random-weight model, so adopted weights never reach the model the other tests share; the
validation score comes from an injected scorer with known values, so the adoption sequence is known in advance.
"""
from __future__ import annotations

import copy
import signal
import time
from pathlib import Path

import pytest
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticStatus
from std_srvs.srv import Trigger

import riav_core
from riav_core.adapt import is_adaptation_checkpoint
from riav_core.adapt import learner as learner_module
from riav_ros.bag import BagReader
from riav_ros.tools.demo import DEMO_TOPICS, make_demo_bag
from riav_ros.node.diagnostics import DiagnosticsBuilder, values_of
from riav_ros.pipeline.params import NodeParams, ParamError
from riav_ros.pipeline.depth_pipeline import DepthPipeline
from riav_ros.tools.replay import main as replay_main
from riav_ros.messages import conversions as cv

from conftest import unique_namespace

pytestmark = pytest.mark.usefixtures("single_torch_thread")

TINY = dict(inference_width=96, inference_height=64, gru_iters=2, n_measurement_frames=1)
#: validate after every step, every 2nd keyframe held out, one GRU iteration per learner step: the least work
FAST_ADAPT = dict(adapt=True, adapt_validate_every=1, adapt_holdout_every=2, adapt_iters=1)


class CandidateScorer:
    """The learner's own weights score the next value of `candidates` (one per validation); any other weights
    (the start weights, those in use on a newly held-out keyframe) score 1.0."""

    def __init__(self, candidates=()) -> None:
        self.candidates = list(candidates)
        self.pipeline: DepthPipeline | None = None

    def __call__(self, model, samples):
        if model is self.pipeline.learner.model:
            value = self.candidates.pop(0) if self.candidates else 0.5
            return [value] * len(samples)
        return [1.0] * len(samples)


def _state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


class Run:
    """A pipeline with adaptation on a private model, the injected scorer, and the slot version each
    prediction ran with."""

    def __init__(self, tiny_checkpoint, tiny_model, stream, scorer: CandidateScorer, **overrides) -> None:
        self.model = copy.deepcopy(tiny_model)
        self.start = _state(self.model)
        params = NodeParams.from_dict({"checkpoint": str(tiny_checkpoint), **TINY, **FAST_ADAPT, **overrides})
        self.pipeline = DepthPipeline(params, lambda key, msg: None, model=self.model, adapt_scorer=scorer)
        scorer.pipeline = self.pipeline
        self.stream = stream
        self.versions: list[int] = []
        self.model.register_forward_pre_hook(
            lambda module, inputs: self.versions.append(self.pipeline.learner.slot.applied_version(module)))

    def feed(self, indices, wait: bool = False) -> None:
        p, s = self.pipeline, self.stream
        for i in indices:
            before = p.stats.snapshot().predictions
            p.on_camera_info(s.camera_info(i))
            p.on_pose(s.pose(i))
            p.on_image(s.image(i))
            p.process_pending()
            if wait and i > 0:  # the worker predicts it: wait for it (a deadline, not a timing assertion)
                deadline = time.monotonic() + 60.0
                while p.stats.snapshot().predictions == before and time.monotonic() < deadline:
                    time.sleep(0.01)


def test_buffer_fills_the_learner_steps_and_adopted_weights_apply_between_predictions(
        tiny_checkpoint, tiny_model, synthetic_stream):
    # validations after steps 2..6 (step 1 has no held-out keyframe yet) score the candidate 0.5, 2.0, 0.5, 0.25,
    # 0.9 against 1.0 for the start weights and for the weights in use on a newly held-out keyframe: adopted,
    # rejected (2.0 > the 0.5 in use), adopted (0.5 < (0.5 + 1) / 2), adopted, rejected (0.9 > (0.25 + 0.25 + 1) / 3)
    run = Run(tiny_checkpoint, tiny_model, synthetic_stream(), CandidateScorer([0.5, 2.0, 0.5, 0.25, 0.9]))
    run.feed(range(7))  # frame 0 starts the keyframe buffer; frames 1..6 are predicted
    status = run.pipeline.adaptation_status()
    learner = run.pipeline.learner
    # one synchronous step after each of the 6 predictions
    assert status["steps"] == 6 and status["errors"] == 0
    assert (status["buffer"], status["holdout"], status["added"]) == (3, 3, 6)  # every 2nd keyframe held out
    assert status["validations"] == 5 and status["swaps"] == 3
    # the version each prediction ran: a swap after prediction k is in use from prediction k + 1, never within
    assert run.versions == [0, 0, 1, 1, 2, 3]
    assert status["validation_start"] == 1.0 and status["validation_now"] == pytest.approx(0.25 * 2 / 3 + 1 / 3)
    version, adopted = learner.slot.current()
    assert version == 3 and _same(_state(run.model), adopted) and not _same(adopted, run.start)
    assert not learner.running  # no worker: the replay's synchronous mode, no learner thread


def test_buffer_caps_bound_what_the_pipeline_keeps(tiny_checkpoint, tiny_model, synthetic_stream):
    # one sample is 2 views of 96x64x3 bytes + intrinsics + poses; the byte cap holds two of them
    sample_bytes = 2 * 96 * 64 * 3 + 2 * 9 * 4 + 2 * 16 * 4
    run = Run(tiny_checkpoint, tiny_model, synthetic_stream(), CandidateScorer(),
              adapt_buffer_count=2, adapt_holdout_count=1, adapt_holdout_every=3,
              adapt_buffer_bytes=2 * sample_bytes + 10, adapt_validate_every=1000)
    # paused: the buffer takes every keyframe as it does while learning, without the learner steps' seconds
    run.pipeline.update_params(run.pipeline.params.with_changes({"adapt": False}))
    run.feed(range(8))
    status = run.pipeline.adaptation_status()
    assert status["steps"] == 0 and status["added"] == 7 and status["bytes"] == 2 * sample_bytes
    assert status["buffer"] + status["holdout"] == 2 and status["evicted"] == 5


def test_pause_keeps_the_adopted_weights_and_reset_returns_to_the_start_weights(
        tiny_checkpoint, tiny_model, synthetic_stream):
    run = Run(tiny_checkpoint, tiny_model, synthetic_stream(), CandidateScorer())  # every validation adopts
    run.feed(range(4))  # predictions 1..3: swaps after steps 2 and 3
    learner = run.pipeline.learner
    assert learner.swaps == 2 and run.versions == [0, 0, 1]
    params = run.pipeline.params
    run.pipeline.update_params(params.with_changes({"adapt": False}))
    run.feed(range(4, 6))
    adopted = learner.slot.current()[1]
    assert learner.paused and learner.steps == 3 and learner.swaps == 2  # no step while paused
    assert learner.buffer.added == 5  # the buffer still takes the keyframes
    assert run.versions[-1] == 2 and _same(_state(run.model), adopted) and not _same(adopted, run.start)

    assert "start weights" in run.pipeline.reset_adaptation()
    run.feed(range(6, 7))
    assert learner.resets == 1 and _same(_state(run.model), run.start)  # the prediction after it ran them
    assert _same(_state(learner.model), run.start)  # the learner starts again from them too
    run.pipeline.update_params(params)  # adapt true again: learning resumes
    run.feed(range(7, 8))
    assert learner.steps == 4 and not learner.paused


def test_a_learner_fault_is_counted_and_reported_and_the_worker_keeps_predicting(
        tiny_checkpoint, tiny_model, synthetic_stream, monkeypatch, tmp_path):
    original = learner_module._StepEngine.train_step
    calls = {"n": 0}

    def failing_once(self, batch):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("injected learner fault " + "x" * 5000)
        return original(self, batch)

    monkeypatch.setattr(learner_module._StepEngine, "train_step", failing_once)
    checkpoint = tmp_path / "adapted.pt"
    run = Run(tiny_checkpoint, tiny_model, synthetic_stream(), CandidateScorer(), adapt_checkpoint=str(checkpoint))
    pipeline = run.pipeline
    pipeline.start_worker()
    try:
        assert pipeline.learner.running
        run.feed(range(3), wait=True)
        deadline = time.monotonic() + 120.0
        while pipeline.learner.swaps < 1 and time.monotonic() < deadline:  # learning restarted after the fault
            time.sleep(0.05)
        status = pipeline.adaptation_status()
        assert status["errors"] == 1 and "injected learner fault" in status["last_error"]
        assert len(status["last_error"]) <= 300 and status["swaps"] >= 1
        diagnostics = DiagnosticsBuilder("/riav_depth_node").build(
            pipeline.stats.snapshot(), stamp=cv.seconds_to_stamp(1.0), model_info=pipeline.model_info,
            stale_timeout=60.0, uptime_s=1.0, adaptation=status)
        adaptation = diagnostics.status[3]
        assert adaptation.name == "/riav_depth_node: adaptation" and adaptation.level == DiagnosticStatus.WARN
        assert values_of(adaptation)["errors"] == "1" and values_of(adaptation)["swaps"] == str(status["swaps"])
        run.feed(range(3, 5), wait=True)
        assert pipeline.stats.snapshot().predictions == 4 and pipeline.stats.snapshot().drops.get("model_error") is None
    finally:
        assert pipeline.stop_worker(timeout=60.0)
    assert not pipeline.learner.running and is_adaptation_checkpoint(checkpoint)
    saved = riav_core.load_model(str(checkpoint))
    assert _same(_state(saved), pipeline.learner.slot.current()[1])


def test_cameras_on_one_model_share_one_learner_that_yields_to_any_waiting_keyframe(
        tiny_checkpoint, tiny_model, synthetic_stream):
    front = Run(tiny_checkpoint, tiny_model, synthetic_stream(), CandidateScorer(), adapt_validate_every=1000)
    model = front.pipeline.model
    params = front.pipeline.params
    side = DepthPipeline(params, lambda key, msg: None, model=model)  # a second camera on the same model
    shared = front.pipeline._shared_learner
    assert side.learner is front.pipeline.learner and shared is side._shared_learner
    front.feed(range(2))  # one prediction and one synchronous step on the front camera
    stream = synthetic_stream(t0=3000.0)
    for i in range(2):  # the side camera's keyframe stays queued: no process_pending
        side.on_camera_info(stream.camera_info(i))
        side.on_pose(stream.pose(i))
        side.on_image(stream.image(i))
    assert side._slot is not None and shared.should_yield()  # a keyframe of any camera waits
    assert side.process_pending() == 1 and not shared.should_yield()
    learner = side.learner
    assert learner.buffer.added == 2 and learner.steps == 2  # both cameras' keyframes, one buffer


def test_adapt_parameters_map_onto_the_learner_config_and_onnxruntime_is_refused():
    config = NodeParams.from_dict({"adapt": True, "adapt_threads": 1, "adapt_validate_every": 7,
                                   "adapt_buffer_count": 9, "adapt_buffer_bytes": 12345, "adapt_seed": 3,
                                   "adapt_checkpoint": "/tmp/a.pt", "adapt_resume": False,
                                   "adapt_steps_per_keyframe": 2, "adapt_lr": 0.002}).adapt_config()
    assert (config.enabled, config.threads, config.validate_every, config.buffer_count, config.buffer_bytes,
            config.seed, config.checkpoint, config.resume, config.steps_per_keyframe, config.lr) == \
        (True, 1, 7, 9, 12345, 3, "/tmp/a.pt", False, 2, 0.002)
    with pytest.raises(ParamError, match="adapt needs backend torch"):
        NodeParams.from_dict({"adapt": True, "backend": "onnxruntime"})
    with pytest.raises(ParamError, match="adapt needs backend torch"):
        NodeParams.from_dict({"backend": "onnxruntime"}).with_changes({"adapt": True})


# -- riav-replay --adapt ------------------------------------------------------------------------------------

def _depth_bytes(path: Path) -> list[bytes]:
    reader = BagReader(path)
    try:
        return [bytes(m.msg.data) for m in reader.messages(topics=["/depth/image"])]
    finally:
        reader.close()


def test_replay_with_adapt_and_a_seed_is_deterministic_and_differs_from_no_adapt(
        tiny_checkpoint, tmp_path, monkeypatch):
    # The validation score is the weights' distance from the start weights, negated: the real training steps
    # move the learner's weights away from them, so validations adopt (a random-weight model's photometric
    # score hardly moves in a few steps); it is a function of the weights alone, so it repeats exactly.
    start = riav_core.load_model(str(tiny_checkpoint)).state_dict()

    def farthest_from_start(iters, depth_range):
        def score(model, samples):
            with torch.no_grad():
                distance = sum(float((v.float() - start[k].float()).abs().sum()) for k, v in model.state_dict().items()
                               if v.is_floating_point())
            return [-distance] * len(samples)
        return score

    monkeypatch.setattr(learner_module, "photometric_scorer", farthest_from_start)
    bag = make_demo_bag(tmp_path / "in.mcap", frames=8, width=96, height=64, fps=3.0).path
    common = [str(bag), "--image", DEMO_TOPICS.image, "--camera-info", DEMO_TOPICS.camera_info,
              "--pose", DEMO_TOPICS.pose, "-q", "-p", f"checkpoint:={tiny_checkpoint}",
              *[a for k, v in TINY.items() for a in ("-p", f"{k}:={v}")]]
    adapt = ["--adapt", "--seed", "3", "--adapt-steps-per-keyframe", "1", "-p", "adapt_validate_every:=1",
             "-p", "adapt_holdout_every:=2", "-p", "adapt_iters:=1"]
    outputs = {}
    for name, extra in (("a", adapt), ("b", adapt), ("plain", [])):
        outputs[name] = tmp_path / f"{name}.mcap"
        assert replay_main([*common, "-o", str(outputs[name]), *extra]) == 0
    first, second, plain = (_depth_bytes(outputs[n]) for n in ("a", "b", "plain"))
    assert len(first) == len(plain) >= 4
    assert first == second  # byte-identical depth maps with the same seed
    assert first[:2] == plain[:2]  # the first swap follows the 2nd prediction (the first held-out keyframe)
    assert first[2:] != plain[2:]  # from then on the adopted weights predict


# -- the node over DDS ----------------------------------------------------------------------------------------

@pytest.mark.ros
@pytest.mark.timeout(300)
def test_node_adapts_over_dds_reports_it_resets_and_sigterm_saves_a_loadable_checkpoint(
        tiny_checkpoint, synthetic_stream, tmp_path):
    from rclpy.context import Context

    from test_node_dds import Tester, dds_node

    checkpoint = tmp_path / "adapted.pt"
    namespace = unique_namespace("riav_adapt")
    proc = dds_node(tiny_checkpoint, "-p", "adapt:=true", "-p", f"adapt_checkpoint:={checkpoint}",
                    "-p", "adapt_validate_every:=1", "-p", "adapt_holdout_every:=2", "-p", "adapt_iters:=1",
                    "-p", "adapt_threads:=1", namespace=namespace)
    ctx = Context()
    rclpy.init(context=ctx)
    tester = Tester(ctx, namespace)
    try:
        tester.wait_connected(proc)
        assert tester.value("adaptation", "state") == "learning", proc.output
        stream = synthetic_stream(t0=5000.0)
        i = tester.start_sequence(stream)
        for j in range(i, i + 3):
            tester.send_and_wait_for_depth(stream, j)

        def learnt() -> bool:
            return int(tester.value("adaptation", "steps", "0")) >= 1 \
                and int(tester.value("adaptation", "keyframes added", "0")) >= 4
        assert tester.spin_until(learnt, 120.0), proc.output
        assert tester.value("adaptation", "errors") == "0" and int(tester.value("adaptation", "held out")) >= 2

        client = tester.node.create_client(Trigger, f"{tester.fqn}/adapt_reset")
        assert tester.spin_until(client.service_is_ready, 20.0)
        future = client.call_async(Trigger.Request())
        assert tester.spin_until(future.done, 20.0)
        assert future.result().success and "start weights" in future.result().message
        assert tester.spin_until(lambda: tester.value("adaptation", "resets") == "1", 20.0), proc.output
        assert proc.handles_sigterm()
        assert proc.stop(signal.SIGTERM, timeout=60.0) == 0, proc.output
    finally:
        tester.close()
        rclpy.try_shutdown(context=ctx)
        proc.stop()
    assert "clean exit" in proc.output, proc.output
    assert is_adaptation_checkpoint(checkpoint)  # the reset changed the weights in use: saved at shutdown
    loaded = riav_core.load_model(str(checkpoint))
    assert loaded.state_dict().keys() == riav_core.load_model(str(tiny_checkpoint)).state_dict().keys()
