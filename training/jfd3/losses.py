"""The JFD3 training objective (jfd3_spec.md §4.3–4.5): DEIM detection losses + L_deb + L_FCSS.

    L = L_det + λ1·L_deb + λ2·L_FCSS

L_det sums, over the final layer, the auxiliary layers, the pre-decoder boxes, the encoder proposals,
and the denoising layers, the terms MAL, L1 (`loss_bbox`), GIoU, FGL and DDF, each weighted by the
weight of its base name (`loss_mal 1, loss_bbox 5, loss_giou 2, loss_fgl 0.15, loss_ddf 1.5`).
Keys of the returned dict: `loss_mal`, `loss_mal_aux_0`, `loss_mal_pre`, `loss_mal_enc_0`,
`loss_mal_dn_0`, `loss_mal_dn_pre`, ... plus `loss_deblur` and `loss_BR`. All values are unweighted
(`nan_to_num`'d); `SetCriterion.total(losses)` applies the weight dict.
"""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .matcher import HungarianMatcher, Indices, union_indices
from .models.dfine_decoder import weighting_function
from .util.box_ops import box_cxcywh_to_xyxy, box_iou, generalized_box_iou

# ---------------------------------------------------------------------------------------------------------
# Pieces (free functions with shapes)
# ---------------------------------------------------------------------------------------------------------


def matched_iou(pred_boxes: Tensor, tgt_boxes: Tensor) -> Tensor:
    """IoU of each matched pair; pred_boxes, tgt_boxes [K, 4] cxcywh -> [K] (detached)."""
    if pred_boxes.numel() == 0:
        return pred_boxes.new_zeros(0)
    iou, _ = box_iou(box_cxcywh_to_xyxy(pred_boxes.detach(), clamp_size=True), box_cxcywh_to_xyxy(tgt_boxes))
    return torch.diag(iou)


def fgl_targets(ref_points: Tensor, tgt_boxes: Tensor, reg_max: int, up: Tensor, reg_scale: Tensor):
    """FGL bin targets (§4.4). ref_points [K, 4] cxcywh (r_init), tgt_boxes [K, 4] cxcywh.

    τ per edge = distance of the target edge from the reference centre in units of w_ref/c, minus c/2
    (left (cx−x1)/(w/c) − c/2, top, right (x2−cx)/(w/c) − c/2, bottom). Returns (index [K·4] float:
    the left bin i, or 31.9 above the last edge, weight_right [K·4], weight_left [K·4]).
    """
    c = reg_scale.abs().to(torch.float32)
    pts = ref_points.detach().float()
    xyxy = box_cxcywh_to_xyxy(tgt_boxes.float())
    sw = pts[:, 2] / c + 1e-16
    sh = pts[:, 3] / c + 1e-16
    tau = torch.stack([(pts[:, 0] - xyxy[:, 0]) / sw - 0.5 * c, (pts[:, 1] - xyxy[:, 1]) / sh - 0.5 * c,
                       (xyxy[:, 2] - pts[:, 0]) / sw - 0.5 * c, (xyxy[:, 3] - pts[:, 1]) / sh - 0.5 * c],
                      -1).reshape(-1)  # [K·4]
    w = weighting_function(reg_max, up, reg_scale).to(tau.device)  # [R+1]
    idx = ((w[None, :] - tau[:, None]) <= 0).sum(1) - 1  # [K·4] left bin, −1 below W(0)
    below, above = idx < 0, idx >= reg_max
    inside = ~(below | above)
    li = idx.clamp(0, reg_max - 1)
    left_v, right_v = w[li], w[li + 1]
    w_right = torch.where(inside, (tau - left_v).abs() / ((tau - left_v).abs() + (right_v - tau).abs()),
                          torch.zeros_like(tau))
    w_right = torch.where(above, torch.ones_like(tau), w_right)
    w_left = 1.0 - w_right
    index = torch.where(above, torch.full_like(tau, reg_max - 0.1), li.to(tau.dtype))
    return index, w_right, w_left


