"""SIGINT/SIGTERM for the training tools (riav-train, riav-finetune): stop after the current step, then save.

A signal handler that raises (SystemExit, KeyboardInterrupt) runs at the next bytecode boundary, which during
training can be the middle of an AdamW step (moments updated, parameters not) or of the checkpoint being
written. So while a trainer runs the handler only records the request; ``Trainer.run`` reads it between steps,
finishes the step in flight and saves ``last.pt`` and ``model.pt``. Before training starts (building the data,
reading bags, loading weights) there is no step to finish and nothing to save, so the first signal raises
KeyboardInterrupt instead.

    stop = StopRequest()
    with stop.installed():              # SIGINT/SIGTERM handled from here on (previous handlers restored after)
        trainer = ...                   # a signal here raises KeyboardInterrupt
        trainer.stop_event = stop.event
        with stop.training():           # a signal here only sets stop.event
            trainer.run()
    return INTERRUPTED_EXIT_CODE if stop.event.is_set() else 0
"""
from __future__ import annotations

import contextlib
import signal
import threading
from types import FrameType
from typing import Iterator

__all__ = ["StopRequest", "INTERRUPTED_EXIT_CODE"]

#: Exit status of a training tool stopped by SIGINT or SIGTERM (the state was saved; run it again to resume).
#: The same code for both signals, as riav-replay and riav-depth-node use for an interrupted run.
INTERRUPTED_EXIT_CODE = 130


class StopRequest:
    """The first SIGINT/SIGTERM, as an Event a training loop polls between steps; remembers which signal came."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.event = threading.Event()
        self.received: signal.Signals | None = None
        self._training = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signal.Signals(signum)
        self.event.set()
        if not self._training:
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def installed(self) -> Iterator["StopRequest"]:
        """This object handles SIGINT and SIGTERM inside the block (main thread only); the previous handlers after."""
        previous = {signum: signal.signal(signum, self) for signum in self.SIGNALS}
        try:
            yield self
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)

    @contextlib.contextmanager
    def training(self) -> Iterator[None]:
        """Inside the block a signal raises nothing: the trainer sees ``event`` after its current step."""
        self._training = True
        try:
            yield
        finally:
            self._training = False

    @property
    def name(self) -> str:
        return self.received.name if self.received is not None else "a stop signal"
