"""The repository is an ordinary ament_python package: `colcon build` (colcon-ros from PyPI) accepts it.

On a robot the package is built in a ROS 2 workspace; this builds it the same way in a temporary one and checks
what a `ros2 run riav_ros ...` user relies on: the console scripts in lib/riav_ros, package.xml and config/ in
share/riav_ros, the ament index marker, and the packaged default weights in the install space.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).parent / "colcon"
SOURCES = ("setup.py", "setup.cfg", "package.xml", "README.md", "resource", "config", "launch", "riav_core",
           "riav_ros")


def _copy_sources(target: Path) -> None:
    """Only what a workspace checkout holds: no venv, runs or caches."""
    target.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for name in SOURCES:
        source = REPO / name
        if source.is_dir():
            shutil.copytree(source, target / name, ignore=ignore)
        elif source.exists():
            shutil.copy2(source, target / name)


@pytest.mark.skipif(not COLCON.exists(), reason="colcon is installed with the 'test' extra")
def test_colcon_build_installs_the_ros_package(tmp_path):
    _copy_sources(tmp_path / "src" / "riav_ros")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("AMENT_", "COLCON_"))}
    build = subprocess.run([str(COLCON), "build", "--packages-select", "riav_ros", "--event-handlers",
                            "console_direct-"], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=300)
    assert build.returncode == 0, build.stdout[-2000:] + build.stderr[-2000:]
    install = tmp_path / "install" / "riav_ros"
    scripts = {p.name for p in (install / "lib" / "riav_ros").iterdir()}
    assert {"riav-depth-node", "riav-replay", "riav-demo", "riav-eval", "riav-train"} <= scripts
    share = install / "share" / "riav_ros"
    assert (share / "package.xml").read_text() == (REPO / "package.xml").read_text()
    assert {"riav_node.yaml", "fastdds_localhost.xml", "riav_depth.rviz", "riav_depth.foxglove.json"} \
        <= {p.name for p in (share / "config").iterdir()}
    launch = share / "launch" / "riav_depth.launch.py"
    assert launch.read_text() == (REPO / "launch" / "riav_depth.launch.py").read_text()
    assert (install / "share" / "ament_index" / "resource_index" / "packages" / "riav_ros").is_file()
    site = next((install / "lib").glob("python3*/site-packages"))
    weights = site / "riav_core" / "weights" / "riav_default.pt"
    assert weights.stat().st_size == (REPO / "riav_core" / "weights" / "riav_default.pt").stat().st_size
    found = subprocess.run([sys.executable, "-c", "import riav_ros.pipeline.params, riav_core.model.config; "
                            "print(riav_ros.pipeline.params.__file__)"], env={**env, "PYTHONPATH": str(site)},
                           cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert found.returncode == 0, found.stderr
    assert Path(found.stdout.strip()).is_relative_to(site)  # the install space, not the checkout
