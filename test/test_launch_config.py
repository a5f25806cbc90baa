"""launch/riav_depth.launch.py and the RViz2 / Foxglove configs: they name what the node really has.

The pip install has no launch / launch_ros wheels, so the launch file is checked as source (it compiles, its
remaps are the node's inputs, its parameters file exists); test_colcon.py checks where colcon installs them.
"""
from __future__ import annotations

import ast
import json
from pathlib import Path

import yaml

from riav_ros.pipeline.params import ON_REQUEST_OUTPUTS, OUTPUT_TOPICS, NodeParams

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch" / "riav_depth.launch.py"


def _call_keywords(tree: ast.AST, name: str) -> dict[str, ast.expr]:
    (call,) = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == name]
    return {k.arg: k.value for k in call.keywords}


def test_launch_file_starts_the_node_with_its_inputs_remapped():
    tree = ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))
    compile(tree, str(LAUNCH), "exec")
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
    node = _call_keywords(tree, "Node")
    assert ast.literal_eval(node["package"]) == "riav_ros" and ast.literal_eval(node["executable"]) == "riav-depth-node"
    remapped = [ast.literal_eval(pair.elts[0]) for pair in node["remappings"].elts]
    assert remapped == ["image", "camera_info", "pose"]
    params = node["parameters"].elts[1]
    assert {ast.literal_eval(k) for k in params.keys} - {"use_sim_time"} <= set(NodeParams.names())
    declared = [ast.literal_eval(c.args[0]) for c in ast.walk(tree)
                if isinstance(c, ast.Call) and getattr(c.func, "id", None) == "DeclareLaunchArgument"]
    assert {"namespace", "params_file", "image", "camera_info", "pose"} <= set(declared)
    default = [c for c in ast.walk(tree)
               if isinstance(c, ast.Call) and getattr(c.func, "id", None) == "PathJoinSubstitution"]
    parts = [ast.literal_eval(e) for e in default[0].args[0].elts[1:]]
    assert (REPO.joinpath(*parts)).is_file()  # config/riav_node.yaml, installed under share/riav_ros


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
