"""DFINETransformer (spec §2.6, §4.1, §4.2): official keys/shapes/dtypes, parameter counts, W(n), the
deformable sampling against a slow reference, the whole eval path against an independent re-derivation
from the spec text, training outputs, detach rules and contrastive denoising. Small maps only
(P4 [B,128,8,10], P5 [B,128,4,5] -> 100 tokens, so num_queries = 50)."""
import copy
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from jfd3.models.denoising import get_contrastive_denoising_training_group
from jfd3.models.dfine_decoder import (DFINETransformer, MSDeformableAttention, deformable_attention_core,
                                       split_value_by_level, weighting_function)

FIXTURE = Path(__file__).parent / "fixtures" / "state_dict_head.txt"
SHAPES = [(8, 10), (4, 5)]
Q = 50


def load_expected(prefix):
    expected = {}
    for line in FIXTURE.read_text().splitlines():
        key, shape = line.split()
        if key.startswith(prefix):
            expected[key] = tuple(int(s) for s in shape.strip("[]").split(",") if s)
    return expected


def small_feats(batch=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, 128, h, w, generator=g) for h, w in SHAPES]


def randomised_decoder(num_classes=1, seed=0, **kwargs):
    """A decoder whose every trainable weight is random, so no path hides behind a zero initialisation."""
    torch.manual_seed(seed)
    dec = DFINETransformer(num_classes=num_classes, num_queries=Q, **kwargs)
    with torch.no_grad():
        for p in dec.parameters():
            if p.requires_grad:
                p.normal_(0.0, 0.15)
    return dec


@pytest.fixture(scope="module")
def decoder():
    return randomised_decoder().eval()


# --- structure ---------------------------------------------------------------------------------------------

def test_state_dict_matches_appendix_a():
    dec = DFINETransformer()
    expected = load_expected("decoder.")
    got = {f"decoder.{k}": tuple(v.shape) for k, v in dec.state_dict().items()}
    assert sorted(set(expected) - set(got)) == []
    assert sorted(set(got) - set(expected)) == []
    assert {k: v for k, v in got.items() if expected[k] != v} == {}


def test_dtypes_and_shared_constants():
    dec = DFINETransformer()
    sd = dec.state_dict()
    assert sd["reg_scale"].dtype == torch.int64 and sd["reg_scale"].tolist() == [4]
    assert sd["up"].dtype == torch.float32 and sd["up"].tolist() == [0.5]
    assert sd["valid_mask"].dtype == torch.bool and bool(sd["valid_mask"].all())
    others = {k: v.dtype for k, v in sd.items() if k not in ("reg_scale", "decoder.reg_scale", "valid_mask")}
    assert set(others.values()) == {torch.float32}
    # decoder.up / decoder.decoder.up are one tensor (two state_dict keys, one parameter).
    assert dec.decoder.up is dec.up and dec.decoder.reg_scale is dec.reg_scale
    assert not dec.up.requires_grad and not dec.reg_scale.requires_grad
    assert DFINETransformer(reg_scale=4.0).reg_scale.dtype == torch.float32


def test_parameter_counts():
    dec = DFINETransformer()
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(dec) == 1_177_597
    assert count(dec.decoder.layers) == 904_416
    assert count(dec.decoder.layers[0]) == 301_472
    assert count(dec.dec_bbox_head[0]) == 50_052 and count(dec.decoder.lqe_layers[0]) == 1_409
    assert count(dec.pre_bbox_head) == 33_540 and count(dec.enc_bbox_head) == 33_540
    assert count(dec.enc_output) == 16_768 and count(dec.query_pos_head) == 34_176
    assert count(dec.denoising_class_embed) == 256
    assert count(dec) - count(dec.decoder.layers) == 273_181
    # §2.8: per extra class, 129 in each of enc_score_head and the 3 dec_score_heads, 128 in the dn embedding.
    dec3 = DFINETransformer(num_classes=3)
    assert count(dec3) == 1_177_597 + 644 * 2
    assert dec3.state_dict()["dec_score_head.2.weight"].shape == (3, 128)
    assert dec3.state_dict()["denoising_class_embed.weight"].shape == (4, 128)


