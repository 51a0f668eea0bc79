"""D-FINE transformer decoder with fine-grained distribution refinement (jfd3_spec.md §2.6, §4.1, §4.2).

`DFINETransformer(feats=[P4, P5])`, N config (1,177,597 parameters for C = 1), keys = official
`decoder.*` of Appendix A:

  1. memory M = concat(flatten(P4), flatten(P5))                       # [B, T, 128], level 0 first
  2. query selection (§2.6.1): O = enc_output(M ⊙ valid); top-Q tokens by max_c enc_score_head(O);
     content = O[idx], r⁰ = σ(enc_bbox_head(O[idx]) + anchor_logit[idx])  # [B, Q, 128], [B, Q, 4]
  3. three decoder layers (§2.6.2): self-attention, deformable cross-attention over M (8 heads × (6+6)
     points, one soft-max across both levels, no value/output projection), gate, FFN;
  4. FDR (§2.6.3): each layer predicts 4×33 corner logits (residual across layers) whose expectations
     under W(n) are edge distances relative to r_init = σ(pre_bbox_head(t₀) + logit(r⁰)).

Eval: {"pred_logits" [B,Q,C], "pred_boxes" [B,Q,4] cxcywh in [0,1]} of the last layer.
Train: the DEIM output dict of §4.1 (+ denoising outputs of §4.2 when targets are given).
"""
import copy
import math
from collections import OrderedDict
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..util.box_ops import box_xyxy_to_cxcywh, inverse_sigmoid
from .denoising import get_contrastive_denoising_training_group

SpatialShapes = List[Tuple[int, int]]


def _make_activation(name: Optional[str]) -> nn.Module:
    """Activation by its config name (DEIM: 'silu' everywhere in the decoder, stock D-FINE: 'relu')."""
    if name is None:
        return nn.Identity()
    table = {"silu": nn.SiLU, "relu": nn.ReLU, "gelu": nn.GELU, "identity": nn.Identity}
    if name.lower() not in table:
        raise ValueError(f"unknown activation '{name}', expected one of {sorted(table)} or None")
    return table[name.lower()]()


def bias_init_with_prob(prior_prob: float) -> float:
    """Bias whose sigmoid is prior_prob: −ln((1 − p)/p); 0.01 -> −4.595 (focal-loss prior)."""
    return float(-math.log((1 - prior_prob) / prior_prob))


