"""Tests of the HGNetv2-B0 backbone with FSGM guidance (spec §2.2-§2.4, §2.8, §3, Appendix A)."""
import io
import os
import warnings
from typing import Dict, List

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from jfd3.models.fdd import MIMOUNet
from jfd3.models.hgnetv2 import ConvBNAct, HGNetv2

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "state_dict_backbone.txt")


def load_fixture(prefix: str) -> Dict[str, List[int]]:
    """key -> shape of the official state_dict (Appendix A), for keys starting with `prefix`."""
    expected = {}
    with open(FIXTURE) as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            key, shape = line.split()
            if key.startswith(prefix):
                expected[key[len(prefix):]] = [int(v) for v in shape.strip("[]").split(",") if v]
    return expected


def randomize_bn(module: nn.Module, seed: int = 0) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.rand(n, generator=gen) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(n, generator=gen) + 0.5)
                m.weight.copy_(torch.rand(n, generator=gen) + 0.5)
                m.bias.copy_(torch.rand(n, generator=gen) * 0.2 - 0.1)


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts():
    m = HGNetv2()
    assert n_params(m.stem) == 6474
    assert n_params(m.guide) == 19705
    assert n_params(m.guide_proj) + n_params(m.guide_proj_out) == 304
    assert [n_params(s) for s in m.stages] == [11306, 91786, 639636, 1101194]
    assert n_params(m) == 6474 + 19705 + 304 + 1843922


def test_state_dict_matches_appendix_a():
    expected = load_fixture("backbone.")
    state = HGNetv2().state_dict()
    got = {k: list(v.shape) for k, v in state.items()}
    assert sorted(set(expected) - set(got)) == []
    assert sorted(set(got) - set(expected)) == []
    assert {k: v for k, v in got.items() if v != expected[k]} == {}
    counters = [k for k in got if k.endswith("num_batches_tracked")]
    assert len(counters) == 55 and all(state[k].dtype == torch.int64 for k in counters)
    assert all(v.dtype == torch.float32 for k, v in state.items() if k not in counters)


def test_baseline_backbone_has_no_guide():
    m = HGNetv2(use_guide=False)
    assert not any(k.startswith("guide") for k in m.state_dict())
    assert n_params(m) == 6474 + 1843922
    expected = {k: v for k, v in load_fixture("backbone.").items() if not k.startswith("guide")}
    assert {k: list(v.shape) for k, v in m.state_dict().items()} == expected
    out = m(torch.rand(1, 3, 64, 96))                            # no prior needed
    assert [tuple(o.shape) for o in out] == [(1, 512, 4, 6), (1, 1024, 2, 3)]


def test_strict_load_round_trip():
    a, b = HGNetv2(), HGNetv2()
    b.load_state_dict(a.state_dict(), strict=True)
    assert torch.equal(a.guide.frm.HPF.freq_radius, b.guide.frm.HPF.freq_radius)


def test_shapes_and_trace():
    torch.manual_seed(0)
    m = HGNetv2().eval()
    x, prior = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 16, 24)
    trace = {}
    with torch.no_grad():
        c4, c5 = m(x, prior, trace=trace)
    assert c4.shape == (2, 512, 4, 6) and c5.shape == (2, 1024, 2, 3)
    expected = {"backbone.stem": (2, 16, 16, 24), "backbone.guide_in": (2, 16, 16, 24),
                "backbone.fsgm": (2, 16, 16, 24), "backbone.guide_out": (2, 16, 16, 24),
                "backbone.stage0": (2, 64, 16, 24), "backbone.stage1": (2, 256, 8, 12),
                "backbone.C4": (2, 512, 4, 6), "backbone.C5": (2, 1024, 2, 3)}
    fsgm_names = {"fsgm.hf", "fsgm.key_map", "fsgm.q", "fsgm.k", "fsgm.attn", "fsgm.lepe"}
    assert set(trace) == set(expected) | fsgm_names
    assert {k: tuple(trace[k].shape) for k in expected} == expected
    assert torch.equal(trace["backbone.C4"], c4) and torch.equal(trace["backbone.C5"], c5)
    # the wiring of §2.3: guide_in = guide_proj(F3), guide_out = guide_proj_out(fsgm) replaces the stem
    assert torch.allclose(trace["backbone.guide_in"], m.guide_proj(prior), atol=1e-6)
    assert torch.allclose(trace["backbone.guide_out"], m.guide_proj_out(trace["backbone.fsgm"]), atol=1e-6)
    assert torch.allclose(trace["backbone.stage0"], m.stages[0](trace["backbone.guide_out"]), atol=1e-5)
    # batch elements are independent in eval mode
    with torch.no_grad():
        c4_single, _ = m(x[1:], prior[1:])
    assert torch.allclose(c4_single, c4[1:], atol=1e-5)


def test_return_idx_and_size_checks():
    m = HGNetv2(return_idx=[1, 2, 3]).eval()
    with torch.no_grad():
        outs = m(torch.rand(1, 3, 96, 64), torch.rand(1, 3, 24, 16))
    assert [tuple(o.shape) for o in outs] == [(1, 256, 12, 8), (1, 512, 6, 4), (1, 1024, 3, 2)]
    with pytest.raises(ValueError):
        m(torch.rand(1, 3, 80, 64), torch.rand(1, 3, 20, 16))   # 80 is not a multiple of 32
    with pytest.raises(ValueError):
        m(torch.rand(1, 3, 64, 64))                              # guide without prior


