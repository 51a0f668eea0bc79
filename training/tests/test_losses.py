"""Loss pieces of jfd3_spec.md §4.4–4.5 against hand-computed cases, and the full criterion on a
real training forward."""
import math

import pytest
import torch
import torch.nn.functional as F

from jfd3.losses import SetCriterion, deblur_loss, fcss_loss, fgl_targets, ssim
from jfd3.matcher import HungarianMatcher
from jfd3.models.dfine_decoder import weighting_function

UP, REG = torch.tensor([0.5]), torch.tensor([4.0])


def _crit(**kw):
    return SetCriterion(HungarianMatcher(), num_classes=1, **kw)


def test_giou_and_l1_of_known_boxes():
    # pred xyxy [0,0,2,2]/4, gt [1,1,3,3]/4: IoU 1/7, hull 9/16, union 7/16 -> GIoU = 1/7 − 2/9.
    out = {"pred_boxes": torch.tensor([[[0.25, 0.25, 0.5, 0.5]]])}
    t = [{"labels": torch.tensor([0]), "boxes": torch.tensor([[0.5, 0.5, 0.5, 0.5]])}]
    idx = [(torch.tensor([0]), torch.tensor([0]))]
    got = _crit().loss_boxes(out, t, idx, num_boxes=1.0)
    assert abs(float(got["loss_giou"]) - (1 - (1 / 7 - 2 / 9))) < 1e-6
    assert abs(float(got["loss_bbox"]) - 0.5) < 1e-6  # |0.5 − 0.25| for cx and cy


def test_mal_by_hand():
    # Q = 2, C = 1; query 0 matched with IoU 1 -> target 1, weight 1; query 1 target 0, weight σ(l)^1.5.
    logits = torch.tensor([[[0.3], [-1.2]]])
    box = torch.tensor([0.5, 0.5, 0.2, 0.2])
    out = {"pred_logits": logits, "pred_boxes": torch.stack([box, box])[None]}
    t = [{"labels": torch.tensor([0]), "boxes": box[None]}]
    got = float(_crit().loss_mal(out, t, [(torch.tensor([0]), torch.tensor([0]))], num_boxes=2.0)["loss_mal"])
    want = (-math.log(torch.sigmoid(torch.tensor(0.3)).item())
            + torch.sigmoid(torch.tensor(-1.2)).item() ** 1.5 * -math.log(1 - torch.sigmoid(torch.tensor(-1.2)).item())) / 2
    assert abs(got - want) < 1e-6


