"""riav_core promises no ROS: no module of it imports rclpy, ROS message packages or riav_ros."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[1] / "riav_core"
ROS_PACKAGES = {"rclpy", "riav_ros", "sensor_msgs", "geometry_msgs", "nav_msgs", "std_msgs", "builtin_interfaces",
                "diagnostic_msgs", "rosbags", "mcap_ros2", "rosidl_runtime_py", "tf2_msgs"}


def _imported_packages(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in {
                "import_module", "__import__"} and node.args and isinstance(node.args[0], ast.Constant):
            names.add(str(node.args[0].value).split(".")[0])
    return names


@pytest.mark.parametrize("module", sorted(str(p.relative_to(CORE)) for p in CORE.rglob("*.py")))
def test_core_module_imports_no_ros(module):
    assert not _imported_packages(CORE / module) & ROS_PACKAGES


def test_the_check_sees_dynamic_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("import importlib\nimportlib.import_module('riav_ros.tools.replay')\nfrom rclpy.node import Node\n")
    assert _imported_packages(probe) >= {"riav_ros", "rclpy"}
