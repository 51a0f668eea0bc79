"""Export -> load round trip of whole models, and the loader's refusal of mismatched files."""
import json

import pytest
import torch

from jfd3.export import ModelFileError, check_state_dict, export_safetensors, load_model
from jfd3.models.jfd3 import JFD3
from jfd3.safetensors_io import SafetensorsError, load_safetensors, save_safetensors


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    model = JFD3(num_classes=2, num_queries=100).eval()
    path = tmp_path_factory.mktemp("export") / "model.safetensors"
    meta = export_safetensors(model, str(path), class_names=["drone", "bird"],
                              input_size=(512, 640), trained_on="test")
    return model, str(path), meta


def test_metadata_has_the_design_keys(exported):
    _, path, _ = exported
    _, meta = load_safetensors(path)
    for key in ("format", "format_version", "arch", "num_classes", "class_names", "input_size",
                "activation", "hpf", "preprocess", "trained_on"):
        assert key in meta, key
    assert meta["format"] == "jfd3" and meta["arch"] == "jfd3-n"
    assert json.loads(meta["class_names"]) == ["drone", "bird"]
    assert json.loads(meta["input_size"]) == [512, 640]
    assert json.loads(meta["hpf"]) == {"mode": "hard", "cutoff": 0.5, "temperature": 0.02}


def test_round_trip_gives_identical_outputs(exported):
    model, path, _ = exported
    loaded, _ = load_model(path, num_queries=100)
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and a.dtype == b.dtype and torch.equal(a, b), k
    x = torch.rand(1, 3, 128, 160)
    with torch.no_grad():
        a, b = model(x), loaded(x)
    assert torch.equal(a["pred_logits"], b["pred_logits"])
    assert torch.equal(a["pred_boxes"], b["pred_boxes"])


def _rewrite(path, tmp_path, edit):
    tensors, meta = load_safetensors(path)
    edit(tensors, meta)
    out = tmp_path / "edited.safetensors"
    save_safetensors(str(out), tensors, meta)
    return str(out)


def test_missing_tensor_is_named(exported, tmp_path):
    _, path, _ = exported
    bad = _rewrite(path, tmp_path, lambda t, m: t.pop("decoder.enc_score_head.bias"))
    with pytest.raises(ModelFileError, match="missing tensor 'decoder.enc_score_head.bias'"):
        load_model(bad)


def test_wrong_shape_is_named(exported, tmp_path):
    _, path, _ = exported
    def edit(t, m):
        t["backbone.stem.stem1.conv.weight"] = torch.zeros(16, 3, 5, 5)
    with pytest.raises(ModelFileError,
                       match=r"'backbone.stem.stem1.conv.weight' has shape \[16, 3, 5, 5\], "
                             r"expected \[16, 3, 3, 3\]"):
        load_model(_rewrite(path, tmp_path, edit))


def test_wrong_dtype_is_named(exported, tmp_path):
    _, path, _ = exported
    def edit(t, m):
        t["encoder.lateral_convs.0.conv.weight"] = t["encoder.lateral_convs.0.conv.weight"].half()
    with pytest.raises(ModelFileError, match="'encoder.lateral_convs.0.conv.weight' has dtype"):
        load_model(_rewrite(path, tmp_path, edit))


def test_nan_weights_and_wrong_arch_and_class_count(exported, tmp_path):
    _, path, _ = exported
    def nan(t, m):
        t["deblur.feat_extract.0.main.0.bias"][0] = float("nan")
    with pytest.raises(ModelFileError, match="NaN"):
        load_model(_rewrite(path, tmp_path, nan))
    def arch(t, m):
        m["arch"] = "deim-n"
    with pytest.raises(ModelFileError, match="unexpected tensor 'deblur."):
        load_model(_rewrite(path, tmp_path, arch))
    def classes(t, m):
        m["num_classes"] = "3"
    with pytest.raises(ModelFileError, match="decoder.*has shape"):
        load_model(_rewrite(path, tmp_path, classes))


def test_truncated_model_file(exported, tmp_path):
    _, path, _ = exported
    raw = open(path, "rb").read()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(SafetensorsError, match="outside"):
        load_model(str(cut))


def test_optional_num_batches_tracked_and_int_or_float_reg_scale():
    model = JFD3(num_classes=1)
    sd = {k: v for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    sd["decoder.reg_scale"] = torch.tensor([4.0])
    out = check_state_dict(model, sd, "mem")
    model.load_state_dict(out, strict=True)
    assert out["decoder.reg_scale"].dtype == model.state_dict()["decoder.reg_scale"].dtype
