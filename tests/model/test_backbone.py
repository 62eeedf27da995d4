"""ResNet18-FPN shapes and the LoFTR ResNetFPN_8_2 state-dict layout."""

from __future__ import annotations

import pytest
import torch

from oamatcher_sfm.model.backbone import ResNetFPN, convert_loftr_state_dict
from oamatcher_sfm.model.config import BackboneConfig, paper

# A few LoFTR ResNetFPN_8_2 (initial 128, blocks 128/196/256) keys and shapes.
LOFTR_SHAPES = {
    "conv1.weight": (128, 1, 7, 7),
    "layer1.0.conv1.weight": (128, 128, 3, 3),
    "layer2.0.downsample.0.weight": (196, 128, 1, 1),
    "layer3.1.bn2.running_var": (256,),
    "layer3_outconv.weight": (256, 256, 1, 1),
    "layer2_outconv.weight": (256, 196, 1, 1),
    "layer2_outconv2.3.weight": (196, 256, 3, 3),
    "layer1_outconv.weight": (196, 128, 1, 1),
    "layer1_outconv2.1.weight": (196,),
    "layer1_outconv2.3.weight": (128, 196, 3, 3),
}


def test_shapes_batch_1_and_2():
    net = ResNetFPN(BackboneConfig(initial_dim=16, block_dims=(16, 24, 32))).eval()
    for b in (1, 2):
        coarse, fine = net(torch.rand(b, 1, 64, 96))
        assert coarse.shape == (b, 32, 8, 12) and fine.shape == (b, 16, 32, 48)


def test_loftr_layout_and_prefixed_state_dict_loads():
    net = ResNetFPN(paper().backbone)
    sd = net.state_dict()
    assert len(sd) == 107  # LoFTR ResNetFPN_8_2 has 107 entries
    for key, shape in LOFTR_SHAPES.items():
        assert tuple(sd[key].shape) == shape, key
    g = torch.Generator().manual_seed(0)
    loftr = {
        "matcher.backbone." + k: torch.randn(v.shape, generator=g)
        if v.is_floating_point()
        else v
        for k, v in sd.items()
    }
    loftr["matcher.loftr_coarse.layers.0.q_proj.weight"] = torch.zeros(256, 256)
    converted = convert_loftr_state_dict(loftr)
    assert set(converted) == set(sd)
    other = ResNetFPN(paper().backbone)
    other.load_state_dict(converted, strict=True)
    assert torch.equal(other.layer3_outconv.weight, converted["layer3_outconv.weight"])


def test_same_outputs_as_kornia_loftr_backbone():
    kornia_fpn = pytest.importorskip("kornia.feature.loftr.backbone.resnet_fpn")
    conf = BackboneConfig(initial_dim=16, block_dims=(16, 24, 32))
    ref = kornia_fpn.ResNetFPN_8_2({"initial_dim": 16, "block_dims": [16, 24, 32]})
    ref.eval()
    ours = ResNetFPN(conf).eval()
    sd = {"backbone." + k: v for k, v in ref.state_dict().items()}
    ours.load_state_dict(convert_loftr_state_dict(sd), strict=True)
    x = torch.rand(1, 1, 32, 48)
    with torch.no_grad():
        c_ref, f_ref = ref(x)
        c, f = ours(x)
    torch.testing.assert_close(c, c_ref)
    torch.testing.assert_close(f, f_ref)


def test_fused_batchnorm_copy_computes_the_same():
    torch.manual_seed(0)
    net = ResNetFPN(BackboneConfig(initial_dim=16, block_dims=(16, 24, 32)))
    net.train()
    with torch.no_grad():
        net(torch.rand(2, 1, 32, 48))  # non-trivial running statistics
    net.eval()
    fused = net.fused()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    x = torch.rand(1, 1, 32, 48)
    with torch.no_grad():
        for a, b in zip(net(x), fused(x), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