def test_initialisation():
    torch.manual_seed(0)
    dec = DFINETransformer()
    prior = -math.log(99.0)
    assert torch.allclose(dec.enc_score_head.bias, torch.full((1,), prior))
    assert all(torch.allclose(h.bias, torch.full((1,), prior)) for h in dec.dec_score_head)
    for head in [dec.enc_bbox_head, dec.pre_bbox_head, *dec.dec_bbox_head]:
        assert head.layers[-1].weight.abs().sum() == 0 and head.layers[-1].bias.abs().sum() == 0
    layer = dec.decoder.layers[0]
    assert layer.gateway.gate.weight.abs().sum() == 0 and layer.gateway.gate.bias.abs().sum() == 0
    assert layer.cross_attn.attention_weights.weight.abs().sum() == 0
    assert dec.decoder.lqe_layers[0].reg_conf.layers[-1].weight.abs().sum() == 0
    bias = layer.cross_attn.sampling_offsets.bias.reshape(8, 12, 2)
    # head 0 points along +x, head 2 along +y, head 1 along the diagonal; point k of a level at distance k.
    assert torch.allclose(bias[0, :6], torch.tensor([[k, 0.0] for k in range(1, 7)]), atol=1e-6)
    assert torch.allclose(bias[0, 6:], bias[0, :6])
    assert torch.allclose(bias[2, :3], torch.tensor([[0.0, 1.0], [0.0, 2.0], [0.0, 3.0]]), atol=1e-6)
    assert torch.allclose(bias[1, 1], torch.tensor([2.0, 2.0]), atol=1e-6)
    assert torch.allclose(layer.cross_attn.num_points_scale, torch.full((12,), 1 / 6))
    assert dec.denoising_class_embed.weight[1].abs().sum() == 0  # padding row


def test_anchor_buffers_match_runtime_anchors():
    dec = DFINETransformer()
    anchors, valid = dec.runtime_anchors([(40, 40), (20, 20)], torch.device("cpu"))
    assert torch.equal(anchors, dec.anchors) and torch.equal(valid, dec.valid_mask)
    a = torch.sigmoid(anchors[0])
    assert torch.allclose(a[41], torch.tensor([1.5 / 40, 1.5 / 40, 0.05, 0.05]), atol=1e-6)  # level 0, (y,x)=(1,1)
    assert torch.allclose(a[1600 + 20 + 3], torch.tensor([3.5 / 20, 1.5 / 20, 0.1, 0.1]), atol=1e-6)
    # Validity is strict (0.01, 0.99): on a 60-wide map the outermost centres (0.5/60 < 0.01) are invalid.
    anchors, valid = dec.runtime_anchors([(1, 60), (1, 1)], torch.device("cpu"))
    assert valid[0, :, 0].tolist() == [False] + [True] * 58 + [False] + [True]
    assert torch.isinf(anchors[0, 0]).all() and torch.isfinite(anchors[0, 1]).all()
    assert dec.runtime_anchors(SHAPES, torch.device("cpu"))[0] is dec.runtime_anchors(SHAPES, torch.device("cpu"))[0]


# --- W(n) and the deformable sampling --------------------------------------------------------------------

def test_weighting_function_values():
    w = weighting_function(32, torch.tensor([0.5]), torch.tensor([4]))
    assert w.shape == (33,) and w.dtype == torch.float32
    expected_left = [-4.0, -1.999999, -1.788130, -1.591224, -1.408224, -1.238148, -1.080083, -0.933182, -0.796655,
                     -0.669770, -0.551845, -0.442249, -0.340393, -0.245731, -0.157754, -0.075990, 0.0]
    assert torch.allclose(w[:17], torch.tensor(expected_left), atol=1.5e-6)
    assert torch.allclose(w, -w.flip(0), atol=1e-6)  # symmetric
    assert w[16] == 0 and torch.isclose(w[32], torch.tensor(4.0))
    assert torch.allclose(w, weighting_function(32, torch.tensor([0.5]), torch.tensor([4.0])))


