"""FDD: the MIMO-UNet deblurring front end of JFD3 (spec §2.1).

A three-scale U-Net (full, 1/2, 1/4 resolution) with base channel 2 and two residual blocks per
encoder/decoder level. `one_forward` returns the six inner features of the official code:

    F0 = res1 [B, 2, H, W]        F3 = structure prior, 1/4-scale restored image [B, 3, H/4, W/4]
    F1 = res2 [B, 4, H/2, W/2]    F4 = 1/2-scale restored image [B, 3, H/2, W/2] (training only)
    F2 =      [B, 8, H/4, W/4]    F5 = restored image fed to the backbone [B, 3, H, W] (not clamped)

Submodule names reproduce the official `deblur.*` state_dict keys (Appendix A) when this module is
mounted as attribute `deblur`. The dual-branch (blur / clear) wrapper lives elsewhere.
"""
from typing import Dict, List, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import static_shape

__all__ = ["BasicConv", "ResBlock", "EBlock", "DBlock", "SCM", "FAM", "AFF", "MIMOUNet", "build_fdd"]


class BasicConv(nn.Module):
    """Conv (or 4x4 stride-2 transposed conv) with bias, optionally followed by ReLU.

    Stored as `main.0` (the conv) so the keys read `<name>.main.0.{weight,bias}`.
    """

    def __init__(self, in_channel: int, out_channel: int, kernel_size: int, stride: int = 1,
                 relu: bool = True, transpose: bool = False):
        super().__init__()
        if transpose:
            # pad k//2 - 1 = 1 for k=4, s=2: the output is exactly twice the input (spec §2.0)
            conv = nn.ConvTranspose2d(in_channel, out_channel, kernel_size, stride=stride,
                                      padding=kernel_size // 2 - 1, bias=True)
        else:
            conv = nn.Conv2d(in_channel, out_channel, kernel_size, stride=stride,
                             padding=kernel_size // 2, bias=True)
        layers: List[nn.Module] = [conv]
        if relu:
            layers.append(nn.ReLU(inplace=False))
        self.main = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.main(x)


class ResBlock(nn.Module):
    """x + Conv3x3(ReLU(Conv3x3(x)))."""

    def __init__(self, channel: int):
        super().__init__()
        self.main = nn.Sequential(BasicConv(channel, channel, 3, relu=True),
                                  BasicConv(channel, channel, 3, relu=False))

    def forward(self, x: Tensor) -> Tensor:
        return self.main(x) + x


class EBlock(nn.Module):
    """Encoder level: `num_res` ResBlocks at constant width (keys `layers.k`)."""

    def __init__(self, channel: int, num_res: int = 2):
        super().__init__()
        self.layers = nn.Sequential(*[ResBlock(channel) for _ in range(num_res)])

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)


class DBlock(EBlock):
    """Decoder level: same structure as EBlock (kept as its own type to mirror the official names)."""


class SCM(nn.Module):
    """Shallow convolutional module: lifts a down-scaled 3-channel image to `out_plane` channels.

    t = four BasicConvs (3x3, 1x1, 3x3, 1x1, all ReLU) ending at out_plane - 3 channels; the image
    itself is concatenated first so the output still "sees" the raw pixels; a final 1x1 mixes them.
    """

    def __init__(self, out_plane: int):
        super().__init__()
        self.main = nn.Sequential(
            BasicConv(3, out_plane // 4, 3, relu=True),
            BasicConv(out_plane // 4, out_plane // 2, 1, relu=True),
            BasicConv(out_plane // 2, out_plane // 2, 3, relu=True),
            BasicConv(out_plane // 2, out_plane - 3, 1, relu=True),
        )
        self.conv = BasicConv(out_plane, out_plane, 1, relu=False)

    def forward(self, x: Tensor) -> Tensor:
        # x: [B, 3, h, w] -> [B, out_plane, h, w]
        return self.conv(torch.cat([x, self.main(x)], dim=1))


class FAM(nn.Module):
    """Feature attention module: a + Conv3x3(a * b) (no ReLU)."""

    def __init__(self, channel: int):
        super().__init__()
        self.merge = BasicConv(channel, channel, 3, relu=False)

    def forward(self, a: Tensor, b: Tensor) -> Tensor:
        return a + self.merge(a * b)


class AFF(nn.Module):
    """Asymmetric feature fusion of the three encoder scales (already resized to one scale)."""

    def __init__(self, in_channel: int, out_channel: int):
        super().__init__()
        self.conv = nn.Sequential(BasicConv(in_channel, out_channel, 1, relu=True),
                                  BasicConv(out_channel, out_channel, 3, relu=False))

    def forward(self, u: Tensor, v: Tensor, w: Tensor) -> Tensor:
        return self.conv(torch.cat([u, v, w], dim=1))


def _half(x: Tensor) -> Tensor:
    # nearest x0.5: out[y, x] = in[2y, 2x] (no averaging, spec §2.0)
    return F.interpolate(x, scale_factor=0.5, mode="nearest")


def _double(x: Tensor) -> Tensor:
    # nearest x2: every pixel becomes a 2x2 block
    return F.interpolate(x, scale_factor=2.0, mode="nearest")


class MIMOUNet(nn.Module):
    """MIMO-UNet with `base_channel` width at full resolution (2 for JFD3-N, 9,081 parameters).

    Input sizes must be multiples of 4 (two stride-2 levels); in JFD3 they are multiples of 32.
    """

    def __init__(self, num_res: int = 2, base_channel: int = 2):
        super().__init__()
        c = base_channel
        # registration order = official state_dict order (Encoder, feat_extract, Decoder, ...)
        self.Encoder = nn.ModuleList([EBlock(c, num_res), EBlock(2 * c, num_res), EBlock(4 * c, num_res)])
        self.feat_extract = nn.ModuleList([
            BasicConv(3, c, 3, stride=1, relu=True),
            BasicConv(c, 2 * c, 3, stride=2, relu=True),
            BasicConv(2 * c, 4 * c, 3, stride=2, relu=True),
            BasicConv(4 * c, 2 * c, 4, stride=2, relu=True, transpose=True),
            BasicConv(2 * c, c, 4, stride=2, relu=True, transpose=True),
            BasicConv(c, 3, 3, stride=1, relu=False),
        ])
        self.Decoder = nn.ModuleList([DBlock(4 * c, num_res), DBlock(2 * c, num_res), DBlock(c, num_res)])
        self.Convs = nn.ModuleList([BasicConv(4 * c, 2 * c, 1, relu=True),
                                    BasicConv(2 * c, c, 1, relu=True)])
        self.ConvsOut = nn.ModuleList([BasicConv(4 * c, 3, 3, relu=False),
                                       BasicConv(2 * c, 3, 3, relu=False)])
        # AFF input = concat of all three encoder widths: c + 2c + 4c = 7c (14 for c = 2)
        self.AFFs = nn.ModuleList([AFF(7 * c, c), AFF(7 * c, 2 * c)])
        self.FAM1 = FAM(4 * c)
        self.SCM1 = SCM(4 * c)
        self.FAM2 = FAM(2 * c)
        self.SCM2 = SCM(2 * c)

    def one_forward(self, x: Tensor, trace: Optional[Dict[str, Tensor]] = None) -> List[Tensor]:
        """One deblurring pass; returns [F0, F1, F2, F3, F4, F5] (see module docstring)."""
        h, w = static_shape(x)[-2:]
        if h % 4 or w % 4:
            raise ValueError(f"MIMOUNet needs H and W divisible by 4, got {(h, w)}")
        x_2 = _half(x)                                   # [B, 3, H/2, W/2]
        x_4 = _half(x_2)                                 # [B, 3, H/4, W/4]
        z2 = self.SCM2(x_2)                              # [B, 2c, H/2, W/2]
        z4 = self.SCM1(x_4)                              # [B, 4c, H/4, W/4]

        res1 = self.Encoder[0](self.feat_extract[0](x))  # F0 [B, c, H, W]
        z = self.FAM2(self.feat_extract[1](res1), z2)    # [B, 2c, H/2, W/2]
        res2 = self.Encoder[1](z)                        # F1 [B, 2c, H/2, W/2]
        z = self.FAM1(self.feat_extract[2](res2), z4)    # [B, 4c, H/4, W/4]
        z = self.Encoder[2](z)                           # F2 [B, 4c, H/4, W/4]
        f0, f1, f2 = res1, res2, z

        # cross-scale fusion: every level sees all three encoder outputs at its own scale
        z12 = _half(res1)                                # [B, c, H/2, W/2]
        z21 = _double(res2)                              # [B, 2c, H, W]
        z42 = _double(z)                                 # [B, 4c, H/2, W/2]
        z41 = _double(z42)                               # [B, 4c, H, W]
        res2 = self.AFFs[1](z12, res2, z42)              # [B, 2c, H/2, W/2]
        res1 = self.AFFs[0](res1, z21, z41)              # [B, c, H, W]

        z = self.Decoder[0](z)                           # [B, 4c, H/4, W/4]
        f3 = self.ConvsOut[0](z) + x_4                   # F3 [B, 3, H/4, W/4], the structure prior
        z = self.feat_extract[3](z)                      # [B, 2c, H/2, W/2]

        z = self.Convs[0](torch.cat([z, res2], dim=1))   # [B, 2c, H/2, W/2]
        z = self.Decoder[1](z)
        f4 = self.ConvsOut[1](z) + x_2                   # F4 [B, 3, H/2, W/2]
        z = self.feat_extract[4](z)                      # [B, c, H, W]

        z = self.Convs[1](torch.cat([z, res1], dim=1))   # [B, c, H, W]
        z = self.Decoder[2](z)
        f5 = self.feat_extract[5](z) + x                 # F5 [B, 3, H, W]

        feats = [f0, f1, f2, f3, f4, f5]
        if trace is not None:
            for i, f in enumerate(feats):
                trace[f"fdd.F{i}"] = f.detach()
        return feats

    def forward(self, x: Tensor, trace: Optional[Dict[str, Tensor]] = None) -> List[Tensor]:
        return self.one_forward(x, trace=trace)


def build_fdd(cfg: Optional[dict] = None) -> MIMOUNet:
    """Factory: reads `num_res` and `base_channel` from an optional config dict."""
    cfg = cfg or {}
    return MIMOUNet(num_res=int(cfg.get("num_res", 2)), base_channel=int(cfg.get("base_channel", 2)))
