"""InferenceWorker: latest-wins per camera, cameras served round-robin on one thread, errors counted.

Every ordering here is forced with events (a job that blocks until released), never with sleeps.
"""
from __future__ import annotations

import threading

import pytest

from riav_ros.pipeline.inference_worker import InferenceWorker

WAIT_S = 10.0  # generous bound for a thread to reach a point; a pass never waits for it


class Recorder:
    """Runs jobs by recording (camera, job); a job listed in ``hold`` blocks until ``release``."""

    def __init__(self, hold: set[str] = frozenset()) -> None:
        self.ran: list[tuple[str, str]] = []
        self.hold = set(hold)
        self.started = {name: threading.Event() for name in self.hold}
        self.release = threading.Event()
        self.done = threading.Condition()

    def runner(self, camera: str):
        def run(job: str) -> None:
            if job in self.hold:
                self.started[job].set()
                assert self.release.wait(WAIT_S)
            with self.done:
                self.ran.append((camera, job))
                self.done.notify_all()
        return run

    def wait_for(self, count: int) -> None:
        with self.done:
            assert self.done.wait_for(lambda: len(self.ran) >= count, WAIT_S), self.ran


def _worker_with(recorder: Recorder, *cameras: str, errors: list[str] | None = None):
    worker = InferenceWorker()
    slots = {name: worker.slot(name, recorder.runner(name),
                               lambda name=name: (errors if errors is not None else []).append(name))
             for name in cameras}
    return worker, slots


def test_a_newer_job_replaces_the_waiting_one_and_cameras_take_turns():
    recorder = Recorder(hold={"a1"})
    worker, slots = _worker_with(recorder, "front", "left")
    worker.start()
    try:
        assert slots["front"].put("a1") is False
        assert recorder.started["a1"].wait(WAIT_S)  # the worker is inside front's first job
        assert slots["front"].put("a2") is False
        assert slots["front"].put("a3") is True  # a2 was still waiting: replaced (the caller counts a drop)
        assert slots["left"].put("b1") is False
        recorder.release.set()
        recorder.wait_for(3)
    finally:
        assert worker.stop()
    # after front's a1 the next turn is left's, although front's a3 was queued first
    assert recorder.ran == [("front", "a1"), ("left", "b1"), ("front", "a3")]
    assert (slots["front"].served, slots["left"].served) == (2, 1)


def test_a_camera_that_always_has_a_job_does_not_starve_the_other():
    ran: list[str] = []
    done = threading.Event()
    worker = InferenceWorker()
    slots = {}

    def flood(job: int) -> None:  # front queues its next keyframe from inside every prediction
        ran.append("front")
        if len(ran) < 50:
            slots["front"].put(job + 1)
        else:
            done.set()

    def once(job: int) -> None:
        ran.append("left")

    slots["front"] = worker.slot("front", flood, lambda: None)
    slots["left"] = worker.slot("left", once, lambda: None)
    slots["front"].put(0)
    slots["left"].put(0)  # both wait before the thread starts: front is first in slot order
    worker.start()
    try:
        assert done.wait(WAIT_S)
    finally:
        assert worker.stop()
    assert ran[:2] == ["front", "left"]
    assert ran.count("left") == 1 and len(ran) == 50


def test_take_hands_the_waiting_job_to_a_caller_without_a_thread():
    worker, slots = _worker_with(Recorder(), "front")
    assert slots["front"].take() is None
    slots["front"].put("a1")
    assert slots["front"].put("a2") is True
    assert slots["front"].take() == "a2"
    assert slots["front"].take() is None
    assert not worker.running


def test_an_exception_from_a_job_is_counted_and_the_worker_goes_on():
    errors: list[str] = []
    ran: list[str] = []
    served = threading.Event()
    worker = InferenceWorker()

    def failing(job: str) -> None:
        raise RuntimeError("model fell over")

    def fine(job: str) -> None:
        ran.append(job)
        served.set()

    bad = worker.slot("front", failing, lambda: errors.append("front"))
    good = worker.slot("left", fine, lambda: errors.append("left"))
    worker.start()
    try:
        bad.put("x")
        good.put("y")
        assert served.wait(WAIT_S)
    finally:
        assert worker.stop()
    assert errors == ["front"] and ran == ["y"]


def test_stop_discards_waiting_jobs_and_a_restart_serves_new_ones():
    recorder = Recorder(hold={"a1"})
    worker, slots = _worker_with(recorder, "front", "left")
    worker.start()
    slots["front"].put("a1")
    assert recorder.started["a1"].wait(WAIT_S)
    slots["left"].put("b1")
    stopper = threading.Thread(target=lambda: worker.stop(WAIT_S))
    stopper.start()
    recorder.release.set()
    stopper.join(WAIT_S)
    assert worker.stopping and not worker.running
    assert slots["left"].job is None  # discarded by the stop
    worker.start()
    try:
        slots["left"].put("b2")
        recorder.wait_for(2)
    finally:
        assert worker.stop()
    assert recorder.ran == [("front", "a1"), ("left", "b2")]


@pytest.mark.timeout(30)
def test_stop_reports_a_job_still_running_after_the_timeout():
    recorder = Recorder(hold={"a1"})
    worker, slots = _worker_with(recorder, "front")
    worker.start()
    slots["front"].put("a1")
    assert recorder.started["a1"].wait(WAIT_S)
    assert worker.stop(timeout=0.05) is False
    recorder.release.set()