def bn_eval(x, bn):
    return F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)


def test_stem_matches_spec_reference():
    torch.manual_seed(0)
    m = HGNetv2(use_guide=False).eval()
    randomize_bn(m.stem, seed=1)
    with torch.no_grad():
        for name in ("stem1", "stem2a", "stem2b", "stem3", "stem4"):
            lab = getattr(m.stem, name).lab
            lab.scale.fill_(0.9)
            lab.bias.fill_(0.05)
    sd = m.stem.state_dict()

    def cba(x, name, stride, pad):
        y = F.conv2d(x, sd[f"{name}.conv.weight"], stride=stride, padding=pad)
        y = F.relu(bn_eval(y, getattr(m.stem, name).bn))
        return sd[f"{name}.lab.scale"] * y + sd[f"{name}.lab.bias"]

    x = torch.rand(2, 3, 64, 96)
    a = cba(x, "stem1", 2, 1)                                    # [2, 16, 32, 48]
    a_pad = F.pad(a, (0, 1, 0, 1))                               # right column, bottom row
    b = cba(F.pad(cba(a_pad, "stem2a", 1, 0), (0, 1, 0, 1)), "stem2b", 1, 0)
    pooled = F.max_pool2d(a_pad, 2, stride=1)                    # the padded zeros take part
    ref = cba(cba(torch.cat([pooled, b], 1), "stem3", 2, 1), "stem4", 1, 0)
    with torch.no_grad():
        out = m.stem(x)
    assert out.shape == (2, 16, 16, 24)
    assert torch.allclose(out, ref, atol=1e-6)


@pytest.mark.parametrize("kwargs", [dict(kernel_size=3, use_lab=True), dict(kernel_size=1, use_act=False),
                                    dict(kernel_size=3, stride=2, groups=8, use_act=False)])
def test_conv_bn_act_deploy(kwargs):
    torch.manual_seed(0)
    m = ConvBNAct(8, 8, **kwargs)
    randomize_bn(m, seed=2)
    if isinstance(m.lab, nn.Module) and hasattr(m.lab, "scale"):
        with torch.no_grad():
            m.lab.scale.fill_(1.3)
            m.lab.bias.fill_(-0.2)
    m.eval()
    x = torch.randn(2, 8, 12, 20)
    with torch.no_grad():
        before = m(x)
        m.convert_to_deploy()
        after = m(x)
    assert isinstance(m.bn, nn.Identity) and m.conv.bias is not None
    assert (before - after).abs().max() < 1e-5


def test_backbone_deploy():
    torch.manual_seed(0)
    m = HGNetv2()
    randomize_bn(m, seed=3)
    m.eval()
    x, prior = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 16, 24)
    with torch.no_grad():
        before = m(x, prior)
        for module in m.modules():                               # DEIM's deploy() loop
            if hasattr(module, "convert_to_deploy"):
                module.convert_to_deploy()
        after = m(x, prior)
    assert not any(isinstance(mod, nn.BatchNorm2d) for mod in m.stages.modules())
    for a, b in zip(before, after):
        assert (a - b).abs().max() <= 1e-5 * max(1.0, float(a.abs().max()))


@pytest.mark.parametrize("hpf_mode", ["hard", "soft"])
def test_trains_with_gradients(hpf_mode):
    torch.manual_seed(0)
    deblur, m = MIMOUNet(), HGNetv2(hpf_mode=hpf_mode)
    m.train()
    feats = deblur(torch.rand(2, 3, 64, 96))
    c4, c5 = m(feats[5], feats[3])
    (c4.square().mean() + c5.square().mean()).backward()
    unused = tuple(f"guide.{n}." for n in m.guide.UNUSED_SUBMODULES)
    missing = [n for n, p in m.named_parameters()
               if p.grad is None and not n.startswith(unused) and n != "guide.frm.HPF.cutoff"]
    assert missing == []
    cutoff_grad = m.guide.frm.HPF.cutoff.grad
    if hpf_mode == "hard":
        assert cutoff_grad is None
    else:
        assert cutoff_grad is not None and cutoff_grad.abs() > 0
    # the prior path reaches the deblurring network
    assert deblur.ConvsOut[0].main[0].weight.grad.abs().max() > 0


def test_onnx_export():
    onnx = pytest.importorskip("onnx")
    torch.manual_seed(0)
    m = HGNetv2().eval()

    class Wrapper(nn.Module):
        def __init__(self, backbone):
            super().__init__()
            self.backbone = backbone

        def forward(self, x, prior):
            c4, c5 = self.backbone(x, prior)
            return c4, c5

    x, prior = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 16, 24)
    buf = io.BytesIO()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.onnx.export(Wrapper(m), (x, prior), buf, opset_version=16)
    assert not [w for w in caught if "might cause the trace to be incorrect" in str(w.message)]
    model = onnx.load_from_string(buf.getvalue())
    onnx.checker.check_model(model)
    assert len(model.graph.output) == 2
