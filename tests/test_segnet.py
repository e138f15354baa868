"""The segmentation network: shapes, bias, determinism, equivariance, gradients, bad tiles."""

from __future__ import annotations

import json
import math

import pytest
import torch

from pointcrack3d.config import ModelConfig
from pointcrack3d.errors import BadInputError, ConfigError
from pointcrack3d.model import PointConvSegNet, feature_channels, level_sizes

SMALL = ModelConfig(width=0.125, features=("intensity",))


def _tile(b: int, n: int, c: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor | None]:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(b, n, 3, generator=g)
    return xyz, (torch.rand(b, n, c, generator=g) if c else None)


def test_feature_channels() -> None:
    assert feature_channels(()) == 0
    assert feature_channels(("intensity",)) == 1
    assert feature_channels(("rgb",)) == 3
    assert feature_channels(("rgb", "intensity")) == 4
    with pytest.raises(ConfigError, match="'normals'"):
        feature_channels(("rgb", "normals"))


def test_level_sizes() -> None:
    cfg = (2048, 512, 128, 32)
    assert level_sizes(2048, cfg) == [2048, 512, 128, 32]
    assert level_sizes(256, cfg) == [256, 64, 16, 4]
    assert level_sizes(100, cfg) == [100, 25, 7, 2]
    assert level_sizes(4096, cfg) == [2048, 512, 128, 32]
    assert level_sizes(1, cfg) == [1, 1, 1, 1]


@pytest.mark.parametrize("c", [0, 1, 3, 4])
def test_output_shape_for_each_feature_set(c: int) -> None:
    torch.manual_seed(0)
    net = PointConvSegNet(c, SMALL)
    xyz, feats = _tile(2, 96, c)
    out = net(xyz, feats)
    assert out.shape == (2, 96) and out.dtype == torch.float32
    assert torch.isfinite(out).all()


def test_xyz_only_accepts_empty_features() -> None:
    net = PointConvSegNet(0, SMALL).eval()
    xyz, _ = _tile(1, 64, 0)
    torch.testing.assert_close(net(xyz, torch.zeros(1, 64, 0)), net(xyz, None))


def test_last_bias_is_log_prior_ratio() -> None:
    net = PointConvSegNet(1, SMALL, pos_fraction=0.1)
    assert net.classifier.bias.item() == pytest.approx(math.log(0.1 / 0.9))
    assert PointConvSegNet(1, SMALL).classifier.bias.item() == 0.0


def test_width_scales_the_parameter_count() -> None:
    def count(width: float) -> int:
        return sum(p.numel() for p in PointConvSegNet(4, ModelConfig(width=width)).parameters())

    assert count(1.0) > 8 * count(0.25) > 0


def test_eval_is_deterministic_and_permutation_equivariant() -> None:
    torch.manual_seed(0)
    net = PointConvSegNet(1, SMALL).eval()
    xyz, feats = _tile(2, 200, 1, seed=4)
    a = net(xyz, feats)
    assert torch.equal(a, net(xyz, feats))
    perm = torch.randperm(200, generator=torch.Generator().manual_seed(5))
    b = net(xyz[:, perm], feats[:, perm])
    torch.testing.assert_close(b, a[:, perm], rtol=1e-5, atol=1e-5)
    # tiles are independent in eval mode
    torch.testing.assert_close(net(xyz[1:], feats[1:]), a[1:], rtol=1e-5, atol=1e-5)


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    net = PointConvSegNet(3, SMALL, pos_fraction=0.2).train()
    xyz, feats = _tile(2, 128, 3, seed=6)
    targets = (torch.rand(2, 128, generator=torch.Generator().manual_seed(7)) < 0.3).float()
    loss = torch.nn.functional.binary_cross_entropy_with_logits(net(xyz, feats), targets)
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max() > 0, name


@pytest.mark.parametrize("kind", ["identical", "collinear", "padding"])
def test_degenerate_tiles_give_no_nan(kind: str) -> None:
    torch.manual_seed(0)
    n = 64
    xyz, feats = _tile(2, n, 1, seed=8)
    if kind == "identical":
        xyz[0] = 0.3
    elif kind == "collinear":
        xyz[0] = torch.linspace(0, 1, n).unsqueeze(-1) * torch.tensor([1.0, 0.5, 0.0])
    else:
        xyz[0] = 0.0
        feats[0] = 0.0
    net = PointConvSegNet(1, SMALL)
    out = net(xyz, feats)
    out.sum().backward()
    assert torch.isfinite(out).all()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())
    net.eval()
    assert torch.isfinite(net(xyz, feats)).all()
    assert torch.isfinite(net(xyz[:1], feats[:1])).all()  # a batch of one degenerate tile


def test_float64_network_runs() -> None:
    torch.manual_seed(0)
    net = PointConvSegNet(1, SMALL).double().eval()
    xyz, feats = _tile(1, 80, 1)
    out = net(xyz.double(), feats.double())
    assert out.dtype == torch.float64 and torch.isfinite(out).all()


def test_hparams_round_trip_through_json() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(width=0.125, features=("rgb",), n_centroids=(256, 64, 16, 8), k_encoder=8)
    net = PointConvSegNet(3, cfg, pos_fraction=0.05).eval()
    hp = json.loads(json.dumps(net.hparams))
    again = PointConvSegNet.from_hparams(hp).eval()
    assert again.config == cfg and again.in_features == 3 and again.pos_fraction == 0.05
    again.load_state_dict(net.state_dict())
    xyz, feats = _tile(1, 100, 3)
    assert torch.equal(again(xyz, feats), net(xyz, feats))
    with pytest.raises(ConfigError, match="hparams"):
        PointConvSegNet.from_hparams({"config": {}})


def test_bad_inputs_raise_typed_errors() -> None:
    net = PointConvSegNet(1, SMALL)
    xyz, feats = _tile(1, 32, 1)
    with pytest.raises(BadInputError, match="takes 1 feature"):
        net(xyz, None)
    with pytest.raises(BadInputError, match="takes 1 feature"):
        net(xyz, torch.rand(1, 32, 3))
    with pytest.raises(BadInputError, match=r"\(B, N, 3\)"):
        net(xyz[..., :2], feats)
    with pytest.raises(BadInputError, match="features must have shape"):
        net(xyz, feats[:, :10])
    with pytest.raises(ConfigError, match="pos_fraction"):
        PointConvSegNet(1, SMALL, pos_fraction=1.0)
    with pytest.raises(ConfigError, match="width"):
        PointConvSegNet(1, ModelConfig(width=0))
    with pytest.raises(ConfigError, match="4 levels"):
        PointConvSegNet(1, ModelConfig(radii=(0.1, 0.2)))
