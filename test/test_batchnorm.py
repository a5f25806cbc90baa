"""BatchNorm statistics: momentum override and exact recalibration (the fix for MnasNet's 0.0003 momentum)."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from riav_core.train.batchnorm import batchnorm_layers, recalibrate_batchnorm, set_batchnorm_momentum


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(2, 3, 1), nn.BatchNorm2d(3, momentum=0.0003), nn.ReLU(), nn.BatchNorm2d(3))


def test_set_momentum_reaches_every_layer_and_is_not_saved():
    net = _net()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    assert set_batchnorm_momentum(net, 0.05) == 2
    assert all(layer.momentum == 0.05 for layer in batchnorm_layers(net))
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())


def test_recalibration_gives_the_average_of_the_batch_statistics():
    net = _net()
    weights = net[0].weight.clone()
    g = torch.Generator().manual_seed(1)
    batches = [torch.randn(4, 2, 5, 5, generator=g) * (1 + i) + i for i in range(3)]
    used = recalibrate_batchnorm(net, batches, lambda model, x: model(x))
    assert used == 3 and not net.training
    conv_out = [net[0](x) for x in batches]
    mean = torch.stack([o.mean((0, 2, 3)) for o in conv_out]).mean(0)
    var = torch.stack([o.var((0, 2, 3), unbiased=True) for o in conv_out]).mean(0)
    assert torch.allclose(net[1].running_mean, mean, atol=1e-5)
    assert torch.allclose(net[1].running_var, var, rtol=1e-4)
    assert int(net[1].num_batches_tracked) == 3
    assert net[1].momentum == 0.0003 and net[3].momentum == 0.1          # restored
    assert torch.equal(net[0].weight, weights)


def test_recalibration_without_batches_is_an_error():
    with pytest.raises(ValueError, match="at least one batch"):
        recalibrate_batchnorm(_net(), [], lambda model, x: model(x))


@pytest.mark.slow
def test_a_completed_run_recalibrates_before_the_final_checkpoint(tmp_path, single_torch_thread):
    from riav_core import load_model
    from riav_core.data.datasets import SampleConfig, SyntheticDataset, SyntheticDatasetConfig
    from riav_core.train.trainer import TrainConfig, Trainer

    data = SyntheticDataset([3, 4], SyntheticDatasetConfig(num_frames=60, samples_per_sequence=2,
                                                           sample=SampleConfig(height=64, width=64)))
    config = TrainConfig(objective="matching", height=64, width=64, steps=2, out_dir=str(tmp_path),
                         preview_every=0, checkpoint_every=1000, resume=False, feature_bn_momentum=0.05,
                         bn_recalibration_samples=3)
    trainer = Trainer(config, dataset=data)
    assert trainer.model.depth.feature_extractor.layer1[1].momentum == 0.05
    trainer.run()
    layer = "depth.feature_extractor.layer1.1"
    assert int(trainer.model.state_dict()[f"{layer}.num_batches_tracked"]) == 3
    saved = load_model(tmp_path / "model.pt").state_dict()[f"{layer}.running_var"]
    assert torch.allclose(saved, trainer.model.state_dict()[f"{layer}.running_var"].to(saved.dtype), rtol=2e-3)


def test_a_run_from_other_weights_records_its_own_plane_range(tmp_path, single_torch_thread, capsys):
    """A plane-range stage starts from 0.25-20 m weights and trains on 0.4-10 m planes: its checkpoints say 0.4-10."""
    import riav_core
    from riav_core.data.datasets import SampleConfig, SyntheticDataset, SyntheticDatasetConfig
    from riav_core.train.trainer import TrainConfig, Trainer

    start = tmp_path / "start.pt"
    riav_core.save_checkpoint(riav_core.build_model("base"), start)
    data = SyntheticDataset([5], SyntheticDatasetConfig(num_frames=60, samples_per_sequence=1,
                                                        sample=SampleConfig(height=64, width=64)))
    config = TrainConfig(objective="matching", variant="base", height=64, width=64, steps=1, min_depth=0.4,
                         max_depth=10.0, init_checkpoint=str(start), out_dir=str(tmp_path / "run"),
                         preview_every=0, resume=False)
    Trainer(config, dataset=data).run()
    saved = riav_core.load_model(tmp_path / "run" / "model.pt").config
    assert (saved.min_depth, saved.max_depth, saved.train_height, saved.train_width) == (0.4, 10.0, 64, 64)
    assert "was trained on 0.25-20 m planes; this run uses 0.4-10 m" in capsys.readouterr().out
