"""Every third-party module the package imports is declared, for both ways of installing it.

A ROS workspace resolves ``package.xml`` with rosdep; pip resolves ``setup.py``. A module is declared when it
is a ROS package with its own ``exec_depend``, or a pip requirement (``install_requires``; an ``extras_require``
entry for an optional one, which is then imported only inside the functions that use it). In package.xml a pip
requirement appears as its rosdep key where ros/rosdistro has one, and is named in a comment where it has
none, so a rosdep user knows pip brings it.
"""
from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OWN = {"riav_core", "riav_ros"}

#: The rosdep key package.xml declares for a pip requirement (keys as in ros/rosdistro rosdep/python.yaml).
ROSDEP_KEYS = {"numpy": "python3-numpy", "opencv-python-headless": "python3-opencv", "pyyaml": "python3-yaml",
               "rosbags": "python3-rosbags-pip"}
#: Requirements ros/rosdistro has no key for (rosdep/python.yaml and base.yaml): named in a package.xml comment.
PIP_ONLY = {"torch", "mcap", "zstandard", "lz4"}


def _requirement_name(text: str) -> str:
    return re.split(r"[<>=!~\[;\s]", text, maxsplit=1)[0].lower()


def _setup_requirements() -> tuple[set[str], set[str]]:
    """(install_requires, every extras_require entry) of setup.py, read without running it."""
    call = next(node for node in ast.walk(ast.parse((REPO / "setup.py").read_text()))
                if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "setup")
    keywords = {k.arg: k.value for k in call.keywords}
    required = {_requirement_name(r) for r in ast.literal_eval(keywords["install_requires"])}
    extras = {_requirement_name(r) for group in ast.literal_eval(keywords["extras_require"]).values() for r in group}
    return required, extras


def _package_xml() -> tuple[set[str], str]:
    """(exec_depend names, the text of every XML comment) of package.xml."""
    text = (REPO / "package.xml").read_text()
    depends = {e.text.strip() for e in ET.fromstring(text).iter("exec_depend")}
    return depends, " ".join(re.findall(r"<!--(.*?)-->", text, flags=re.S))


def _third_party_imports() -> dict[str, bool]:
    """Top-level module name -> imported at module level somewhere (False: only inside functions)."""
    found: dict[str, bool] = {}

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            names: list[str] = []
            if isinstance(child, ast.Import):
                names = [alias.name for alias in child.names]
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                names = [child.module]
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top not in OWN and top != "__future__":
                    found[top] = found.get(top, False) or not in_function
            visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    for package in sorted(OWN):
        for path in sorted((REPO / package).rglob("*.py")):
            visit(ast.parse(path.read_text(), filename=str(path)), False)
    return found


def test_every_third_party_import_is_declared_in_package_xml_or_setup_py():
    required, extras = _setup_requirements()
    depends, _ = _package_xml()
    distributions = importlib.metadata.packages_distributions()
    imports = _third_party_imports()
    assert {"rclpy", "torch", "mcap", "rosbags", "cv2", "onnxruntime"} <= set(imports)  # the scan sees them
    undeclared = []
    for module, at_module_level in sorted(imports.items()):
        names = {d.lower() for d in distributions.get(module, [])}
        assert names, f"{module} is imported but not installed in this environment"
        if any(name.startswith("ros-") for name in names) or module in depends:
            # a ROS package: a ros-* wheel from PyPI, or one that scripts/ builds locally (tf2_msgs)
            ok = module in depends
        else:
            ok = bool(names & required) or (not at_module_level and bool(names & extras))
        if not ok:
            undeclared.append(f"{module} ({', '.join(sorted(names))})")
    assert not undeclared, f"imported but declared neither in package.xml nor in setup.py: {undeclared}"


def test_package_xml_gives_every_pip_requirement_its_rosdep_key_or_says_it_comes_from_pip():
    required, extras = _setup_requirements()
    depends, comments = _package_xml()
    assert required == set(ROSDEP_KEYS) | PIP_ONLY                  # a new requirement needs a decision here
    assert {ROSDEP_KEYS[name] for name in ROSDEP_KEYS} <= depends
    for name in PIP_ONLY:
        assert re.search(rf"\b{re.escape(name)}\b", comments), f"package.xml does not say {name} comes from pip"
    assert "pip" in comments and "install_requires" in comments
    # Optional imports (the onnx extra) are not runtime dependencies of the ROS package.
    assert {"onnx", "onnxruntime"} <= extras
    assert not {"python3-onnxruntime-pip", "python3-onnx-pip", "onnxruntime", "onnx"} & depends
