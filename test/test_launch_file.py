"""launch/riav_depth.launch.py: which argument overrides what, and the launch file run as `ros2 launch` runs it.

The rules are riav_ros/node/launch_args.py, tested here as plain functions. Where launch_ros and ros2launch
import (a ROS 2 install, or the source route in docs/testing.md), the launch file is also run through
ros2launch's own launch_a_launch_file in a subprocess, with a temporary ament prefix that holds riav_ros, and
the node it starts is probed over DDS: its namespace, the topics it subscribes, its parameters
(GetParameters), its lifecycle state, and the exit status after SIGINT.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from conftest import stop_process_group, unique_namespace
from node_process import CONSOLE_SCRIPT
from riav_ros.node import cli
from riav_ros.node.launch_args import (LAUNCH_ARGUMENTS, node_arguments, parameter_overrides, params_file,
                                       remappings, ros_arguments)
from riav_ros.pipeline.params import ROS_OWNED_PARAMETERS, NodeParams

REPO = Path(__file__).resolve().parents[1]
LAUNCH_FILE = REPO / "launch" / "riav_depth.launch.py"
PACKAGED_WEIGHTS = REPO / "riav_core" / "weights" / "riav_default.pt"
NODE = "riav_depth_node"


def _not_passed(**passed: str) -> dict[str, str]:
    """What the launch file's function receives: each declared default, then the arguments given."""
    return {**{argument.name: argument.default for argument in LAUNCH_ARGUMENTS}, **passed}


# -- the rules (no launch, no ROS) ----------------------------------------------------------------------------

def test_arguments_not_passed_override_nothing_so_the_params_file_values_stand():
    assert parameter_overrides(_not_passed()) == {}  # image_transport, use_sim_time: the file's, whatever it says
    assert node_arguments(_not_passed()) == [] and ros_arguments(_not_passed()) == []
    assert params_file(_not_passed(), "/opt/ws/share/riav_ros") == "/opt/ws/share/riav_ros/config/riav_node.yaml"
    assert remappings(_not_passed()) == [("image", "/camera/image_raw"), ("camera_info", "/camera/camera_info"),
                                         ("pose", "/camera/pose")]


def test_passed_arguments_override_their_parameters_with_the_parameter_types():
    given = _not_passed(image_transport="compressed", use_sim_time="true", device="cuda:1", checkpoint="/w/m.pt",
                        pose_source="tf", params_file="/tmp/mine.yaml", image="cam/image", pose="slam/pose")
    assert parameter_overrides(given) == {"image_transport": "compressed", "use_sim_time": True,
                                          "device": "cuda:1", "checkpoint": "/w/m.pt", "pose_source": "tf"}
    assert parameter_overrides(_not_passed(use_sim_time="False")) == {"use_sim_time": False}  # over a file's true
    assert params_file(given, "/opt/ws/share/riav_ros") == "/tmp/mine.yaml"
    assert remappings(given) == [("image", "cam/image"), ("camera_info", "/camera/camera_info"),
                                 ("pose", "slam/pose")]
    assert set(parameter_overrides(given)) <= set(NodeParams.names()) | ROS_OWNED_PARAMETERS


def test_lifecycle_and_log_level_become_the_node_and_ros_arguments():
    given = _not_passed(lifecycle="true", log_level="debug")
    assert node_arguments(given) == ["--lifecycle"] and ros_arguments(given) == ["--log-level", "debug"]
    argv = ["riav-depth-node", *node_arguments(given), "--ros-args", *ros_arguments(given)]
    assert cli.wants_lifecycle(argv)  # what the node's own command line makes of them
    assert not cli.wants_lifecycle(["riav-depth-node", *node_arguments(_not_passed(lifecycle="false")),
                                    "--ros-args", *ros_arguments(given)])


@pytest.mark.parametrize("name", ["lifecycle", "use_sim_time"])
def test_a_flag_that_is_neither_true_nor_false_is_refused_without_echoing_it(name):
    with pytest.raises(ValueError, match=f"{name} takes true or false") as refused:
        (node_arguments if name == "lifecycle" else parameter_overrides)(_not_passed(**{name: "yes" * 10_000}))
    assert "yes" not in str(refused.value)


