import pytest
import torch

from factory.config import ConfigError
from factory.train.crops import CropConfig
from factory.train.dataset import CropDataset, index_crops
from factory.train.loop import OptimConfig, TrainConfig, evaluate_losses, train_epoch
from factory.train.losses import LossConfig
from factory.train.model import ModelConfig, Pix2PoseNet


def test_a_tiny_model_overfits_a_handful_of_crops(tiny_source):
    config = CropConfig(size=32)
    ds = CropDataset(tiny_source, index_crops(tiny_source, config)[:6], config, seed=0, cache=True)
    ds.precompute()
    loader = torch.utils.data.DataLoader(ds, batch_size=len(ds))
    torch.manual_seed(0)
    model = Pix2PoseNet(ModelConfig(base_channels=12, depth=2))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    device = torch.device("cpu")
    before = evaluate_losses(model, loader, LossConfig(), device)
    history = []
    while len(history) < 300 and (not history or history[-1] > history[0] / 10):
        history.append(train_epoch(model, loader, optimizer, LossConfig(), device)["loss"])
    assert history[-1] < history[0] / 10, history[::20]
    for _ in range(20):  # let BatchNorm's running statistics catch up for the eval-mode check
        train_epoch(model, loader, optimizer, LossConfig(), device)
    after = evaluate_losses(model, loader, LossConfig(), device)
    assert after["loss"] < before["loss"] / 5, (before, after)
    assert after["xyz"] < before["xyz"] / 4


def test_train_config_checks_crop_size_against_model_depth():
    with pytest.raises(ConfigError, match="crop.size"):
        TrainConfig(crop=CropConfig(size=40), model=ModelConfig(depth=4))
    with pytest.raises(ConfigError, match="lr_gamma"):
        OptimConfig(lr_gamma=0.0)