def bilinear_slow(img, u, v):
    """Spec §2.0: px = u·W − 0.5, py = v·H − 0.5, four taps, taps outside the map contribute 0."""
    c, h, w = img.shape
    px, py = u * w - 0.5, v * h - 0.5
    x0, y0 = math.floor(px), math.floor(py)
    fx, fy = px - x0, py - y0
    out = torch.zeros(c, dtype=torch.float64)
    for yy, wy in ((y0, 1 - fy), (y0 + 1, fy)):
        for xx, wx in ((x0, 1 - fx), (x0 + 1, fx)):
            if 0 <= yy < h and 0 <= xx < w:
                out += wy * wx * img[:, yy, xx].double()
    return out


def test_deformable_core_matches_slow_reference():
    torch.manual_seed(1)
    b, q, heads, hd = 2, 3, 2, 3
    shapes = [(3, 4), (2, 2)]
    points = [2, 3]
    memory = torch.randn(b, sum(h * w for h, w in shapes), heads * hd)
    loc = torch.rand(b, q, heads, sum(points), 2) * 1.4 - 0.2  # some points outside [0, 1]
    loc[0, 0, 0, 0] = torch.tensor([0.01, 0.99])  # near the borders
    loc[0, 0, 0, 1] = torch.tensor([-0.3, 1.2])  # fully outside -> 0
    loc[1, 2, 1, 4] = torch.tensor([0.999, 0.001])
    weights = torch.softmax(torch.randn(b, q, heads, sum(points)), dim=-1)
    out = deformable_attention_core(split_value_by_level(memory, shapes, heads), shapes, loc, weights, points)
    assert out.shape == (b, q, heads * hd)

    starts = [0, shapes[0][0] * shapes[0][1]]
    level_of = [0] * points[0] + [1] * points[1]
    for bi in range(b):
        for qi in range(q):
            for h in range(heads):
                ref = torch.zeros(hd, dtype=torch.float64)
                for p in range(sum(points)):
                    lvl = level_of[p]
                    lh, lw = shapes[lvl]
                    tokens = memory[bi, starts[lvl]:starts[lvl] + lh * lw, h * hd:(h + 1) * hd]  # [h·w, hd]
                    img = tokens.T.reshape(hd, lh, lw)
                    u, v = loc[bi, qi, h, p].tolist()
                    ref += weights[bi, qi, h, p].double() * bilinear_slow(img, u, v)
                assert torch.allclose(out[bi, qi, h * hd:(h + 1) * hd].double(), ref, atol=1e-5), (bi, qi, h)


def test_cross_attention_locations_and_single_softmax():
    """ℓ = r.xy + Δ·(1/6)·r.wh·0.5, α = one soft-max over all 12 points of both levels."""
    torch.manual_seed(2)
    attn = MSDeformableAttention(16, 2, [6, 6])
    with torch.no_grad():
        for p in attn.parameters():
            p.normal_(0, 0.5)
    query = torch.randn(1, 4, 16)
    ref = torch.rand(1, 4, 4) * 0.5 + 0.25
    memory = torch.randn(1, sum(h * w for h, w in SHAPES), 16)
    value = split_value_by_level(memory, SHAPES, 2)
    out = attn(query, ref, value, SHAPES)
    delta = attn.sampling_offsets(query).reshape(1, 4, 2, 12, 2)
    alpha = torch.softmax(attn.attention_weights(query).reshape(1, 4, 2, 12), dim=-1)
    loc = ref[:, :, None, None, :2] + delta / 6 * ref[:, :, None, None, 2:] * 0.5
    expected = deformable_attention_core(value, SHAPES, loc, alpha, [6, 6])
    assert torch.allclose(out, expected, atol=1e-6)


# --- the eval path against the spec text ------------------------------------------------------------------

