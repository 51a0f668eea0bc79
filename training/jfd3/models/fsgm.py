"""FSGM: frequency structure guidance module of JFD3 (spec §2.3, §2.0).

FSGM(x = stem output [B, 16, h, w], prior = guide_proj(F3) [B, 16, h, w]) with h, w = H/4, W/4:

    lepe    = BN(DilatedReparamBlock_7x7(x))                                   # §2.3.1
    hf      = HPF(prior)                 (high-pass in the 2-D frequency domain, §2.3.2)
    key_map = SCA(hf) + CDSA(hf)
    q       = 0.5 * BN(Conv1x1_16->8(x))                                       # [B, 8, h, w]
    k       = BN(Conv1x1_16->8(AdaptiveAvgPool7(key_map)))                     # [B, 8, 7, 7]
    s[g,n,l]= sum_c q[2g+c, n] * k[2g+c, l]         (G = 4 groups of 2 channels, 49 cells l)
    L       = weight_proj(s)                        (1x1 conv 49 -> 25 + 49 window logits)
    attn_m  = softmax(L_m + RPB_m)                  (5x5 window, then 7x7 window)
    out     = NA-AV(attn_m, x[8m:8m+8])             (values are the raw stem output)
    FSGM    = BN(Conv1x1(out)) + lepe               (no residual from x; returns (FSGM, None))

Neighbourhood attention (NATTEN `na2d_av` semantics: windows shifted inwards at the borders) and its
relative position bias are implemented natively with cached gather indices. Every forward op exports
with torch.onnx.export (opset 16) once `set_onnx_friendly()` switched the HPF to its DFT-matmul path
and the 7x7 pooling to its matmul form.

The module also carries the ContMix submodules that the official FSGM constructs but never runs
(dwconv1, norm1, fusion, se_layer, gate, proj, dwconv2, norm2, mlp: 8,080 parameters) so that official
checkpoints load strictly; their forwards are implemented but FSGM.forward never calls them.
"""
import math
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import AdaptiveAvgPool2dExportable, fuse_conv_bn, static_shape, untraced

__all__ = [
    "fftfreq", "frequency_radius", "LearnableHighPassFilter2D", "SCA", "CDSA", "FRM",
    "DilatedReparamBlock", "na_window_start", "na2d_av", "na2d_rpb", "LayerNorm2d", "GRN",
    "ResDWConv", "SEModule", "FSGM", "build_fsgm",
]


# ----------------------------------------------------------------------------------------------------
# High-pass filter (spec §2.3.2)
# ----------------------------------------------------------------------------------------------------

