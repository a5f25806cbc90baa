"""InferenceWorker: one thread that runs the model for every camera of a node, fairly.

Why one worker for several cameras: the model is the expensive part (its weights in memory, its cores
while it runs), so a node serving N cameras keeps one copy and one prediction at a time. Each camera owns
a latest-wins ``JobSlot`` of one job: a newer keyframe replaces the one still waiting (``put`` says so, and
the camera counts it as an ``inference_busy`` drop). The worker serves the slots round-robin, starting
after the camera it served last, so a camera that floods keyframes cannot starve the others. A node with
one camera is the same thing with one slot.

    worker = InferenceWorker()
    front = worker.slot("front", run=front_pipeline_run, on_error=lambda: front_stats.drop("model_error"))
    worker.start(); front.put(job); ...; worker.stop(timeout=2.0)

Without a thread (replay, tests) ``JobSlot.take`` hands the waiting job to the caller instead.
"""
from __future__ import annotations

import threading
import traceback
from typing import Any, Callable

__all__ = ["InferenceWorker", "JobSlot"]


class JobSlot:
    """One camera's place in the worker: at most one waiting job, replaced by a newer one."""

    def __init__(self, worker: "InferenceWorker", name: str, run: Callable[[Any], None],
                 on_error: Callable[[], None]) -> None:
        self.worker = worker
        self.name = name
        self.run = run  # runs one job (in the worker thread); handles its own model and publisher failures
        self.on_error = on_error  # an exception escaped ``run``: the camera counts it
        self.job: Any | None = None
        self.served = 0  # jobs the worker thread ran for this camera

    def put(self, job: Any) -> bool:
        """Queue ``job``; True when it replaced a job that was still waiting (that one is dropped)."""
        return self.worker._put(self, job)

    def take(self) -> Any | None:
        """The waiting job, removed from the slot, or None (for callers that run jobs themselves)."""
        return self.worker._take(self)


class InferenceWorker:
    """Round-robin over the registered slots on one daemon thread; see the module docstring."""

    def __init__(self, thread_name: str = "riav-inference") -> None:
        self._thread_name = thread_name
        self._cond = threading.Condition()
        self._slots: list[JobSlot] = []
        self._next = 0  # the slot the next search starts at: the one after the slot served last
        self._thread: threading.Thread | None = None
        self._generation = 0  # one per start: a thread left behind by a timed-out stop never serves again
        self.stopping = False  # set by stop(): a prediction that ends now is not published

    def slot(self, name: str, run: Callable[[Any], None], on_error: Callable[[], None]) -> JobSlot:
        """Register a camera; its jobs are served in turn with the others'."""
        slot = JobSlot(self, name, run, on_error)
        with self._cond:
            self._slots.append(slot)
        return slot

    @property
    def running(self) -> bool:
        return self._thread is not None

    def _put(self, slot: JobSlot, job: Any) -> bool:
        with self._cond:
            replaced = slot.job is not None
            slot.job = job
            self._cond.notify()
        return replaced

    def _take(self, slot: JobSlot) -> Any | None:
        with self._cond:
            job, slot.job = slot.job, None
            return job

    def _next_job(self) -> tuple[JobSlot, Any] | None:
        """The first waiting job at or after ``_next`` in slot order (wrapping round); caller holds the lock."""
        count = len(self._slots)
        for offset in range(count):
            index = (self._next + offset) % count
            slot = self._slots[index]
            if slot.job is not None:
                job, slot.job = slot.job, None
                self._next = (index + 1) % count
                return slot, job
        return None

    def start(self) -> None:
        """Serve the slots on a background thread from now on; a no-op while it runs."""
        with self._cond:
            if self._thread is not None:
                return
            self.stopping = False
            self._generation += 1
            self._thread = threading.Thread(target=self._loop, args=(self._generation,), name=self._thread_name,
                                            daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 10.0) -> bool:
        """Stop after the prediction in progress; waiting jobs are discarded.

        Returns False when a prediction was still running after ``timeout`` seconds (the thread is a daemon;
        its result is not published).
        """
        with self._cond:
            thread = self._thread
            if thread is None:
                return True
            self.stopping = True
            for slot in self._slots:
                slot.job = None
            self._cond.notify_all()
        thread.join(timeout)
        stopped = not thread.is_alive()
        with self._cond:
            self._thread = None
        return stopped

    def _loop(self, generation: int) -> None:
        while True:
            with self._cond:
                picked = None
                while generation == self._generation and not self.stopping \
                        and (picked := self._next_job()) is None:
                    self._cond.wait()
                if picked is None:
                    return
            slot, job = picked
            slot.served += 1
            try:
                slot.run(job)
            except Exception:  # run handles model and publisher failures; nothing else may end the thread
                slot.on_error()
                traceback.print_exc()  # not through the logger: it may be what failed
