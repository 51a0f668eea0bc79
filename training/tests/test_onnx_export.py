"""The inference graph exports to ONNX (opset 16) and the exported graph is well-formed."""
import pytest
import torch

from jfd3.golden import reference_model
from jfd3.models.jfd3 import JFD3
from jfd3.onnx_export import export_onnx


def test_export_small_size(tmp_path):
    model = JFD3(num_classes=1, num_queries=100)
    model.load_state_dict(reference_model().state_dict())
    path = tmp_path / "jfd3.onnx"
    export_onnx(model, str(path), (128, 160))
    import onnx  # python3-onnx, installed by scripts/setup.sh
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto)
    ops = {n.op_type for n in proto.graph.node}
    assert "GridSample" in ops and "TopK" in ops
    assert [o.name for o in proto.graph.output] == ["labels", "boxes", "scores"]
    # The export must leave the model on its FFT path.
    assert not model.backbone.guide.frm.HPF.use_dft_matmul


def test_export_rejects_bad_size(tmp_path):
    with pytest.raises(ValueError, match="multiples of 32"):
        export_onnx(JFD3(), str(tmp_path / "x.onnx"), (100, 160))
