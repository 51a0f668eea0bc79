"""HybridEncoder (spec §2.5): official keys/shapes, parameter counts, position embedding, deploy folding,
trace names, batching and gradients. Small maps only ([B,512,8,10] / [B,1024,4,5], a 128x160 input)."""
import copy
import math
from pathlib import Path

import pytest
import torch
from torch import nn

from jfd3.models.hybrid_encoder import (ConvNormLayer_fuse, HybridEncoder, VGGBlock,
                                        build_2d_sincos_position_embedding)

FIXTURE = Path(__file__).parent / "fixtures" / "state_dict_head.txt"


def load_expected(prefix):
    """key -> shape for one top-level module from the Appendix A expansion (C = 1)."""
    expected = {}
    for line in FIXTURE.read_text().splitlines():
        key, shape = line.split()
        if key.startswith(prefix):
            expected[key] = tuple(int(s) for s in shape.strip("[]").split(",") if s)
    return expected


def count(module):
    return sum(p.numel() for p in module.parameters())


def randomise_bn(module, seed=0):
    """Non-trivial BN statistics and affine parameters so that folding is actually exercised."""
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.5)
            m.running_var.copy_(torch.rand(n, generator=g) * 1.5 + 0.2)
            m.weight.data.copy_(torch.randn(n, generator=g) * 0.5 + 1.0)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.3)


@pytest.fixture(scope="module")
def encoder():
    torch.manual_seed(0)
    enc = HybridEncoder()
    with torch.no_grad():
        randomise_bn(enc)
    return enc.eval()


def small_feats(batch=1, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, 512, 8, 10, generator=g), torch.randn(batch, 1024, 4, 5, generator=g)]


def test_state_dict_matches_appendix_a(encoder):
    expected = load_expected("encoder.")
    got = {f"encoder.{k}": tuple(v.shape) for k, v in encoder.state_dict().items()}
    assert sorted(set(expected) - set(got)) == []
    assert sorted(set(got) - set(expected)) == []
    assert {k: v for k, v in got.items() if expected[k] != v} == {}
    for k, v in encoder.state_dict().items():
        assert v.dtype == (torch.int64 if k.endswith("num_batches_tracked") else torch.float32), k


def test_parameter_counts(encoder):
    assert count(encoder) == 703_824
    assert count(encoder.input_proj) == 197_120
    assert count(encoder.encoder) == 198_272
    assert count(encoder.lateral_convs) == 16_640
    assert count(encoder.fpn_blocks) == 136_872
    assert count(encoder.downsample_convs) == 18_048
    assert count(encoder.pan_blocks) == 136_872


