"""HGNetv2-B0 backbone with LAB and the JFD3 frequency structure guidance (spec §2.2-§2.4).

    D = F5 [B, 3, H, W], P = F3 [B, 3, H/4, W/4]
    x = stem(D)                                   # [B, 16, H/4, W/4]
    x = guide_proj_out(FSGM(x, guide_proj(P))[0]) # [B, 16, H/4, W/4] (replaces x, no residual)
    stage0 -> [B, 64, H/4, W/4]; stage1 -> [B, 256, H/8, W/8]
    stage2 -> C4 [B, 512, H/16, W/16]; stage3 -> C5 [B, 1024, H/32, W/32]
    returns the stage outputs listed in return_idx ([2, 3] -> [C4, C5])

With `use_guide=False` there is no guide/guide_proj/guide_proj_out and the prior is ignored: that is
the stock DEIM-D-FINE-N backbone. Module names give the official `backbone.*` state_dict keys when
mounted as attribute `backbone`.
"""
from typing import Dict, List, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import fuse_conv_bn, static_shape
from .fsgm import FSGM

__all__ = ["LearnableAffineBlock", "ConvBNAct", "LightConvBNAct", "StemBlock", "HG_Block", "HG_Stage",
           "HGNetv2", "build_hgnetv2"]


class LearnableAffineBlock(nn.Module):
    """LAB: y = scale * x + bias with scalar learnable scale and bias (shape [1] each)."""

    def __init__(self, scale_value: float = 1.0, bias_value: float = 0.0):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor([scale_value]))
        self.bias = nn.Parameter(torch.tensor([bias_value]))

    def forward(self, x: Tensor) -> Tensor:
        return self.scale * x + self.bias


class ConvBNAct(nn.Module):
    """conv (no bias, pad (k-1)//2) -> BN -> ReLU (if use_act) -> LAB (if use_act and use_lab).

    `convert_to_deploy()` folds the BN into a conv with bias (BN becomes Identity). LAB stays a scalar
    affine after the ReLU: it cannot be folded into the next conv exactly because of zero padding.
    """

    def __init__(self, in_chs: int, out_chs: int, kernel_size: int, stride: int = 1, groups: int = 1,
                 use_act: bool = True, use_lab: bool = False):
        super().__init__()
        self.use_act = use_act
        self.use_lab = use_lab
        self.conv = nn.Conv2d(in_chs, out_chs, kernel_size, stride=stride, padding=(kernel_size - 1) // 2,
                              groups=groups, bias=False)
        self.bn: nn.Module = nn.BatchNorm2d(out_chs)
        self.act: nn.Module = nn.ReLU() if use_act else nn.Identity()
        if use_act and use_lab:
            self.lab: nn.Module = LearnableAffineBlock()
        else:
            self.lab = nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.lab(self.act(self.bn(self.conv(x))))

    @torch.no_grad()
    def convert_to_deploy(self) -> None:
        """Folds BN (running statistics) into the conv; call in eval mode, after training."""
        if not isinstance(self.bn, nn.BatchNorm2d):
            return
        old = self.conv
        weight, bias = fuse_conv_bn(old.weight, old.bias, self.bn)
        conv = nn.Conv2d(old.in_channels, old.out_channels, old.kernel_size, stride=old.stride,
                         padding=old.padding, dilation=old.dilation, groups=old.groups,
                         bias=True).to(device=weight.device, dtype=weight.dtype)
        conv.weight.copy_(weight)
        conv.bias.copy_(bias)
        self.conv = conv
        self.bn = nn.Identity()


class LightConvBNAct(nn.Module):
    """Light layer of stages 2/3: 1x1 ConvBN (no act, no LAB) -> depthwise kxk ConvBNAct (ReLU + LAB)."""

    def __init__(self, in_chs: int, out_chs: int, kernel_size: int, use_lab: bool = False):
        super().__init__()
        self.conv1 = ConvBNAct(in_chs, out_chs, 1, use_act=False, use_lab=use_lab)
        self.conv2 = ConvBNAct(out_chs, out_chs, kernel_size, groups=out_chs, use_act=True, use_lab=use_lab)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(self.conv1(x))


