"""riav-replay as a subprocess for the signal tests: stopped once its read loop has started.

Its own process group, so a replay that ignores the signal is killed without touching anything else.
"""
from __future__ import annotations

import subprocess

from conftest import stop_process_group


def signal_after_first_progress(cmd: list[str], sig: int, timeout: float) -> tuple[int, str, str]:
    """Run `cmd` (a riav-replay command line), send `sig` once its first progress line is on stderr (the read
    loop has started), and return (exit code, stdout, the rest of stderr) within `timeout` seconds."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        line = ""
        while not line.startswith("replay"):
            line = proc.stderr.readline()
            assert line, "riav-replay ended before its first progress line"
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=timeout)
    finally:
        stop_process_group(proc)
    return proc.returncode, stdout, stderr