def test_mal_target_is_iou_to_the_gamma():
    torch.manual_seed(0)
    logits = torch.randn(1, 1, 1, requires_grad=True)
    out = {"pred_logits": logits, "pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.2]]])}
    t = [{"labels": torch.tensor([0]), "boxes": torch.tensor([[0.55, 0.5, 0.2, 0.2]])}]
    iou = (0.15 * 0.2) / (2 * 0.04 - 0.15 * 0.2)
    loss = _crit().loss_mal(out, t, [(torch.tensor([0]), torch.tensor([0]))], 1.0)["loss_mal"]
    loss.backward()
    # d BCE / d logit = σ(l) − t with weight 1 at the matched query.
    assert abs(float(logits.grad) - (float(torch.sigmoid(logits)) - iou ** 1.5)) < 1e-6


def _ref_and_target_for_tau(tau):
    """A reference box at the centre (w = h = 0.4) and a target whose four edges give distance τ."""
    c = 4.0
    ref = torch.tensor([[0.5, 0.5, 0.4, 0.4]])
    half = (tau + c / 2) * 0.4 / c  # edge distance from the centre
    return ref, torch.tensor([[0.5, 0.5, 2 * half, 2 * half]])


def _two_hot(index, w_right, w_left):
    """The target mass over the 33 bins that the FGL cross-entropies encode."""
    left = index.long()
    return F.one_hot(left, 33).float() * w_left[:, None] + F.one_hot(left + 1, 33).float() * w_right[:, None]


def test_fgl_targets_on_w_edges_and_between():
    w = weighting_function(32, UP, REG)
    for k in (3, 16, 20):
        ref, tgt = _ref_and_target_for_tau(float(w[k]))
        index, w_right, w_left = fgl_targets(ref, tgt, 32, UP, REG)
        # On an edge, rounding may land just below it (bin k−1 with w_right ≈ 1): same target mass.
        assert torch.allclose(_two_hot(index, w_right, w_left), F.one_hot(torch.full((4,), k), 33).float(),
                              atol=1e-4), (k, index, w_right)
    mid = float(w[17] + w[18]) / 2
    index, w_right, w_left = fgl_targets(*_ref_and_target_for_tau(mid), 32, UP, REG)
    assert index.tolist() == [17] * 4 and torch.allclose(w_right, torch.full((4,), 0.5), atol=1e-4)


def test_fgl_targets_outside_the_range():
    w = weighting_function(32, UP, REG)
    index, w_right, w_left = fgl_targets(*_ref_and_target_for_tau(float(w[0]) - 0.5), 32, UP, REG)
    assert index.tolist() == [0] * 4 and w_left.tolist() == [1.0] * 4 and w_right.tolist() == [0.0] * 4
    index, w_right, w_left = fgl_targets(*_ref_and_target_for_tau(float(w[32]) + 0.5), 32, UP, REG)
    assert torch.allclose(index, torch.full((4,), 31.9)) and w_right.tolist() == [1.0] * 4


def test_ssim_identical_is_one_and_matches_the_formula_on_a_flat_pair():
    x = torch.rand(2, 3, 20, 24)
    assert abs(float(ssim(x, x)) - 1.0) < 1e-6
    # Constant images a, b: σ = 0, so SSIM = (2ab + C1) / (a² + b² + C1).
    a, b = 0.3, 0.6
    c1 = 0.01 ** 2
    got = ssim(torch.full((1, 1, 16, 16), a, dtype=torch.float64), torch.full((1, 1, 16, 16), b, dtype=torch.float64))
    assert abs(float(got) - (2 * a * b + c1) / (a * a + b * b + c1)) < 1e-5


def test_deblur_and_fcss_vanish_on_identical_features():
    feats = [torch.rand(2, c, s, s) for c, s in ((2, 32), (4, 16), (8, 16), (3, 16), (3, 24), (3, 32))]
    assert float(deblur_loss(feats, [f.clone() for f in feats])) == pytest.approx(0.0, abs=1e-6)
    bb = [torch.rand(2, 16, 4, 4), torch.rand(2, 32, 2, 2)]
    assert float(fcss_loss(bb, [f.clone() for f in bb])) == pytest.approx(0.0, abs=1e-6)
    # Orthogonal pooled vectors: 1 − cos = 1 per stage, summed over the two stages.
    e0, e1 = torch.zeros(1, 2, 2, 2), torch.zeros(1, 2, 2, 2)
    e0[:, 0], e1[:, 1] = 1, 1
    assert float(fcss_loss([e0, e0], [e1, e1])) == pytest.approx(2.0)


def test_lambda_schedule_steps_down():
    crit = _crit(lambda_switch_step=10)
    assert crit.weight("loss_deblur", 9) == 0.4 and crit.weight("loss_BR", 9) == 0.2
    assert crit.weight("loss_deblur", 10) == 0.01 and crit.weight("loss_BR", 10) == 0.01
    assert crit.weight("loss_giou_aux_1", 10) == 2.0 and crit.weight("loss_ddf_dn_0") == 1.5


@pytest.fixture(scope="module")
def training_outputs():
    from jfd3.models.jfd3 import JFD3
    torch.manual_seed(0)
    model = JFD3(num_classes=2, num_queries=20).train()
    targets = [{"labels": torch.tensor([0, 1]), "boxes": torch.tensor([[0.3, 0.4, 0.2, 0.2], [0.7, 0.6, 0.1, 0.2]])},
               {"labels": torch.tensor([1]), "boxes": torch.tensor([[0.5, 0.5, 0.3, 0.2]])}]
    blur, clear = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    return model, model((blur, clear), targets), targets


def test_criterion_names_every_output_and_is_finite(training_outputs):
    model, out, targets = training_outputs
    crit = SetCriterion(HungarianMatcher(), num_classes=2)
    losses = crit(out, targets)
    for name in ("loss_mal", "loss_bbox", "loss_giou", "loss_fgl", "loss_mal_aux_0", "loss_ddf_aux_1",
                 "loss_fgl_aux_1", "loss_mal_pre", "loss_giou_pre", "loss_mal_enc_0", "loss_bbox_enc_0",
                 "loss_mal_dn_0", "loss_fgl_dn_2", "loss_ddf_dn_0", "loss_mal_dn_pre", "loss_deblur", "loss_BR"):
        assert name in losses, name
    assert "loss_ddf" not in losses and "loss_fgl_pre" not in losses
    assert all(torch.isfinite(v) for v in losses.values())
    total = crit.total(losses)
    total.backward()
    assert model.deblur.Encoder[0].layers[0].main[0].main[0].weight.grad.abs().sum() > 0


def test_ddf_by_hand():
    # One query, one edge group: student = teacher + δ; unmatched query -> weight max σ(teacher logit).
    torch.manual_seed(1)
    teacher = torch.randn(1, 1, 4 * 33)
    student = teacher + 0.3 * torch.randn(1, 1, 4 * 33)
    t_logits = torch.tensor([[[0.4]]])
    out = {"pred_corners": student, "pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.2]]]),
           "ref_points": torch.tensor([[[0.5, 0.5, 0.2, 0.2]]]), "teacher_corners": teacher,
           "teacher_logits": t_logits}
    empty = [(torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.int64))]
    t = [{"labels": torch.zeros(0, dtype=torch.int64), "boxes": torch.zeros(0, 4)}]
    counts = [0.0, 0.0]
    got = _crit().loss_local(out, t, empty, 1.0, UP, REG, counts)["loss_ddf"]
    p = F.softmax(teacher.reshape(4, 33) / 5, 1)
    kl = (p * (p.log() - F.log_softmax(student.reshape(4, 33) / 5, 1))).sum(1) * 25
    want = (kl * torch.sigmoid(torch.tensor(0.4))).mean()
    assert abs(float(got) - float(want)) < 1e-5
    assert counts[0] == 0 and counts[1] == pytest.approx(math.sqrt(4 * 8.0))
