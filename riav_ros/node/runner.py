"""riav-depth-node's run: rclpy started, the node built and spun until a signal, everything released.

Why apart from the node classes: the plain and the lifecycle node start, stop and exit the same way, and
this is the one place that maps how a run ended to the exit status (docs/node.md): 0 on SIGINT/SIGTERM
once ready, INTERRUPTED_EXIT_CODE before, 2 for a refused configuration, 1 for anything else.

Why the node spins in short turns under ``stop.deferred()``, and rclpy gets no signal handlers: a
KeyboardInterrupt raised inside rclpy's executor (in the middle of its wait set or a callback), or rclpy's
own signal thread shutting the context down while the main thread destroys the node, can crash the
process (seen: a segfault on SIGINT while a posed stream arrived). Once ready, a signal only sets
``stop.event``; the loop sees it within SPIN_TURN_S and the main thread tears everything down in order,
alone.
"""
from __future__ import annotations

import contextlib
import os
import sys
import traceback
from typing import Any, Callable

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from riav_core.stop_signal import INTERRUPTED_EXIT_CODE, StopRequest
from riav_ros.node.cameras import NODE_NAME, START_UP_ERRORS, WORKER_STOP_TIMEOUT_S

__all__ = ["run_node", "SPIN_TURN_S"]

SPIN_TURN_S = 0.1  # the longest the executor waits for work before it checks for a stop request


def run_node(make_node: Callable[[], Any], argv: list[str], stop: StopRequest) -> int:
    """Start rclpy with ``argv`` (sys.argv's form), build the node with ``make_node`` and spin it; the exit code.

    ``stop`` is installed already (riav_ros.node.cli): during start-up a signal raises KeyboardInterrupt,
    which cuts a model load short; once ready it only ends the spin loop. An exception raised after a
    signal is part of that stop, not a failure.
    """
    args = list(argv)
    log = rclpy.logging.get_logger(NODE_NAME)
    context = rclpy.get_default_context()
    node: Any | None = None  # DepthNode, or DepthLifecycleNode with --lifecycle
    executor: SingleThreadedExecutor | None = None
    initialised = ready = False
    code = 0
    try:
        try:
            rclpy.init(args=args, context=context, signal_handler_options=SignalHandlerOptions.NO)
            initialised = True
            node = make_node()
            log = node.get_logger()  # the namespaced name ('robot1.riav_depth_node') for the lines below
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            ready = True
            node.log_ready()
            with stop.deferred():  # from here a signal only sets stop.event
                while context.ok() and not stop.event.is_set():
                    executor.spin_once(timeout_sec=SPIN_TURN_S)
        finally:
            stop.disarm()  # clean-up below is bounded and runs to the end whatever else arrives
    except (KeyboardInterrupt, Exception) as err:
        if stop.received is not None or isinstance(err, (KeyboardInterrupt, ExternalShutdownException)) \
                or (initialised and not context.ok()):
            code = 0 if ready else INTERRUPTED_EXIT_CODE
        elif not ready and isinstance(err, START_UP_ERRORS):
            log.fatal(f"cannot start: {err}")
            code = 2
        else:
            log.fatal(f"stopped by an unexpected error:\n{traceback.format_exc()}")
            code = 1
    finally:
        worker_stopped = _release(executor, node)
    if code == 0:
        log.info("clean exit")
    elif code == INTERRUPTED_EXIT_CODE:
        log.warning(f"interrupted during start-up ({stop.name}); exiting")
    if not worker_stopped:
        # Finalising the interpreter under a running torch operation aborts the process (std::terminate in
        # torch's thread pool), so a prediction still running after the wait ends with the process instead.
        log.info(f"a prediction was still running after {WORKER_STOP_TIMEOUT_S:g} s; not waiting for it")
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _release(executor: SingleThreadedExecutor | None, node: Any | None) -> bool:
    """Inference worker, executor, node and rclpy, in that order; each step runs even if one before failed.

    The worker goes first so that no prediction publishes while the rest is torn down. Failures here come
    from a half-built node or context and change nothing about the exit, so they are not reported.
    Returns False when the inference worker was still inside a prediction at the end of the wait.
    """
    worker_stopped = True
    if node is not None:
        with contextlib.suppress(Exception):
            worker_stopped = node.stop_inference(timeout=WORKER_STOP_TIMEOUT_S)
    if executor is not None:
        with contextlib.suppress(Exception):
            executor.shutdown(timeout_sec=1.0)
    if node is not None:
        with contextlib.suppress(Exception):
            node.destroy_node()
    with contextlib.suppress(Exception):
        rclpy.try_shutdown()
    return worker_stopped
