"""One flag name per concept across riav-replay, riav-finetune and riav-eval (docs/replay.md, "Names used across
the tools"); second spellings still parse, and --help lists only the names."""
from __future__ import annotations

import dataclasses
import re

import pytest

from riav_core.evaluation import cli as core_cli
from riav_core.train.finetune import FinetuneConfig
from riav_ros.tools import eval_cli, finetune, replay
from riav_ros.tools.topic_args import ReplayTopics, topics_from_args


def _replay(extra: list[str]):
    return replay._parse_args(["in.mcap", "-o", "out.mcap", *extra])


def _finetune(extra: list[str]):
    return finetune._parse_args(["in.mcap", "-o", "out.pt", "--steps", "3", *extra])


def _eval(extra: list[str]):
    return core_cli.build_parser(eval_cli.add_bag_source).parse_args(["--bag", "in.mcap", *extra])


TOOLS = pytest.mark.parametrize("parse", [_replay, _finetune, _eval], ids=["replay", "finetune", "eval"])
TOPICS = ["--image", "/a/image", "--camera-info", "/a/info", "--pose", "/a/pose", "--gt-depth", "/a/gt"]
SECOND_SPELLINGS = ["--image-topic", "/a/image", "--camera-info-topic", "/a/info", "--pose-topic", "/a/pose",
                    "--gt-topic", "/a/gt"]


@TOOLS
@pytest.mark.parametrize("spelling", [TOPICS, SECOND_SPELLINGS], ids=["names", "second_spellings"])
def test_every_tool_reads_the_same_topic_flags(parse, spelling):
    args = parse([*spelling, "--pose-frames", "map", "camera_optical"])
    assert topics_from_args(args) == ReplayTopics("/a/image", "/a/info", "/a/pose", "/a/gt",
                                                  ("map", "camera_optical"))


@TOOLS
def test_topic_defaults_are_the_demo_bags(parse):
    assert topics_from_args(parse([])) == ReplayTopics("/camera/image_raw", "/camera/camera_info", "/camera/pose")


def _flag_listed(flag: str, text: str) -> bool:
    return re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", text) is not None


@TOOLS
def test_help_lists_the_names_only(parse, capsys):
    with pytest.raises(SystemExit):
        parse(["--help"])
    text = capsys.readouterr().out
    assert all(_flag_listed(flag, text) for flag in ("--image", "--camera-info", "--pose", "--gt-depth",
                                                     "--pose-frames"))
    assert not any(_flag_listed(flag, text) for flag in (*SECOND_SPELLINGS[::2], "--iters"))


def test_inference_iterations_are_gru_iters_in_riav_eval():
    assert _eval(["--gru-iters", "3"]).gru_iters == 3
    assert _eval(["--iters", "3"]).gru_iters == 3  # the second spelling
    assert core_cli.build_parser().parse_args([]).gru_iters == 12  # the node's gru_iters default


def test_unrolled_iterations_are_gru_iters_in_riav_export_onnx(capsys):
    from riav_core.export import cli as export_cli
    base = ["default", "-o", "out.onnx", "--size", "96x64", "--views", "2"]
    assert export_cli.build_parser().parse_args([*base, "--gru-iters", "3"]).gru_iters == 3
    assert export_cli.build_parser().parse_args([*base, "--iters", "3"]).gru_iters == 3  # the second spelling
    with pytest.raises(SystemExit):
        export_cli.main(base)  # the count is required: it is unrolled into the graph
    assert "--gru-iters" in capsys.readouterr().err


def test_training_iterations_are_train_iters_in_riav_finetune():
    assert _finetune(["--train-iters", "5"]).iters == 5  # FinetuneConfig.iters
    assert _finetune(["--iters", "5"]).iters == 5  # the second spelling, with the same meaning
    assert _finetune([]).iters == 4
    with pytest.raises(SystemExit):
        _finetune(["--gru-iters", "5"])  # validation runs at the node's gru_iters (-p gru_iters:=N)


def test_finetune_options_are_finetune_config_fields_with_its_defaults():
    names = {f.name for f in dataclasses.fields(FinetuneConfig)}
    assert set(finetune.TRAINING_OPTIONS) <= names
    args, defaults = _finetune([]), FinetuneConfig()
    assert {n: getattr(args, n) for n in finetune.TRAINING_OPTIONS} == {
        n: getattr(defaults, n) for n in finetune.TRAINING_OPTIONS}


def test_keep_sets_the_output_choice_of_the_run():
    args = _finetune(["--keep", "best", "--train-iters", "2", "--lr", "0.001"])
    request = finetune.FinetuneRequest(bags=("in.mcap",), output="out.pt", steps=3,
                                       training={n: getattr(args, n) for n in finetune.TRAINING_OPTIONS})
    config = finetune._config(request)
    assert (config.output_choice, config.iters, config.lr, config.trainable) == ("best", 2, 0.001, "no_features")
