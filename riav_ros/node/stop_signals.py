"""SIGINT/SIGTERM for riav-depth-node: one clean stop, from the first instruction of the console script on.

rclpy shuts its contexts down on both signals but raises KeyboardInterrupt only for SIGINT, and a signal
during the seconds that importing torch, OpenCV and rclpy takes would end in a traceback (SIGINT) or an
abrupt kill (SIGTERM). ``StopSignals`` is installed before those imports: the first SIGINT or SIGTERM
becomes one KeyboardInterrupt in the main thread (rclpy, initialised later, chains its own handler to
it), and once clean-up has begun (``disarm``) further signals are only recorded.

    riav-depth-node [--ros-args ...]     # riav_ros.node.cli -> node_entry_point: 0 on a signal once ready, 130 before
"""
from __future__ import annotations

import signal
import sys
from types import FrameType

__all__ = ["StopSignals", "node_entry_point", "INTERRUPTED_EXIT_CODE"]

INTERRUPTED_EXIT_CODE = 130  # the shell's code for a process stopped by SIGINT, used for any stop before ready


class StopSignals:
    """Turns the first SIGINT/SIGTERM into KeyboardInterrupt while armed; remembers which signal came."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.received: signal.Signals | None = None
        self._armed = True

    @classmethod
    def install(cls) -> "StopSignals":
        handler = cls()
        for signum in cls.SIGNALS:
            signal.signal(signum, handler)
        return handler

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signal.Signals(signum)
        if self._armed:
            self._armed = False
            raise KeyboardInterrupt

    def disarm(self) -> None:
        """From now on a signal raises nothing: clean-up (bounded) runs to the end."""
        self._armed = False

    @property
    def name(self) -> str:
        return self.received.name if self.received is not None else "a stop signal"


def node_entry_point(argv: list[str] | None = None) -> int:
    """The node's start: handlers first, then the (slow) imports and the node (``argv``: sys.argv's form)."""
    stop = StopSignals.install()
    try:
        from riav_ros.node.depth_node import main

        return main(argv, stop=stop)  # handles every signal from its first statement on
    except (KeyboardInterrupt, ImportError) as err:  # during the imports, or before main's first statement
        # A C extension whose initialisation the signal interrupted reports it as an ImportError.
        if isinstance(err, ImportError) and stop.received is None:
            raise
        stop.disarm()
        print(f"riav-depth-node: interrupted during start-up ({stop.name}); exiting", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
