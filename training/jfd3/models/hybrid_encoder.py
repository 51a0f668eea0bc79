"""HybridEncoder (D-FINE version): AIFI on the coarsest level, then CCFF top-down / bottom-up fusion.

Implements jfd3_spec.md §2.5 (N config: 703,824 parameters). Keys match the official `encoder.*`
state_dict of Appendix A. For the N config with C4 [B,512,H/16,W/16] and C5 [B,1024,H/32,W/32]:

    S4 = input_proj.0(C4), S5 = input_proj.1(C5)                          # [B,128,h4,w4], [B,128,h5,w5]
    S5 = AIFI(S5)  (post-norm transformer layer, sin-cos position, §2.5.2)  # [B,128,h5,w5]
    Y5 = lateral_convs.0(S5)                                               # 1x1 conv+BN, no activation
    P4 = fpn_blocks.0(concat[up2(Y5), S4])                                 # RepNCSPELAN4 256 -> 128
    P5 = pan_blocks.0(concat[downsample_convs.0(P4), Y5])                  # SCDown then RepNCSPELAN4
    return [P4, P5]

Deploy form (§3): `convert_to_deploy()` folds BN into the convs of every ConvNormLayer_fuse and merges
each VGGBlock into a single 3x3 conv; the outputs are unchanged up to float rounding.
"""
import copy
import math
from collections import OrderedDict
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _make_activation(name: Optional[str]) -> nn.Module:
    """Activation by its config name. GELU is the exact erf form (nn.GELU default), as the spec requires."""
    if name is None:
        return nn.Identity()
    table = {"silu": nn.SiLU, "relu": nn.ReLU, "gelu": nn.GELU, "identity": nn.Identity}
    if name.lower() not in table:
        raise ValueError(f"unknown activation '{name}', expected one of {sorted(table)} or None")
    return table[name.lower()]()


def _fold_bn(weight: Tensor, norm: nn.BatchNorm2d) -> Tuple[Tensor, Tensor]:
    """Conv weight [Co, Ci/g, k, k] followed by inference-form BN -> equivalent (weight, bias).

    W' = W·γ/√(σ²+ε), b' = β − μ·γ/√(σ²+ε)  (spec §3).
    """
    std = (norm.running_var + norm.eps).sqrt()  # [Co]
    scale = norm.weight / std  # [Co]
    return weight * scale.reshape(-1, 1, 1, 1), norm.bias - norm.running_mean * scale


class ConvNormLayer(nn.Module):
    """conv (no bias) -> BN -> act. The branches of VGGBlock; it has no deploy form of its own because
    VGGBlock merges both branches at once (a per-branch fold would only be undone again)."""

    def __init__(self, ch_in: int, ch_out: int, kernel_size: int, stride: int, padding: int,
                 act: Optional[str] = None) -> None:
        super().__init__()
        self.conv = nn.Conv2d(ch_in, ch_out, kernel_size, stride, padding=padding, bias=False)
        self.norm = nn.BatchNorm2d(ch_out)
        self.act = _make_activation(act)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.norm(self.conv(x)))


class ConvNormLayer_fuse(nn.Module):
    """conv (no bias, pad (k−1)//2, groups g) -> BN -> act (Identity if act is None).

    Keys `conv.weight`, `norm.*`; after convert_to_deploy() `conv_bn_fused.{weight,bias}`.
    """

    def __init__(self, ch_in: int, ch_out: int, kernel_size: int, stride: int, g: int = 1,
                 act: Optional[str] = None) -> None:
        super().__init__()
        self.ch_in, self.ch_out = ch_in, ch_out
        self.kernel_size, self.stride, self.g = kernel_size, stride, g
        self.padding = (kernel_size - 1) // 2
        self.conv = nn.Conv2d(ch_in, ch_out, kernel_size, stride, padding=self.padding, groups=g, bias=False)
        self.norm = nn.BatchNorm2d(ch_out)
        self.act = _make_activation(act)

    def forward(self, x: Tensor) -> Tensor:
        if hasattr(self, "conv_bn_fused"):
            return self.act(self.conv_bn_fused(x))
        return self.act(self.norm(self.conv(x)))

    @torch.no_grad()
    def convert_to_deploy(self) -> None:
        if hasattr(self, "conv_bn_fused"):
            return
        weight, bias = _fold_bn(self.conv.weight, self.norm)
        fused = nn.Conv2d(self.ch_in, self.ch_out, self.kernel_size, self.stride, padding=self.padding,
                          groups=self.g, bias=True).to(weight.device, weight.dtype)
        fused.weight.copy_(weight)
        fused.bias.copy_(bias)
        del self.conv, self.norm
        self.conv_bn_fused = fused


