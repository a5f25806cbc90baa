"""The parameter reference in docs/node.md is exactly what NodeParams generates, and the generator is right."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from riav_ros.node.param_table import BEGIN_MARKER, END_MARKER, markdown_table, replace_block
from riav_ros.pipeline.params import NodeParams

NODE_DOC = Path(__file__).resolve().parents[1] / "docs" / "node.md"


def test_docs_node_md_holds_the_generated_parameter_table():
    text = NODE_DOC.read_text(encoding="utf-8")
    block = text[text.index(BEGIN_MARKER) + len(BEGIN_MARKER): text.index(END_MARKER)]
    assert block == "\n" + markdown_table(), (
        "docs/node.md is out of date: run `python -m riav_ros.node.param_table --write docs/node.md`")


def test_table_has_one_row_per_parameter_with_its_default_and_range():
    rows = markdown_table().splitlines()[2:]
    assert [row.split("|")[1].strip(" `") for row in rows] == [f.name for f in dataclasses.fields(NodeParams)]
    by_name = {row.split("|")[1].strip(" `"): [cell.strip() for cell in row.split("|")[1:-1]] for row in rows}
    assert by_name["inference_width"][1:4] == ["`320`", "no", "32 – 2048, step 32"]
    assert by_name["gru_iters"][1:4] == ["`12`", "yes", "1 – 64"]
    assert by_name["max_pose_gap"][1:4] == ["`0.1`", "yes", "0.001 – 10"]
    assert by_name["points_max_depth"][1] == "`10.0`"
    assert by_name["checkpoint"][1] == '`""`'
    assert by_name["publish_depth"][1] == "`true`"
    assert by_name["pose_msg_type"][3] == "PoseStamped, Odometry"
    assert by_name["camera_from_pose_frame"][1] == "`[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]`"


def test_replace_block_keeps_the_text_around_it_and_needs_the_markers():
    doc = f"intro\n{BEGIN_MARKER}\nold table\n{END_MARKER}\noutro\n"
    assert replace_block(doc, "| new |\n") == f"intro\n{BEGIN_MARKER}\n| new |\n{END_MARKER}\noutro\n"
    with pytest.raises(ValueError, match="markers"):
        replace_block("no markers here", "| new |\n")
