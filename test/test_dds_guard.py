"""The venv's loopback DDS guard: loopback unless the user chose otherwise (an exported profile, or opting out)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
GUARD = Path(sysconfig.get_paths()["purelib"]) / "00_riav_localhost_dds.pth"
VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "ROS_AUTOMATIC_DISCOVERY_RANGE")

pytestmark = pytest.mark.skipif(not GUARD.exists(), reason="this Python has no guard (not a setup_venv.sh venv)")


def _seen_by_a_new_python(**env: str) -> dict[str, str | None]:
    """The two variables as a fresh interpreter of this venv sees them, started with only ``env`` set."""
    clean = {k: v for k, v in os.environ.items() if k not in VARIABLES and k != "RIAV_DDS_GUARD"} | env
    code = "import os, json; print(json.dumps({k: os.environ.get(k) for k in %r}))" % (VARIABLES,)
    out = subprocess.run([sys.executable, "-c", code], env=clean, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_unset_variables_get_the_loopback_profile():
    seen = _seen_by_a_new_python()
    assert seen == {"FASTRTPS_DEFAULT_PROFILES_FILE": str(REPO / "config" / "fastdds_localhost.xml"),
                    "ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT"}


def test_a_profile_the_user_exported_is_kept(tmp_path):
    profile = tmp_path / "robot_network.xml"
    seen = _seen_by_a_new_python(FASTRTPS_DEFAULT_PROFILES_FILE=str(profile), ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET")
    assert seen == {"FASTRTPS_DEFAULT_PROFILES_FILE": str(profile), "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}


def test_the_guard_can_be_turned_off():
    assert _seen_by_a_new_python(RIAV_DDS_GUARD="off") == dict.fromkeys(VARIABLES)
