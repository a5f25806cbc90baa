"""Test harness: loopback-only DDS before anything can import rclpy, a ROS domain per run, shared fixtures.

The DDS settings are mandatory on this machine (no multicast on real interfaces): they are set here at
import time, before any test module imports rclpy, and inherited by every subprocess a test starts.
"""
from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(REPO_ROOT / "config" / "fastdds_localhost.xml")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
os.environ["ROS_DOMAIN_ID"] = os.environ.get("TEST_ROS_DOMAIN_ID") or str(10 + os.getpid() % 90)
os.environ.setdefault("OMP_NUM_THREADS", "2")

import pytest  # noqa: E402

GOLDEN_DIR = Path(os.environ.get("RIAV_GOLDEN_DIR", REPO_ROOT.parent / "shared" / "reference" / "golden"))


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    if not (GOLDEN_DIR / "parity_full_dev.pt").exists():
        pytest.skip(f"parity fixture not found in {GOLDEN_DIR} (set RIAV_GOLDEN_DIR)")
    return GOLDEN_DIR
