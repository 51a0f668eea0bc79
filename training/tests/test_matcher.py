"""Hungarian matcher (jfd3_spec.md §4.3): hand-computed 2×2 costs, empty targets, batched == single,
and the union ("go") set."""
import math

import torch

from jfd3.matcher import HungarianMatcher, focal_class_cost, union_indices


def _logit(p):
    return math.log(p / (1 - p))


def test_focal_class_cost_matches_the_formula():
    p = 0.7
    got = focal_class_cost(torch.tensor([[_logit(p)]]), torch.tensor([0]))
    want = 0.25 * (1 - p) ** 2 * -math.log(p + 1e-8) - 0.75 * p ** 2 * -math.log(1 - p + 1e-8)
    assert abs(float(got) - want) < 1e-6


def test_two_by_two_cost_and_assignment():
    # Query 0 sits on GT 1, query 1 on GT 0: the assignment must be the anti-diagonal.
    gt = torch.tensor([[0.25, 0.25, 0.2, 0.2], [0.75, 0.75, 0.2, 0.2]])
    pred = torch.tensor([[[0.75, 0.75, 0.2, 0.2], [0.25, 0.25, 0.2, 0.2]]])
    logits = torch.zeros(1, 2, 1)  # p = 0.5 everywhere: the class cost is the same for every pair
    m = HungarianMatcher()
    cost = m.cost_matrix(logits[0], pred[0], torch.tensor([0, 0]), gt)
    cls = 0.25 * 0.25 * math.log(2) - 0.75 * 0.25 * math.log(2)
    # Off pairs: L1 = 0.5 + 0.5 = 1; the boxes are disjoint: IoU 0, hull 0.7², union 0.08 -> GIoU = −(0.49−0.08)/0.49.
    giou_off = -(0.49 - 0.08) / 0.49
    assert abs(float(cost[0, 1]) - (2 * cls + 2 * -1.0)) < 1e-5
    assert abs(float(cost[0, 0]) - (5 * 1.0 + 2 * cls - 2 * giou_off)) < 1e-5
    (rows, cols), = m({"pred_logits": logits, "pred_boxes": pred}, [{"labels": torch.tensor([0, 0]), "boxes": gt}])
    assert rows.tolist() == [0, 1] and cols.tolist() == [1, 0]


def test_empty_targets_and_batched_equals_single():
    torch.manual_seed(0)
    m = HungarianMatcher()
    out = {"pred_logits": torch.randn(2, 10, 3), "pred_boxes": torch.rand(2, 10, 4) * 0.5 + 0.25}
    t = [{"labels": torch.tensor([1, 2]), "boxes": torch.tensor([[0.3, 0.3, 0.1, 0.1], [0.6, 0.5, 0.2, 0.1]])},
         {"labels": torch.zeros(0, dtype=torch.int64), "boxes": torch.zeros(0, 4)}]
    both = m(out, t)
    single = m({k: v[:1] for k, v in out.items()}, t[:1])
    assert [x.tolist() for x in both[0]] == [x.tolist() for x in single[0]]
    assert len(both[0][0]) == 2 and len(both[1][0]) == 0


def test_union_keeps_the_most_frequent_gt_per_query():
    a = [(torch.tensor([0, 3]), torch.tensor([0, 1]))]
    b = [(torch.tensor([0, 5]), torch.tensor([1, 1]))]
    c = [(torch.tensor([0, 3]), torch.tensor([0, 1]))]
    (q, g), = union_indices([a, b, c])
    assert q.tolist() == [0, 3, 5] and g.tolist() == [0, 1, 1]
    (q, g), = union_indices([a, b])  # query 0: gt 0 once, gt 1 once -> the tie keeps the lower gt
    assert q.tolist() == [0, 3, 5] and g.tolist() == [0, 1, 1]
