"""SIGINT/SIGTERM as one stop request, for riav-depth-node, riav-replay, riav-train and riav-finetune.

While armed, the first signal raises KeyboardInterrupt in the main thread: that cuts short what is running
(imports, a model load, a long prediction), and the tool's ``except KeyboardInterrupt`` finishes what it
must (an output bag, the metrics) and exits INTERRUPTED_EXIT_CODE. A raising handler runs at the next
bytecode boundary, which can be the middle of an AdamW step, of a checkpoint being written or of clean-up
that must run to its end, so there the request is not armed (``deferred`` for a block, ``disarm`` for good):
a signal only sets ``event``, which the work polls at a safe point (between training steps, before each
message of a replay). CPython drops an exception raised inside some internal callbacks (seen: an import
lock's weakref callback), so polling ``event`` also catches a first KeyboardInterrupt that was lost. Signals
after the one that raised are only recorded: the tool's stop is under way, and a second exception would
cut it short.

    stop = StopRequest()
    with stop.installed():              # SIGINT/SIGTERM handled inside (previous handlers restored after)
        trainer = ...                   # a signal here raises KeyboardInterrupt
        trainer.stop_event = stop.event
        with stop.deferred():           # a signal here only sets stop.event
            trainer.run()
    return INTERRUPTED_EXIT_CODE if stop.event.is_set() else 0

    stop = StopRequest()
    stop.install()                      # riav-depth-node: for the rest of the process, before the slow imports
"""
from __future__ import annotations

import contextlib
import signal
import threading
from types import FrameType
from typing import Callable, Iterator

__all__ = ["StopRequest", "INTERRUPTED_EXIT_CODE"]

#: Exit status of a tool stopped by SIGINT or SIGTERM (the shell's code for SIGINT; the same for both):
#: an interrupted replay, demo or training run (whose state is saved: run it again to resume), and the node
#: stopped before it was ready.
INTERRUPTED_EXIT_CODE = 130


class StopRequest:
    """The first SIGINT/SIGTERM: KeyboardInterrupt while armed, always ``event``; remembers which signal came."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.event = threading.Event()
        self.received: signal.Signals | None = None
        self._armed = True   # False once a signal raised, or clean-up began (disarm)
        self._deferred = 0   # depth of ``deferred`` blocks

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signal.Signals(signum)
        self.event.set()
        if self._armed and not self._deferred:
            self._armed = False
            raise KeyboardInterrupt

    def install(self) -> Callable[[], None]:
        """Handle SIGINT and SIGTERM from now on (main thread only); returns what puts the previous handlers
        back (riav-depth-node never calls it: its handlers stay until the process ends)."""
        previous = {signum: signal.signal(signum, self) for signum in self.SIGNALS}

        def restore() -> None:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        return restore

    @contextlib.contextmanager
    def installed(self) -> Iterator["StopRequest"]:
        """This object handles SIGINT and SIGTERM inside the block (main thread only); the previous handlers after."""
        restore = self.install()
        try:
            yield self
        finally:
            restore()

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """Inside the block a signal raises nothing (``event`` tells the work to stop at its next safe point)."""
        self._deferred += 1
        try:
            yield
        finally:
            self._deferred -= 1

    def disarm(self) -> None:
        """From now on a signal raises nothing: clean-up that has begun runs to its end."""
        self._armed = False

    @property
    def name(self) -> str:
        return self.received.name if self.received is not None else "a stop signal"
