"""Checkpoint loading: official layouts and their quirks, the project format, and clear errors."""
from __future__ import annotations

import pytest
import torch

from riav_core import CheckpointError, build_model, load_model, save_checkpoint
from riav_core.model.checkpoint import infer_variant
from test_model_api import small_inputs


def official_file(tmp_path, model, top_key="state_dict", prefix="module.", half=True, edit=None):
    state = {prefix + k: (v.half() if half and v.is_floating_point() else v) for k, v in model.state_dict().items()}
    if edit:
        edit(state)
    path = tmp_path / "riavmvs_test.pth.tar"
    torch.save({"epoch": 1, "step": 10, "height": 256, "width": 256, top_key: state}, path)
    return path


@pytest.fixture(scope="module")
def base():
    torch.manual_seed(3)
    return build_model("base")


def depth(model, seed=0):
    with torch.no_grad():
        return model(*small_inputs(seed=seed), iters=2)["depth"]


@pytest.mark.parametrize("top_key, prefix", [("state_dict", "module."), ("model", ""), ("model", "module.")])
def test_official_layouts_load_and_reproduce(tmp_path, base, top_key, prefix):
    path = official_file(tmp_path, base, top_key, prefix, half=False)
    loaded = load_model(path)
    assert loaded.variant == "base" and loaded.config.train_height == 256
    assert torch.equal(depth(loaded), depth(base))


def test_project_format_round_trip_records_config(tmp_path, base):
    path = save_checkpoint(base, tmp_path / "ck.pt", metadata={"steps": 5})
    raw = torch.load(path, weights_only=True)
    assert raw["config"]["variant"] == "base" and raw["config"]["num_bins"] == 64 and raw["metadata"]["steps"] == 5
    assert raw["state_dict"]["depth.cnet.conv1.weight"].dtype == torch.float16
    loaded = load_model(path)
    rounded = build_model("base")
    rounded.load_state_dict({k: (v.half().float() if v.is_floating_point() else v)
                             for k, v in base.state_dict().items()})
    assert torch.equal(depth(loaded), depth(rounded))


def test_variant_inference_from_keys():
    assert infer_variant(build_model("full").state_dict()) == "full"
    assert infer_variant(build_model("pose").state_dict()) == "pose"
    assert infer_variant(build_model("base").state_dict()) == "base"


def test_unknown_missing_and_misshaped_keys_are_named(tmp_path, base):
    def edit(state):
        state["module.depth.something_new.weight"] = torch.zeros(3)
        del state["module.depth.update_block.gru08.convz.bias"]
        state["module.depth.prob_net.prob_mask.0.weight"] = torch.zeros(1, 1, 3, 3)
    with pytest.raises(CheckpointError) as err:
        load_model(official_file(tmp_path, base, edit=edit))
    text = str(err.value)
    assert "depth.something_new.weight" in text and "gru08.convz.bias" in text and "prob_mask.0.weight" in text


def test_legacy_names_and_single_alias_are_accepted(tmp_path):
    torch.manual_seed(4)
    full = build_model("full")

    def edit(state):
        for old, new in (("to_v.weight", "value_conv.weight"), ("gamma", "scale_factor"),
                         ("project.weight", "projection_layer.weight")):
            state[f"module.depth.f1_aggregator.{old}"] = state.pop(f"module.depth.f1_aggregator.{new}")
        for key in [k for k in state if ".downsample.1." in k and "cnet" in k]:
            del state[key]                                 # keep only the norm3 alias
        fpn = "module.depth.feature_shrinker.fpn.inner_blocks.0"
        state[f"{fpn}.weight"] = state.pop(f"{fpn}.0.weight")
        del state["module.depth.f1_att.pos_emb.rel_ind"]
        state["module.depth_tracker.dummy"] = torch.zeros(1)
    loaded = load_model(official_file(tmp_path, full, half=False, edit=edit))
    assert torch.equal(loaded.state_dict()["depth.cnet.layer2.0.downsample.1.running_var"],
                       full.state_dict()["depth.cnet.layer2.0.norm3.running_var"])
    with torch.no_grad():
        a = loaded(*small_inputs(n=2), iters=1)["depth"]
        b = full(*small_inputs(n=2), iters=1)["depth"]
    assert torch.equal(a, b)


def test_variant_mismatch_and_corrupt_files(tmp_path, base):
    path = official_file(tmp_path, base)
    with pytest.raises(CheckpointError, match="base"):
        load_model(path, variant="full")
    broken = tmp_path / "broken.pth.tar"
    broken.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="cannot read"):
        load_model(broken)
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "absent.pt")
