"""Tests of FSGM and its parts (spec §2.0, §2.3): HPF (both paths, both modes), neighbourhood attention
and RPB against literal loops, the 7x7 pooling, LePE re-parameterisation, and the whole block against
a reference written from the spec text."""
import copy
import io
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from jfd3.models.common import AdaptiveAvgPool2dExportable, adaptive_pool_matrix
from jfd3.models.fsgm import (FSGM, DilatedReparamBlock, LearnableHighPassFilter2D, frequency_radius,
                              na2d_av, na2d_rpb)


def randomize_bn(module: nn.Module, seed: int = 0) -> None:
    """Non-trivial inference statistics and affine parameters for every BatchNorm2d."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.rand(n, generator=gen) * 0.4 - 0.2)
                m.running_var.copy_(torch.rand(n, generator=gen) + 0.5)
                m.weight.copy_(torch.rand(n, generator=gen) + 0.5)
                m.bias.copy_(torch.rand(n, generator=gen) * 0.4 - 0.2)


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ----------------------------------------------------------------------------------------------------
# HPF
# ----------------------------------------------------------------------------------------------------

def test_runtime_radius_equals_official_buffer():
    hpf = LearnableHighPassFilter2D(160, 160)
    assert hpf.freq_radius.shape == (160, 160) and hpf.freq_radius.dtype == torch.float32
    assert torch.equal(hpf.radius(160, 160, torch.device("cpu")), hpf.freq_radius)


@pytest.mark.parametrize("size", [(160, 160), (128, 160), (64, 96), (7, 9)])
def test_radius_matches_torch_fftfreq(size):
    h, w = size
    fy = torch.fft.fftfreq(h)[:, None]
    fx = torch.fft.fftfreq(w)[None, :]
    assert torch.equal(frequency_radius(h, w), torch.sqrt(fx ** 2 + fy ** 2))


@pytest.mark.parametrize("size,count,band", [((160, 160), 781, (60, 101, 60, 101)),
                                             ((128, 160), 617, (48, 81, 60, 101))])
def test_hard_mask_counts_and_band(size, count, band):
    hpf = LearnableHighPassFilter2D()
    h, w = size
    mask = hpf.mask(hpf.radius(h, w, torch.device("cpu")))
    assert int(mask.sum()) == count
    assert mask[0, 0] == 0                                      # DC removed
    assert hpf.band(h, w, torch.device("cpu")) == band


def hpf_reference(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """float64 numpy FFT (unnormalised forward, 1/(HW) inverse: same total scale as ortho/ortho)."""
    spec = np.fft.fft2(x.double().numpy(), axes=(-2, -1))
    return torch.from_numpy(np.fft.ifft2(spec * mask.double().numpy(), axes=(-2, -1)).real)


@pytest.mark.parametrize("mode", ["hard", "soft"])
@pytest.mark.parametrize("size", [(128, 160), (160, 160), (64, 96)])
def test_fft_and_dft_matmul_paths_agree(mode, size):
    torch.manual_seed(0)
    h, w = size
    hpf = LearnableHighPassFilter2D(mode=mode)
    x = torch.randn(2, 3, h, w)
    with torch.no_grad():
        out_fft = hpf(x)
        hpf.use_dft_matmul = True
        out_mm = hpf(x)
    ref = hpf_reference(x, hpf.mask(hpf.radius(h, w, x.device)).detach())
    assert out_fft.shape == out_mm.shape == x.shape
    assert (out_fft.double() - ref).abs().max() < 1e-5
    assert (out_mm - out_fft).abs().max() < 1e-5


def test_dft_matmul_path_with_other_cutoffs():
    torch.manual_seed(1)
    x = torch.randn(1, 2, 64, 96)
    for cutoff in (-3.0, 0.0, 0.9, 3.0):                       # wide band ... nothing passes
        hpf = LearnableHighPassFilter2D(init_cutoff=cutoff)
        with torch.no_grad():
            ref = hpf(x)
            hpf.use_dft_matmul = True
            assert (hpf(x) - ref).abs().max() < 1e-5


def test_soft_cutoff_learns_hard_does_not():
    torch.manual_seed(0)
    x = torch.randn(1, 2, 32, 48)
    soft = LearnableHighPassFilter2D(mode="soft", temperature=0.05)
    soft(x).pow(2).sum().backward()
    assert soft.cutoff.grad is not None and soft.cutoff.grad.abs() > 0
    for use_matmul in (False, True):
        soft.cutoff.grad = None
        soft.use_dft_matmul = use_matmul
        soft(x).pow(2).sum().backward()
        assert soft.cutoff.grad.abs() > 0

    hard = LearnableHighPassFilter2D(mode="hard")
    xr = x.clone().requires_grad_(True)
    hard(xr).pow(2).sum().backward()
    assert hard.cutoff.grad is None or hard.cutoff.grad.abs() == 0
    assert xr.grad is not None and xr.grad.abs().max() > 0      # the input still gets a gradient


def test_soft_mask_tends_to_hard_mask():
    hard = LearnableHighPassFilter2D(mode="hard")
    soft = LearnableHighPassFilter2D(mode="soft", temperature=1e-6)
    r = hard.radius(128, 160, torch.device("cpu"))
    with torch.no_grad():
        assert (soft.mask(r) - hard.mask(r)).abs().max() < 1e-3


# ----------------------------------------------------------------------------------------------------
# Neighbourhood attention + RPB
# ----------------------------------------------------------------------------------------------------

def window_start(i: int, length: int, k: int) -> int:
    return min(max(i - (k - 1) // 2, 0), length - k)


def na_loop_reference(attn, value, rpb, k):
    """Literal §2.0: per query (i, j), window start (si, sj); returns (av, bias)."""
    b, g, h, w, d = value.shape
    out = torch.zeros_like(value)
    bias = torch.zeros(g, h, w, k * k)
    for i in range(h):
        si = window_start(i, h, k)
        for j in range(w):
            sj = window_start(j, w, k)
            for a in range(k):
                for bb in range(k):
                    out[:, :, i, j] += attn[:, :, i, j, a * k + bb, None] * value[:, :, si + a, sj + bb]
                    bias[:, i, j, a * k + bb] = rpb[:, (k - 1) + si + a - i, (k - 1) + sj + bb - j]
    return out, bias


@pytest.mark.parametrize("k", [5, 7])
def test_na2d_av_and_rpb_match_loops(k):
    torch.manual_seed(k)
    b, g, h, w, d = 2, 3, 9, 12, 2
    attn = torch.softmax(torch.randn(b, g, h, w, k * k), dim=-1)
    value = torch.randn(b, g, h, w, d)
    rpb = torch.randn(g, 2 * k - 1, 2 * k - 1)
    ref_av, ref_bias = na_loop_reference(attn, value, rpb, k)
    assert torch.allclose(na2d_av(attn, value, k), ref_av, atol=1e-6)
    assert torch.equal(na2d_rpb(rpb, h, w, k), ref_bias)


def test_na2d_av_rejects_small_maps():
    with pytest.raises(ValueError):
        na2d_av(torch.rand(1, 1, 6, 8, 49), torch.rand(1, 1, 6, 8, 2), 7)


# ----------------------------------------------------------------------------------------------------
# Pooling and LePE
# ----------------------------------------------------------------------------------------------------

def test_adaptive_pool_bins_and_matmul_form():
    starts_ends = [(int(np.nonzero(row)[0][0]), int(np.nonzero(row)[0][-1]) + 1)
                   for row in adaptive_pool_matrix(160, 7).numpy()]
    assert starts_ends == [(0, 23), (22, 46), (45, 69), (68, 92), (91, 115), (114, 138), (137, 160)]
    torch.manual_seed(0)
    pool = AdaptiveAvgPool2dExportable(7)
    for h, w in [(160, 160), (128, 160), (16, 24), (9, 12)]:
        x = torch.randn(2, 3, h, w)
        pool.use_matmul = True
        assert torch.allclose(pool(x), F.adaptive_avg_pool2d(x, 7), atol=1e-6)


def test_dilated_reparam_block_deploy():
    torch.manual_seed(0)
    block = DilatedReparamBlock(16, 7)
    randomize_bn(block, seed=3)
    block.eval()
    x = torch.randn(2, 16, 20, 28)
    with torch.no_grad():
        before = block(x)
        block.convert_to_deploy()
        after = block(x)
    assert block.lk_origin.bias is not None and block.lk_origin.weight.shape == (16, 1, 7, 7)
    assert not hasattr(block, "origin_bn") and not hasattr(block, "dil_conv_k3_3")
    assert (before - after).abs().max() < 1e-5


# ----------------------------------------------------------------------------------------------------
# The whole FSGM
# ----------------------------------------------------------------------------------------------------

def make_fsgm(seed: int = 0, **kwargs) -> FSGM:
    torch.manual_seed(seed)
    m = FSGM(**kwargs)
    randomize_bn(m, seed)
    with torch.no_grad():                                       # zero-initialised in the official code
        m.rpb1.normal_(0, 0.5)
        m.rpb2.normal_(0, 0.5)
    return m


def test_fsgm_parameter_counts():
    m = FSGM()
    assert n_params(m) == 19705
    assert n_params(m.frm) == 4541
    unused = sum(n_params(getattr(m, name)) for name in FSGM.UNUSED_SUBMODULES)
    assert unused == 8080


def bn_eval(x, bn):
    return F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)


def fsgm_reference(m: FSGM, x: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
    """FSGM written from the text of spec §2.3 with explicit per-pixel windows (eval-mode BN)."""
    b, c, h, w = x.shape
    sd = m.state_dict()
    # LePE: 7x7 + four dilated branches, each with its BN, then lepe.1
    lp = m.lepe[0]
    lepe = bn_eval(F.conv2d(x, sd["lepe.0.lk_origin.weight"], padding=3, groups=c), lp.origin_bn)
    for k, r in [(5, 1), (3, 1), (3, 2), (3, 3)]:
        y = F.conv2d(x, sd[f"lepe.0.dil_conv_k{k}_{r}.weight"], padding=r * (k - 1) // 2, dilation=r,
                     groups=c)
        lepe = lepe + bn_eval(y, getattr(lp, f"dil_bn_k{k}_{r}"))
    lepe = bn_eval(lepe, m.lepe[1])
    # FRM: HPF -> SCA + CDSA
    r = frequency_radius(h, w).double()
    mask = (r >= torch.sigmoid(sd["frm.HPF.cutoff"])).double()
    hf = hpf_reference(prior, mask).to(x.dtype)
    u = F.conv_transpose2d(F.conv2d(hf, sd["frm.ca.convpool.weight"], sd["frm.ca.convpool.bias"], stride=4,
                                    groups=c), sd["frm.ca.deconv.weight"], sd["frm.ca.deconv.bias"], stride=4)
    sca = hf * torch.sigmoid(u)
    t = bn_eval(F.conv2d(hf, sd["frm.sa.pwconv1.weight"], sd["frm.sa.pwconv1.bias"]), m.frm.sa.bn)
    cdsa = hf * torch.sigmoid(F.conv2d(t, sd["frm.sa.pwconv2.weight"], sd["frm.sa.pwconv2.bias"]))
    key_map = sca + cdsa
    q = 0.5 * bn_eval(F.conv2d(x, sd["weight_query.0.weight"]), m.weight_query[1])        # [B, 8, h, w]
    kk = bn_eval(F.conv2d(F.adaptive_avg_pool2d(key_map, 7), sd["weight_key.1.weight"]), m.weight_key[2])
    kk = kk.reshape(b, 8, 49)
    wp = sd["weight_proj.weight"][:, :, 0, 0]                                             # [74, 49]
    bp = sd["weight_proj.bias"]
    out = torch.zeros(b, 16, h, w, dtype=x.dtype)
    for i in range(h):
        for j in range(w):
            for g in range(4):
                s = q[:, 2 * g, i, j, None] * kk[:, 2 * g] + q[:, 2 * g + 1, i, j, None] * kk[:, 2 * g + 1]
                logits = s @ wp.t() + bp                                                  # [B, 74]
                for mset, (ksz, rpb, lo) in enumerate([(5, sd["rpb1"], 0), (7, sd["rpb2"], 25)]):
                    si, sj = window_start(i, h, ksz), window_start(j, w, ksz)
                    bias = rpb[g, (ksz - 1) + si - i:(ksz - 1) + si - i + ksz,
                               (ksz - 1) + sj - j:(ksz - 1) + sj - j + ksz].reshape(-1)
                    attn = torch.softmax(logits[:, lo:lo + ksz * ksz] + bias, dim=-1)     # [B, K*K]
                    ch = 8 * mset + 2 * g
                    win = x[:, ch:ch + 2, si:si + ksz, sj:sj + ksz].reshape(b, 2, -1)     # [B, 2, K*K]
                    out[:, ch:ch + 2, i, j] = (win * attn[:, None, :]).sum(-1)
    out = bn_eval(F.conv2d(out, sd["dyconv_proj.0.weight"]), m.dyconv_proj[1])
    return out + lepe


def test_fsgm_matches_spec_reference():
    m = make_fsgm(seed=1).double().eval()
    torch.manual_seed(2)
    x = torch.randn(2, 16, 16, 24, dtype=torch.float64)
    prior = torch.randn(2, 16, 16, 24, dtype=torch.float64)
    with torch.no_grad():
        out, second = m(x, prior)
        ref = fsgm_reference(m, x, prior)
    assert second is None
    assert (out - ref).abs().max() < 1e-9


def test_fsgm_trace_and_paths():
    m = make_fsgm(seed=2).eval()
    x, prior = torch.randn(1, 16, 16, 24), torch.randn(1, 16, 16, 24)
    trace = {}
    with torch.no_grad():
        out, _ = m(x, prior, trace=trace)
        m.set_onnx_friendly(True)
        out_mm, _ = m(x, prior)
    assert set(trace) == {"fsgm.hf", "fsgm.key_map", "fsgm.q", "fsgm.k", "fsgm.attn", "fsgm.lepe"}
    assert trace["fsgm.q"].shape == (1, 8, 16, 24) and trace["fsgm.k"].shape == (1, 8, 7, 7)
    assert torch.allclose(trace["fsgm.attn"] + trace["fsgm.lepe"], out)
    assert (out_mm - out).abs().max() < 1e-5


def test_fsgm_deploy():
    m = make_fsgm(seed=3).eval()
    x, prior = torch.randn(2, 16, 16, 24), torch.randn(2, 16, 16, 24)
    with torch.no_grad():
        before, _ = m(x, prior)
        m.convert_to_deploy()
        m.convert_to_deploy()                                   # idempotent
        after, _ = m(x, prior)
    assert isinstance(m.lepe[1], nn.Identity)
    assert (before - after).abs().max() < 1e-5


@pytest.mark.parametrize("hpf_mode", ["hard", "soft"])
def test_fsgm_trains(hpf_mode):
    m = make_fsgm(seed=4, hpf_mode=hpf_mode).train()
    x = torch.randn(2, 16, 16, 24, requires_grad=True)
    prior = torch.randn(2, 16, 16, 24, requires_grad=True)
    out, _ = m(x, prior)
    out.square().mean().backward()
    assert x.grad.abs().max() > 0 and prior.grad.abs().max() > 0
    for name, p in m.named_parameters():
        unused = name.split(".")[0] in FSGM.UNUSED_SUBMODULES
        if unused or (name == "frm.HPF.cutoff" and hpf_mode == "hard"):
            assert p.grad is None, name
        else:
            assert p.grad is not None, name
    assert m.frm.HPF.cutoff.grad is None if hpf_mode == "hard" else m.frm.HPF.cutoff.grad.abs() > 0


def test_fsgm_onnx_export():
    onnx = pytest.importorskip("onnx")
    m = make_fsgm(seed=5).eval()
    x, prior = torch.randn(1, 16, 16, 24), torch.randn(1, 16, 16, 24)

    class Wrapper(nn.Module):
        def __init__(self, fsgm):
            super().__init__()
            self.fsgm = fsgm

        def forward(self, x, prior):
            return self.fsgm(x, prior)[0]

    wrapper = Wrapper(copy.deepcopy(m))                         # fresh caches: built while exporting
    buf = io.BytesIO()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.onnx.export(wrapper, (x, prior), buf, opset_version=16)
    tracer_warnings = [w for w in caught if "trace might not generalize" in str(w.message)
                       or "might cause the trace to be incorrect" in str(w.message)]
    assert not tracer_warnings, [str(w.message) for w in tracer_warnings]
    model = onnx.load_from_string(buf.getvalue())
    onnx.checker.check_model(model)
    ops = {n.op_type for n in model.graph.node}
    assert not any("fft" in op.lower() or "dft" in op.lower() for op in ops)
    assert "AdaptiveAvgPool" not in " ".join(ops)
    # the traced graph computes the same as eager (ONNX Runtime is not available here)
    m.set_onnx_friendly(True)
    traced = torch.jit.trace(Wrapper(m), (x, prior), check_trace=False)
    with torch.no_grad():
        assert (traced(x, prior) - Wrapper(m)(x, prior)).abs().max() < 1e-6