def spec_bilinear(img, loc):
    """Vectorised §2.0 bilinear sampling by explicit gathers (independent of grid_sample).
    img [N, C, H, W], loc [N, Q, P, 2] normalised (x, y) -> [N, C, Q, P]."""
    n, c, h, w = img.shape
    px, py = loc[..., 0] * w - 0.5, loc[..., 1] * h - 0.5
    x0, y0 = px.floor(), py.floor()
    out = 0
    flat = img.flatten(2)  # [N, C, H·W]
    for dy in (0, 1):
        for dx in (0, 1):
            xx, yy = x0 + dx, y0 + dy
            wgt = (1 - (px - xx).abs()) * (1 - (py - yy).abs())  # [N, Q, P]
            inside = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
            idx = (yy.clamp(0, h - 1) * w + xx.clamp(0, w - 1)).long()  # [N, Q, P]
            vals = flat.gather(2, idx.flatten(1)[:, None, :].expand(n, c, -1)).reshape(n, c, *idx.shape[1:])
            out = out + vals * (wgt * inside)[:, None]
    return out


def spec_eval_forward(dec, feats):
    """§2.6.1–2.6.3 written out from the spec, reusing only the Linear/LayerNorm weights."""
    b = feats[0].shape[0]
    m = torch.cat([f.flatten(2).transpose(1, 2) for f in feats], 1)  # [B, T, 128]
    anchors = []
    for lvl, (h, w) in enumerate(SHAPES):
        for y in range(h):
            for x in range(w):
                anchors.append([(x + 0.5) / w, (y + 0.5) / h, 0.05 * 2 ** lvl, 0.05 * 2 ** lvl])
    a = torch.tensor(anchors)
    valid = ((a > 0.01) & (a < 0.99)).all(-1, keepdim=True)
    a_logit = torch.where(valid, torch.log(a / (1 - a)), torch.tensor(float("inf")))
    o = dec.enc_output.norm(dec.enc_output.proj(m * valid))
    enc_logits = dec.enc_score_head(o)
    idx = enc_logits.max(-1).values.topk(Q, dim=-1).indices  # [B, Q]
    sel = torch.stack([o[i, idx[i]] for i in range(b)])  # [B, Q, 128]
    r = torch.sigmoid(dec.enc_bbox_head(sel) + a_logit[idx])
    t = sel

    step = 3.0 ** (1 / 15)
    wn = torch.tensor([-4.0] + [-(step ** i - 1) for i in range(15, 0, -1)] + [0.0]
                      + [step ** i - 1 for i in range(1, 16)] + [4.0])
    logit_eps = lambda x: torch.log(x.clamp(0, 1).clamp(min=1e-5) / (1 - x.clamp(0, 1)).clamp(min=1e-5))  # noqa

    h_prev, corners_prev = 0, 0
    for i, layer in enumerate(dec.decoder.layers):
        qpos = dec.query_pos_head(r).clamp(-10, 10)
        # self-attention, heads = contiguous 16-channel slices
        x = t + qpos
        wq, wk, wv = layer.self_attn.in_proj_weight.chunk(3)
        bq, bk, bv = layer.self_attn.in_proj_bias.chunk(3)
        qh = (x @ wq.T + bq).reshape(b, Q, 8, 16).transpose(1, 2)
        kh = (x @ wk.T + bk).reshape(b, Q, 8, 16).transpose(1, 2)
        vh = (t @ wv.T + bv).reshape(b, Q, 8, 16).transpose(1, 2)
        sa = (torch.softmax(qh @ kh.transpose(-1, -2) / 4.0, -1) @ vh).transpose(1, 2).reshape(b, Q, 128)
        t = layer.norm1(t + layer.self_attn.out_proj(sa))
        # deformable cross-attention
        z = t + qpos
        delta = layer.cross_attn.sampling_offsets(z).reshape(b, Q, 8, 12, 2)
        alpha = torch.softmax(layer.cross_attn.attention_weights(z).reshape(b, Q, 8, 12), -1)
        loc = r[:, :, None, None, :2] + delta * (1 / 6) * r[:, :, None, None, 2:] * 0.5  # [B, Q, 8, 12, 2]
        ca = torch.zeros(b, Q, 8, 16)
        start = 0
        for lvl, (h, w) in enumerate(SHAPES):
            img = m[:, start:start + h * w].reshape(b, h, w, 8, 16).permute(0, 3, 4, 1, 2).reshape(b * 8, 16, h, w)
            start += h * w
            pts = slice(6 * lvl, 6 * lvl + 6)
            s = spec_bilinear(img, loc[:, :, :, pts].transpose(1, 2).reshape(b * 8, Q, 6, 2))  # [B·8, 16, Q, 6]
            s = s.reshape(b, 8, 16, Q, 6).permute(0, 3, 1, 4, 2)  # [B, Q, 8, 6, 16]
            ca = ca + (alpha[:, :, :, pts, None] * s).sum(3)
        ca = ca.reshape(b, Q, 128)
        g = torch.sigmoid(layer.gateway.gate(torch.cat([t, ca], -1)))
        t = layer.gateway.norm(g[..., :128] * t + g[..., 128:] * ca)
        t = layer.norm3((t + layer.linear2(F.silu(layer.linear1(t)))).clamp(-65504, 65504))
        if i == 0:
            r_init = torch.sigmoid(dec.pre_bbox_head(t) + logit_eps(r))
        corners = dec.dec_bbox_head[i](t + h_prev) + corners_prev
        p = torch.softmax(corners.reshape(b, Q, 4, 33), -1)
        d = (p * wn).sum(-1)  # [B, Q, 4]
        cx, cy, w_, h_ = r_init.unbind(-1)
        x1, y1 = cx - (2 + d[..., 0]) * w_ / 4, cy - (2 + d[..., 1]) * h_ / 4
        x2, y2 = cx + (2 + d[..., 2]) * w_ / 4, cy + (2 + d[..., 3]) * h_ / 4
        box = torch.stack([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1], -1)
        if i == 2:
            top = p.topk(4, -1).values
            stat = torch.cat([top, top.mean(-1, keepdim=True)], -1).reshape(b, Q, 20)
            lqe = dec.decoder.lqe_layers[2].reg_conf
            quality = lqe.layers[1](F.silu(lqe.layers[0](stat)))
            return dec.dec_score_head[2](t) + quality, box, idx
        r, h_prev, corners_prev = box, t, corners


