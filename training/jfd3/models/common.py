"""Small building blocks shared by the JFD3 model files.

* `fuse_conv_bn`: fold an inference-form BatchNorm into the preceding convolution (spec §3).
* `AdaptiveAvgPool2dExportable`: `nn.AdaptiveAvgPool2d` with the exact bin rule of spec §2.0, plus a
  matmul form that ONNX can export for any input size (torch's exporter refuses adaptive pooling when
  the input size is not a multiple of the output size, e.g. 160 -> 7).
* `untraced`, `static_shape`: per-size constants (index maps, DFT matrices) and shape checks in plain
  Python, outside a running trace.
"""
import contextlib
from typing import Dict, Iterator, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["untraced", "static_shape", "fuse_conv_bn", "adaptive_pool_matrix", "AdaptiveAvgPool2dExportable"]


@contextlib.contextmanager
def untraced() -> Iterator[None]:
    """Suspends the TorchScript tracer (used by torch.onnx.export) inside the block.

    Per-size constants and shape decisions (which DFT band to keep, NA gather indices) are made in
    plain Python; building them while tracing would either record throw-away ops or warn that a
    tensor was converted to a Python number. With the tracer paused the results enter the graph
    as constants, which is exactly what they are for a fixed export size and fixed weights.
    `torch._C._get_tracing_state` is private but present from torch 1.x through 2.x; without it
    this is a no-op (the trace is then still correct, only noisier).
    """
    get_state = getattr(torch._C, "_get_tracing_state", None)
    set_state = getattr(torch._C, "_set_tracing_state", None)
    state = get_state() if get_state is not None else None
    if state is None or set_state is None:
        yield
        return
    set_state(None)
    try:
        yield
    finally:
        set_state(state)


def static_shape(x: Tensor) -> Tuple[int, ...]:
    """x.shape as Python ints, also while tracing.

    Under torch.onnx.export the sizes of traced tensors are themselves traced 0-dim tensors, so shape
    checks and per-size cache keys would warn (or key caches on tensor objects). The exported graph
    has a fixed input size anyway, so reading the sizes as constants is exact.
    """
    with untraced():
        return tuple(int(s) for s in x.shape)


@torch.no_grad()
def fuse_conv_bn(conv_weight: Tensor, conv_bias: Optional[Tensor],
                 bn: nn.BatchNorm2d) -> Tuple[Tensor, Tensor]:
    """Returns (weight, bias) of one conv equal to `bn(conv(x))` with the BN in inference form.

    W' = W * gamma / sqrt(var + eps) (per output channel = dim 0 of a Conv2d weight),
    b' = beta + (b - mean) * gamma / sqrt(var + eps).
    Only valid for Conv2d weights [C_out, C_in/groups, kH, kW] (not transposed convs, whose output
    channel is dim 1).
    """
    std = torch.sqrt(bn.running_var + bn.eps)                       # [C_out]
    gamma = bn.weight if bn.weight is not None else torch.ones_like(std)
    beta = bn.bias if bn.bias is not None else torch.zeros_like(std)
    factor = gamma / std                                            # [C_out]
    weight = conv_weight * factor.reshape(-1, *([1] * (conv_weight.dim() - 1)))
    bias = conv_bias if conv_bias is not None else torch.zeros_like(bn.running_mean)
    bias = beta + (bias - bn.running_mean) * factor
    return weight, bias


def adaptive_pool_matrix(in_size: int, out_size: int) -> Tensor:
    """Averaging matrix P [out_size, in_size] of `adaptive_avg_pool` along one axis (float64).

    Bin i covers [floor(i*n/o), ceil((i+1)*n/o)) (spec §2.0); bins may overlap by one sample
    when n is not a multiple of o, which is why this is not a plain reshape-and-mean.
    """
    mat = torch.zeros(out_size, in_size, dtype=torch.float64)
    for i in range(out_size):
        start = (i * in_size) // out_size
        end = -((-(i + 1) * in_size) // out_size)  # ceil division on integers
        mat[i, start:end] = 1.0 / (end - start)
    return mat


class AdaptiveAvgPool2dExportable(nn.Module):
    """Adaptive average pooling to `output_size` x `output_size` with two equivalent paths.

    `use_matmul = False` (default): `F.adaptive_avg_pool2d`, bit-identical to the official module.
    `use_matmul = True`: `P_h @ x @ P_w^T` with the separable bin-averaging matrices, which exports to
    ONNX at every size (and is taken automatically inside torch.onnx.export); it differs from the
    first path only by float rounding (~1e-7 relative).
    The module has no parameters or buffers, so it does not change the state_dict.
    """

    def __init__(self, output_size: int = 7):
        super().__init__()
        self.output_size = output_size
        self.use_matmul = False
        self._cache: Dict[Tuple[int, int, torch.device, torch.dtype], Tuple[Tensor, Tensor]] = {}

    def _matrices(self, height: int, width: int, device: torch.device,
                  dtype: torch.dtype) -> Tuple[Tensor, Tensor]:
        key = (height, width, device, dtype)
        if key not in self._cache:
            with untraced():
                ph = adaptive_pool_matrix(height, self.output_size).to(device=device, dtype=dtype)
                pw = adaptive_pool_matrix(width, self.output_size).t().contiguous().to(device=device,
                                                                                       dtype=dtype)
            self._cache[key] = (ph, pw)                              # [o, H], [W, o]
        return self._cache[key]

    def forward(self, x: Tensor) -> Tensor:
        # x: [B, C, H, W] -> [B, C, o, o]
        # torch's ONNX exporter rejects adaptive pooling at sizes like 160 -> 7, so export always
        # takes the matmul form
        if not (self.use_matmul or torch.onnx.is_in_onnx_export()):
            return F.adaptive_avg_pool2d(x, self.output_size)
        h, w = static_shape(x)[-2:]
        ph, pw = self._matrices(h, w, x.device, x.dtype)
        return torch.matmul(torch.matmul(ph, x), pw)                 # [B, C, o, W] -> [B, C, o, o]

    def extra_repr(self) -> str:
        return f"output_size={self.output_size}, use_matmul={self.use_matmul}"
