"""JFD3-N: feature-domain deblurring (FDD) + frequency structure guidance (FSGM) + DEIM-D-FINE-N.

jfd3_spec.md §1. Inference (one blurred image I, [B,3,H,W], H and W multiples of 32):
    F0..F5 = deblur(I)                  # MIMO-UNet; F5 restored image, F3 1/4-scale structure prior
    C4, C5 = backbone(F5, prior=F3)     # HGNetv2-B0 with FSGM between stem and stage 0
    P4, P5 = encoder([C4, C5])          # hybrid encoder
    out    = decoder([P4, P5])          # D-FINE decoder: pred_logits [B,Q,C], pred_boxes [B,Q,4]

Training (§1.3, §4.1) runs both branches with shared weights: deblur on the blurred and on the
clear frame, the detection path on the blurred branch, and a second backbone pass on the clear
restored image (fed the blurred branch's prior, as the official code does, unless
`clear_uses_own_prior`) for the feature-consistency loss.

Variants for the paper's ablation, same code and state_dict names:
    arch "jfd3-n"      deblur + guide (the full model)
    arch "jfd3-n-fdd"  deblur, no guide: backbone(F5)
    arch "deim-n"      neither: backbone(I), the DEIM-N baseline
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import nn

from .dfine_decoder import DFINETransformer
from .fdd import MIMOUNet
from .hgnetv2 import HGNetv2
from .hybrid_encoder import HybridEncoder

ARCHS = {
    # arch: (use_deblur, use_guide)
    "jfd3-n": (True, True),
    "jfd3-n-fdd": (True, False),
    "deim-n": (False, False),
}

# Parameters that exist in every checkpoint (for strict loading) but are not on the inference
# path (jfd3_spec.md §2.8, §3): ContMix leftovers in FSGM, the training-only ConvsOut.1, the
# decoder's non-final score/LQE heads, the denoising embedding, and the two constants.
_UNUSED_AT_INFERENCE_PREFIXES = (
    "deblur.ConvsOut.1.",
    "backbone.guide.dwconv1.", "backbone.guide.norm1.", "backbone.guide.fusion.",
    "backbone.guide.se_layer.", "backbone.guide.gate.", "backbone.guide.proj.",
    "backbone.guide.dwconv2.", "backbone.guide.norm2.", "backbone.guide.mlp.",
    "decoder.dec_score_head.0.", "decoder.dec_score_head.1.",
    "decoder.decoder.lqe_layers.0.", "decoder.decoder.lqe_layers.1.",
    "decoder.denoising_class_embed.",
)
_CONSTANTS = ("decoder.up", "decoder.reg_scale", "decoder.decoder.up", "decoder.decoder.reg_scale")


def unused_at_inference(name: str) -> bool:
    """True for state_dict keys the inference graph never reads."""
    return name in _CONSTANTS or name.startswith(_UNUSED_AT_INFERENCE_PREFIXES)


class JFD3(nn.Module):
    def __init__(self, num_classes: int = 1, arch: str = "jfd3-n", num_queries: int = 300,
                 activation: str = "silu", hpf_mode: str = "hard",
                 hpf_temperature: float = 0.02,
                 eval_spatial_size: Tuple[int, int] = (640, 640),
                 clear_uses_own_prior: bool = False):
        super().__init__()
        if arch not in ARCHS:
            raise ValueError(f"unknown arch '{arch}', expected one of {sorted(ARCHS)}")
        self.arch = arch
        self.num_classes = num_classes
        self.activation = activation
        self.hpf_mode = hpf_mode
        self.hpf_temperature = hpf_temperature
        self.clear_uses_own_prior = clear_uses_own_prior
        use_deblur, use_guide = ARCHS[arch]
        # Registration order = the official state_dict order: deblur, backbone, decoder, encoder.
        self.deblur = MIMOUNet(num_res=2, base_channel=2) if use_deblur else None
        self.backbone = HGNetv2(use_guide=use_guide, hpf_mode=hpf_mode,
                                hpf_temperature=hpf_temperature)
        self.decoder = DFINETransformer(num_classes=num_classes, num_queries=num_queries,
                                        activation=activation,
                                        eval_spatial_size=eval_spatial_size)
        self.encoder = HybridEncoder()

    @property
    def use_deblur(self) -> bool:
        return self.deblur is not None

    def detect_features(self, image: torch.Tensor, trace: Optional[dict] = None
                        ) -> Tuple[List[torch.Tensor], List[torch.Tensor]]:
        """One branch up to the backbone: returns (deblur inner feats or [], [C4, C5])."""
        if self.deblur is None:
            return [], self.backbone(image, None, trace=trace)
        feats = self.deblur(image, trace=trace)          # F0..F5
        return feats, self.backbone(feats[5], feats[3], trace=trace)

    def forward(self, images, targets: Optional[Sequence[Dict[str, torch.Tensor]]] = None,
                trace: Optional[dict] = None) -> Dict[str, object]:
        """`images` is a blurred batch [B,3,H,W] (inference) or a (blurred, clear) pair (training)."""
        if isinstance(images, (tuple, list)):
            return self._forward_pair(images[0], images[1], targets)
        _, backbone_feats = self.detect_features(images, trace=trace)
        feats = self.encoder(backbone_feats, trace=trace)
        return self.decoder(feats, targets, trace=trace)

    def _forward_pair(self, blur: torch.Tensor, clear: torch.Tensor,
                      targets: Optional[Sequence[Dict[str, torch.Tensor]]]) -> Dict[str, object]:
        """Dual-branch training forward (jfd3_spec.md §4.1); no tensor is detached between them."""
        blur_inner, blur_backbone = self.detect_features(blur)
        out = self.decoder(self.encoder(blur_backbone), targets)
        if self.deblur is not None:
            clear_inner = self.deblur(clear)
            prior = clear_inner[3] if self.clear_uses_own_prior else blur_inner[3]
            clear_backbone = self.backbone(clear_inner[5], prior)
        else:
            # DEIM-N baseline: the clear branch only serves the feature-consistency loss.
            clear_inner, clear_backbone = [], self.backbone(clear, None)
        out.update(blur_inner_feats=blur_inner, clear_inner_feats=clear_inner,
                   blur_backbone_feats=blur_backbone, clear_backbone_feats=clear_backbone)
        return out

    def convert_to_deploy(self) -> "JFD3":
        """Fold BatchNorms and merge re-parameterised branches in every submodule that can."""
        # Parents first (pre-order), from a list: a merge may remove the children it absorbed.
        for module in list(self.modules()):
            if module is not self and hasattr(module, "convert_to_deploy"):
                module.convert_to_deploy()
        return self


def count_parameters(model: nn.Module, inference_only: bool = False) -> int:
    """Parameters as PyTorch counts them (shared tensors once); optionally only those used."""
    total = 0
    for name, p in model.named_parameters():
        if inference_only and unused_at_inference(name):
            continue
        total += p.numel()
    return total


def build_model(cfg: Dict[str, object]) -> JFD3:
    """The one place that reads a config dict (keys as JFD3's constructor arguments)."""
    return JFD3(**cfg)