class MLP(nn.Module):
    """`num_layers` Linear layers (`layers.0 … layers.{L−1}`), activation after all but the last."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int, act: str = "relu") -> None:
        super().__init__()
        dims_in = [input_dim] + [hidden_dim] * (num_layers - 1)
        dims_out = [hidden_dim] * (num_layers - 1) + [output_dim]
        self.layers = nn.ModuleList([nn.Linear(i, o) for i, o in zip(dims_in, dims_out)])
        self.act = _make_activation(act)

    def forward(self, x: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = self.act(x)
        return x


# ---------------------------------------------------------------------------------------------------------
# Deformable cross-attention
# ---------------------------------------------------------------------------------------------------------

def split_value_by_level(memory: Tensor, spatial_shapes: SpatialShapes, num_heads: int) -> List[Tensor]:
    """memory [B, T, D] -> per level [B·heads, D/heads, h_l, w_l].

    Head h owns the contiguous channel slice h·hd … (h+1)·hd − 1 (spec §2.6.2); the memory itself is the
    value (D-FINE has no value projection), so this is done once per forward and shared by all layers.
    """
    b, t, d = memory.shape
    value = memory.reshape(b, t, num_heads, d // num_heads).permute(0, 2, 3, 1)  # [B, heads, hd, T]
    levels = value.split([h * w for h, w in spatial_shapes], dim=-1)
    return [v.reshape(b * num_heads, d // num_heads, h, w) for v, (h, w) in zip(levels, spatial_shapes)]


def deformable_attention_core(value: List[Tensor], spatial_shapes: SpatialShapes, sampling_locations: Tensor,
                              attention_weights: Tensor, num_points_list: Sequence[int]) -> Tensor:
    """Multi-scale deformable attention sampling, `grid_sample` form (bilinear, zero padding,
    align_corners=False: location (u, v) ∈ [0,1]² reads pixel (u·W − 0.5, v·H − 0.5), taps outside
    the map contribute 0; spec §2.0).

    value: per level [B·heads, hd, h_l, w_l] (from split_value_by_level)
    sampling_locations: [B, Q, heads, P, 2] normalised (x, y), points of level 0 first (P = Σ num_points_list)
    attention_weights: [B, Q, heads, P], already normalised over all P points of a head
    returns: [B, Q, heads·hd]
    """
    bh, hd = value[0].shape[:2]
    b, q, heads, p, _ = sampling_locations.shape
    grids = 2 * sampling_locations - 1  # grid_sample wants [−1, 1]
    grids = grids.permute(0, 2, 1, 3, 4).flatten(0, 1)  # [B·heads, Q, P, 2]
    sampled = []
    for v, grid in zip(value, grids.split(list(num_points_list), dim=-2)):
        # [B·heads, hd, Q, P_l]
        sampled.append(F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False))
    weights = attention_weights.permute(0, 2, 1, 3).reshape(bh, 1, q, p)  # [B·heads, 1, Q, P]
    out = (torch.cat(sampled, dim=-1) * weights).sum(-1)  # [B·heads, hd, Q]
    return out.reshape(b, heads * hd, q).permute(0, 2, 1)  # [B, Q, heads·hd]


class MSDeformableAttention(nn.Module):
    """Deformable cross-attention of a decoder layer (`cross_attn.*`).

    With query z [B,Q,D] and reference box r = (cx, cy, w, h):
      Δ = sampling_offsets(z) -> [heads, P, 2];  α = softmax_P(attention_weights(z)) -> [heads, P];
      ℓ[h,p] = r.xy + Δ[h,p] · (1/P_level(p)) · r.wh · offset_scale;
      out[h·hd + c] = Σ_p α[h,p] · bilinear(M_h on level(p), ℓ[h,p])[c].
    """

    def __init__(self, embed_dim: int = 128, num_heads: int = 8, num_points: Sequence[int] = (6, 6),
                 offset_scale: float = 0.5) -> None:
        super().__init__()
        if embed_dim % num_heads != 0:
            raise ValueError(f"embed_dim {embed_dim} must be divisible by num_heads {num_heads}")
        self.embed_dim, self.num_heads = embed_dim, num_heads
        self.num_points_list = list(num_points)
        self.total_points = sum(self.num_points_list)
        self.offset_scale = offset_scale
        # Stored in official checkpoints, hence a (persistent) buffer: 1/P_l for every point of level l.
        scale = [1.0 / n for n in self.num_points_list for _ in range(n)]
        self.register_buffer("num_points_scale", torch.tensor(scale, dtype=torch.float32))
        self.sampling_offsets = nn.Linear(embed_dim, num_heads * self.total_points * 2)
        self.attention_weights = nn.Linear(embed_dim, num_heads * self.total_points)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # Start as a fixed star of points: head h looks along direction h·2π/heads (scaled so its larger
        # component is 1), point k of a level at distance k; uniform attention (spec §4.6).
        nn.init.constant_(self.sampling_offsets.weight, 0)
        thetas = torch.arange(self.num_heads, dtype=torch.float32) * (2.0 * math.pi / self.num_heads)
        grid = torch.stack([thetas.cos(), thetas.sin()], -1)  # [heads, 2]
        grid = grid / grid.abs().max(-1, keepdim=True).values
        grid = grid.reshape(self.num_heads, 1, 2).tile([1, self.total_points, 1])  # [heads, P, 2]
        steps = torch.cat([torch.arange(1, n + 1) for n in self.num_points_list]).reshape(1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_((grid * steps).flatten())
        nn.init.constant_(self.attention_weights.weight, 0)
        nn.init.constant_(self.attention_weights.bias, 0)

    def forward(self, query: Tensor, reference_points: Tensor, value: List[Tensor],
                spatial_shapes: SpatialShapes) -> Tensor:
        # query [B, Q, D], reference_points [B, Q, 4] cxcywh, value from split_value_by_level.
        b, q = query.shape[:2]
        offsets = self.sampling_offsets(query).reshape(b, q, self.num_heads, self.total_points, 2)
        weights = self.attention_weights(query).reshape(b, q, self.num_heads, self.total_points)
        weights = F.softmax(weights, dim=-1)  # one soft-max over the points of all levels
        ref = reference_points[:, :, None, None, :]  # [B, Q, 1, 1, 4]
        scale = self.num_points_scale.to(query.dtype)[:, None]  # [P, 1]
        locations = ref[..., :2] + offsets * scale * ref[..., 2:] * self.offset_scale  # [B, Q, heads, P, 2]
        return deformable_attention_core(value, spatial_shapes, locations, weights, self.num_points_list)


class Gate(nn.Module):
    """γ = σ(gate(concat[x1, x2])); norm(γ[:D]·x1 + γ[D:]·x2). Zero init -> both inputs weighted 0.5."""

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.gate = nn.Linear(2 * d_model, 2 * d_model)
        nn.init.constant_(self.gate.weight, 0)
        nn.init.constant_(self.gate.bias, bias_init_with_prob(0.5))
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:
        g1, g2 = torch.sigmoid(self.gate(torch.cat([x1, x2], dim=-1))).chunk(2, dim=-1)
        return self.norm(g1 * x1 + g2 * x2)


class TransformerDecoderLayer(nn.Module):
    """One D-FINE decoder layer (spec §2.6.2); `target` [B, Q, D] -> [B, Q, D]."""

    def __init__(self, d_model: int = 128, n_head: int = 8, dim_feedforward: int = 512, dropout: float = 0.0,
                 activation: str = "silu", n_points: Sequence[int] = (6, 6)) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, n_head, dropout=dropout, batch_first=True)
        self.dropout1 = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.cross_attn = MSDeformableAttention(d_model, n_head, n_points)
        self.dropout2 = nn.Dropout(dropout)
        self.gateway = Gate(d_model)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.activation = _make_activation(activation)
        self.dropout3 = nn.Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.dropout4 = nn.Dropout(dropout)
        self.norm3 = nn.LayerNorm(d_model)
        nn.init.xavier_uniform_(self.linear1.weight)
        nn.init.xavier_uniform_(self.linear2.weight)

    def forward(self, target: Tensor, reference_points: Tensor, value: List[Tensor], spatial_shapes: SpatialShapes,
                attn_mask: Optional[Tensor] = None, query_pos_embed: Optional[Tensor] = None) -> Tensor:
        q = k = target if query_pos_embed is None else target + query_pos_embed
        attn, _ = self.self_attn(q, k, value=target, attn_mask=attn_mask, need_weights=False)
        target = self.norm1(target + self.dropout1(attn))
        z = target if query_pos_embed is None else target + query_pos_embed
        cross = self.cross_attn(z, reference_points, value, spatial_shapes)  # [B, Q, D]
        target = self.gateway(target, self.dropout2(cross))
        ffn = self.linear2(self.dropout3(self.activation(self.linear1(target))))
        # The clamp keeps fp16 (AMP) activations finite before the norm.
        return self.norm3((target + self.dropout4(ffn)).clamp(min=-65504, max=65504))


class LQE(nn.Module):
    """Localisation quality estimate: per edge the top-k probabilities of the corner distribution and
    their mean (edge-major, 4·(k+1) numbers) -> MLP -> one scalar added to every class logit."""

    def __init__(self, k: int = 4, hidden_dim: int = 64, num_layers: int = 2, reg_max: int = 32,
                 act: str = "silu") -> None:
        super().__init__()
        self.k, self.reg_max = k, reg_max
        self.reg_conf = MLP(4 * (k + 1), hidden_dim, 1, num_layers, act=act)
        # Zero last layer: quality starts neutral so the early classifier is not perturbed.
        nn.init.constant_(self.reg_conf.layers[-1].weight, 0)
        nn.init.constant_(self.reg_conf.layers[-1].bias, 0)

    def forward(self, scores: Tensor, pred_corners: Tensor) -> Tensor:
        # scores [B, Q, C], pred_corners [B, Q, 4·(reg_max+1)]
        b, q, _ = pred_corners.shape
        prob = F.softmax(pred_corners.reshape(b, q, 4, self.reg_max + 1), dim=-1)  # [B, Q, 4, 33]
        top, _ = prob.topk(self.k, dim=-1)  # [B, Q, 4, k], descending
        stat = torch.cat([top, top.mean(dim=-1, keepdim=True)], dim=-1)  # [B, Q, 4, k+1]
        return scores + self.reg_conf(stat.reshape(b, q, -1))  # [B, Q, C]


# ---------------------------------------------------------------------------------------------------------
# Fine-grained distribution refinement
# ---------------------------------------------------------------------------------------------------------

def weighting_function(reg_max: int, up: Tensor, reg_scale: Tensor) -> Tensor:
    """W(n), n = 0 … reg_max (spec §2.6.3): the distance value of each corner-distribution bin.

    a1 = |up|·|c|, a2 = 2·a1, step = (a1 + 1)^(2/(reg_max − 2));
    W = [−a2, −(step^(R/2−1) − 1), …, −(step − 1), 0, step − 1, …, step^(R/2−1) − 1, a2].
    Bins are dense near 0 (small corrections) and sparse at the ends.
    up [1] float, reg_scale [1] (int64 or float) -> [R+1], float32.
    """
    up = up.abs().to(torch.float32)
    a1 = up[0] * reg_scale.abs().to(torch.float32)  # [1]
    a2 = a1 * 2
    step = (a1 + 1) ** (2 / (reg_max - 2))  # [1]
    left = [-(step ** i) + 1 for i in range(reg_max // 2 - 1, 0, -1)]
    right = [step ** i - 1 for i in range(1, reg_max // 2)]
    return torch.cat([-a2] + left + [torch.zeros_like(a1)] + right + [a2], dim=0)  # [R+1]


def distribution_to_distance(pred_corners: Tensor, project: Tensor) -> Tensor:
    """Expected edge distance: softmax over the R+1 bins of each edge, dotted with W.
    pred_corners [..., 4·(R+1)], project [R+1] -> [..., 4] (left, top, right, bottom)."""
    shape = pred_corners.shape
    prob = F.softmax(pred_corners.reshape(-1, project.shape[0]), dim=1)  # [N·4, R+1]
    return F.linear(prob, project.to(prob.dtype)[None]).reshape(*shape[:-1], 4)


def distance2bbox(points: Tensor, distance: Tensor, reg_scale: Tensor) -> Tensor:
    """Decode edge distances against reference boxes (spec §2.6.3 step 5).

    points [..., 4] cxcywh, distance [..., 4] (l, t, r, b) in units of w/c (h/c), c = |reg_scale|:
    x1 = cx − (c/2 + d_l)·w/c, …; returns [..., 4] cxcywh.
    """
    c = reg_scale.abs().to(points.dtype)
    x1 = points[..., 0] - (0.5 * c + distance[..., 0]) * (points[..., 2] / c)
    y1 = points[..., 1] - (0.5 * c + distance[..., 1]) * (points[..., 3] / c)
    x2 = points[..., 0] + (0.5 * c + distance[..., 2]) * (points[..., 2] / c)
    y2 = points[..., 1] + (0.5 * c + distance[..., 3]) * (points[..., 3] / c)
    return box_xyxy_to_cxcywh(torch.stack([x1, y1, x2, y2], -1))


class TransformerDecoder(nn.Module):
    """The layer stack with FDR (`decoder.decoder.*`). The heads live in DFINETransformer (their official
    keys are `decoder.dec_bbox_head.*` etc.) and are passed into forward.

    `up` / `reg_scale` are the very Parameter objects of the parent, so the state_dict lists them twice
    (`decoder.up` and `decoder.decoder.up`) while parameters() counts them once.
    """

    def __init__(self, hidden_dim: int, decoder_layer: TransformerDecoderLayer, num_layers: int, reg_max: int,
                 reg_scale: nn.Parameter, up: nn.Parameter, eval_idx: int = -1, lqe_act: str = "silu") -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.num_layers = num_layers
        self.eval_idx = eval_idx if eval_idx >= 0 else num_layers + eval_idx
        self.up, self.reg_scale, self.reg_max = up, reg_scale, reg_max
        self.layers = nn.ModuleList([copy.deepcopy(decoder_layer) for _ in range(num_layers)])
        self.lqe_layers = nn.ModuleList([LQE(4, 64, 2, reg_max, act=lqe_act) for _ in range(num_layers)])

    def convert_to_deploy(self) -> None:
        """Precompute W(n), drop layers past eval_idx and the unused LQEs (spec §3)."""
        self.register_buffer("project", weighting_function(self.reg_max, self.up, self.reg_scale).detach(),
                             persistent=False)
        self.layers = self.layers[:self.eval_idx + 1]
        self.lqe_layers = nn.ModuleList([nn.Identity()] * self.eval_idx + [self.lqe_layers[self.eval_idx]])

    def forward(self, target: Tensor, ref_points_unact: Tensor, memory: Tensor, spatial_shapes: SpatialShapes,
                bbox_head: nn.ModuleList, score_head: nn.ModuleList, query_pos_head: nn.Module,
                pre_bbox_head: nn.Module, attn_mask: Optional[Tensor] = None,
                trace: Optional[Dict[str, Tensor]] = None) -> Tuple[Tensor, ...]:
        """target [B, Q, D] (detached content), ref_points_unact [B, Q, 4] (detached logits), memory [B, T, D].

        Returns stacked per-layer (boxes [L', B, Q, 4], logits [L', B, Q, C], corners [L', B, Q, 132],
        refs [L', B, Q, 4]) plus pre_boxes [B, Q, 4] and pre_logits [B, Q, C] (None in eval); L' = all
        layers in training, only the eval layer in eval.
        """
        value = split_value_by_level(memory, spatial_shapes, self.layers[0].cross_attn.num_heads)
        if hasattr(self, "project"):
            project = self.project  # deploy form: precomputed
        else:
            project = weighting_function(self.reg_max, self.up, self.reg_scale)

        out_boxes, out_logits, out_corners, out_refs = [], [], [], []
        pre_boxes = pre_logits = None
        output = target
        # State carried across layers (§2.6.3): the previous layer's feature (detached) and its corner
        # logits (not detached: the residual corner chain back-propagates through all layers).
        output_detach: Union[Tensor, float] = 0.0
        corners_prev: Union[Tensor, float] = 0.0
        ref_detach = torch.sigmoid(ref_points_unact)  # [B, Q, 4]
        ref_initial = ref_detach
        for i, layer in enumerate(self.layers):
            query_pos = query_pos_head(ref_detach).clamp(min=-10, max=10)  # [B, Q, D]
            output = layer(output, ref_detach, value, spatial_shapes, attn_mask, query_pos)  # [B, Q, D]

            if i == 0:
                # r_init: the fixed reference of every layer's box decode. Its own loss keeps gradients,
                # but as a reference it is detached.
                pre_boxes = torch.sigmoid(pre_bbox_head(output) + inverse_sigmoid(ref_detach))  # [B, Q, 4]
                ref_initial = pre_boxes.detach()
                if self.training:
                    pre_logits = score_head[0](output)  # "pre scores": no LQE
                if trace is not None:
                    trace["dec.r_init"] = ref_initial

            corners = bbox_head[i](output + output_detach) + corners_prev  # [B, Q, 4·(R+1)]
            boxes = distance2bbox(ref_initial, distribution_to_distance(corners, project), self.reg_scale)
            if trace is not None:
                trace[f"dec.layer{i}.t"] = output.detach()
                trace[f"dec.layer{i}.corners"] = corners.detach()
                trace[f"dec.layer{i}.box"] = boxes.detach()

            if self.training or i == self.eval_idx:
                logits = self.lqe_layers[i](score_head[i](output), corners)  # [B, Q, C]
                out_logits.append(logits)
                out_boxes.append(boxes)
                out_corners.append(corners)
                out_refs.append(ref_initial)
                if not self.training:
                    break

            corners_prev = corners
            ref_detach = boxes.detach()
            output_detach = output.detach()

        return (torch.stack(out_boxes), torch.stack(out_logits), torch.stack(out_corners), torch.stack(out_refs),
                pre_boxes, pre_logits)


# ---------------------------------------------------------------------------------------------------------
# The decoder module
# ---------------------------------------------------------------------------------------------------------

class DFINETransformer(nn.Module):
    """D-FINE decoder head; defaults = JFD3-N / DEIM-N (spec §0), except `num_classes`.

    forward(feats=[P4, P5] each [B, 128, h_l, w_l], targets=None, trace=None) -> dict (see module doc).
    `eval_spatial_size` (H, W) only shapes the `anchors` / `valid_mask` buffers kept for strict loading
    of official checkpoints; the anchors actually used are generated for the runtime feature sizes.
    `num_queries` must not exceed the number of memory tokens (300 needs at least a 320×320 input).
    `activation` drives the FFNs (and the LQEs unless `lqe_act` is given), `mlp_act` all other MLPs;
    stock D-FINE is activation='relu', mlp_act='relu', lqe_act='relu' (spec §5 item 18).
    """

    def __init__(self, num_classes: int = 1, hidden_dim: int = 128, num_queries: int = 300,
                 feat_channels: Sequence[int] = (128, 128), feat_strides: Sequence[int] = (16, 32),
                 num_levels: int = 2, num_points: Sequence[int] = (6, 6), nhead: int = 8, num_layers: int = 3,
                 dim_feedforward: int = 512, dropout: float = 0.0, activation: str = "silu", mlp_act: str = "silu",
                 lqe_act: Optional[str] = None, num_denoising: int = 100, label_noise_ratio: float = 0.5,
                 box_noise_scale: float = 1.0, eval_spatial_size: Optional[Tuple[int, int]] = (640, 640),
                 eval_idx: int = -1, eps: float = 1e-2, aux_loss: bool = True, reg_max: int = 32,
                 reg_scale: Union[int, float] = 4) -> None:
        super().__init__()
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        if len(feat_channels) != num_levels or len(feat_strides) != num_levels or len(num_points) != num_levels:
            raise ValueError("feat_channels, feat_strides and num_points need one entry per level "
                             f"(num_levels={num_levels}), got {feat_channels}, {feat_strides}, {num_points}")
        self.num_classes = num_classes
        self.hidden_dim = hidden_dim
        self.num_queries = num_queries
        self.feat_strides = list(feat_strides)
        self.num_levels = num_levels
        self.nhead = nhead
        self.num_layers = num_layers
        self.eps = eps
        self.aux_loss = aux_loss
        self.reg_max = reg_max
        self.eval_spatial_size = tuple(eval_spatial_size) if eval_spatial_size else None
        self.eval_idx = eval_idx if eval_idx >= 0 else num_layers + eval_idx
        self.num_denoising = num_denoising
        self.label_noise_ratio = label_noise_ratio
        self.box_noise_scale = box_noise_scale

        # Non-trainable constants stored in checkpoints. reg_scale keeps the config value's type, like
        # upstream: DEIM's YAML says `reg_scale: 4` (an int), so official checkpoints hold int64 [4].
        self.up = nn.Parameter(torch.tensor([0.5]), requires_grad=False)
        self.reg_scale = nn.Parameter(torch.tensor([reg_scale]), requires_grad=False)

        # Identity when the encoder already gives hidden_dim channels (N), otherwise a 1x1 conv+BN.
        self.input_proj = nn.ModuleList()
        for c in feat_channels:
            if c == hidden_dim:
                self.input_proj.append(nn.Identity())
            else:
                self.input_proj.append(nn.Sequential(OrderedDict([
                    ("conv", nn.Conv2d(c, hidden_dim, 1, bias=False)), ("norm", nn.BatchNorm2d(hidden_dim))])))

        layer = TransformerDecoderLayer(hidden_dim, nhead, dim_feedforward, dropout, activation, num_points)
        self.decoder = TransformerDecoder(hidden_dim, layer, num_layers, reg_max, self.reg_scale, self.up,
                                          eval_idx, lqe_act=lqe_act or activation)

        if num_denoising > 0:
            # Row C is the padding class of padded GT slots (zero vector, no gradient).
            self.denoising_class_embed = nn.Embedding(num_classes + 1, hidden_dim, padding_idx=num_classes)

        self.query_pos_head = MLP(4, 2 * hidden_dim, hidden_dim, 2, act=mlp_act)
        self.enc_output = nn.Sequential(OrderedDict([("proj", nn.Linear(hidden_dim, hidden_dim)),
                                                     ("norm", nn.LayerNorm(hidden_dim))]))
        self.enc_score_head = nn.Linear(hidden_dim, num_classes)
        self.enc_bbox_head = MLP(hidden_dim, hidden_dim, 4, 3, act=mlp_act)
        self.dec_score_head = nn.ModuleList([nn.Linear(hidden_dim, num_classes) for _ in range(num_layers)])
        self.pre_bbox_head = MLP(hidden_dim, hidden_dim, 4, 3, act=mlp_act)
        self.dec_bbox_head = nn.ModuleList([MLP(hidden_dim, hidden_dim, 4 * (reg_max + 1), 3, act=mlp_act)
                                            for _ in range(num_layers)])

        self._anchor_cache: Dict[tuple, Tuple[Tensor, Tensor]] = {}
        if self.eval_spatial_size:
            h, w = self.eval_spatial_size
            shapes = [(int(h / s), int(w / s)) for s in self.feat_strides]
            anchors, valid_mask = self._generate_anchors(shapes)
            self.register_buffer("anchors", anchors)  # [1, T, 4]
            self.register_buffer("valid_mask", valid_mask)  # [1, T, 1] bool
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        """Initialisation of spec §4.6 for the parts this module owns (the attention, gate and LQE init
        happens in their constructors)."""
        prior = bias_init_with_prob(0.01)  # −4.595: every query starts as "background" under focal loss
        nn.init.constant_(self.enc_score_head.bias, prior)
        # Zero last layers: the first boxes are exactly the anchors / r⁰ / r_init, and the first corner
        # distributions are uniform.
        for head in [self.enc_bbox_head, self.pre_bbox_head, *self.dec_bbox_head]:
            nn.init.constant_(head.layers[-1].weight, 0)
            nn.init.constant_(head.layers[-1].bias, 0)
        for cls in self.dec_score_head:
            nn.init.constant_(cls.bias, prior)
        nn.init.xavier_uniform_(self.enc_output.proj.weight)
        nn.init.xavier_uniform_(self.query_pos_head.layers[0].weight)
        nn.init.xavier_uniform_(self.query_pos_head.layers[1].weight)
        for proj in self.input_proj:
            if isinstance(proj, nn.Sequential):
                nn.init.xavier_uniform_(proj.conv.weight)

    def _generate_anchors(self, spatial_shapes: SpatialShapes, grid_size: float = 0.05) -> Tuple[Tensor, Tensor]:
        """Anchor logits [1, T, 4] and validity [1, T, 1] (spec §2.6.1 step 2): token (y, x) of level l
        has a = ((x+0.5)/w, (y+0.5)/h, 0.05·2^l, 0.05·2^l); valid iff all coordinates are in (eps, 1−eps);
        invalid anchors get logit +inf."""
        anchors = []
        for lvl, (h, w) in enumerate(spatial_shapes):
            gy, gx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
            xy = (torch.stack([gx, gy], dim=-1).to(torch.float32) + 0.5) / torch.tensor([w, h], dtype=torch.float32)
            wh = torch.full_like(xy, grid_size * (2.0 ** lvl))
            anchors.append(torch.cat([xy, wh], dim=-1).reshape(1, h * w, 4))
        anchors = torch.cat(anchors, dim=1)  # [1, T, 4]
        valid = ((anchors > self.eps) & (anchors < 1 - self.eps)).all(-1, keepdim=True)  # [1, T, 1]
        logits = torch.log(anchors / (1 - anchors))
        return torch.where(valid, logits, torch.full_like(logits, float("inf"))), valid

    def runtime_anchors(self, spatial_shapes: SpatialShapes, device: torch.device) -> Tuple[Tensor, Tensor]:
        """Anchors for the actual feature sizes, generated once per (sizes, device)."""
        key = (tuple(spatial_shapes), device)
        if key not in self._anchor_cache:
            anchors, valid = self._generate_anchors(spatial_shapes)
            self._anchor_cache[key] = (anchors.to(device), valid.to(device))
        return self._anchor_cache[key]

    def _get_encoder_input(self, feats: List[Tensor]) -> Tuple[Tensor, SpatialShapes]:
        if len(feats) != self.num_levels:
            raise ValueError(f"DFINETransformer expects {self.num_levels} feature maps, got {len(feats)}")
        flat, shapes = [], []
        for proj, feat in zip(self.input_proj, feats):
            feat = proj(feat)  # [B, D, h, w]
            shapes.append((int(feat.shape[2]), int(feat.shape[3])))
            flat.append(feat.flatten(2).permute(0, 2, 1))  # [B, h·w, D], row-major
        return torch.cat(flat, dim=1), shapes  # [B, T, D]

    def _get_decoder_input(self, memory: Tensor, spatial_shapes: SpatialShapes,
                           trace: Optional[Dict[str, Tensor]]) -> Tuple[Tensor, Tensor, Tensor, Optional[Tensor]]:
        """Encoder-side query selection (spec §2.6.1).

        Returns content [B, Q, D] and ref logits [B, Q, 4] (both detached, as the decoder input), the
        undetached ref logits (for the encoder auxiliary loss) and the top-k encoder logits (training only).
        """
        b, t, d = memory.shape
        if t < self.num_queries:
            raise ValueError(f"{t} memory tokens cannot provide num_queries={self.num_queries}; "
                             "use a larger input or a smaller num_queries")
        anchors, valid = self.runtime_anchors(spatial_shapes, memory.device)  # [1, T, 4], [1, T, 1]
        output = self.enc_output(valid.to(memory.dtype) * memory)  # O [B, T, D]
        logits = self.enc_score_head(output)  # [B, T, C]
        _, idx = torch.topk(logits.max(-1).values, self.num_queries, dim=-1)  # [B, Q] int64, descending

        topk_output = output.gather(1, idx[..., None].expand(b, self.num_queries, d))  # [B, Q, D]
        topk_anchors = anchors.expand(b, -1, -1).gather(1, idx[..., None].expand(b, self.num_queries, 4))
        ref_unact = self.enc_bbox_head(topk_output) + topk_anchors.to(topk_output.dtype)  # [B, Q, 4]
        topk_logits = None
        if self.training:
            topk_logits = logits.gather(1, idx[..., None].expand(b, self.num_queries, logits.shape[-1]))

        if trace is not None:
            trace["dec.enc_output"] = output.detach()
            trace["dec.enc_logits"] = logits.detach()
            trace["dec.topk_idx"] = idx.detach()
            trace["dec.ref0"] = torch.sigmoid(ref_unact).detach()
            trace["dec.content"] = topk_output.detach()
        # The selection is trained by the encoder losses only; the decoder gets detached inputs.
        return topk_output.detach(), ref_unact.detach(), ref_unact, topk_logits

    def forward(self, feats: List[Tensor], targets: Optional[List[Dict[str, Tensor]]] = None,
                trace: Optional[Dict[str, Tensor]] = None) -> Dict:
        memory, spatial_shapes = self._get_encoder_input(feats)  # [B, T, D]
        if trace is not None:
            trace["dec.memory"] = memory.detach()

        dn_content = dn_ref = attn_mask = dn_meta = None
        if self.training and self.num_denoising > 0 and targets is not None:
            dn_content, dn_ref, attn_mask, dn_meta = get_contrastive_denoising_training_group(
                targets, self.num_classes, self.num_queries, self.denoising_class_embed, self.num_denoising,
                self.label_noise_ratio, self.box_noise_scale)

        content, ref_unact, enc_ref_unact, enc_logits = self._get_decoder_input(memory, spatial_shapes, trace)
        if dn_content is not None:
            content = torch.cat([dn_content, content], dim=1)  # [B, N_dn + Q, D]
            ref_unact = torch.cat([dn_ref, ref_unact], dim=1)  # [B, N_dn + Q, 4]

        boxes, logits, corners, refs, pre_boxes, pre_logits = self.decoder(
            content, ref_unact, memory, spatial_shapes, self.dec_bbox_head, self.dec_score_head,
            self.query_pos_head, self.pre_bbox_head, attn_mask=attn_mask, trace=trace)

        if not self.training:
            if trace is not None:
                trace["dec.logits"] = logits[-1].detach()
                trace["dec.boxes"] = boxes[-1].detach()
            return {"pred_logits": logits[-1], "pred_boxes": boxes[-1]}

        if dn_meta is not None:
            split = dn_meta["dn_num_split"]
            dn_pre_logits, pre_logits = torch.split(pre_logits, split, dim=1)
            dn_pre_boxes, pre_boxes = torch.split(pre_boxes, split, dim=1)
            dn_boxes, boxes = torch.split(boxes, split, dim=2)
            dn_logits, logits = torch.split(logits, split, dim=2)
            dn_corners, corners = torch.split(corners, split, dim=2)
            dn_refs, refs = torch.split(refs, split, dim=2)

        last_logits, last_corners = logits[-1], corners[-1]  # one object each: outputs and teachers
        if trace is not None:
            trace["dec.logits"] = last_logits.detach()
            trace["dec.boxes"] = boxes[-1].detach()
        out = {"pred_logits": last_logits, "pred_boxes": boxes[-1], "pred_corners": last_corners,
               "ref_points": refs[-1], "up": self.up, "reg_scale": self.reg_scale}
        if self.aux_loss:
            out["aux_outputs"] = self._aux_outputs(logits[:-1], boxes[:-1], corners[:-1], refs[:-1],
                                                   last_corners, last_logits)
            out["enc_aux_outputs"] = [{"pred_logits": enc_logits, "pred_boxes": torch.sigmoid(enc_ref_unact)}]
            out["pre_outputs"] = {"pred_logits": pre_logits, "pred_boxes": pre_boxes}
            out["enc_meta"] = {"class_agnostic": False}
            if dn_meta is not None:
                out["dn_outputs"] = self._aux_outputs(dn_logits, dn_boxes, dn_corners, dn_refs,
                                                      dn_corners[-1], dn_logits[-1])
                out["dn_pre_outputs"] = {"pred_logits": dn_pre_logits, "pred_boxes": dn_pre_boxes}
                out["dn_meta"] = dn_meta
        return out

    @staticmethod
    def _aux_outputs(logits: Tensor, boxes: Tensor, corners: Tensor, refs: Tensor, teacher_corners: Tensor,
                     teacher_logits: Tensor) -> List[Dict[str, Tensor]]:
        # The last layer teaches the others (DDF loss); it is passed as is and the loss detaches it.
        return [{"pred_logits": a, "pred_boxes": b, "pred_corners": c, "ref_points": d,
                 "teacher_corners": teacher_corners, "teacher_logits": teacher_logits}
                for a, b, c, d in zip(logits, boxes, corners, refs)]

    def convert_to_deploy(self) -> None:
        """Inference-only form (spec §3): W(n) precomputed, dec_score_head / lqe of layers before the eval
        layer replaced by Identity. Training outputs are unavailable afterwards."""
        self.decoder.convert_to_deploy()
        self.dec_score_head = nn.ModuleList([nn.Identity()] * self.eval_idx + [self.dec_score_head[self.eval_idx]])


def build_dfine_transformer(cfg: dict) -> DFINETransformer:
    """DFINETransformer from a config mapping (keys = constructor argument names; missing keys -> N defaults)."""
    return DFINETransformer(**cfg)
