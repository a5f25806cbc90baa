"""launch/riav_depth.launch.py and the RViz2 / Foxglove configs: they name what the node really has.

The pip install has no launch / launch_ros wheels, so here the launch file is checked as source (it compiles,
it builds the node from riav_ros/node/launch_args.py, its docstring lists every argument, its parameters file
exists); test_launch_file.py runs it where launch_ros imports, test_colcon.py checks where colcon installs it.
"""
from __future__ import annotations

import ast
import json
from pathlib import Path

import yaml

from riav_ros.node import launch_args
from riav_ros.pipeline.params import ON_REQUEST_OUTPUTS, OUTPUT_TOPICS

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch" / "riav_depth.launch.py"


def _call_keywords(tree: ast.AST, name: str) -> dict[str, ast.expr]:
    (call,) = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == name]
    return {k.arg: k.value for k in call.keywords}


def _launch_args_function(expr: ast.expr) -> str | None:
    """``launch_args.NAME(...)`` -> NAME (the rule the launch file applies), else None."""
    func = expr.func if isinstance(expr, ast.Call) else None
    return func.attr if isinstance(func, ast.Attribute) and getattr(func.value, "id", None) == "launch_args" else None


def test_launch_file_starts_the_node_from_the_launch_args_rules():
    tree = ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))
    compile(tree, str(LAUNCH), "exec")
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
    node = _call_keywords(tree, "Node")
    assert ast.literal_eval(node["package"]) == "riav_ros" and ast.literal_eval(node["executable"]) == "riav-depth-node"
    assert {key: _launch_args_function(node[key]) for key in ("remappings", "arguments", "ros_arguments")} \
        == {"remappings": "remappings", "arguments": "node_arguments", "ros_arguments": "ros_arguments"}
    assert [_launch_args_function(e) for e in node["parameters"].elts] == ["params_file", "parameter_overrides"]
    assert launch_args.REMAPPED_INPUTS == ("image", "camera_info", "pose")  # the node's inputs
    declared = _call_keywords(tree, "DeclareLaunchArgument")
    assert ast.unparse(declared["default_value"]) == "argument.default"  # one per row of LAUNCH_ARGUMENTS
    names = [argument.name for argument in launch_args.LAUNCH_ARGUMENTS]
    assert {"namespace", "params_file", "image", "camera_info", "pose", "image_transport", "use_sim_time", "device",
            "checkpoint", "pose_source", "lifecycle", "log_level"} == set(names)
    usage = ast.get_docstring(tree)
    assert all(f"\n  {name} " in usage for name in names), usage  # the docstring lists every argument
    assert (REPO.joinpath(*launch_args.PACKAGED_PARAMS_FILE)).is_file()  # installed under share/riav_ros


def test_rviz_and_foxglove_configs_show_the_node_outputs():
    shown = {"/" + topic for key, topic in OUTPUT_TOPICS.items()
             if key != "depth/camera_info" and key not in ON_REQUEST_OUTPUTS}
    assert shown == {"/depth/image", "/points", "/confidence/image"}
    rviz = yaml.safe_load((REPO / "config" / "riav_depth.rviz").read_text())
    rviz_topics = {d["Topic"]["Value"] for d in rviz["Visualization Manager"]["Displays"] if "Topic" in d}
    assert shown | {"/camera/image_raw"} == rviz_topics
    fox = json.loads((REPO / "config" / "riav_depth.foxglove.json").read_text())
    fox_topics = {c["imageMode"]["imageTopic"] for c in fox["configById"].values() if "imageMode" in c}
    fox_topics |= {t for c in fox["configById"].values() for t in c.get("topics", {})}
    assert shown | {"/camera/image_raw"} == fox_topics

    def panels(node):
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])
    assert sorted(panels(fox["layout"])) == sorted(fox["configById"])