def fftfreq(n: int) -> Tensor:
    """float32 sample frequencies, bit-identical to `torch.fft.fftfreq(n)`.

    k/n for k < ceil(n/2), (k - n)/n otherwise, computed as float32(k) * float32(1/n) like torch does.
    Written with arange so that building it never needs an FFT op (not exportable to ONNX).
    """
    k = torch.arange(n, dtype=torch.int64)
    k = torch.where(k < (n + 1) // 2, k, k - n)
    return k.to(torch.float32) * (1.0 / n)


def frequency_radius(height: int, width: int) -> Tensor:
    """r[ky, kx] = sqrt(fy^2 + fx^2) in float32, [height, width]: the official `freq_radius` map."""
    fy = fftfreq(height)[:, None]                                    # [H, 1]
    fx = fftfreq(width)[None, :]                                     # [1, W]
    return torch.sqrt(fx ** 2 + fy ** 2)                             # [H, W]


def _dft_matrices(n: int, start: int, stop: int) -> Tuple[Tensor, Tensor]:
    """cos / sin of the DFT phase 2*pi*k*t/n for rows k in [start, stop), t in [0, n): [stop-start, n].

    E_n[k, t] = exp(-2*pi*i*k*t/n) = cos - i*sin. The phase is reduced mod n in integers and the
    trigonometry done in float64, so the float32 matrices are correctly rounded.
    """
    k = torch.arange(start, stop, dtype=torch.int64)[:, None]
    t = torch.arange(n, dtype=torch.int64)[None, :]
    phase = (k * t % n).to(torch.float64) * (2.0 * math.pi / n)
    return torch.cos(phase), torch.sin(phase)


class LearnableHighPassFilter2D(nn.Module):
    """Per-channel ideal high-pass filter in the orthonormal 2-D DFT domain (`frm.HPF`).

        HF = Re(IDFT2(M * DFT2(x))),  M[ky, kx] = mask(r[ky, kx], sigmoid(cutoff))

    mode="hard" (official): M = 1[r >= sigmoid(cutoff)]. The comparison has no gradient, so `cutoff`
        never learns (spec §5 item 7); use this to reproduce official weights.
    mode="soft" (our variant): M = sigmoid((r - sigmoid(cutoff)) / temperature), a smooth step of
        width ~temperature in normalised frequency (r is in [0, 0.71]); cutoff receives a gradient.
        As temperature -> 0 it tends to the hard mask (up to the r == threshold bins, which get 0.5).

    The radius map is built from the runtime (H, W) of the input, so any size works; the
    `freq_radius` buffer is the 160x160 map of the official model, kept only for strict loading.

    Two equivalent computation paths, chosen by `self.use_dft_matmul`:
      False: torch.fft.fft2 / ifft2 (norm="ortho"), the official computation;
      True:  an exact band-limited real DFT with plain matmuls (spec §2.3.2 option (b)): only the
             contiguous row range Ky and column range Kx that contain passing bins are transformed
             (41 of 160 for the trained cutoff), complex products are spelled out with cos/sin
             matrices. This is the ONNX export path (torch.fft does not export in torch 1.13).
             In soft mode every bin passes with some weight, so the band is the full spectrum.
    """

    def __init__(self, height: int = 160, width: int = 160, init_cutoff: float = 0.5,
                 mode: str = "hard", temperature: float = 0.02):
        super().__init__()
        if mode not in ("hard", "soft"):
            raise ValueError(f"HPF mode must be 'hard' or 'soft', got {mode!r}")
        if mode == "soft" and not temperature > 0:
            raise ValueError(f"soft HPF needs temperature > 0, got {temperature}")
        self.mode = mode
        self.temperature = float(temperature)
        self.use_dft_matmul = False
        self.cutoff = nn.Parameter(torch.tensor(float(init_cutoff)))  # 0-dim, as in the checkpoint
        # the official buffer, built the official way; runtime maps come from frequency_radius()
        fy = torch.fft.fftfreq(height, dtype=torch.float32)[:, None]
        fx = torch.fft.fftfreq(width, dtype=torch.float32)[None, :]
        self.register_buffer("freq_radius", torch.sqrt(fx ** 2 + fy ** 2))  # [160, 160]
        self._radius_cache: Dict[Tuple[int, int, torch.device], Tensor] = {}
        self._band_cache: Dict[tuple, Tuple[int, int, int, int]] = {}
        self._dft_cache: Dict[tuple, Tuple[Tensor, ...]] = {}

    def radius(self, height: int, width: int, device: torch.device) -> Tensor:
        """Cached runtime radius map [H, W] (float32) on `device`."""
        key = (height, width, device)
        if key not in self._radius_cache:
            with untraced():
                self._radius_cache[key] = frequency_radius(height, width).to(device)
        return self._radius_cache[key]

    def mask(self, radius: Tensor) -> Tensor:
        """Frequency mask for a radius map (any shape), float32, differentiable in soft mode."""
        threshold = torch.sigmoid(self.cutoff)
        if self.mode == "hard":
            return (radius >= threshold).to(radius.dtype)
        return torch.sigmoid((radius - threshold) / self.temperature)

    def band(self, height: int, width: int, device: torch.device) -> Tuple[int, int, int, int]:
        """(ky0, ky1, kx0, kx1): half-open row/column ranges that hold every passing bin.

        Passing rows are those with |fy| above some value, i.e. a contiguous range around n/2, so a
        [min, max] range loses nothing (bins inside it that fail the test are zeroed by the mask).
        Depends on the current cutoff value, read in Python (it is a shape choice).
        """
        if self.mode == "soft":
            return 0, height, 0, width
        with untraced():
            threshold = torch.sigmoid(self.cutoff.detach())
            key = (height, width, float(threshold))
            if key not in self._band_cache:
                passing = self.radius(height, width, device) >= threshold.to(device)  # [H, W]
                rows = torch.nonzero(passing.any(dim=1)).flatten().tolist()
                cols = torch.nonzero(passing.any(dim=0)).flatten().tolist()
                if not rows:                    # nothing passes: an empty band, HF = 0
                    self._band_cache[key] = (0, 0, 0, 0)
                else:
                    self._band_cache[key] = (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1)
        return self._band_cache[key]

    def _dft(self, height: int, width: int, band: Tuple[int, int, int, int], device: torch.device,
             dtype: torch.dtype) -> Tuple[Tensor, ...]:
        key = (height, width, band, device, dtype)
        if key not in self._dft_cache:
            ky0, ky1, kx0, kx1 = band
            with untraced():
                ch, sh = _dft_matrices(height, ky0, ky1)             # [ny, H]
                cw, sw = _dft_matrices(width, kx0, kx1)              # [nx, W]
                # the inverse carries the whole 1/(H*W) of the two orthonormal transforms
                inv = 1.0 / (height * width)
                mats = (ch, sh, cw.t(), sw.t(), ch.t(), sh.t(), cw * inv, sw * inv)
                self._dft_cache[key] = tuple(m.contiguous().to(device=device, dtype=dtype) for m in mats)
        return self._dft_cache[key]

    def _forward_fft(self, x: Tensor) -> Tensor:
        h, w = static_shape(x)[-2:]
        m = self.mask(self.radius(h, w, x.device)).to(x.dtype)     # [H, W]
        spectrum = torch.fft.fft2(x, norm="ortho")                   # [B, C, H, W] complex
        return torch.fft.ifft2(spectrum * m, norm="ortho").real      # [B, C, H, W]

    def _forward_matmul(self, x: Tensor) -> Tensor:
        h, w = static_shape(x)[-2:]
        band = self.band(h, w, x.device)
        ky0, ky1, kx0, kx1 = band
        if ky1 == ky0:
            return x * 0.0
        ch, sh, cw_t, sw_t, ch_t, sh_t, cw_inv, sw_inv = self._dft(h, w, band, x.device, x.dtype)
        m = self.mask(self.radius(h, w, x.device)[ky0:ky1, kx0:kx1]).to(x.dtype)  # [ny, nx]
        # forward: A = E_H[Ky] x E_W[Kx]^T, with E = cos - i sin
        pr = torch.matmul(ch, x)                                     # [B, C, ny, W]
        pi = -torch.matmul(sh, x)                                    # [B, C, ny, W]
        ar = torch.matmul(pr, cw_t) + torch.matmul(pi, sw_t)         # [B, C, ny, nx]
        ai = torch.matmul(pi, cw_t) - torch.matmul(pr, sw_t)         # [B, C, ny, nx]
        br, bi = ar * m, ai * m
        # inverse: Re(E_H[Ky]^H B conj(E_W[Kx])) / (H W), E^H = cos^T + i sin^T
        qr = torch.matmul(ch_t, br) - torch.matmul(sh_t, bi)         # [B, C, H, nx]
        qi = torch.matmul(ch_t, bi) + torch.matmul(sh_t, br)         # [B, C, H, nx]
        return torch.matmul(qr, cw_inv) - torch.matmul(qi, sw_inv)   # [B, C, H, W]

    def forward(self, x: Tensor) -> Tensor:
        # x: [B, C, H, W] -> [B, C, H, W]
        dtype = x.dtype
        if dtype in (torch.float16, torch.bfloat16):
            x = x.float()               # FFT / long DFT sums want float32 accumulation
        # torch.fft has no ONNX export (torch 1.13), so export always takes the matmul path
        use_matmul = self.use_dft_matmul or torch.onnx.is_in_onnx_export()
        out = self._forward_matmul(x) if use_matmul else self._forward_fft(x)
        return out.to(dtype)

    def extra_repr(self) -> str:
        soft = f", temperature={self.temperature}" if self.mode == "soft" else ""
        return f"mode={self.mode}{soft}, use_dft_matmul={self.use_dft_matmul}"


class SCA(nn.Module):
    """Spatial-aware channel attention: x * sigmoid(deconv4x4s4(dwconv4x4s4(x))).

    Needs H and W divisible by 4 (the 4x4/stride-4 pair must return to the input size).
    """

    def __init__(self, in_channels: int):
        super().__init__()
        self.convpool = nn.Conv2d(in_channels, in_channels, 4, stride=4, groups=in_channels, bias=True)
        self.deconv = nn.ConvTranspose2d(in_channels, in_channels, 4, stride=4, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        pooled = self.convpool(x)                                    # [B, C, H/4, W/4]
        return x * torch.sigmoid(self.deconv(pooled))                # [B, C, H, W]


class CDSA(nn.Module):
    """Channel-modulated spatial attention: x * sigmoid(pwconv2(BN(pwconv1(x)))), no activation between."""

    def __init__(self, in_channels: int, reduction: int = 4):
        super().__init__()
        hidden = in_channels // reduction
        # bn is registered first: that is its position in the official state_dict
        self.bn = nn.BatchNorm2d(hidden, eps=1e-5, momentum=0.1)
        self.pwconv1 = nn.Conv2d(in_channels, hidden, 1, bias=True)
        self.pwconv2 = nn.Conv2d(hidden, in_channels, 1, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        w = torch.sigmoid(self.pwconv2(self.bn(self.pwconv1(x))))    # [B, C, H, W]
        return x * w


class FRM(nn.Module):
    """Frequency refinement of the prior: key_map = SCA(HPF(x)) + CDSA(HPF(x))."""

    def __init__(self, channel: int = 16, height: int = 160, width: int = 160,
                 hpf_mode: str = "hard", hpf_temperature: float = 0.02):
        super().__init__()
        self.HPF = LearnableHighPassFilter2D(height, width, mode=hpf_mode, temperature=hpf_temperature)
        self.ca = SCA(channel)
        self.sa = CDSA(channel, reduction=4)

    def forward(self, x: Tensor, trace: Optional[Dict[str, Tensor]] = None) -> Tensor:
        hf = self.HPF(x)                                             # [B, C, H, W]
        if trace is not None:
            trace["fsgm.hf"] = hf.detach()
        return self.ca(hf) + self.sa(hf)


# ----------------------------------------------------------------------------------------------------
# LePE branch (spec §2.3.1)
# ----------------------------------------------------------------------------------------------------

class DilatedReparamBlock(nn.Module):
    """UniRepLKNet dilated reparam block: depthwise KxK + BN plus parallel dilated depthwise branches.

        y = BN_0(dw_KxK(x)) + sum_i BN_i(dw_{k_i}, dilation r_i (x))

    For K = 7 the branches are (k, r) = (5,1), (3,1), (3,2), (3,3) (each keeps the size: pad r(k-1)/2).
    `convert_to_deploy()` folds every BN into its kernel, re-writes each dilated kernel as a dense one
    (zeros between the taps), centres it in KxK and sums: one depthwise KxK conv with bias (spec §3).
    """

    _BRANCHES = {5: ((3, 1), (3, 2)), 7: ((5, 1), (3, 1), (3, 2), (3, 3))}

    def __init__(self, channels: int, kernel_size: int = 7):
        super().__init__()
        if kernel_size not in self._BRANCHES:
            raise ValueError(f"DilatedReparamBlock supports kernel_size {sorted(self._BRANCHES)}, "
                             f"got {kernel_size}")
        self.channels = channels
        self.kernel_size = kernel_size
        self.branches: Sequence[Tuple[int, int]] = self._BRANCHES[kernel_size]
        self.deploy = False
        self.lk_origin = nn.Conv2d(channels, channels, kernel_size, padding=kernel_size // 2,
                                   groups=channels, bias=False)
        self.origin_bn = nn.BatchNorm2d(channels)
        for k, r in self.branches:
            setattr(self, f"dil_conv_k{k}_{r}",
                    nn.Conv2d(channels, channels, k, padding=r * (k - 1) // 2, dilation=r,
                              groups=channels, bias=False))
            setattr(self, f"dil_bn_k{k}_{r}", nn.BatchNorm2d(channels))

    def forward(self, x: Tensor) -> Tensor:
        # x: [B, C, H, W] -> [B, C, H, W]
        if self.deploy:
            return self.lk_origin(x)
        out = self.origin_bn(self.lk_origin(x))
        for k, r in self.branches:
            conv = getattr(self, f"dil_conv_k{k}_{r}")
            bn = getattr(self, f"dil_bn_k{k}_{r}")
            out = out + bn(conv(x))
        return out

    @torch.no_grad()
    def merged_kernel(self) -> Tuple[Tensor, Tensor]:
        """(weight [C, 1, K, K], bias [C]) of the single conv equal to the block in eval mode."""
        weight, bias = fuse_conv_bn(self.lk_origin.weight, None, self.origin_bn)
        for k, r in self.branches:
            w_b, b_b = fuse_conv_bn(getattr(self, f"dil_conv_k{k}_{r}").weight, None,
                                    getattr(self, f"dil_bn_k{k}_{r}"))
            span = r * (k - 1) + 1                                   # dense size of the dilated kernel
            dense = w_b.new_zeros(w_b.shape[0], 1, span, span)
            dense[:, :, ::r, ::r] = w_b
            pad = self.kernel_size // 2 - span // 2
            weight = weight + F.pad(dense, [pad, pad, pad, pad])
            bias = bias + b_b
        return weight, bias

    @torch.no_grad()
    def convert_to_deploy(self) -> None:
        """Replaces all branches by one depthwise KxK conv with bias (uses BN running statistics)."""
        if self.deploy:
            return
        weight, bias = self.merged_kernel()
        merged = nn.Conv2d(self.channels, self.channels, self.kernel_size, padding=self.kernel_size // 2,
                           groups=self.channels, bias=True).to(device=weight.device, dtype=weight.dtype)
        merged.weight.copy_(weight)
        merged.bias.copy_(bias)
        self.lk_origin = merged
        del self.origin_bn
        for k, r in self.branches:
            delattr(self, f"dil_conv_k{k}_{r}")
            delattr(self, f"dil_bn_k{k}_{r}")
        self.deploy = True


# ----------------------------------------------------------------------------------------------------
# Neighbourhood attention (spec §2.0)
# ----------------------------------------------------------------------------------------------------

_NA_CACHE: Dict[tuple, Tensor] = {}


def na_window_start(length: int, kernel_size: int) -> Tensor:
    """First key index of each query's window along one axis: clamp(i - (K-1)/2, 0, length - K)."""
    ns = (kernel_size - 1) // 2
    return torch.clamp(torch.arange(length) - ns, 0, length - kernel_size)


def _na_indices(height: int, width: int, kernel_size: int, device: torch.device) -> Tuple[Tensor, Tensor]:
    """Cached (value gather index [H*W*K*K], rpb gather index [H*W*K*K]) for one map size."""
    key = (height, width, kernel_size, device)
    if key not in _NA_CACHE:
        with untraced():
            k = kernel_size
            offs = torch.arange(k)
            rows = na_window_start(height, k)[:, None] + offs[None, :]    # [H, K] key rows si + a
            cols = na_window_start(width, k)[:, None] + offs[None, :]     # [W, K] key cols sj + b
            # value index: (si + a) * W + (sj + b), laid out [i, j, a, b]
            value_idx = rows[:, None, :, None] * width + cols[None, :, None, :]   # [H, W, K, K]
            # rpb index into the flattened [2K-1, 2K-1] table: (K-1 + si+a - i, K-1 + sj+b - j)
            dr = (k - 1) + rows - torch.arange(height)[:, None]                # [H, K]
            dc = (k - 1) + cols - torch.arange(width)[:, None]                 # [W, K]
            rpb_idx = dr[:, None, :, None] * (2 * k - 1) + dc[None, :, None, :]  # [H, W, K, K]
            _NA_CACHE[key] = (value_idx.reshape(-1).to(device), rpb_idx.reshape(-1).to(device))
    return _NA_CACHE[key]


def na2d_av(attn: Tensor, value: Tensor, kernel_size: int) -> Tensor:
    """Neighbourhood attention AV (NATTEN `na2d_av`, dilation 1, heads-first layout).

    attn: [B, G, H, W, K*K] (weight a*K+b <-> key (si+a, sj+b)), value: [B, G, H, W, D]
    returns [B, G, H, W, D] with out[i, j] = sum_ab attn[i, j, a*K+b] * value[si+a, sj+b].
    Windows are shifted inwards at the borders (never padded), so H, W >= K is required.
    """
    b, g, h, w, d = static_shape(value)
    kk = kernel_size * kernel_size
    if h < kernel_size or w < kernel_size:
        raise ValueError(f"neighbourhood attention with K={kernel_size} needs a map of at least "
                         f"{kernel_size}x{kernel_size}, got {h}x{w}")
    value_idx, _ = _na_indices(h, w, kernel_size, value.device)
    neighbours = value.reshape(b, g, h * w, d).index_select(2, value_idx)   # [B, G, H*W*K*K, D]
    neighbours = neighbours.reshape(b, g, h * w, kk, d)                      # [B, G, HW, KK, D]
    out = torch.matmul(attn.reshape(b, g, h * w, 1, kk), neighbours)         # [B, G, HW, 1, D]
    return out.reshape(b, g, h, w, d)


def na2d_rpb(rpb: Tensor, height: int, width: int, kernel_size: int) -> Tensor:
    """Relative position bias of every query's window: [G, 2K-1, 2K-1] -> [G, H, W, K*K].

    bias[g, i, j, a*K+b] = rpb[g, K-1 + (si+a) - i, K-1 + (sj+b) - j]  (ContMix apply_rpb == NATTEN).
    """
    g = static_shape(rpb)[0]
    _, rpb_idx = _na_indices(height, width, kernel_size, rpb.device)
    bias = rpb.reshape(g, -1).index_select(1, rpb_idx)                       # [G, H*W*K*K]
    return bias.reshape(g, height, width, kernel_size * kernel_size)


# ----------------------------------------------------------------------------------------------------
# ContMix leftovers: constructed (for strict loading of official checkpoints), never executed by FSGM
# ----------------------------------------------------------------------------------------------------

class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over the channels of an NCHW map (eps 1e-6, as in ContMix)."""

    def __init__(self, dim: int):
        super().__init__(dim, eps=1e-6)

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2).contiguous()


class GRN(nn.Module):
    """Global response normalisation (ConvNeXt V2), parameters [1, C, 1, 1]."""

    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.zeros(1, dim, 1, 1))
        self.beta = nn.Parameter(torch.zeros(1, dim, 1, 1))

    def forward(self, x: Tensor) -> Tensor:
        gx = torch.norm(x, p=2, dim=(-1, -2), keepdim=True)         # [B, C, 1, 1]
        nx = gx / (gx.mean(dim=1, keepdim=True) + 1e-6)
        return (self.gamma * nx + 1) * x + self.beta


class ResDWConv(nn.Conv2d):
    """Depthwise conv with bias and a residual: x + dwconv(x) (keys `weight`, `bias` directly)."""

    def __init__(self, dim: int, kernel_size: int = 3):
        super().__init__(dim, dim, kernel_size, padding=kernel_size // 2, groups=dim, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        return x + super().forward(x)


class SEModule(nn.Module):
    """Squeeze-excitation: x * sigmoid(conv(GELU(conv(GAP(x))))); keys `proj.1`, `proj.3`."""

    def __init__(self, dim: int, reduction: int = 8):
        super().__init__()
        inner = max(16, dim // reduction)
        self.proj = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(dim, inner, 1), nn.GELU(),
                                  nn.Conv2d(inner, dim, 1), nn.Sigmoid())

    def forward(self, x: Tensor) -> Tensor:
        return x * self.proj(x)


# ----------------------------------------------------------------------------------------------------
# FSGM
# ----------------------------------------------------------------------------------------------------

class FSGM(nn.Module):
    """Frequency structure guidance module (`backbone.guide`), the is_first = is_last = True variant.

    Args:
        dim: channels of the stem features x (16 for B0); also the prior's channels (ctx_dim).
        ctx_dim: channels of the prior after guide_proj (must equal dim here: the prior feeds the key).
        kernel_size: large NA window K2 (7), also the LePE kernel.
        smk_size: small NA window K1 (5).
        num_heads: as in the official constructor; the module uses G = 2 * num_heads groups.
        mlp_ratio: width of the unused ContMix MLP (kept for the state_dict shapes).
        hpf_size: (H, W) of the official `freq_radius` buffer; the filter itself is size-agnostic.
        hpf_mode, hpf_temperature: see LearnableHighPassFilter2D.
    """

    # ContMix submodules present in official checkpoints but never executed (8,080 parameters)
    UNUSED_SUBMODULES = ("dwconv1", "norm1", "fusion", "se_layer", "gate", "proj", "dwconv2", "norm2", "mlp")

    def __init__(self, dim: int = 16, ctx_dim: int = 16, kernel_size: int = 7, smk_size: int = 5,
                 num_heads: int = 2, mlp_ratio: float = 4.0, hpf_size: Tuple[int, int] = (160, 160),
                 hpf_mode: str = "hard", hpf_temperature: float = 0.02):
        super().__init__()
        if ctx_dim != dim:
            raise ValueError(f"FSGM feeds the prior to the key branch and needs ctx_dim == dim, "
                             f"got {ctx_dim} != {dim}")
        self.dim = dim
        self.kernel_size = kernel_size
        self.smk_size = smk_size
        self.num_heads = 2 * num_heads                               # G = 4 groups for B0
        if dim % (2 * self.num_heads):
            raise ValueError(f"dim {dim} must split into 2 value sets x {self.num_heads} groups")
        head_dim = dim // self.num_heads
        self.scale = head_dim ** -0.5                                # 0.5 for head_dim 4
        out_dim = dim + ctx_dim
        mlp_dim = int(dim * mlp_ratio)

        # Registration order reproduces the official state_dict order (rpb1/rpb2 come first as the
        # module's own parameters, then children: frm, leftovers, used layers, leftovers).
        self.frm = FRM(channel=dim, height=hpf_size[0], width=hpf_size[1],
                       hpf_mode=hpf_mode, hpf_temperature=hpf_temperature)
        self.dwconv1 = ResDWConv(out_dim, 3)                                      # unused
        self.norm1 = LayerNorm2d(out_dim)                                         # unused
        self.fusion = nn.Sequential(                                              # unused
            nn.Conv2d(out_dim, out_dim, 3, padding=1, groups=out_dim), nn.BatchNorm2d(out_dim), nn.GELU(),
            nn.Conv2d(out_dim, dim, 1), GRN(dim))
        self.weight_query = nn.Sequential(nn.Conv2d(dim, dim // 2, 1, bias=False), nn.BatchNorm2d(dim // 2))
        self.weight_key = nn.Sequential(AdaptiveAvgPool2dExportable(7),
                                        nn.Conv2d(ctx_dim, dim // 2, 1, bias=False),
                                        nn.BatchNorm2d(dim // 2))
        # 1x1 conv over the 49 similarities: logits of the 5x5 window (first 25) and 7x7 window (49)
        self.weight_proj = nn.Conv2d(49, smk_size ** 2 + kernel_size ** 2, 1, bias=True)
        self.dyconv_proj = nn.Sequential(nn.Conv2d(dim, dim, 1, bias=False), nn.BatchNorm2d(dim))
        self.lepe = nn.Sequential(DilatedReparamBlock(dim, kernel_size), nn.BatchNorm2d(dim))
        self.se_layer = SEModule(dim)                                             # unused
        self.gate = nn.Sequential(                                                # unused
            nn.Conv2d(dim, dim, 1, bias=False), nn.BatchNorm2d(dim), nn.SiLU())
        self.proj = nn.Sequential(nn.BatchNorm2d(dim), nn.Conv2d(dim, out_dim, 1))                    # unused
        self.dwconv2 = ResDWConv(out_dim, 3)                                      # unused
        self.norm2 = LayerNorm2d(out_dim)                                         # unused
        self.mlp = nn.Sequential(                                                 # unused
            nn.Conv2d(out_dim, mlp_dim, 1), nn.GELU(), ResDWConv(mlp_dim, 3), GRN(mlp_dim),
            nn.Conv2d(mlp_dim, out_dim, 1))
        # relative position bias tables [G, 2K-1, 2K-1], zero-initialised like the official code
        self.rpb1 = nn.Parameter(torch.zeros(self.num_heads, 2 * smk_size - 1, 2 * smk_size - 1))
        self.rpb2 = nn.Parameter(torch.zeros(self.num_heads, 2 * kernel_size - 1, 2 * kernel_size - 1))

    def set_onnx_friendly(self, enabled: bool = True) -> None:
        """Switches the HPF to its DFT-matmul path and the 7x7 pooling to its matmul form."""
        self.frm.HPF.use_dft_matmul = enabled
        self.weight_key[0].use_matmul = enabled

    def forward(self, x: Tensor, prior: Tensor,
                trace: Optional[Dict[str, Tensor]] = None) -> Tuple[Tensor, None]:
        """x: stem output [B, C, h, w]; prior: guide_proj(F3) [B, C, h, w] -> ([B, C, h, w], None)."""
        b, c, h, w = static_shape(x)
        if static_shape(prior)[-2:] != (h, w):
            raise ValueError(f"FSGM prior size {static_shape(prior)[-2:]} != feature size {(h, w)}")
        if h % 4 or w % 4:
            raise ValueError(f"FSGM needs a map size divisible by 4 (SCA 4x4/stride 4), got {h}x{w}")
        g = self.num_heads
        k1, k2 = self.smk_size, self.kernel_size

        lepe = self.lepe(x)                                          # [B, C, h, w]
        key_map = self.frm(prior, trace=trace)                       # [B, C, h, w]
        q = self.weight_query(x) * self.scale                        # [B, C/2, h, w]
        k = self.weight_key(key_map)                                 # [B, C/2, 7, 7]

        # similarities of every pixel's query with the 49 pooled keys, per group
        q_g = q.reshape(b, g, -1, h * w)                             # [B, G, 2, hw]
        k_g = k.reshape(b, g, -1, 49)                # [B, G, 2, 49]
        sim = torch.matmul(q_g.transpose(-2, -1), k_g)               # [B, G, hw, 49]
        # weight_proj is a 1x1 conv with the 49 similarities as channels (official layout)
        logits = self.weight_proj(sim.permute(0, 3, 1, 2))           # [B, 74, G, hw]
        logits = logits.permute(0, 2, 3, 1).reshape(b, g, h, w, -1)  # [B, G, h, w, 74]
        attn1, attn2 = torch.split(logits, [k1 * k1, k2 * k2], dim=-1)
        attn1 = torch.softmax(attn1 + na2d_rpb(self.rpb1, h, w, k1), dim=-1)  # [B, G, h, w, 25]
        attn2 = torch.softmax(attn2 + na2d_rpb(self.rpb2, h, w, k2), dim=-1)  # [B, G, h, w, 49]

        # values = raw stem channels: channel 8m + 2g + c is (set m, group g, component c)
        value = x.reshape(b, 2, g, c // (2 * g), h, w).permute(1, 0, 2, 4, 5, 3)  # [2, B, G, h, w, 2]
        out1 = na2d_av(attn1, value[0], k1)                          # [B, G, h, w, 2]
        out2 = na2d_av(attn2, value[1], k2)                          # [B, G, h, w, 2]
        out = torch.cat([out1, out2], dim=1)                         # [B, 2G, h, w, 2]
        out = out.permute(0, 1, 4, 2, 3).reshape(b, c, h, w)         # [B, C, h, w]
        out = self.dyconv_proj(out)

        if trace is not None:
            trace["fsgm.key_map"] = key_map.detach()
            trace["fsgm.q"] = q.detach()
            trace["fsgm.k"] = k.detach()
            trace["fsgm.attn"] = out.detach()
            trace["fsgm.lepe"] = lepe.detach()
        return out + lepe, None

    @torch.no_grad()
    def convert_to_deploy(self) -> None:
        """Merges the LePE branches and folds the following BN (lepe.1) into the merged 7x7 conv."""
        block = self.lepe[0]
        block.convert_to_deploy()
        if isinstance(self.lepe[1], nn.BatchNorm2d):
            weight, bias = fuse_conv_bn(block.lk_origin.weight, block.lk_origin.bias, self.lepe[1])
            block.lk_origin.weight.copy_(weight)
            block.lk_origin.bias.copy_(bias)
            self.lepe[1] = nn.Identity()


def build_fsgm(cfg: Optional[dict] = None) -> FSGM:
    """Factory: FSGM for HGNetv2-B0 (dim 16), HPF options from an optional config dict."""
    cfg = cfg or {}
    return FSGM(dim=int(cfg.get("dim", 16)), ctx_dim=int(cfg.get("dim", 16)),
                hpf_mode=str(cfg.get("hpf_mode", "hard")),
                hpf_temperature=float(cfg.get("hpf_temperature", 0.02)))
