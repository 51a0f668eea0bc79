"""Tests of the MIMO-UNet deblurring front end (spec §2.1, Appendix A)."""
import io
import os
import warnings
from typing import Dict, List

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from jfd3.models.fdd import MIMOUNet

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


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts():
    m = MIMOUNet(num_res=2, base_channel=2)
    assert n_params(m) == 9081
    parts = {"Encoder": 3080, "Decoder": 3080, "feat_extract": 1131, "Convs": 46, "ConvsOut": 330,
             "AFFs": 276, "FAM1": 584, "FAM2": 148, "SCM1": 313, "SCM2": 93}
    assert {name: n_params(getattr(m, name)) for name in parts} == parts
    assert [n_params(e) for e in m.Encoder] == [152, 592, 2336]
    assert n_params(m.ConvsOut[1]) == 111


def test_state_dict_matches_appendix_a():
    got = {k: list(v.shape) for k, v in MIMOUNet().state_dict().items()}
    assert got == load_fixture("deblur.")


def test_shapes_and_trace():
    torch.manual_seed(0)
    m = MIMOUNet()
    x = torch.rand(2, 3, 64, 96)
    trace = {}
    feats = m(x, trace=trace)
    shapes = [(2, 2, 64, 96), (2, 4, 32, 48), (2, 8, 16, 24), (2, 3, 16, 24), (2, 3, 32, 48), (2, 3, 64, 96)]
    assert [tuple(f.shape) for f in feats] == shapes
    assert sorted(trace) == [f"fdd.F{i}" for i in range(6)]
    assert all(torch.equal(trace[f"fdd.F{i}"], f) and not trace[f"fdd.F{i}"].requires_grad
               for i, f in enumerate(feats))
    assert all(torch.equal(a, b) for a, b in zip(m.one_forward(x), feats))
    with pytest.raises(ValueError):
        m(torch.rand(1, 3, 64, 90))


def test_zero_weights_give_identity_residuals():
    # with every conv zeroed the outputs reduce to their image skips:
    # F5 = x, F4 = x[::2, ::2], F3 = x[::4, ::4] (nearest x0.5 takes the even pixels)
    m = MIMOUNet()
    with torch.no_grad():
        for p in m.parameters():
            p.zero_()
    x = torch.rand(1, 3, 64, 96)
    feats = m(x)
    assert torch.equal(feats[5], x)
    assert torch.equal(feats[4], x[:, :, ::2, ::2])
    assert torch.equal(feats[3], x[:, :, ::4, ::4])


def mimo_reference(m: MIMOUNet, x: torch.Tensor) -> List[torch.Tensor]:
    """One MIMO-UNet pass written from the step list of spec §2.1, reading weights by official key."""
    sd = m.state_dict()

    def conv(name, t, relu, stride=1, transpose=False):
        w, b = sd[f"{name}.main.0.weight"], sd[f"{name}.main.0.bias"]
        if transpose:
            y = F.conv_transpose2d(t, w, b, stride=2, padding=1)
        else:
            y = F.conv2d(t, w, b, stride=stride, padding=w.shape[-1] // 2)
        return F.relu(y) if relu else y

    def res(name, t):
        return t + conv(f"{name}.main.1", conv(f"{name}.main.0", t, True), False)

    def block(name, t):
        return res(f"{name}.layers.1", res(f"{name}.layers.0", t))

    def scm(name, t):
        u = conv(f"{name}.main.0", t, True)
        u = conv(f"{name}.main.1", u, True)
        u = conv(f"{name}.main.2", u, True)
        u = conv(f"{name}.main.3", u, True)
        return conv(f"{name}.conv", torch.cat([t, u], 1), False)

    def fam(name, a, b):
        return a + conv(f"{name}.merge", a * b, False)

    def aff(name, u, v, w):
        return conv(f"{name}.conv.1", conv(f"{name}.conv.0", torch.cat([u, v, w], 1), True), False)

    half = lambda t: t[:, :, ::2, ::2]                              # nearest x0.5
    double = lambda t: t.repeat_interleave(2, 2).repeat_interleave(2, 3)  # nearest x2
    x2, x4 = half(x), half(half(x))
    z2, z4 = scm("SCM2", x2), scm("SCM1", x4)
    res1 = block("Encoder.0", conv("feat_extract.0", x, True))
    res2 = block("Encoder.1", fam("FAM2", conv("feat_extract.1", res1, True, stride=2), z2))
    z = block("Encoder.2", fam("FAM1", conv("feat_extract.2", res2, True, stride=2), z4))
    f0, f1, f2 = res1, res2, z
    z42 = double(z)
    res2p = aff("AFFs.1", half(res1), res2, z42)
    res1p = aff("AFFs.0", res1, double(res2), double(z42))
    z = block("Decoder.0", z)
    f3 = conv("ConvsOut.0", z, False) + x4
    z = conv("feat_extract.3", z, True, transpose=True)
    z = block("Decoder.1", conv("Convs.0", torch.cat([z, res2p], 1), True))
    f4 = conv("ConvsOut.1", z, False) + x2
    z = conv("feat_extract.4", z, True, transpose=True)
    z = block("Decoder.2", conv("Convs.1", torch.cat([z, res1p], 1), True))
    f5 = conv("feat_extract.5", z, False) + x
    return [f0, f1, f2, f3, f4, f5]


def test_matches_spec_reference():
    torch.manual_seed(0)
    m = MIMOUNet()
    with torch.no_grad():
        for p in m.parameters():                                   # non-trivial, but bounded, weights
            p.copy_(torch.randn_like(p) * 0.3)
        x = torch.rand(2, 3, 64, 96)
        for got, ref in zip(m(x), mimo_reference(m, x)):
            assert got.shape == ref.shape
            assert (got - ref).abs().max() <= 1e-5 * max(1.0, float(ref.abs().max()))


def test_trains_with_gradients():
    torch.manual_seed(0)
    m = MIMOUNet().train()
    x = torch.rand(1, 3, 64, 96)
    feats = m(x)
    sum(f.square().mean() for f in feats).backward()
    assert all(p.grad is not None and p.grad.abs().max() > 0 for p in m.parameters())


def test_onnx_export():
    onnx = pytest.importorskip("onnx")
    m = MIMOUNet().eval()

    class Wrapper(nn.Module):
        def __init__(self, fdd):
            super().__init__()
            self.fdd = fdd

        def forward(self, x):
            feats = self.fdd(x)
            return feats[3], feats[5]

    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # exporter notes about constant folding of the resize scales
        torch.onnx.export(Wrapper(m), (torch.rand(1, 3, 64, 96),), buf, opset_version=16)
    onnx.checker.check_model(onnx.load_from_string(buf.getvalue()))