def test_eval_path_matches_spec_rederivation(decoder):
    feats = small_feats(batch=2, seed=3)
    trace = {}
    with torch.no_grad():
        out = decoder(feats, trace=trace)
        logits, boxes, idx = spec_eval_forward(decoder, feats)
    assert set(out) == {"pred_logits", "pred_boxes"}
    assert out["pred_logits"].shape == (2, Q, 1) and out["pred_boxes"].shape == (2, Q, 4)
    assert torch.equal(trace["dec.topk_idx"], idx)
    assert torch.allclose(out["pred_logits"], logits, atol=1e-4)
    assert torch.allclose(out["pred_boxes"], boxes, atol=1e-5)


def test_trace_names_and_shapes(decoder):
    trace = {}
    with torch.no_grad():
        out = decoder(small_feats(seed=4), trace=trace)
    expected = {"dec.memory": (1, 100, 128), "dec.enc_output": (1, 100, 128), "dec.enc_logits": (1, 100, 1),
                "dec.topk_idx": (1, Q), "dec.ref0": (1, Q, 4), "dec.content": (1, Q, 128), "dec.r_init": (1, Q, 4),
                "dec.logits": (1, Q, 1), "dec.boxes": (1, Q, 4)}
    for i in range(3):
        expected.update({f"dec.layer{i}.t": (1, Q, 128), f"dec.layer{i}.corners": (1, Q, 132),
                         f"dec.layer{i}.box": (1, Q, 4)})
    assert {k: tuple(v.shape) for k, v in trace.items()} == expected
    assert trace["dec.topk_idx"].dtype == torch.int64
    assert torch.equal(trace["dec.boxes"], out["pred_boxes"])
    assert torch.equal(trace["dec.layer2.box"], out["pred_boxes"])


def test_batch_equals_single_images(decoder):
    feats = small_feats(batch=2, seed=5)
    with torch.no_grad():
        both = decoder(feats)
        for i in range(2):
            one = decoder([f[i:i + 1] for f in feats])
            assert torch.allclose(both["pred_logits"][i:i + 1], one["pred_logits"], atol=1e-5)
            assert torch.allclose(both["pred_boxes"][i:i + 1], one["pred_boxes"], atol=1e-5)