# -- the launch file, run as `ros2 launch` runs it --------------------------------------------------------------

def _launch_ros_missing() -> str | None:
    try:
        import launch_ros.actions  # noqa: F401
        import ros2launch.api  # noqa: F401
    except ImportError as error:
        return (f"launch_ros / ros2launch not importable ({error.name}): a ROS 2 install, or the source route "
                "of docs/testing.md, runs this")
    return None


# ros2launch's entry point for `ros2 launch FILE name:=value ...`, minus the command-line parsing
RUN_LAUNCH_FILE = ("import sys; from ros2launch.api import launch_a_launch_file; "
                   "sys.exit(launch_a_launch_file(launch_file_path=sys.argv[1], "
                   "launch_file_arguments=sys.argv[2:], noninteractive=True))")
# A user's parameters file that sets what the launch file also takes as arguments.
USER_PARAMS = {"image_transport": "compressed", "use_sim_time": True, "pose_source": "tf", "device": "cuda",
               "gru_iters": 3}


@pytest.fixture(scope="module")
def ament_prefix(tmp_path_factory) -> Path:
    """An install prefix with riav_ros in its ament index: the share directory and lib/riav_ros/riav-depth-node."""
    prefix = tmp_path_factory.mktemp("ament_prefix")
    index = prefix / "share" / "ament_index" / "resource_index" / "packages"
    index.mkdir(parents=True)
    (index / "riav_ros").touch()
    (prefix / "share" / "riav_ros" / "config").mkdir(parents=True)
    (prefix / "share" / "riav_ros" / "config" / "riav_node.yaml").write_bytes(
        (REPO / "config" / "riav_node.yaml").read_bytes())
    (prefix / "lib" / "riav_ros").mkdir(parents=True)
    (prefix / "lib" / "riav_ros" / "riav-depth-node").symlink_to(CONSOLE_SCRIPT)
    return prefix


class LaunchProcess:
    """The launch file under ros2launch in its own process group; its output (and the node's) collected."""

    def __init__(self, prefix: Path, log_dir: Path, **arguments: str) -> None:
        def first(path: Path, variable: str) -> str:
            return os.pathsep.join(filter(None, [str(path), os.environ.get(variable)]))

        # this prefix's riav_ros before any installed one; the checkout's riav_ros.node.launch_args for the file
        env = {**os.environ, "AMENT_PREFIX_PATH": first(prefix, "AMENT_PREFIX_PATH"),
               "PYTHONPATH": first(REPO, "PYTHONPATH"), "ROS_LOG_DIR": str(log_dir)}
        self.proc = subprocess.Popen([sys.executable, "-c", RUN_LAUNCH_FILE, str(LAUNCH_FILE),
                                      *[f"{name}:={value}" for name, value in arguments.items()]],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                     start_new_session=True, cwd=log_dir)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(line.rstrip() for line in self.proc.stdout),
                                        daemon=True)
        self._reader.start()

    @property
    def output(self) -> str:
        return "\n".join(self.lines[-60:])

    def interrupt(self, timeout: float = 20.0) -> int:
        """SIGINT, as Ctrl-C in `ros2 launch`; the exit status (the group is killed if it hangs)."""
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout)
        finally:
            self.close()

    def close(self) -> None:
        stop_process_group(self.proc, 20.0)
        self._reader.join(5)


