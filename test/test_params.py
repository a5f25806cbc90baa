"""NodeParams: defaults, validation, runtime flags, the parameters file and the ROS descriptors built from it."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from rcl_interfaces.msg import ParameterType

from riav_ros.node.cameras import _descriptor
from riav_ros.pipeline.params import NodeParams, ParamError

CONFIG = Path(__file__).resolve().parents[1] / "config" / "riav_node.yaml"


def test_defaults_are_valid_and_documented():
    NodeParams().validate()
    for spec in NodeParams.specs():
        assert spec.description, spec.name
        if spec.min is not None:
            assert spec.min <= spec.default <= spec.max, spec.name


def test_params_file_mirrors_the_defaults_under_the_wildcard_key():
    doc = yaml.safe_load(CONFIG.read_text())
    assert list(doc) == ["/**"]
    values = doc["/**"]["ros__parameters"]
    assert values == NodeParams().as_dict()
    for name, value in values.items():  # a double written as an integer would be refused by rclpy
        assert type(value) is type(NodeParams.spec(name).default), name


def test_runtime_flags_match_the_issue():
    runtime = {s.name for s in NodeParams.specs() if s.runtime}
    assert {"gru_iters", "min_depth", "max_depth", "keyframe_pose_distance", "optimal_t_score",
            "optimal_R_score", "n_measurement_frames", "publish_depth", "publish_points",
            "publish_confidence"} <= runtime
    assert not {"checkpoint", "device", "inference_width", "inference_height"} & runtime


@pytest.mark.parametrize("changes, match", [
    ({"gru_iters": 0}, "gru_iters=0 is outside"),
    ({"gru_iters": 65}, "outside"),
    ({"gru_iters": 2.5}, "expects int"),
    ({"gru_iters": True}, "expects int"),
    ({"min_depth": 5.0, "max_depth": 4.0}, "min_depth .* must be smaller than max_depth"),
    ({"min_depth": -1.0}, "min_depth=-1.0 is outside"),
    ({"points_min_depth": 3.0, "points_max_depth": 2.0}, "points_min_depth"),
    ({"output_resolution": "half"}, "must be one of model, camera"),
    ({"publish_points": 1}, "expects bool"),
    ({"camera_from_pose_frame": [0.0, 0.0, 0.0]}, "7 finite numbers"),
    ({"camera_from_pose_frame": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0]}, "unit quaternion"),
    ({"no_such_parameter": 1}, "unknown parameter"),
    ({"checkpoint": "/other.pt"}, "read-only"),
    ({"inference_width": 352}, "read-only"),
])
def test_invalid_changes_are_refused_with_a_reason(changes, match):
    with pytest.raises(ParamError, match=match):
        NodeParams().with_changes(changes)


def test_start_up_values_are_validated_too():
    with pytest.raises(ParamError, match="multiple of 32"):
        NodeParams.from_dict({"inference_width": 100})
    with pytest.raises(ParamError, match="device"):
        NodeParams.from_dict({"device": "gpu"})
    params = NodeParams.from_dict({"inference_width": 96, "inference_height": 64, "device": "cuda:1"})
    assert (params.inference_width, params.inference_height, params.device) == (96, 64, "cuda:1")


def test_valid_changes_return_a_new_object_and_coerce_ints_to_floats():
    base = NodeParams()
    changed = base.with_changes({"gru_iters": 3, "max_depth": 8, "camera_from_pose_frame": [0, 0, 1, 0, 0, 0, 1]})
    assert (changed.gru_iters, changed.max_depth) == (3, 8.0) and isinstance(changed.max_depth, float)
    assert changed.camera_from_pose_frame == (0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    assert base.gru_iters == 12  # immutable
    assert base.with_changes({"checkpoint": ""}) == base  # re-setting a read-only value to itself is harmless


def test_ros_descriptors_carry_type_range_and_read_only():
    by_name = {s.name: _descriptor(s) for s in NodeParams.specs()}
    gru = by_name["gru_iters"]
    assert gru.type == ParameterType.PARAMETER_INTEGER and not gru.read_only
    assert (gru.integer_range[0].from_value, gru.integer_range[0].to_value, gru.integer_range[0].step) == (1, 64, 1)
    width = by_name["inference_width"]
    assert width.read_only and width.integer_range[0].step == 32
    depth = by_name["max_depth"]
    assert depth.type == ParameterType.PARAMETER_DOUBLE and depth.floating_point_range[0].to_value == 1000.0
    assert by_name["checkpoint"].read_only and by_name["checkpoint"].type == ParameterType.PARAMETER_STRING
    assert by_name["publish_points"].type == ParameterType.PARAMETER_BOOL
    assert by_name["camera_from_pose_frame"].type == ParameterType.PARAMETER_DOUBLE_ARRAY
    assert "one of model, camera" in by_name["output_resolution"].additional_constraints


def test_depth_range_zero_takes_the_checkpoints_range_bound_by_bound():
    trained = (0.4, 10.0)
    assert NodeParams().depth_range(trained) == (0.4, 10.0)
    assert NodeParams.from_dict({"max_depth": 6.0}).depth_range(trained) == (0.4, 6.0)
    assert NodeParams.from_dict({"min_depth": 0.25, "max_depth": 20.0}).depth_range(trained) == (0.25, 20.0)
    with pytest.raises(ParamError, match=r"min_depth \(12.0\) must be smaller than max_depth \(10.0\) \(0 takes"):
        NodeParams.from_dict({"min_depth": 12.0}).depth_range(trained)


def _alias_bomb_params_file(path: Path, name: str, levels: int = 6, width: int = 9) -> Path:
    """A params file of ~0.5 KB whose value expands to width**levels strings (531,441 here) when loaded."""
    lines = [f"a0: &a0 [{', '.join(['lol'] * width)}]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]" for i in range(1, levels)]
    lines += ["/**:", "  ros__parameters:", f"    {name}: *a{levels - 1}"]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("name", ["camera_from_pose_frame", "pose_msg_type", "gru_iters"])
def test_errors_never_echo_a_whole_alias_bomb(tmp_path, name):
    from riav_ros.tools.replay import load_params_file

    path = _alias_bomb_params_file(tmp_path / "bomb.yaml", name)
    assert path.stat().st_size < 600
    with pytest.raises(ParamError) as err:
        NodeParams.from_dict(load_params_file(path))
    message = str(err.value)
    assert message.startswith(f"{name} expects") and "got list [[[" in message and len(message) < 200, \
        f"{len(message)} characters: {message[:300]}"


def test_an_unknown_name_or_a_long_string_is_echoed_cut_short():
    with pytest.raises(ParamError) as err:
        NodeParams.from_dict({"x" * 100_000: 1})
    assert str(err.value).startswith("unknown parameter 'xxx") and len(str(err.value)) < 120
    for changes in ({"output_resolution": "y" * 100_000}, {"device": "z" * 100_000}):
        with pytest.raises(ParamError) as err:
            NodeParams.from_dict(changes)
        assert "..." in str(err.value) and len(str(err.value)) < 200, str(err.value)[:300]


def test_backend_and_provider_parameters():
    params = NodeParams.from_dict({"backend": "onnxruntime", "onnx_providers": " CUDAExecutionProvider, "
                                                                              "CPUExecutionProvider"})
    assert params.provider_list == ("CUDAExecutionProvider", "CPUExecutionProvider")
    assert NodeParams().provider_list == ("TensorrtExecutionProvider", "CUDAExecutionProvider",
                                          "CPUExecutionProvider")
    assert not NodeParams.spec("backend").runtime and not NodeParams.spec("onnx_providers").runtime
    for values, match in (({"backend": "tensorrt"}, "must be one of torch, onnxruntime"),
                          ({"onnx_providers": ""}, "comma-separated list"),
                          ({"onnx_providers": "CUDA;CPU"}, "comma-separated list"),
                          ({"backend": "onnxruntime", "device": "mps"}, "not mps")):
        with pytest.raises(ParamError, match=match):
            NodeParams.from_dict(values)


def test_unknown_parameters_are_refused_naming_the_closest_known_one():
    with pytest.raises(ParamError, match=r"unknown parameter 'gru_iter'; did you mean gru_iters\?"):
        NodeParams.refuse_unknown(["checkpoint", "gru_iter"])
    with pytest.raises(ParamError, match="unknown parameter 'zzz'; riav-depth-node --help lists"):
        NodeParams.refuse_unknown(["zzz"])
    # rclpy's own parameters and QoS overrides belong to every node
    NodeParams.refuse_unknown(["use_sim_time", "start_type_description_service",
                               "qos_overrides./camera/image_raw.subscription.depth", "gru_iters"])
    with pytest.raises(ParamError) as err:
        NodeParams.refuse_unknown(["y" * 100_000])
    assert len(str(err.value)) < 200
