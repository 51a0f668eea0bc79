"""Post-processor, focal (sigmoid) mode (jfd3_spec.md §2.7).

scores = σ(logits) flattened query-major (index = q·C + c); the top-K (K = num_top_queries, 300) give
label = index mod C, query = index div C; that query's box goes cxcywh -> xyxy and is scaled by the
original image size (W, H, W, H). No NMS, no score threshold (a display threshold belongs to the caller).
For C = 1 this is the queries sorted by score; near-tied scores may swap order (compare as sets).
"""
from typing import Dict, List, Optional, Tuple, Union

import torch
from torch import Tensor, nn

from ..util.box_ops import box_cxcywh_to_xyxy


class PostProcessor(nn.Module):
    """forward(outputs, orig_sizes) -> per image {"scores" [K], "labels" [K] int64, "boxes" [K, 4] xyxy px}.

    orig_sizes: [B, 2] as (W, H) of the images as received (before the square resize). K is
    min(num_top_queries, Q·C), so small test models with fewer queries still work. C is read from the
    logits; `num_classes`, if given (DEIM's signature), is checked against it.
    After convert_to_deploy() (or via forward_tensors) the result is the tensor triple
    (labels [B, K], boxes [B, K, 4], scores [B, K]), the form exported to ONNX.
    """

    def __init__(self, num_classes: Optional[int] = None, num_top_queries: int = 300) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.num_top_queries = num_top_queries
        self.deploy_mode = False

    def convert_to_deploy(self) -> None:
        self.deploy_mode = True

    def forward_tensors(self, logits: Tensor, boxes: Tensor, orig_sizes: Tensor,
                        trace: Optional[Dict[str, Tensor]] = None) -> Tuple[Tensor, Tensor, Tensor]:
        """logits [B, Q, C], boxes [B, Q, 4] cxcywh normalised, orig_sizes [B, 2] (W, H)
        -> labels [B, K] int64, boxes [B, K, 4] xyxy pixels, scores [B, K]."""
        b, q, c = logits.shape
        if self.num_classes is not None and c != self.num_classes:
            raise ValueError(f"PostProcessor built for {self.num_classes} classes got logits with {c}")
        k = min(self.num_top_queries, q * c)
        # Inverted FDR boxes (negative w or h) come out as zero-size boxes, as in the C++ engine.
        xyxy = box_cxcywh_to_xyxy(boxes, clamp_size=True) * orig_sizes.to(boxes.dtype).repeat(1, 2)[:, None, :]  # [B, Q, 4]
        scores, index = torch.topk(torch.sigmoid(logits).flatten(1), k, dim=-1)  # [B, K], descending
        # Integer division written out (rather than %) so that it exports as plain ONNX Div/Mul/Sub.
        query = torch.div(index, c, rounding_mode="floor")  # [B, K]
        labels = index - query * c  # [B, K]
        picked = xyxy.gather(1, query[..., None].expand(b, k, 4))  # [B, K, 4]
        if trace is not None:
            trace["post.scores"] = scores.detach()
            trace["post.labels"] = labels.detach()
            trace["post.boxes"] = picked.detach()
        return labels, picked, scores

    def forward(self, outputs: Dict[str, Tensor], orig_sizes: Tensor, trace: Optional[Dict[str, Tensor]] = None
                ) -> Union[List[Dict[str, Tensor]], Tuple[Tensor, Tensor, Tensor]]:
        labels, boxes, scores = self.forward_tensors(outputs["pred_logits"], outputs["pred_boxes"], orig_sizes, trace)
        if self.deploy_mode:
            return labels, boxes, scores
        return [{"scores": s, "labels": l, "boxes": bx} for s, l, bx in zip(scores, labels, boxes)]


def build_postprocessor(cfg: dict) -> PostProcessor:
    """PostProcessor from a config mapping (keys = constructor argument names)."""
    return PostProcessor(**cfg)
