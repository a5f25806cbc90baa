"""One line that says where and on what a benchmark table was measured: machine, torch, commit.

Every benchmark prints it above its table, so a table pasted into docs/performance.md carries its own
provenance and tables from different machines or commits are never compared by accident.
"""
from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _commit() -> str:
    try:
        out = subprocess.run(["git", "-C", str(REPO), "describe", "--always", "--dirty"], capture_output=True,
                             text=True, timeout=10, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def measurement_stamp(threads: int | None = None) -> str:
    """`machine: <cpu>, N cores | torch X | commit abc1234` (and the torch thread count if given)."""
    import torch

    parts = [f"machine: {_cpu_name()}, {os.cpu_count()} cores", f"torch {torch.__version__}"]
    if threads is not None:
        parts.append(f"{threads} threads")
    if torch.cuda.is_available():
        parts.append(f"GPU {torch.cuda.get_device_name(0)}")
    parts.append(f"commit {_commit()}")
    return " | ".join(parts)