class StemBlock(nn.Module):
    """HGNetv2 stem: [B, 3, H, W] -> [B, out_chs, H/4, W/4] (spec §2.2).

    The 2x2 convs and the 2x2 max-pool run on maps zero-padded by one column right and one row bottom,
    so they keep the size; the pool branch and the conv branch are concatenated (pool first).
    """

    def __init__(self, in_chs: int = 3, mid_chs: int = 16, out_chs: int = 16, use_lab: bool = False):
        super().__init__()
        self.stem1 = ConvBNAct(in_chs, mid_chs, 3, stride=2, use_lab=use_lab)
        self.stem2a = ConvBNAct(mid_chs, mid_chs // 2, 2, stride=1, use_lab=use_lab)
        self.stem2b = ConvBNAct(mid_chs // 2, mid_chs, 2, stride=1, use_lab=use_lab)
        self.stem3 = ConvBNAct(mid_chs * 2, mid_chs, 3, stride=2, use_lab=use_lab)
        self.stem4 = ConvBNAct(mid_chs, out_chs, 1, stride=1, use_lab=use_lab)
        self.pool = nn.MaxPool2d(kernel_size=2, stride=1, ceil_mode=True)

    def forward(self, x: Tensor) -> Tensor:
        x = self.stem1(x)                                    # [B, mid, H/2, W/2]
        x = F.pad(x, (0, 1, 0, 1))                           # [B, mid, H/2+1, W/2+1]
        b = self.stem2a(x)                                   # [B, mid/2, H/2, W/2]
        b = self.stem2b(F.pad(b, (0, 1, 0, 1)))              # [B, mid, H/2, W/2]
        a = self.pool(x)                                     # [B, mid, H/2, W/2] (padded zeros take part)
        x = self.stem3(torch.cat([a, b], dim=1))             # [B, mid, H/4, W/4]
        return self.stem4(x)                                 # [B, out, H/4, W/4]


class HG_Block(nn.Module):
    """HG block: `layer_num` chained layers, concat of the input and every layer output, two 1x1
    aggregation ConvBNActs ('se' aggregation: cat -> out/2 -> out), optional identity residual."""

    def __init__(self, in_chs: int, mid_chs: int, out_chs: int, layer_num: int, kernel_size: int = 3,
                 residual: bool = False, light_block: bool = False, use_lab: bool = False):
        super().__init__()
        self.residual = residual
        layers: List[nn.Module] = []
        for i in range(layer_num):
            cin = in_chs if i == 0 else mid_chs
            if light_block:
                layers.append(LightConvBNAct(cin, mid_chs, kernel_size, use_lab=use_lab))
            else:
                layers.append(ConvBNAct(cin, mid_chs, kernel_size, use_lab=use_lab))
        self.layers = nn.ModuleList(layers)
        total_chs = in_chs + layer_num * mid_chs
        self.aggregation = nn.Sequential(ConvBNAct(total_chs, out_chs // 2, 1, use_lab=use_lab),
                                         ConvBNAct(out_chs // 2, out_chs, 1, use_lab=use_lab))

    def forward(self, x: Tensor) -> Tensor:
        identity = x
        outputs = [x]
        for layer in self.layers:
            x = layer(x)
            outputs.append(x)
        x = self.aggregation(torch.cat(outputs, dim=1))      # [B, out, h, w]
        return x + identity if self.residual else x


class HG_Stage(nn.Module):
    """Optional depthwise 3x3 stride-2 ConvBN downsample (no act/LAB), then `block_num` HG blocks
    (residual from the second block on)."""

    def __init__(self, in_chs: int, mid_chs: int, out_chs: int, block_num: int, layer_num: int,
                 downsample: bool = True, light_block: bool = False, kernel_size: int = 3,
                 use_lab: bool = False):
        super().__init__()
        if downsample:
            self.downsample: nn.Module = ConvBNAct(in_chs, in_chs, 3, stride=2, groups=in_chs,
                                                   use_act=False, use_lab=use_lab)
        else:
            self.downsample = nn.Identity()
        self.blocks = nn.Sequential(*[
            HG_Block(in_chs if i == 0 else out_chs, mid_chs, out_chs, layer_num, kernel_size=kernel_size,
                     residual=i != 0, light_block=light_block, use_lab=use_lab)
            for i in range(block_num)])

    def forward(self, x: Tensor) -> Tensor:
        return self.blocks(self.downsample(x))


# name -> stem channels and stage table (in, mid, out, blocks, downsample, light, kernel, layers)
_ARCH = {
    "B0": {
        "stem_channels": (3, 16, 16),
        "stages": (
            (16, 16, 64, 1, False, False, 3, 3),
            (64, 32, 256, 1, True, False, 3, 3),
            (256, 64, 512, 2, True, True, 5, 3),
            (512, 128, 1024, 1, True, True, 5, 3),
        ),
    },
}


class HGNetv2(nn.Module):
    """HGNetv2 with optional FSGM guidance between the stem and stage 0 (JFD3 backbone).

    Args:
        name: architecture (only "B0", the N-size model, is defined).
        use_lab: learnable affine blocks after every activated ConvBNAct.
        return_idx: stage indices whose outputs are returned, in order.
        use_guide: build guide_proj / guide (FSGM) / guide_proj_out; False = stock DEIM-N backbone.
        hpf_mode, hpf_temperature: FSGM high-pass filter options ("hard" = official).
    """

    def __init__(self, name: str = "B0", use_lab: bool = True, return_idx: Sequence[int] = (2, 3),
                 use_guide: bool = True, hpf_mode: str = "hard", hpf_temperature: float = 0.02):
        super().__init__()
        if name not in _ARCH:
            raise ValueError(f"unknown HGNetv2 variant {name!r}; defined: {sorted(_ARCH)}")
        arch = _ARCH[name]
        self.use_guide = use_guide
        self.return_idx = [int(i) for i in return_idx]
        if not self.return_idx or any(i < 0 or i >= len(arch["stages"]) for i in self.return_idx):
            raise ValueError(f"return_idx must pick stages 0..{len(arch['stages']) - 1}, got {return_idx}")
        in_chs, mid_chs, out_chs = arch["stem_channels"]
        self.stem = StemBlock(in_chs, mid_chs, out_chs, use_lab=use_lab)
        self.stages = nn.ModuleList([
            HG_Stage(cin, cmid, cout, blocks, layers, downsample=down, light_block=light, kernel_size=k,
                     use_lab=use_lab)
            for cin, cmid, cout, blocks, down, light, k, layers in arch["stages"]])
        if use_guide:
            dim = arch["stages"][0][0]                       # stage-0 input width (16 for B0)
            self.guide = FSGM(dim=dim, ctx_dim=dim, hpf_mode=hpf_mode, hpf_temperature=hpf_temperature)
            self.guide_proj = nn.Conv2d(3, dim, 1, bias=False)
            self.guide_proj_out = nn.Conv2d(dim, dim, 1, bias=False)

    def set_onnx_friendly(self, enabled: bool = True) -> None:
        """Selects the export-friendly paths of FSGM (see FSGM.set_onnx_friendly)."""
        if self.use_guide:
            self.guide.set_onnx_friendly(enabled)

    def forward(self, x: Tensor, prior: Optional[Tensor] = None,
                trace: Optional[Dict[str, Tensor]] = None) -> List[Tensor]:
        """x: restored image F5 [B, 3, H, W]; prior: structure prior F3 [B, 3, H/4, W/4].

        Returns the outputs of the stages in `return_idx` ([C4, C5] by default).
        """
        h, w = static_shape(x)[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"HGNetv2 needs H and W divisible by 32, got {(h, w)}")
        x = self.stem(x)                                     # [B, 16, H/4, W/4]
        if trace is not None:
            trace["backbone.stem"] = x.detach()
        if self.use_guide:
            if prior is None:
                raise ValueError("HGNetv2(use_guide=True) needs the structure prior F3")
            guide_in = self.guide_proj(prior)                # [B, 16, H/4, W/4]
            fsgm_out = self.guide(x, prior=guide_in, trace=trace)[0]
            x = self.guide_proj_out(fsgm_out)                # replaces the stem features
            if trace is not None:
                trace["backbone.guide_in"] = guide_in.detach()
                trace["backbone.fsgm"] = fsgm_out.detach()
                trace["backbone.guide_out"] = x.detach()
        trace_names = ("backbone.stage0", "backbone.stage1", "backbone.C4", "backbone.C5")
        outs: List[Tensor] = []
        for idx, stage in enumerate(self.stages):
            x = stage(x)
            if trace is not None and idx < len(trace_names):
                trace[trace_names[idx]] = x.detach()
            if idx in self.return_idx:
                outs.append(x)
        return outs


def build_hgnetv2(cfg: Optional[dict] = None) -> HGNetv2:
    """Factory: reads the HGNetv2 options from an optional config dict (defaults = JFD3-N)."""
    cfg = cfg or {}
    return HGNetv2(name=str(cfg.get("name", "B0")), use_lab=bool(cfg.get("use_lab", True)),
                   return_idx=tuple(cfg.get("return_idx", (2, 3))),
                   use_guide=bool(cfg.get("use_guide", True)),
                   hpf_mode=str(cfg.get("hpf_mode", "hard")),
                   hpf_temperature=float(cfg.get("hpf_temperature", 0.02)))
