"""Convert an official DEIM / JFD3 PyTorch checkpoint (.pth) into a jfd3 safetensors model.

    /usr/bin/python3 -m jfd3.convert_pth CHECKPOINT.pth OUT.safetensors [--class-names drone,...]

The checkpoint may be a training checkpoint ({"ema": {"module": sd}, "model": sd, ...}; the EMA
weights are preferred, as DEIM evaluates them), or a bare state_dict. A "module." prefix (DDP)
is stripped. The architecture is read from the keys (deblur.* present → FDD; backbone.guide.*
present → FSGM) and the class count from decoder.dec_score_head.2.weight [C, 128]; the N-size
encoder is verified from encoder.input_proj.{0,1} (spec §5 item 21). Every tensor is then
checked by name, shape and dtype before loading (strict).
"""
from __future__ import annotations

import argparse
import pickle
import sys
import zipfile
from typing import Dict, Mapping, Optional, Sequence, Tuple

import torch

from .export import ModelFileError, check_state_dict, export_safetensors
from .models.jfd3 import JFD3


def _read_checkpoint(path: str) -> Mapping[str, object]:
    try:
        # weights_only refuses pickled code: a checkpoint is data (torch >= 1.13 has the flag).
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ModelFileError(f"{path}: no such file") from None
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, OSError) as err:
        raise ModelFileError(f"{path}: not a readable PyTorch checkpoint (truncated or "
                             f"corrupt?): {err}") from None


def select_state_dict(ckpt: Mapping[str, object], origin: str) -> Tuple[Dict[str, torch.Tensor], str]:
    """Pick the weights to convert: ema.module, else model, else the mapping itself."""
    source = "state_dict"
    sd = ckpt
    ema = ckpt.get("ema") if isinstance(ckpt, Mapping) else None
    if isinstance(ema, Mapping) and isinstance(ema.get("module"), Mapping):
        sd, source = ema["module"], "ema.module"
    elif isinstance(ckpt, Mapping) and isinstance(ckpt.get("model"), Mapping):
        sd, source = ckpt["model"], "model"
    if not isinstance(sd, Mapping) or not sd:
        raise ModelFileError(f"{origin}: no state_dict found (expected 'ema.module', 'model' "
                             "or a bare state_dict)")
    out = {}
    for key, value in sd.items():
        if not isinstance(value, torch.Tensor):
            raise ModelFileError(f"{origin}: entry '{key}' of {source} is not a tensor")
        out[key[7:] if key.startswith("module.") else key] = value
    return out, source


def infer_config(sd: Mapping[str, torch.Tensor], origin: str) -> Dict[str, object]:
    head = sd.get("decoder.dec_score_head.2.weight")
    if head is None or head.dim() != 2 or head.shape[1] != 128:
        raise ModelFileError(f"{origin}: tensor 'decoder.dec_score_head.2.weight' is missing or "
                             "not [C, 128]: not a DEIM/D-FINE-N checkpoint")
    for key, shape in (("encoder.input_proj.0.conv.weight", (128, 512, 1, 1)),
                       ("encoder.input_proj.1.conv.weight", (128, 1024, 1, 1))):
        if key not in sd or tuple(sd[key].shape) != shape:
            found = list(sd[key].shape) if key in sd else "missing"
            raise ModelFileError(f"{origin}: tensor '{key}' is {found}, expected {list(shape)} "
                                 "(the N-size HGNetv2-B0 / hybrid encoder)")
    has_deblur = any(k.startswith("deblur.") for k in sd)
    has_guide = any(k.startswith("backbone.guide.") for k in sd)
    if has_guide and not has_deblur:
        raise ModelFileError(f"{origin}: has backbone.guide.* but no deblur.*: the structure "
                             "prior needs the deblurring net")
    arch = "jfd3-n" if has_guide else ("jfd3-n-fdd" if has_deblur else "deim-n")
    return {"num_classes": int(head.shape[0]), "arch": arch}


def convert(path: str, out_path: str, class_names: Optional[Sequence[str]] = None,
            activation: str = "silu") -> Dict[str, str]:
    sd, source = select_state_dict(_read_checkpoint(path), path)
    cfg = infer_config(sd, path)
    model = JFD3(activation=activation, **cfg)
    model.load_state_dict(check_state_dict(model, sd, path), strict=True)
    return export_safetensors(model, out_path, class_names=class_names,
                              trained_on=f"converted from {path} ({source})")


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("out")
    parser.add_argument("--class-names", default=None,
                        help="comma-separated class names (default: drone for one class)")
    parser.add_argument("--activation", default="silu", choices=["silu", "relu"],
                        help="decoder MLP activation: silu for DEIM (default), relu for D-FINE")
    args = parser.parse_args(argv)
    names = args.class_names.split(",") if args.class_names else None
    try:
        meta = convert(args.checkpoint, args.out, names, args.activation)
    except ModelFileError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: arch {meta['arch']}, {meta['num_classes']} classes "
          f"{meta['class_names']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
