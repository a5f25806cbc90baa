"""riav_core.stop_signal.StopRequest, the one SIGINT/SIGTERM handler of every console script, with real signals.

The tools' own tests (test_train_stop, test_replay, test_faults, test_node_dds, test_lifecycle_node) show
what each tool makes of it; here, each mode by itself: armed, deferred, disarmed, installed and restored.
"""
from __future__ import annotations

import signal

import pytest

from riav_core.stop_signal import INTERRUPTED_EXIT_CODE, StopRequest


def test_the_first_signal_raises_once_and_later_ones_are_only_recorded():
    stop = StopRequest()
    with stop.installed():
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGTERM)
        signal.raise_signal(signal.SIGINT)  # the stop is under way: nothing raised
    assert stop.event.is_set() and stop.received is signal.SIGTERM and stop.name == "SIGTERM"


def test_a_deferred_signal_only_sets_the_event_and_the_request_is_armed_after_the_block():
    stop = StopRequest()
    with stop.installed():
        with stop.deferred():
            signal.raise_signal(signal.SIGINT)
            assert stop.event.is_set() and stop.received is signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGTERM)
    assert stop.received is signal.SIGINT  # the first signal is the one named


def test_after_disarm_no_signal_raises():
    stop = StopRequest()
    assert stop.name == "a stop signal"
    with stop.installed():
        stop.disarm()
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGTERM)
    assert stop.received is signal.SIGINT


def test_installed_restores_the_previous_handlers_and_install_returns_their_restore():
    before = {signum: signal.getsignal(signum) for signum in StopRequest.SIGNALS}
    stop = StopRequest()
    with stop.installed():
        assert all(signal.getsignal(signum) is stop for signum in StopRequest.SIGNALS)
    assert {signum: signal.getsignal(signum) for signum in StopRequest.SIGNALS} == before
    restore = stop.install()
    assert all(signal.getsignal(signum) is stop for signum in StopRequest.SIGNALS)
    restore()
    assert {signum: signal.getsignal(signum) for signum in StopRequest.SIGNALS} == before
    assert INTERRUPTED_EXIT_CODE == 128 + signal.SIGINT  # the shell's status for a process SIGINT stopped