class VGGBlock(nn.Module):
    """RepConv: act(BN(Conv3x3(x)) + BN(Conv1x1(x))). Keys `conv1.*` (3x3, pad 1) and `conv2.*` (1x1).

    Deploy form: one 3x3 conv with bias under `conv.*` — the 1x1 kernel, BN-folded, sits in the centre
    tap of the 3x3 kernel, which is exact because the 3x3 branch uses pad 1 and the 1x1 branch pad 0.
    """

    def __init__(self, ch_in: int, ch_out: int, act: Optional[str] = "silu") -> None:
        super().__init__()
        self.ch_in, self.ch_out = ch_in, ch_out
        self.conv1 = ConvNormLayer(ch_in, ch_out, 3, 1, padding=1)
        self.conv2 = ConvNormLayer(ch_in, ch_out, 1, 1, padding=0)
        self.act = _make_activation(act)

    def forward(self, x: Tensor) -> Tensor:
        if hasattr(self, "conv"):
            return self.act(self.conv(x))
        return self.act(self.conv1(x) + self.conv2(x))

    @torch.no_grad()
    def convert_to_deploy(self) -> None:
        if hasattr(self, "conv"):
            return
        w3, b3 = _fold_bn(self.conv1.conv.weight, self.conv1.norm)  # [Co, Ci, 3, 3]
        w1, b1 = _fold_bn(self.conv2.conv.weight, self.conv2.norm)  # [Co, Ci, 1, 1]
        merged = nn.Conv2d(self.ch_in, self.ch_out, 3, 1, padding=1, bias=True).to(w3.device, w3.dtype)
        merged.weight.copy_(w3 + F.pad(w1, [1, 1, 1, 1]))
        merged.bias.copy_(b3 + b1)
        del self.conv1, self.conv2
        self.conv = merged


class CSPLayer(nn.Module):
    """out = conv3(bottlenecks(conv1(x)) + conv2(x)); conv3 is Identity when hidden == out (always in N)."""

    def __init__(self, in_channels: int, out_channels: int, num_blocks: int = 3, expansion: float = 1.0,
                 act: str = "silu") -> None:
        super().__init__()
        hidden = int(out_channels * expansion)
        self.conv1 = ConvNormLayer_fuse(in_channels, hidden, 1, 1, act=act)
        self.conv2 = ConvNormLayer_fuse(in_channels, hidden, 1, 1, act=act)
        self.bottlenecks = nn.Sequential(*[VGGBlock(hidden, hidden, act=act) for _ in range(num_blocks)])
        self.conv3 = (nn.Identity() if hidden == out_channels
                      else ConvNormLayer_fuse(hidden, out_channels, 1, 1, act=act))

    def forward(self, x: Tensor) -> Tensor:
        return self.conv3(self.bottlenecks(self.conv1(x)) + self.conv2(x))