def test_position_embedding_row_column_form():
    h, w, d = 3, 5, 16
    pos = build_2d_sincos_position_embedding(h, w, d)[0]  # [h·w, d]
    omega = 1.0 / 10000 ** (torch.arange(d // 4, dtype=torch.float32) / (d // 4))
    for n in range(h * w):
        y, x = divmod(n, w)
        ref = torch.cat([torch.sin(y * omega), torch.cos(y * omega), torch.sin(x * omega), torch.cos(x * omega)])
        assert torch.allclose(pos[n], ref, atol=1e-6), n


def test_position_embedding_equals_official_formula_on_square_maps():
    # The official builder: meshgrid(w, h, 'ij'), i.e. (floor(n/h), n mod h) in place of (y, x).
    s, d = 6, 32
    grid_w, grid_h = torch.meshgrid(torch.arange(s, dtype=torch.float32), torch.arange(s, dtype=torch.float32),
                                    indexing="ij")
    omega = 1.0 / 10000 ** (torch.arange(d // 4, dtype=torch.float32) / (d // 4))
    out_w = grid_w.flatten()[:, None] @ omega[None]
    out_h = grid_h.flatten()[:, None] @ omega[None]
    official = torch.cat([out_w.sin(), out_w.cos(), out_h.sin(), out_h.cos()], dim=1)[None]
    assert torch.allclose(build_2d_sincos_position_embedding(s, s, d), official, atol=1e-6)


def test_position_embedding_is_cached_per_size(encoder):
    a = encoder.position_embedding(4, 5, torch.device("cpu"), torch.float32)
    assert a is encoder.position_embedding(4, 5, torch.device("cpu"), torch.float32)
    assert a.shape == (1, 20, 128)
    assert encoder.position_embedding(5, 4, torch.device("cpu"), torch.float32).shape == (1, 20, 128)


def test_forward_shapes_and_trace(encoder):
    trace = {}
    with torch.no_grad():
        p4, p5 = encoder(small_feats(), trace=trace)
    assert p4.shape == (1, 128, 8, 10) and p5.shape == (1, 128, 4, 5)
    assert set(trace) == {"enc.S4", "enc.S5", "enc.aifi", "enc.P4", "enc.P5"}
    assert trace["enc.S4"].shape == (1, 128, 8, 10) and trace["enc.S5"].shape == (1, 128, 4, 5)
    assert trace["enc.aifi"].shape == (1, 128, 4, 5)
    assert torch.equal(trace["enc.P4"], p4) and torch.equal(trace["enc.P5"], p5)
    assert not trace["enc.aifi"].requires_grad


def test_forward_matches_spec_dataflow(encoder):
    """Recompute §2.5.1 from the submodules: AIFI with LN(t + MHA(t+pos, t+pos, t)), FPN on the nearest-
    upsampled lateral output, PAN on [SCDown(P4), Y5]."""
    feats = small_feats(seed=3)
    with torch.no_grad():
        p4, p5 = encoder(feats)
        s4 = encoder.input_proj[0](feats[0])
        s5 = encoder.input_proj[1](feats[1])
        layer = encoder.encoder[0].layers[0]
        t = s5.flatten(2).transpose(1, 2)  # [1, 20, 128]
        pos = build_2d_sincos_position_embedding(4, 5, 128)
        attn, _ = layer.self_attn(t + pos, t + pos, t)
        t = layer.norm1(t + attn)
        t = layer.norm2(t + layer.linear2(nn.functional.gelu(layer.linear1(t))))
        aifi = t.transpose(1, 2).reshape(1, 128, 4, 5)
        y5 = encoder.lateral_convs[0](aifi)
        ref_p4 = encoder.fpn_blocks[0](torch.cat([y5.repeat_interleave(2, 2).repeat_interleave(2, 3), s4], 1))
        ref_p5 = encoder.pan_blocks[0](torch.cat([encoder.downsample_convs[0](ref_p4), y5], 1))
    assert torch.allclose(p4, ref_p4, atol=1e-5) and torch.allclose(p5, ref_p5, atol=1e-5)


def test_batch_equals_single_images(encoder):
    feats = small_feats(batch=2, seed=4)
    with torch.no_grad():
        both = encoder(feats)
        first = encoder([f[:1] for f in feats])
        second = encoder([f[1:] for f in feats])
    for lvl in range(2):
        assert torch.allclose(both[lvl][:1], first[lvl], atol=1e-5)
        assert torch.allclose(both[lvl][1:], second[lvl], atol=1e-5)


@pytest.mark.parametrize("cin,cout,k,s,g,act", [(6, 5, 1, 1, 1, None), (5, 5, 3, 2, 5, None), (4, 7, 3, 1, 1, "silu")])
def test_conv_norm_fuse_deploy_is_equivalent(cin, cout, k, s, g, act):
    torch.manual_seed(5)
    layer = ConvNormLayer_fuse(cin, cout, k, s, g=g, act=act)
    with torch.no_grad():
        randomise_bn(layer, seed=6)
    layer.eval()
    x = torch.randn(2, cin, 9, 8)
    with torch.no_grad():
        ref = layer(x)
        layer.convert_to_deploy()
        out = layer(x)
    assert set(layer.state_dict()) == {"conv_bn_fused.weight", "conv_bn_fused.bias"}
    assert torch.allclose(out, ref, atol=1e-5)


def test_vgg_block_deploy_is_equivalent():
    torch.manual_seed(7)
    block = VGGBlock(6, 6, act="silu")
    with torch.no_grad():
        randomise_bn(block, seed=8)
    block.eval()
    x = torch.randn(2, 6, 7, 9)
    with torch.no_grad():
        ref = block(x)
        block.convert_to_deploy()
        out = block(x)
    assert set(block.state_dict()) == {"conv.weight", "conv.bias"}
    assert block.conv.weight.shape == (6, 6, 3, 3)
    assert torch.allclose(out, ref, atol=1e-5)


def test_encoder_deploy_is_equivalent(encoder):
    deployed = copy.deepcopy(encoder)
    deployed.convert_to_deploy()
    keys = set(deployed.state_dict())
    assert not any(".norm." in k and "input_proj" not in k for k in keys)  # every fusable BN folded
    assert "fpn_blocks.0.cv2.0.bottlenecks.0.conv.weight" in keys
    assert "downsample_convs.0.0.cv2.conv_bn_fused.weight" in keys
    feats = small_feats(seed=9)
    with torch.no_grad():
        ref = encoder(feats)
        out = deployed(feats)
    for r, o in zip(ref, out):
        assert torch.allclose(o, r, atol=1e-4 * max(1.0, r.abs().max().item()))


def test_training_mode_gradients():
    torch.manual_seed(10)
    enc = HybridEncoder().train()
    feats = [f.requires_grad_() for f in small_feats(batch=2, seed=11)]
    p4, p5 = enc(feats)
    (p4.square().mean() + p5.mean()).backward()
    assert feats[0].grad is not None and feats[1].grad is not None
    assert enc.encoder[0].layers[0].self_attn.in_proj_weight.grad is not None
    assert enc.fpn_blocks[0].cv2[0].bottlenecks[1].conv1.conv.weight.grad is not None
    assert all(math.isfinite(p.grad.abs().sum().item()) for p in enc.parameters() if p.grad is not None)
