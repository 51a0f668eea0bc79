"""PostProcessor (spec §2.7) and the ONNX export (opset 16) of encoder + decoder + post-processor."""
import inspect
import warnings

import pytest
import torch
from torch import nn

from jfd3.models.dfine_decoder import DFINETransformer
from jfd3.models.hybrid_encoder import HybridEncoder
from jfd3.models.postprocess import PostProcessor


def test_single_class_sorts_queries_and_scales_boxes():
    logits = torch.tensor([[[0.0], [2.0], [-1.0]]])  # [1, 3, 1]
    boxes = torch.tensor([[[0.5, 0.5, 0.2, 0.4], [0.25, 0.5, 0.5, 1.0], [0.1, 0.1, 0.1, 0.1]]])
    sizes = torch.tensor([[640, 512]])  # (W, H)
    trace = {}
    (res,) = PostProcessor(num_top_queries=300)({"pred_logits": logits, "pred_boxes": boxes}, sizes, trace=trace)
    assert set(res) == {"scores", "labels", "boxes"}
    assert torch.allclose(res["scores"], torch.sigmoid(torch.tensor([2.0, 0.0, -1.0])))
    assert res["labels"].tolist() == [0, 0, 0] and res["labels"].dtype == torch.int64
    # query 1: cx 0.25, w 0.5 -> x 0 … 0.5 of 640; cy 0.5, h 1 -> y 0 … 1 of 512
    assert torch.allclose(res["boxes"][0], torch.tensor([0.0, 0.0, 320.0, 512.0]))
    assert torch.allclose(res["boxes"][1], torch.tensor([256.0, 153.6, 384.0, 358.4]), atol=1e-4)
    assert set(trace) == {"post.scores", "post.labels", "post.boxes"}
    assert trace["post.boxes"].shape == (1, 3, 4)


def test_multi_class_query_major_index_and_batch():
    torch.manual_seed(0)
    b, q, c, k = 2, 6, 3, 5
    logits = torch.randn(b, q, c)
    boxes = torch.rand(b, q, 4) * 0.5 + 0.1
    sizes = torch.tensor([[100, 50], [30, 60]])
    post = PostProcessor(num_top_queries=k)
    results = post({"pred_logits": logits, "pred_boxes": boxes}, sizes)
    for i, res in enumerate(results):
        flat = torch.sigmoid(logits[i]).flatten()  # index = query·C + class
        order = flat.argsort(descending=True)[:k]
        assert torch.allclose(res["scores"], flat[order])
        assert res["labels"].tolist() == (order % c).tolist()
        cx, cy, w, h = boxes[i, order // c].unbind(-1)
        expected = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1) * sizes[i].repeat(2)
        assert torch.allclose(res["boxes"], expected, atol=1e-5)
    # deploy form: the same numbers as a tensor triple (labels, boxes, scores)
    post.convert_to_deploy()
    labels, bxs, scores = post({"pred_logits": logits, "pred_boxes": boxes}, sizes)
    assert labels.shape == (b, k) and bxs.shape == (b, k, 4) and scores.shape == (b, k)
    assert torch.equal(labels[1], results[1]["labels"]) and torch.allclose(bxs[0], results[0]["boxes"])


def test_inverted_boxes_come_out_with_zero_size():
    # An FDR box with overlapping distances has w < 0 or h < 0; like the C++ engine, the
    # post-processor reports it at its centre with zero size, never with x2 < x1.
    logits = torch.tensor([[[1.0], [0.0]]])
    boxes = torch.tensor([[[0.5, 0.4, -0.02, 0.1], [0.3, 0.6, 0.2, -0.3]]])
    (res,) = PostProcessor(num_top_queries=300)({"pred_logits": logits, "pred_boxes": boxes},
                                                torch.tensor([[100, 50]]))
    assert torch.allclose(res["boxes"], torch.tensor([[50.0, 17.5, 50.0, 22.5], [20.0, 30.0, 40.0, 30.0]]),
                          atol=1e-4)


def test_top_k_is_capped_by_queries_times_classes():
    res = PostProcessor(num_top_queries=300)({"pred_logits": torch.zeros(1, 4, 2), "pred_boxes": torch.rand(1, 4, 4)},
                             torch.tensor([[10, 10]]))
    assert res[0]["scores"].shape == (8,)
    with pytest.raises(ValueError, match="2 classes"):
        PostProcessor(num_classes=2)({"pred_logits": torch.zeros(1, 4, 3), "pred_boxes": torch.rand(1, 4, 4)},
                                     torch.tensor([[10, 10]]))


class Head(nn.Module):
    """Encoder + decoder + post-processor in the tensor-returning export form."""

    def __init__(self, num_queries: int):
        super().__init__()
        self.encoder = HybridEncoder()
        self.decoder = DFINETransformer(num_classes=1, num_queries=num_queries)
        self.post = PostProcessor(num_classes=1, num_top_queries=300)
        self.post.convert_to_deploy()

    def forward(self, c4, c5, orig_sizes):
        return self.post(self.decoder(self.encoder([c4, c5])), orig_sizes)


@pytest.mark.parametrize("deploy", [True, False])
def test_onnx_export_opset16(tmp_path, deploy):
    torch.manual_seed(1)
    head = Head(num_queries=50).eval()
    if deploy:
        head.encoder.convert_to_deploy()
        head.decoder.convert_to_deploy()
    # C4/C5 of a 128x160 input; 8·10 + 4·5 = 100 tokens.
    args = (torch.randn(1, 512, 8, 10), torch.randn(1, 1024, 4, 5), torch.tensor([[160, 128]]))
    with torch.no_grad():
        labels, boxes, scores = head(*args)
    assert labels.shape == (1, 50) and boxes.shape == (1, 50, 4) and scores.shape == (1, 50)
    kwargs = {}
    if "dynamo" in inspect.signature(torch.onnx.export).parameters:
        kwargs["dynamo"] = False  # torch 2.x: the TorchScript exporter, same as torch 1.13
    path = tmp_path / "head.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about size-dependent constants are expected
        torch.onnx.export(head, args, str(path), opset_version=16, input_names=["c4", "c5", "orig_sizes"],
                          output_names=["labels", "boxes", "scores"], **kwargs)
    assert path.stat().st_size > 1_000_000  # ~1.9 M float weights
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    ops = {node.op_type for node in model.graph.node}
    assert {"GridSample", "TopK"} <= ops