class Probe:
    """A tester node in its own context: the graph, parameter and lifecycle services of the launched node."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("riav_launch_probe", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not predicate():
            self.executor.spin_once(timeout_sec=0.05)
        return bool(predicate())

    def subscriptions(self, namespace: str) -> set[tuple[str, str]]:
        """(topic, type) of every subscription of the node NODE in `namespace`; empty until it is discovered."""
        if (NODE, namespace) not in self.node.get_node_names_and_namespaces():
            return set()
        return {(topic, kind) for topic, kinds in self.node.get_subscriber_names_and_types_by_node(NODE, namespace)
                for kind in kinds}

    def call(self, service_type, name: str, request, launched: LaunchProcess):
        client = self.node.create_client(service_type, name)
        assert self.spin_until(client.service_is_ready, 60.0), f"no {name} service:\n{launched.output}"
        future = client.call_async(request)
        assert self.spin_until(future.done, 30.0), f"no answer from {name}"
        return future.result()

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def probe():
    missing = _launch_ros_missing()
    if missing:
        pytest.skip(missing)
    tester = Probe()
    yield tester
    tester.close()


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_launch_file_starts_the_node_with_the_arguments_given_and_the_params_file_for_the_rest(
        probe, ament_prefix, tmp_path):
    from rcl_interfaces.msg import ParameterType
    from rcl_interfaces.srv import GetParameters

    namespace = unique_namespace("riav_launch")
    user_params = tmp_path / "user_params.yaml"
    user_params.write_text(yaml.safe_dump({"/**": {"ros__parameters": USER_PARAMS}}))
    launched = LaunchProcess(ament_prefix, tmp_path, namespace=namespace, params_file=str(user_params),
                             image="camera/color/image_raw", camera_info="camera/color/camera_info",
                             pose="slam/camera_pose", device="cpu", checkpoint=str(PACKAGED_WEIGHTS),
                             pose_source="topic")
    try:
        inputs = {(f"{namespace}/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
                  (f"{namespace}/camera/color/camera_info", "sensor_msgs/msg/CameraInfo"),
                  (f"{namespace}/slam/camera_pose", "geometry_msgs/msg/PoseStamped"),
                  ("/clock", "rosgraph_msgs/msg/Clock")}  # use_sim_time from the file
        assert probe.spin_until(lambda: inputs <= probe.subscriptions(namespace), 90.0), \
            f"{sorted(probe.subscriptions(namespace))}\n{launched.output}"
        assert not {topic for topic, _ in probe.subscriptions(namespace)} & {"/tf", "/tf_static"}  # pose_source topic

        names = ["checkpoint", "device", "pose_source", "image_transport", "use_sim_time", "gru_iters"]
        values = probe.call(GetParameters, f"{namespace}/{NODE}/get_parameters", GetParameters.Request(names=names),
                            launched).values
        got = {name: {ParameterType.PARAMETER_STRING: v.string_value, ParameterType.PARAMETER_BOOL: v.bool_value,
                      ParameterType.PARAMETER_INTEGER: v.integer_value}.get(v.type) for name, v in zip(names, values)}
        assert got == {"checkpoint": str(PACKAGED_WEIGHTS), "device": "cpu", "pose_source": "topic",
                       "image_transport": "compressed", "use_sim_time": True, "gru_iters": 3}
        assert "[DEBUG]" not in "\n".join(launched.lines)  # no log_level: ROS's default (info)
        assert launched.interrupt() == 0, launched.output
        assert any("process has finished cleanly" in line for line in launched.lines), launched.output
    finally:
        launched.close()


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_launch_file_with_lifecycle_true_starts_the_managed_node_unconfigured(probe, ament_prefix, tmp_path):
    from lifecycle_msgs.msg import State
    from lifecycle_msgs.srv import GetState

    namespace = unique_namespace("riav_launch_lc")
    launched = LaunchProcess(ament_prefix, tmp_path, namespace=namespace, lifecycle="true", log_level="debug",
                             device="cpu", checkpoint=str(PACKAGED_WEIGHTS))
    try:
        state = probe.call(GetState, f"{namespace}/{NODE}/get_state", GetState.Request(), launched).current_state
        assert state.id == State.PRIMARY_STATE_UNCONFIGURED, launched.output
        assert any("[DEBUG]" in line and "[rcl]" in line for line in launched.lines), launched.output
        assert launched.interrupt() == 0, launched.output
        assert any("process has finished cleanly" in line for line in launched.lines), launched.output
    finally:
        launched.close()
