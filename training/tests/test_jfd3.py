"""The assembled JFD3-N: the spec's state_dict and parameter totals, sizes, variants, training."""
from pathlib import Path

import pytest
import torch

from jfd3.models.jfd3 import JFD3, count_parameters

FIXTURES = Path(__file__).parent / "fixtures"


def _expected_keys():
    rows = {}
    for name in ("state_dict_backbone.txt", "state_dict_head.txt"):
        for line in (FIXTURES / name).read_text().splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            key, shape = line.split(None, 1)
            rows[key] = shape.replace(" ", "")
    return rows


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return JFD3(num_classes=1).eval()


def test_state_dict_is_appendix_a(model):
    expected = _expected_keys()
    found = {k: str(list(v.shape)).replace(" ", "") for k, v in model.state_dict().items()}
    assert sorted(set(expected) - set(found)) == []
    assert sorted(set(found) - set(expected)) == []
    wrong = {k: (found[k], expected[k]) for k in expected if found[k] != expected[k]}
    assert wrong == {}
    # Top-level registration order of the official JFD3: deblur, backbone, decoder, encoder.
    order = []
    for k in model.state_dict():
        top = k.split(".")[0]
        if top not in order:
            order.append(top)
    assert order == ["deblur", "backbone", "decoder", "encoder"]


def test_parameter_totals(model):
    assert count_parameters(model) == 3_760_907
    assert count_parameters(model, inference_only=True) == 3_749_382


@pytest.mark.parametrize("num_classes", [2, 4, 80])
def test_parameter_totals_scale_with_classes(num_classes):
    m = JFD3(num_classes=num_classes)
    assert count_parameters(m) == 3_760_907 + 644 * (num_classes - 1)
    assert m.state_dict()["decoder.dec_score_head.2.weight"].shape == (num_classes, 128)


def test_variants_parameter_counts():
    # The DEIM-N baseline has neither FDD (9,081) nor FSGM + projections (19,705 + 304).
    assert count_parameters(JFD3(arch="deim-n")) == 3_760_907 - 9_081 - 19_705 - 304
    assert count_parameters(JFD3(arch="jfd3-n-fdd")) == 3_760_907 - 19_705 - 304


@pytest.mark.parametrize("size", [(128, 160), (160, 160), (256, 320), (96, 224)])
def test_size_agnostic_inference(model, size):
    h, w = size
    tokens = (h // 16) * (w // 16) + (h // 32) * (w // 32)
    m = JFD3(num_classes=1, num_queries=min(300, tokens)).eval()
    m.load_state_dict(model.state_dict())
    trace = {}
    with torch.no_grad():
        out = m(torch.rand(1, 3, h, w), trace=trace)
    q = min(300, tokens)
    assert out["pred_logits"].shape == (1, q, 1)
    assert out["pred_boxes"].shape == (1, q, 4)
    assert torch.isfinite(out["pred_boxes"]).all()
    assert trace["fdd.F3"].shape == (1, 3, h // 4, w // 4)
    assert trace["backbone.C4"].shape == (1, 512, h // 16, w // 16)
    assert trace["backbone.C5"].shape == (1, 1024, h // 32, w // 32)


def test_deploy_conversion_keeps_outputs():
    import cv2
    from jfd3.golden import SAMPLE_FRAME, reference_model
    from jfd3.preprocess import to_model_input
    ref = reference_model()
    x = to_model_input(cv2.imread(SAMPLE_FRAME, cv2.IMREAD_UNCHANGED), (128, 160))
    m = JFD3(num_classes=1, num_queries=100).eval()
    m.load_state_dict(ref.state_dict())
    before, after = {}, {}
    with torch.no_grad():
        m(x, trace=before)
        m.convert_to_deploy()
        m(x, trace=after)
    # BN folding and branch merging change float rounding only: every module boundary agrees to
    # 1e-3 of its own scale, and the top-k indices exactly (the scores are not near-tied here).
    # (Not 1e-4: the real frame's heavy-tailed activations reach ~500 in P5, and the decoder's
    # deformable sampling of that memory amplifies ~1e-6 relative folding noise to ~1e-4.)
    assert set(before) == set(after)
    for name, a in before.items():
        b = after[name]
        if a.is_floating_point():
            scale = a.abs().max().item()
            assert (a - b).abs().max().item() <= 1e-3 * scale, name
        else:
            assert torch.equal(a, b), name


def test_dual_branch_training_step_reaches_both_branches():
    torch.manual_seed(1)
    m = JFD3(num_classes=2, num_queries=50).train()
    blur, clear = torch.rand(2, 3, 128, 160), torch.rand(2, 3, 128, 160)
    targets = [{"labels": torch.tensor([0]), "boxes": torch.tensor([[0.5, 0.5, 0.1, 0.1]])},
               {"labels": torch.tensor([1, 0]),
                "boxes": torch.tensor([[0.3, 0.3, 0.2, 0.1], [0.7, 0.6, 0.1, 0.2]])}]
    out = m((blur, clear), targets)
    for key in ("pred_logits", "pred_boxes", "aux_outputs", "blur_inner_feats",
                "clear_inner_feats", "blur_backbone_feats", "clear_backbone_feats"):
        assert key in out, key
    assert len(out["blur_inner_feats"]) == 6 and len(out["clear_backbone_feats"]) == 2
    # A stand-in loss over the detection outputs and both branches' features.
    loss = out["pred_logits"].sigmoid().mean() + out["pred_boxes"].mean()
    loss = loss + sum((b - c).abs().mean() for b, c in
                      zip(out["blur_inner_feats"], out["clear_inner_feats"]))
    loss = loss + sum((b - c).pow(2).mean() for b, c in
                      zip(out["blur_backbone_feats"], out["clear_backbone_feats"]))
    loss.backward()
    grads = {n: p.grad for n, p in m.named_parameters()}
    assert grads["deblur.feat_extract.0.main.0.weight"].abs().sum() > 0
    assert grads["backbone.guide.weight_proj.weight"].abs().sum() > 0
    assert grads["decoder.dec_score_head.2.weight"].abs().sum() > 0
