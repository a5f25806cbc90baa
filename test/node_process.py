"""riav-depth-node as a subprocess for the end-to-end tests, with the smallest settings that exercise every path.

Tiny checkpoint, 96x64, 2 GRU iterations, 1 measurement frame; its own process group, so a hung node is killed
without touching anything else; output collected by a thread so the pipe never fills.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from conftest import stop_process_group

REPO = Path(__file__).resolve().parents[1]
CONSOLE_SCRIPT = Path(sys.executable).parent / "riav-depth-node"
TINY_NODE = {"inference_width": 96, "inference_height": 64, "gru_iters": 2, "n_measurement_frames": 1}


class NodeProcess:
    """The console script with the packaged parameter file, TINY_NODE and `extra` ROS arguments after them;
    ``lifecycle`` runs the managed node (``--lifecycle``)."""

    def __init__(self, checkpoint: Path, *extra: str, namespace: str, env: dict[str, str] | None = None,
                 lifecycle: bool = False) -> None:
        cmd = [str(CONSOLE_SCRIPT), *(["--lifecycle"] if lifecycle else []), "--ros-args", "--params-file", str(REPO / "config" / "riav_node.yaml"),
               "-p", f"checkpoint:={checkpoint}", *[a for k, v in TINY_NODE.items() for a in ("-p", f"{k}:={v}")],
               "-r", f"__ns:={namespace}", *extra]
        self.namespace = namespace
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True, env=env or os.environ.copy(), cwd=REPO)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    @property
    def output(self) -> str:
        """The last lines, for assertion messages."""
        return "\n".join(self.lines[-80:])

    def wait_for(self, predicate, timeout: float = 90.0) -> bool:
        """Poll `predicate` until it holds, the process exits or `timeout` passes."""
        deadline = time.monotonic() + timeout
        while not predicate() and self.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        return bool(predicate())

    def handles_sigterm(self) -> bool:
        """True once the process has installed a SIGTERM handler (SigCgt in /proc/<pid>/status)."""
        try:
            status = Path(f"/proc/{self.proc.pid}/status").read_text()
        except OSError:
            return False
        caught = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:")), 16)
        return bool(caught & (1 << (signal.SIGTERM - 1)))

    def stop(self, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
        """Send `sig` (unless it has exited), wait up to `timeout`, then SIGKILL its group; the exit code."""
        stop_process_group(self.proc, timeout, sig)
        self._reader.join(5)
        return self.proc.returncode
