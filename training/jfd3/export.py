"""Export a JFD3 model to the safetensors file the C++ engine reads, and load it back.

Metadata (`__metadata__`, every value a string; structured values are JSON text), DESIGN.md:
    format "jfd3", format_version "1", arch ("jfd3-n" | "jfd3-n-fdd" | "deim-n"), num_classes,
    class_names (JSON list), input_size (JSON [H, W]), activation ("silu" | "relu"),
    hpf (JSON {"mode": "hard"|"soft", "cutoff": float, "temperature": float}),
    preprocess (JSON {"color": "gray_to_rgb", "scale": 1/255, "resize": "stretch", ...}),
    trained_on (free text), plus any extra keys the caller adds (schedule, data, commit, ...).
The tensors are the model's training-form state_dict under the official key names.
"""
from __future__ import annotations

import json
from typing import Dict, Mapping, Optional, Sequence, Tuple

import torch

from .models.jfd3 import ARCHS, JFD3
from .safetensors_io import SafetensorsError, load_safetensors, save_safetensors

FORMAT = "jfd3"
FORMAT_VERSION = "1"

# The official DEIM pre-processing (jfd3_spec.md §1.1, §5 item 24): RGB, [0,1], no mean/std.
DEFAULT_PREPROCESS = {
    "color": "gray_to_rgb",     # a grey IR frame is replicated to 3 channels
    "scale": 1.0 / 255.0,       # 8-bit input; 16-bit input is percentile-stretched to 8-bit range
    "mean": [0.0, 0.0, 0.0],
    "std": [1.0, 1.0, 1.0],
    "resize": "stretch",        # non-multiple-of-32 inputs: resized without keeping the aspect
    "interpolation": "bilinear",
}


class ModelFileError(ValueError):
    """A model file does not match the architecture it claims (one message, first problem)."""


def model_metadata(model: JFD3, class_names: Optional[Sequence[str]] = None,
                   input_size: Tuple[int, int] = (640, 640),
                   trained_on: str = "untrained",
                   extra: Optional[Mapping[str, object]] = None) -> Dict[str, str]:
    if class_names is None:
        class_names = ["drone"] if model.num_classes == 1 else [
            f"class{i}" for i in range(model.num_classes)]
    if len(class_names) != model.num_classes:
        raise ValueError(f"{len(class_names)} class names for {model.num_classes} classes")
    cutoff = 0.5
    if model.backbone.use_guide:
        cutoff = float(model.backbone.guide.frm.HPF.cutoff.detach())
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "arch": model.arch,
        "num_classes": str(model.num_classes),
        "class_names": json.dumps(list(class_names)),
        "input_size": json.dumps([int(input_size[0]), int(input_size[1])]),
        "activation": model.activation,
        "hpf": json.dumps({"mode": model.hpf_mode, "cutoff": cutoff,
                           "temperature": model.hpf_temperature}),
        "preprocess": json.dumps(DEFAULT_PREPROCESS),
        "trained_on": trained_on,
    }
    for key, value in (extra or {}).items():
        meta[key] = value if isinstance(value, str) else json.dumps(value)
    return meta


def export_safetensors(model: JFD3, path: str, **metadata_kwargs) -> Dict[str, str]:
    """Write the model's state_dict and metadata to `path`; returns the metadata written."""
    meta = model_metadata(model, **metadata_kwargs)
    save_safetensors(path, model.state_dict(), meta)
    return meta


def _dtype_ok(key: str, found: torch.dtype, expected: torch.dtype) -> bool:
    if found == expected:
        return True
    # reg_scale is int64 under DEIM's YAML and float32 in other builds (jfd3_spec.md §2.8).
    return key.endswith("reg_scale") and {found, expected} <= {torch.int64, torch.float32}


def check_state_dict(model: torch.nn.Module, tensors: Mapping[str, torch.Tensor],
                     origin: str) -> Dict[str, torch.Tensor]:
    """Match `tensors` against the model's state_dict: names, shapes, dtypes.

    Raises ModelFileError naming the first problem. BatchNorm `num_batches_tracked` may be
    absent (FrozenBatchNorm checkpoints, spec §5 item 23) and buffers whose shape depends on
    eval_spatial_size (anchors, valid_mask) may differ: the runtime recomputes them. Returns the
    dict to pass to load_state_dict(strict=True).
    """
    expected = model.state_dict()
    out: Dict[str, torch.Tensor] = {}
    for key, ref in expected.items():
        if key not in tensors:
            if key.endswith("num_batches_tracked"):
                out[key] = ref.clone()
                continue
            raise ModelFileError(f"{origin}: missing tensor '{key}' "
                                 f"(expected {ref.dtype} {list(ref.shape)})")
        t = tensors[key]
        if key in ("decoder.anchors", "decoder.valid_mask") and t.shape != ref.shape:
            out[key] = ref.clone()  # size-dependent table: regenerated for the runtime size
            continue
        if tuple(t.shape) != tuple(ref.shape):
            raise ModelFileError(f"{origin}: tensor '{key}' has shape {list(t.shape)}, "
                                 f"expected {list(ref.shape)}")
        if not _dtype_ok(key, t.dtype, ref.dtype):
            raise ModelFileError(f"{origin}: tensor '{key}' has dtype {t.dtype}, "
                                 f"expected {ref.dtype}")
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise ModelFileError(f"{origin}: tensor '{key}' contains NaN or Inf")
        out[key] = t.to(ref.dtype)
    unexpected = [k for k in tensors if k not in expected]
    if unexpected:
        raise ModelFileError(f"{origin}: unexpected tensor '{unexpected[0]}' "
                             f"({len(unexpected)} in all) for arch '{getattr(model, 'arch', '?')}'")
    return out


def _meta_json(meta: Mapping[str, str], key: str, origin: str, default=None):
    if key not in meta:
        if default is not None:
            return default
        raise ModelFileError(f"{origin}: metadata has no '{key}'")
    try:
        return json.loads(meta[key])
    except json.JSONDecodeError:
        raise ModelFileError(f"{origin}: metadata '{key}' is not JSON: {meta[key]!r}") from None


def load_model(path: str, num_queries: int = 300) -> Tuple[JFD3, Dict[str, str]]:
    """Build the model a safetensors file describes and load its weights (strict)."""
    tensors, meta = load_safetensors(path)
    if meta.get("format") != FORMAT:
        raise ModelFileError(f"{path}: metadata format is {meta.get('format')!r}, expected 'jfd3'")
    arch = meta.get("arch", "")
    if arch not in ARCHS:
        raise ModelFileError(f"{path}: unknown arch {arch!r}, expected one of {sorted(ARCHS)}")
    try:
        num_classes = int(meta.get("num_classes", ""))
    except ValueError:
        raise ModelFileError(f"{path}: metadata num_classes is not an integer") from None
    hpf = _meta_json(meta, "hpf", path, default={"mode": "hard"})
    model = JFD3(num_classes=num_classes, arch=arch, num_queries=num_queries,
                 activation=meta.get("activation", "silu"), hpf_mode=hpf.get("mode", "hard"),
                 hpf_temperature=float(hpf.get("temperature", 0.02)))
    model.load_state_dict(check_state_dict(model, tensors, path), strict=True)
    return model.eval(), meta


__all__ = ["export_safetensors", "load_model", "check_state_dict", "model_metadata",
           "ModelFileError", "SafetensorsError", "DEFAULT_PREPROCESS"]