def test_fresh_model_boxes_are_r_init():
    """Zero-initialised dec_bbox_heads give uniform corner distributions, whose W-expectation is 0, so
    every layer's box is r_init — and with a zero pre_bbox_head r_init = r⁰."""
    torch.manual_seed(6)
    dec = DFINETransformer(num_queries=Q).eval()
    trace = {}
    with torch.no_grad():
        dec(small_feats(seed=6), trace=trace)
    assert torch.allclose(trace["dec.r_init"], trace["dec.ref0"], atol=1e-6)
    assert torch.allclose(trace["dec.boxes"], trace["dec.ref0"], atol=1e-6)


def test_decoder_deploy_is_equivalent(decoder):
    deployed = copy.deepcopy(decoder)
    deployed.convert_to_deploy()
    keys = set(deployed.state_dict())
    assert "dec_score_head.0.weight" not in keys and "decoder.lqe_layers.1.reg_conf.layers.0.weight" not in keys
    assert "dec_score_head.2.weight" in keys and "decoder.lqe_layers.2.reg_conf.layers.0.weight" in keys
    feats = small_feats(seed=7)
    with torch.no_grad():
        ref, out = decoder(feats), deployed(feats)
    assert torch.allclose(out["pred_logits"], ref["pred_logits"], atol=1e-6)
    assert torch.allclose(out["pred_boxes"], ref["pred_boxes"], atol=1e-6)


# --- training mode ---------------------------------------------------------------------------------------