class RepNCSPELAN4(nn.Module):
    """GELAN block: split cv1(x) in two halves, chain two (CSPLayer -> 3x3) stages on the second half and
    fuse all four pieces with a 1x1 conv. N: c1=256, c2=128, c3=256, c4=21, n=2 (cv4 sees 298 channels)."""

    def __init__(self, c1: int, c2: int, c3: int, c4: int, n: int = 3, act: str = "silu") -> None:
        super().__init__()
        self.c = c3 // 2
        self.cv1 = ConvNormLayer_fuse(c1, c3, 1, 1, act=act)
        self.cv2 = nn.Sequential(CSPLayer(c3 // 2, c4, n, 1.0, act=act), ConvNormLayer_fuse(c4, c4, 3, 1, act=act))
        self.cv3 = nn.Sequential(CSPLayer(c4, c4, n, 1.0, act=act), ConvNormLayer_fuse(c4, c4, 3, 1, act=act))
        self.cv4 = ConvNormLayer_fuse(c3 + 2 * c4, c2, 1, 1, act=act)

    def forward(self, x: Tensor) -> Tensor:
        y0, y1 = self.cv1(x).split((self.c, self.c), dim=1)  # [B, c3/2, h, w] each
        y2 = self.cv2(y1)  # [B, c4, h, w]
        y3 = self.cv3(y2)  # [B, c4, h, w]
        return self.cv4(torch.cat([y0, y1, y2, y3], dim=1))  # [B, c2, h, w]


class SCDown(nn.Module):
    """Spatial-channel downsampling: 1x1 conv+BN then depthwise kxk stride-s conv+BN, neither activated."""

    def __init__(self, c1: int, c2: int, k: int, s: int) -> None:
        super().__init__()
        self.cv1 = ConvNormLayer_fuse(c1, c2, 1, 1)
        self.cv2 = ConvNormLayer_fuse(c2, c2, k, s, g=c2)

    def forward(self, x: Tensor) -> Tensor:
        return self.cv2(self.cv1(x))


class TransformerEncoderLayer(nn.Module):
    """Post-norm transformer layer of AIFI (spec §2.5.1 step 2):
    t = LN1(t + MHA(t+pos, t+pos, t)); t = LN2(t + Linear2(act(Linear1(t)))), act = exact GELU."""

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int = 2048, dropout: float = 0.0,
                 activation: str = "gelu") -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.activation = _make_activation(activation)

    def forward(self, src: Tensor, pos_embed: Optional[Tensor] = None) -> Tensor:
        # src: [B, N, D], pos_embed: [1, N, D]; the position enters queries and keys, never the values.
        q = k = src if pos_embed is None else src + pos_embed
        attn, _ = self.self_attn(q, k, value=src, need_weights=False)
        src = self.norm1(src + self.dropout1(attn))
        ffn = self.linear2(self.dropout(self.activation(self.linear1(src))))
        return self.norm2(src + self.dropout2(ffn))


class TransformerEncoder(nn.Module):
    """A stack of identical encoder layers (keys `layers.i.*`); N uses one layer and no final norm."""

    def __init__(self, encoder_layer: TransformerEncoderLayer, num_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList([copy.deepcopy(encoder_layer) for _ in range(num_layers)])

    def forward(self, src: Tensor, pos_embed: Optional[Tensor] = None) -> Tensor:
        for layer in self.layers:
            src = layer(src, pos_embed=pos_embed)
        return src


def build_2d_sincos_position_embedding(h: int, w: int, embed_dim: int = 256,
                                       temperature: float = 10000.0) -> Tensor:
    """AIFI position embedding for an h x w map, tokens in row-major order n = y·w + x -> [1, h·w, D].

    pos[n] = [sin(y·ω), cos(y·ω), sin(x·ω), cos(x·ω)], ω_k = temperature^(−k/(D/4)) (spec §2.5.2). The
    official function substitutes (floor(n/h), n mod h) for (y, x), which is the same thing for square maps
    (the only ones upstream trained on) and a scrambled assignment otherwise; §5 item 19 recommends (y, x).
    """
    if embed_dim % 4 != 0:
        raise ValueError(f"embed_dim must be divisible by 4 for the 2-D sin-cos embedding, got {embed_dim}")
    pos_dim = embed_dim // 4
    omega = 1.0 / temperature ** (torch.arange(pos_dim, dtype=torch.float32) / pos_dim)  # [D/4]
    grid_y, grid_x = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                                    torch.arange(w, dtype=torch.float32), indexing="ij")  # [h, w] each
    out_y = grid_y.flatten()[:, None] * omega[None, :]  # [h·w, D/4]
    out_x = grid_x.flatten()[:, None] * omega[None, :]  # [h·w, D/4]
    return torch.cat([out_y.sin(), out_y.cos(), out_x.sin(), out_x.cos()], dim=1)[None]  # [1, h·w, D]


class HybridEncoder(nn.Module):
    """D-FINE hybrid encoder; the defaults are the JFD3-N / DEIM-N configuration (spec §0, §2.5).

    forward(feats=[C4, C5]) -> [P4, P5], each [B, hidden_dim, h_l, w_l]. `eval_spatial_size` is accepted
    for config compatibility only: the position embedding is always computed for the actual map size
    (cached per size), which equals the official precomputed one at that size.
    """

    def __init__(self, in_channels: Sequence[int] = (512, 1024), feat_strides: Sequence[int] = (16, 32),
                 hidden_dim: int = 128, nhead: int = 8, dim_feedforward: int = 512, dropout: float = 0.0,
                 enc_act: str = "gelu", use_encoder_idx: Sequence[int] = (1,), num_encoder_layers: int = 1,
                 pe_temperature: float = 10000.0, expansion: float = 0.34, depth_mult: float = 0.5,
                 act: str = "silu", eval_spatial_size: Optional[Tuple[int, int]] = (640, 640)) -> None:
        super().__init__()
        self.in_channels = list(in_channels)
        self.feat_strides = list(feat_strides)
        self.hidden_dim = hidden_dim
        self.use_encoder_idx = list(use_encoder_idx)
        self.num_encoder_layers = num_encoder_layers
        self.pe_temperature = pe_temperature
        self.eval_spatial_size = eval_spatial_size
        self.out_channels = [hidden_dim] * len(self.in_channels)
        self.out_strides = self.feat_strides
        num_levels = len(self.in_channels)

        self.input_proj = nn.ModuleList([
            nn.Sequential(OrderedDict([("conv", nn.Conv2d(c, hidden_dim, 1, bias=False)),
                                       ("norm", nn.BatchNorm2d(hidden_dim))]))
            for c in self.in_channels])

        layer = TransformerEncoderLayer(hidden_dim, nhead, dim_feedforward, dropout, enc_act)
        self.encoder = nn.ModuleList([TransformerEncoder(copy.deepcopy(layer), num_encoder_layers)
                                      for _ in self.use_encoder_idx])

        # N: c4 = round(0.34·128 // 2) = 21, n = round(3·0.5) = 2 (spec §2.5).
        c4 = round(expansion * hidden_dim // 2)
        n = round(3 * depth_mult)
        self.lateral_convs = nn.ModuleList()
        self.fpn_blocks = nn.ModuleList()
        for _ in range(num_levels - 1):
            self.lateral_convs.append(ConvNormLayer_fuse(hidden_dim, hidden_dim, 1, 1))
            self.fpn_blocks.append(RepNCSPELAN4(2 * hidden_dim, hidden_dim, 2 * hidden_dim, c4, n, act=act))
        self.downsample_convs = nn.ModuleList()
        self.pan_blocks = nn.ModuleList()
        for _ in range(num_levels - 1):
            # The extra Sequential reproduces the official key `downsample_convs.0.0.*`.
            self.downsample_convs.append(nn.Sequential(SCDown(hidden_dim, hidden_dim, 3, 2)))
            self.pan_blocks.append(RepNCSPELAN4(2 * hidden_dim, hidden_dim, 2 * hidden_dim, c4, n, act=act))

        # Not a buffer: the embedding is a deterministic function of the size and absent from checkpoints.
        self._pos_cache: Dict[Tuple[int, int, torch.device, torch.dtype], Tensor] = {}

    def position_embedding(self, h: int, w: int, device: torch.device, dtype: torch.dtype) -> Tensor:
        """[1, h·w, hidden_dim] for an h x w map, computed once per (size, device, dtype)."""
        key = (h, w, device, dtype)
        if key not in self._pos_cache:
            pos = build_2d_sincos_position_embedding(h, w, self.hidden_dim, self.pe_temperature)
            self._pos_cache[key] = pos.to(device=device, dtype=dtype)
        return self._pos_cache[key]

    def _level_name(self, level: int) -> str:
        # Trace names follow the pyramid level: stride 16 -> "4", stride 32 -> "5".
        return str(int(round(math.log2(self.feat_strides[level]))))

    def forward(self, feats: List[Tensor], trace: Optional[Dict[str, Tensor]] = None) -> List[Tensor]:
        if len(feats) != len(self.in_channels):
            raise ValueError(f"HybridEncoder expects {len(self.in_channels)} feature maps, got {len(feats)}")
        proj = [self.input_proj[i](f) for i, f in enumerate(feats)]  # [B, D, h_l, w_l] per level
        if trace is not None:
            for i, p in enumerate(proj):
                trace[f"enc.S{self._level_name(i)}"] = p.detach()

        for i, level in enumerate(self.use_encoder_idx):
            b, d, h, w = proj[level].shape
            tokens = proj[level].flatten(2).permute(0, 2, 1)  # [B, h·w, D], row-major
            pos = self.position_embedding(h, w, tokens.device, tokens.dtype)  # [1, h·w, D]
            tokens = self.encoder[i](tokens, pos_embed=pos)  # [B, h·w, D]
            proj[level] = tokens.permute(0, 2, 1).reshape(b, d, h, w).contiguous()
            if trace is not None:
                trace["enc.aifi"] = proj[level].detach()

        # Top-down: inner[0] always holds the current coarsest fused map; the lateral output replaces the
        # coarser entry because the bottom-up path consumes the lateral output, not the AIFI output.
        num_levels = len(self.in_channels)
        inner = [proj[-1]]
        for idx in range(num_levels - 1, 0, -1):
            k = num_levels - 1 - idx
            high = self.lateral_convs[k](inner[0])  # [B, D, h_idx, w_idx]
            inner[0] = high
            up = F.interpolate(high, scale_factor=2.0, mode="nearest")  # [B, D, h_{idx-1}, w_{idx-1}]
            inner.insert(0, self.fpn_blocks[k](torch.cat([up, proj[idx - 1]], dim=1)))

        # Bottom-up.
        outs = [inner[0]]
        for idx in range(num_levels - 1):
            down = self.downsample_convs[idx](outs[-1])  # [B, D, h_{idx+1}, w_{idx+1}]
            outs.append(self.pan_blocks[idx](torch.cat([down, inner[idx + 1]], dim=1)))

        if trace is not None:
            for i, o in enumerate(outs):
                trace[f"enc.P{self._level_name(i)}"] = o.detach()
        return outs

    def convert_to_deploy(self) -> None:
        """Fold BN / merge RepConv branches everywhere (spec §3). Irreversible; call on an eval copy."""
        # Collect first: converting deletes submodules, which must not happen while iterating modules().
        targets = [m for m in self.modules() if m is not self and hasattr(m, "convert_to_deploy")]
        for m in targets:
            m.convert_to_deploy()


def build_hybrid_encoder(cfg: dict) -> HybridEncoder:
    """HybridEncoder from a config mapping (keys = constructor argument names; missing keys -> N defaults)."""
    return HybridEncoder(**cfg)
