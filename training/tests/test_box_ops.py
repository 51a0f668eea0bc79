"""Box conversions, IoU / GIoU and the clipped logit (jfd3/util/box_ops.py)."""
import pytest
import torch

from jfd3.util.box_ops import (box_cxcywh_to_xyxy, box_iou, box_xyxy_to_cxcywh, generalized_box_iou,
                               inverse_sigmoid)


def test_conversions_round_trip_and_values():
    torch.manual_seed(0)
    cxcywh = torch.rand(2, 7, 4)
    assert torch.allclose(box_xyxy_to_cxcywh(box_cxcywh_to_xyxy(cxcywh)), cxcywh, atol=1e-6)
    xyxy = box_cxcywh_to_xyxy(torch.tensor([0.5, 0.4, 0.2, 0.6]))
    assert torch.allclose(xyxy, torch.tensor([0.4, 0.1, 0.6, 0.7]))
    cxcywh = box_xyxy_to_cxcywh(torch.tensor([[1.0, 2.0, 5.0, 4.0]]))
    assert torch.allclose(cxcywh, torch.tensor([[3.0, 3.0, 4.0, 2.0]]))


def test_box_iou_known_values():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 1.0, 1.0]])
    b = torch.tensor([[0.0, 0.0, 2.0, 2.0], [1.0, 0.0, 3.0, 2.0], [5.0, 5.0, 6.0, 6.0]])
    iou, union = box_iou(a, b)
    assert iou.shape == (2, 3) and union.shape == (2, 3)
    expected = torch.tensor([[1.0, 2.0 / 6.0, 0.0], [0.25, 0.0, 0.0]])
    assert torch.allclose(iou, expected, atol=1e-6)
    assert torch.allclose(union[0], torch.tensor([4.0, 6.0, 5.0]))


def test_generalized_box_iou_known_values():
    a = torch.tensor([[0.0, 0.0, 1.0, 1.0]])
    b = torch.tensor([[0.0, 0.0, 1.0, 1.0], [2.0, 0.0, 3.0, 1.0], [0.5, 0.0, 1.5, 1.0]])
    giou = generalized_box_iou(a, b)
    # identical -> 1; disjoint with enclosing area 3 and union 2 -> −1/3; half overlap: IoU 1/3, C = union.
    assert torch.allclose(giou, torch.tensor([[1.0, -1.0 / 3.0, 1.0 / 3.0]]), atol=1e-6)
    torch.manual_seed(1)
    boxes1 = box_cxcywh_to_xyxy(torch.rand(5, 4) * 0.5 + 0.1)
    boxes2 = box_cxcywh_to_xyxy(torch.rand(4, 4) * 0.5 + 0.1)
    g = generalized_box_iou(boxes1, boxes2)
    assert g.shape == (5, 4)
    assert torch.allclose(g, generalized_box_iou(boxes2, boxes1).T, atol=1e-6)
    assert (g <= box_iou(boxes1, boxes2)[0] + 1e-6).all() and (g >= -1).all()


def test_generalized_box_iou_rejects_degenerate_boxes():
    with pytest.raises(AssertionError):
        generalized_box_iou(torch.tensor([[1.0, 0.0, 0.0, 1.0]]), torch.tensor([[0.0, 0.0, 1.0, 1.0]]))


def test_inverse_sigmoid_is_clipped_logit():
    x = torch.tensor([0.2, 0.5, 0.9])
    assert torch.allclose(torch.sigmoid(inverse_sigmoid(x)), x, atol=1e-6)
    edge = inverse_sigmoid(torch.tensor([-0.5, 0.0, 1.0, 1.5]))
    assert torch.isfinite(edge).all()
    limit = torch.log(torch.tensor(1e-5 / (1 - 1e-5)))
    assert torch.allclose(edge, torch.stack([limit, limit, -limit, -limit]), atol=1e-4)


def test_clamped_conversion_takes_inverted_boxes_as_points():
    # An FDR box whose left and right distances overlap has a negative width (seen in training).
    inverted = torch.tensor([[0.33, 0.82, -0.04, 0.015]])
    with pytest.raises(AssertionError):
        generalized_box_iou(box_cxcywh_to_xyxy(inverted), box_cxcywh_to_xyxy(torch.rand(2, 4) * 0.2 + 0.3))
    point = box_cxcywh_to_xyxy(inverted, clamp_size=True)
    assert torch.allclose(point, torch.tensor([[0.33, 0.8125, 0.33, 0.8275]]), atol=1e-6)
    # A point box has no area: GIoU 0 inside a target (the enclosing box is the target), negative
    # outside it; finite either way.
    around, beside = torch.tensor([[0.3, 0.8, 0.4, 0.9]]), torch.tensor([[0.5, 0.8, 0.6, 0.9]])
    assert generalized_box_iou(point, around).item() == pytest.approx(0.0, abs=1e-6)
    assert generalized_box_iou(point, beside).item() < -0.1
    valid = torch.rand(3, 4) * 0.3 + 0.2
    assert torch.equal(box_cxcywh_to_xyxy(valid, clamp_size=True), box_cxcywh_to_xyxy(valid))