def make_targets():
    return [{"labels": torch.tensor([0, 0, 0]),
             "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.3], [0.2, 0.3, 0.1, 0.1], [0.7, 0.6, 0.3, 0.2]])},
            {"labels": torch.zeros(0, dtype=torch.int64), "boxes": torch.zeros(0, 4)}]


def test_training_outputs_and_gradients():
    dec = randomised_decoder(seed=8).train()
    feats = [f.requires_grad_() for f in small_feats(batch=2, seed=8)]
    out = dec(feats, make_targets())
    assert set(out) == {"pred_logits", "pred_boxes", "pred_corners", "ref_points", "up", "reg_scale", "aux_outputs",
                        "enc_aux_outputs", "pre_outputs", "enc_meta", "dn_outputs", "dn_pre_outputs", "dn_meta"}
    assert out["pred_corners"].shape == (2, Q, 132) and out["ref_points"].shape == (2, Q, 4)
    assert len(out["aux_outputs"]) == 2 and len(out["dn_outputs"]) == 3 and len(out["enc_aux_outputs"]) == 1
    aux_keys = {"pred_logits", "pred_boxes", "pred_corners", "ref_points", "teacher_corners", "teacher_logits"}
    assert all(set(a) == aux_keys for a in out["aux_outputs"] + out["dn_outputs"])
    assert out["aux_outputs"][0]["teacher_corners"] is out["pred_corners"]
    assert out["aux_outputs"][1]["teacher_logits"] is out["pred_logits"]
    n_dn = 2 * 3 * (100 // 3)
    assert out["dn_meta"]["dn_num_split"] == [n_dn, Q] and out["dn_meta"]["dn_num_group"] == 33
    assert out["dn_outputs"][2]["pred_boxes"].shape == (2, n_dn, 4)
    assert out["dn_pre_outputs"]["pred_logits"].shape == (2, n_dn, 1)
    assert out["pre_outputs"]["pred_boxes"].shape == (2, Q, 4)
    assert out["enc_aux_outputs"][0]["pred_logits"].shape == (2, Q, 1)
    # Detach rules of §4.1.
    assert not out["ref_points"].requires_grad
    assert out["pre_outputs"]["pred_boxes"].requires_grad and out["enc_aux_outputs"][0]["pred_boxes"].requires_grad
    assert out["aux_outputs"][0]["pred_corners"].requires_grad

    out["pred_boxes"].sum().backward(retain_graph=True)
    # r_init, r⁰ and the content are detached, so the final boxes teach neither the query selection nor
    # pre_bbox_head, while the residual corner chain reaches layer 0's bbox head.
    assert dec.pre_bbox_head.layers[0].weight.grad is None
    assert dec.enc_bbox_head.layers[0].weight.grad is None and dec.enc_output.proj.weight.grad is None
    assert dec.dec_bbox_head[0].layers[-1].bias.grad.abs().sum() > 0
    assert feats[0].grad is not None  # through the sampled memory (the value)

    total = (out["pre_outputs"]["pred_boxes"].sum() + out["enc_aux_outputs"][0]["pred_boxes"].sum()
             + sum(o["pred_logits"].sum() for o in out["dn_outputs"]))
    total.backward()
    assert dec.pre_bbox_head.layers[0].weight.grad is not None
    assert dec.enc_bbox_head.layers[0].weight.grad is not None
    assert dec.denoising_class_embed.weight.grad[0].abs().sum() > 0
    assert dec.denoising_class_embed.weight.grad[1].abs().sum() == 0  # padding row


def test_training_without_targets_or_gt():
    dec = randomised_decoder(seed=9).train()
    out = dec(small_feats(seed=9))
    assert "dn_outputs" not in out and "aux_outputs" in out
    empty = [{"labels": torch.zeros(0, dtype=torch.int64), "boxes": torch.zeros(0, 4)}]
    out = dec(small_feats(seed=9), empty)
    assert out["dn_meta"]["dn_num_split"] == [0, Q] and out["dn_outputs"][0]["pred_boxes"].shape == (1, 0, 4)


def test_denoising_group():
    torch.manual_seed(10)
    embed = torch.nn.Embedding(2, 8, padding_idx=1)
    targets = [{"labels": torch.tensor([0, 0]), "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.3, 0.6, 0.1, 0.2]])},
               {"labels": torch.tensor([0]), "boxes": torch.tensor([[0.4, 0.4, 0.2, 0.1]])}]
    content, ref, mask, meta = get_contrastive_denoising_training_group(targets, 1, Q, embed, 10, 0.5, 1.0)
    g, n_dn = 5, 20  # groups = 10 // G_max(2); each group 2 positives + 2 negatives
    assert meta["dn_num_group"] == g and meta["dn_num_split"] == [n_dn, Q]
    assert content.shape == (2, n_dn, 8) and ref.shape == (2, n_dn, 4) and mask.shape == (n_dn + Q, n_dn + Q)
    assert meta["dn_positive_idx"][0].tolist() == [k for grp in range(g) for k in (4 * grp, 4 * grp + 1)]
    assert meta["dn_positive_idx"][1].tolist() == [4 * grp for grp in range(g)]
    # padded slot (image 1, slot 1 of each half) -> padding embedding; real GT -> class 0 embedding
    assert content[1, 1].abs().sum() == 0 and content[1, 3].abs().sum() == 0
    assert torch.allclose(content[1, 0], embed.weight[0]) and torch.allclose(content[0, 2], embed.weight[0])
    # positives: every edge moves by less than half the box size (these boxes never reach the border)
    gt = targets[0]["boxes"]
    boxes = torch.sigmoid(ref[0])
    for grp in range(g):
        for k in range(2):
            noisy = boxes[4 * grp + k]
            edges = torch.stack([noisy[0] - noisy[2] / 2, noisy[1] - noisy[3] / 2, noisy[0] + noisy[2] / 2,
                                 noisy[1] + noisy[3] / 2])
            true = torch.stack([gt[k, 0] - gt[k, 2] / 2, gt[k, 1] - gt[k, 3] / 2, gt[k, 0] + gt[k, 2] / 2,
                                gt[k, 1] + gt[k, 3] / 2])
            half = torch.stack([gt[k, 2], gt[k, 3], gt[k, 2], gt[k, 3]]) / 2
            assert ((edges - true).abs() <= half + 1e-5).all()
    # attention mask: matching queries blind to dn queries; groups blind to each other; else open
    assert mask[n_dn:, :n_dn].all() and not mask[n_dn:, n_dn:].any() and not mask[:n_dn, n_dn:].any()
    for a in range(g):
        for c in range(g):
            block = mask[4 * a:4 * a + 4, 4 * c:4 * c + 4]
            assert bool(block.all()) if a != c else not block.any()