def fgl_loss(corners: Tensor, index: Tensor, w_right: Tensor, w_left: Tensor, weight: Tensor,
             avg_factor: float) -> Tensor:
    """Fine-grained localisation: Σ weight·[w_left·CE(corners, i) + w_right·CE(corners, i+1)] / avg_factor.
    corners [K·4, R+1] logits, index/w_right/w_left/weight [K·4]."""
    left = index.long()
    loss = (F.cross_entropy(corners, left, reduction="none") * w_left
            + F.cross_entropy(corners, left + 1, reduction="none") * w_right)
    return (loss * weight).sum() / avg_factor


def ssim(x: Tensor, y: Tensor, data_range: float = 1.0, win_size: int = 11, sigma: float = 1.5,
         k1: float = 0.01, k2: float = 0.03) -> Tensor:
    """pytorch-msssim's SSIM: separable 11-tap Gaussian (σ 1.5) per channel, valid convolution, mean over
    the map, then channels and batch. x, y [B, C, H, W] -> scalar. A spatial dim shorter than the window
    is not filtered (as pytorch-msssim does)."""
    c = x.shape[1]
    coords = torch.arange(win_size, dtype=x.dtype, device=x.device) - win_size // 2
    g = torch.exp(-(coords ** 2) / (2 * sigma ** 2))
    g = g / g.sum()

    def blur(t: Tensor) -> Tensor:
        if t.shape[2] >= win_size:
            t = F.conv2d(t, g.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)
        if t.shape[3] >= win_size:
            t = F.conv2d(t, g.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
        return t

    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    mu1, mu2 = blur(x), blur(y)
    s11 = blur(x * x) - mu1 * mu1
    s22 = blur(y * y) - mu2 * mu2
    s12 = blur(x * y) - mu1 * mu2
    cs = (2 * s12 + c2) / (s11 + s22 + c2)
    smap = (2 * mu1 * mu2 + c1) / (mu1 * mu1 + mu2 * mu2 + c1) * cs
    return smap.flatten(2).mean(-1).mean()


def deblur_loss(blur_feats: Sequence[Tensor], clear_feats: Sequence[Tensor], reduction: str = "mean") -> Tensor:
    """L_deb (§4.5): L1 (mean) on F0..F2, 1 − SSIM on F3..F5, between the two branches (not detached);
    divided by 6 ("mean", the code) or summed ("sum", the paper)."""
    terms = [(b - c).abs().mean() for b, c in zip(blur_feats[:3], clear_feats[:3])]
    terms += [1 - ssim(b, c) for b, c in zip(blur_feats[3:6], clear_feats[3:6])]
    total = torch.stack(terms).sum()
    return total / 6 if reduction == "mean" else total


def fcss_loss(blur_feats: Sequence[Tensor], clear_feats: Sequence[Tensor]) -> Tensor:
    """L_FCSS (§4.5): Σ_stages (1 − cos(GAP(F_b), GAP(F_c))), mean over the batch. feats [B, C_s, H, W]."""
    total = 0.0
    for fb, fc in zip(blur_feats, clear_feats):
        gb, gc = fb.float().mean((2, 3)), fc.float().mean((2, 3))  # [B, C_s]
        cos = (gb * gc).sum(1) / (gb.norm(dim=1) * gc.norm(dim=1)).clamp(min=1e-8)
        total = total + (1 - cos)
    return total.mean()


# ---------------------------------------------------------------------------------------------------------
# The criterion
# ---------------------------------------------------------------------------------------------------------

DEFAULT_WEIGHTS = {"loss_mal": 1.0, "loss_bbox": 5.0, "loss_giou": 2.0, "loss_fgl": 0.15, "loss_ddf": 1.5,
                   "loss_deblur": 0.4, "loss_BR": 0.2}


class SetCriterion(nn.Module):
    """DEIM criterion + JFD3 terms. `forward(outputs, targets, step)` -> dict of unweighted named losses."""

    def __init__(self, matcher: HungarianMatcher, num_classes: int, weight_dict: Optional[Dict[str, float]] = None,
                 reg_max: int = 32, mal_gamma: float = 1.5, ddf_temperature: float = 5.0,
                 use_uni_set: bool = True, dual_branch: bool = True, deb_reduction: str = "mean",
                 lambda_switch_step: Optional[int] = None, lambda_deblur_after: float = 0.01,
                 lambda_br_after: float = 0.01, distributed: bool = False) -> None:
        super().__init__()
        self.matcher = matcher
        self.num_classes = num_classes
        self.weight_dict = dict(DEFAULT_WEIGHTS, **(weight_dict or {}))
        self.reg_max = reg_max
        self.mal_gamma = mal_gamma
        self.ddf_temperature = ddf_temperature
        self.use_uni_set = use_uni_set
        self.dual_branch = dual_branch
        self.deb_reduction = deb_reduction
        self.lambda_switch_step = lambda_switch_step
        self.lambda_after = {"loss_deblur": lambda_deblur_after, "loss_BR": lambda_br_after}
        self.distributed = distributed

    # --- weights -------------------------------------------------------------------------------------
    def weight(self, name: str, step: int = 0) -> float:
        """Weight of a named loss: by its base name (`loss_mal_aux_0` -> `loss_mal`); λ1/λ2 step down
        to their "after" values at `lambda_switch_step` (§4.5: the paper's epoch 20)."""
        base = "_".join(name.split("_")[:2])
        if base in self.lambda_after and self.lambda_switch_step is not None and step >= self.lambda_switch_step:
            return self.lambda_after[base]
        return self.weight_dict.get(base, 0.0)

    def total(self, losses: Dict[str, Tensor], step: int = 0) -> Tensor:
        return sum(self.weight(k, step) * v for k, v in losses.items())

    # --- normalisers ---------------------------------------------------------------------------------
    def _global_count(self, n: float, device) -> float:
        t = torch.tensor([float(n)], device=device)
        if self.distributed and torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.all_reduce(t)
            t = t / torch.distributed.get_world_size()
        return max(float(t.item()), 1.0)

    # --- single terms --------------------------------------------------------------------------------
    @staticmethod
    def _flat(indices: Indices):
        batch = torch.cat([torch.full_like(q, i) for i, (q, _) in enumerate(indices)])
        query = torch.cat([q for q, _ in indices])
        return batch, query

    def loss_mal(self, out: Dict, targets, indices: Indices, num_boxes: float) -> Dict[str, Tensor]:
        """MAL (§4.4): t = IoU^γ at the matched (query, class), weight = p^γ·(1−onehot) + onehot."""
        logits = out["pred_logits"].float()  # [B, Q, C]
        b, q = self._flat(indices)
        tgt_boxes = torch.cat([t["boxes"][j] for t, (_, j) in zip(targets, indices)])
        tgt_labels = torch.cat([t["labels"][j] for t, (_, j) in zip(targets, indices)])
        ious = matched_iou(out["pred_boxes"][b, q].float(), tgt_boxes.float())
        classes = torch.full(logits.shape[:2], self.num_classes, dtype=torch.int64, device=logits.device)
        classes[b, q] = tgt_labels
        onehot = F.one_hot(classes, self.num_classes + 1)[..., :-1].to(logits.dtype)  # [B, Q, C]
        score = torch.zeros(logits.shape[:2], dtype=logits.dtype, device=logits.device)
        score[b, q] = ious.to(logits.dtype)
        target = onehot * score[..., None] ** self.mal_gamma
        weight = torch.sigmoid(logits).detach() ** self.mal_gamma * (1 - onehot) + onehot
        loss = F.binary_cross_entropy_with_logits(logits, target, weight=weight, reduction="none")
        return {"loss_mal": loss.sum() / num_boxes}

    def loss_boxes(self, out: Dict, targets, indices: Indices, num_boxes: float) -> Dict[str, Tensor]:
        """L1 on cxcywh and 1 − GIoU on xyxy, summed over matched pairs / N."""
        b, q = self._flat(indices)
        src = out["pred_boxes"][b, q].float()  # [K, 4]
        tgt = torch.cat([t["boxes"][j] for t, (_, j) in zip(targets, indices)]).float()
        l1 = F.l1_loss(src, tgt, reduction="none").sum() / num_boxes
        giou = (1 - torch.diag(generalized_box_iou(box_cxcywh_to_xyxy(src, clamp_size=True),
                                                   box_cxcywh_to_xyxy(tgt)))).sum() / num_boxes
        return {"loss_bbox": l1, "loss_giou": giou}

    def loss_local(self, out: Dict, targets, indices: Indices, num_boxes: float, up: Tensor, reg_scale: Tensor,
                   ddf_counts: Optional[List] = None, is_dn: bool = False) -> Dict[str, Tensor]:
        """FGL on the matched queries' corner distributions; DDF against the teacher layer if present."""
        losses: Dict[str, Tensor] = {}
        b, q = self._flat(indices)
        tgt = torch.cat([t["boxes"][j] for t, (_, j) in zip(targets, indices)]).float()
        n1 = self.reg_max + 1
        corners_all = out["pred_corners"].float()  # [B, Q, 4·(R+1)]
        ious = matched_iou(out["pred_boxes"][b, q].float(), tgt)  # [K]
        index, w_right, w_left = fgl_targets(out["ref_points"][b, q], tgt, self.reg_max, up, reg_scale)
        weight = ious[:, None].repeat(1, 4).reshape(-1)
        losses["loss_fgl"] = fgl_loss(corners_all[b, q].reshape(-1, n1), index, w_right, w_left, weight,
                                      num_boxes)

        teacher = out.get("teacher_corners")
        if teacher is not None:
            student = corners_all.reshape(-1, n1)  # [B·Q·4, R+1]
            teach = teacher.detach().float().reshape(-1, n1)
            if torch.equal(student, teach):  # the final layer is its own teacher
                losses["loss_ddf"] = student.sum() * 0.0
                return losses
            conf = torch.sigmoid(out["teacher_logits"].detach().float()).max(-1)[0]  # [B, Q]
            mask = torch.zeros_like(conf, dtype=torch.bool)
            mask[b, q] = True
            conf = conf.clone()
            conf[b, q] = ious.to(conf.dtype)
            w_q = conf[..., None].repeat(1, 1, 4).reshape(-1)  # [B·Q·4]
            m = mask[..., None].repeat(1, 1, 4).reshape(-1)
            t = self.ddf_temperature
            kl = F.kl_div(F.log_softmax(student / t, 1), F.softmax(teach / t, 1), reduction="none").sum(-1)
            kl = w_q * (t * t) * kl
            if not is_dn:
                s = 8.0 / conf.shape[0]
                ddf_counts[:] = [math.sqrt(float(m.sum()) * s), math.sqrt(float((~m).sum()) * s)]
            n_pos, n_neg = ddf_counts
            pos = kl[m].mean() if m.any() else kl.sum() * 0.0
            neg = kl[~m].mean() if (~m).any() else kl.sum() * 0.0
            losses["loss_ddf"] = (pos * n_pos + neg * n_neg) / max(n_pos + n_neg, 1e-12)
        return losses

    # --- one output ----------------------------------------------------------------------------------
    def _output_losses(self, out: Dict, targets, own: Indices, go: Indices, num_boxes: float, num_go: float,
                       suffix: str, up: Tensor, reg_scale: Tensor, ddf_counts: List, is_dn: bool = False):
        box_idx, box_n = (go, num_go) if (self.use_uni_set and not is_dn) else (own, num_boxes)
        terms = dict(self.loss_mal(out, targets, own, num_boxes))
        terms.update(self.loss_boxes(out, targets, box_idx, box_n))
        if "pred_corners" in out:
            terms.update(self.loss_local(out, targets, box_idx, box_n, up, reg_scale, ddf_counts, is_dn))
        return {k + suffix: torch.nan_to_num(v, nan=0.0) for k, v in terms.items()}

    @staticmethod
    def dn_indices(dn_meta: Dict, targets) -> Indices:
        """Denoising pairs: positive query k of group g <-> GT k (§4.2)."""
        out: Indices = []
        for i, t in enumerate(targets):
            n = len(t["labels"])
            if n > 0 and dn_meta["dn_positive_idx"] is not None:
                gt = torch.arange(n, dtype=torch.int64).repeat(dn_meta["dn_num_group"])
                out.append((dn_meta["dn_positive_idx"][i].cpu(), gt))
            else:
                empty = torch.zeros(0, dtype=torch.int64)
                out.append((empty, empty.clone()))
        return out

    def forward(self, outputs: Dict, targets: Sequence[Dict[str, Tensor]], step: int = 0) -> Dict[str, Tensor]:
        device = outputs["pred_logits"].device
        up, reg_scale = outputs["up"], outputs["reg_scale"]
        num_boxes = self._global_count(sum(len(t["labels"]) for t in targets), device)

        main = {k: v for k, v in outputs.items() if k in ("pred_logits", "pred_boxes", "pred_corners", "ref_points")}
        aux = outputs.get("aux_outputs", [])
        pre = outputs.get("pre_outputs")
        enc = outputs.get("enc_aux_outputs", [])

        def to_dev(ind: Indices) -> Indices:
            return [(q.to(device), g.to(device)) for q, g in ind]

        own_main = self.matcher(main, targets)
        own_aux = [self.matcher(a, targets) for a in aux]
        own_pre = self.matcher(pre, targets) if pre is not None else None
        own_enc = [self.matcher(e, targets) for e in enc]
        pool = [own_main] + own_aux + ([own_pre] if own_pre is not None else []) + own_enc
        go = union_indices(pool)
        num_go = self._global_count(sum(len(q) for q, _ in go), device)
        go = to_dev(go)

        losses: Dict[str, Tensor] = {}
        ddf_counts: List[float] = [0.0, 0.0]
        common = dict(num_boxes=num_boxes, num_go=num_go, up=up, reg_scale=reg_scale, ddf_counts=ddf_counts)
        losses.update(self._output_losses(main, targets, to_dev(own_main), go, suffix="", **common))
        for i, (a, ind) in enumerate(zip(aux, own_aux)):
            losses.update(self._output_losses(a, targets, to_dev(ind), go, suffix=f"_aux_{i}", **common))
        if pre is not None:
            losses.update(self._output_losses(pre, targets, to_dev(own_pre), go, suffix="_pre", **common))
        for i, (e, ind) in enumerate(zip(enc, own_enc)):
            losses.update(self._output_losses(e, targets, to_dev(ind), go, suffix=f"_enc_{i}", **common))

        dn_meta = outputs.get("dn_meta")
        if dn_meta is not None and "dn_outputs" in outputs and dn_meta["dn_positive_idx"] is not None:
            dn_ind = to_dev(self.dn_indices(dn_meta, targets))
            dn_common = dict(common, num_boxes=num_boxes * dn_meta["dn_num_group"])
            for i, d in enumerate(outputs["dn_outputs"]):
                losses.update(self._output_losses(d, targets, dn_ind, dn_ind, suffix=f"_dn_{i}", is_dn=True,
                                                  **dn_common))
            if "dn_pre_outputs" in outputs:
                losses.update(self._output_losses(outputs["dn_pre_outputs"], targets, dn_ind, dn_ind,
                                                  suffix="_dn_pre", is_dn=True, **dn_common))

        if self.dual_branch and outputs.get("blur_inner_feats"):
            losses["loss_deblur"] = torch.nan_to_num(
                deblur_loss(outputs["blur_inner_feats"], outputs["clear_inner_feats"], self.deb_reduction), nan=0.0)
        if self.dual_branch and outputs.get("clear_backbone_feats"):
            losses["loss_BR"] = torch.nan_to_num(
                fcss_loss(outputs["blur_backbone_feats"], outputs["clear_backbone_feats"]), nan=0.0)
        return losses


def build_criterion(cfg: Dict, num_classes: int, dual_branch: bool, distributed: bool = False) -> SetCriterion:
    """The criterion from the config's "loss" mapping: {"matcher": {...}, "weight_dict": {...}, other
    SetCriterion arguments}."""
    from .matcher import build_matcher
    cfg = dict(cfg)
    matcher = build_matcher(cfg.pop("matcher", {}))
    return SetCriterion(matcher, num_classes, dual_branch=dual_branch, distributed=distributed, **cfg)
