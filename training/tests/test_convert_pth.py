"""Official .pth checkpoints (training form, `model` or `ema.module`) convert and load strictly."""
import pytest
import torch

from jfd3.convert_pth import convert
from jfd3.export import ModelFileError, load_model
from jfd3.models.jfd3 import JFD3


@pytest.fixture(scope="module")
def official():
    torch.manual_seed(3)
    m = JFD3(num_classes=1).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.01 * torch.randn_like(p)) if p.is_floating_point() else None
    return m


@pytest.mark.parametrize("layout", ["ema", "model", "bare", "ddp"])
def test_checkpoint_layouts_convert(official, tmp_path, layout):
    sd = official.state_dict()
    decoy = {k: torch.zeros_like(v) for k, v in sd.items()}
    if layout == "ema":
        ckpt = {"model": decoy, "ema": {"module": sd, "updates": 10}, "last_epoch": 3}
    elif layout == "model":
        ckpt = {"model": sd, "last_epoch": 3}
    elif layout == "ddp":
        ckpt = {"model": {"module." + k: v for k, v in sd.items()}}
    else:
        ckpt = sd
    pth = tmp_path / "ckpt.pth"
    torch.save(ckpt, pth)
    out = tmp_path / "model.safetensors"
    meta = convert(str(pth), str(out))
    assert meta["arch"] == "jfd3-n" and meta["num_classes"] == "1"
    loaded, _ = load_model(str(out))
    for k, v in sd.items():
        assert torch.equal(loaded.state_dict()[k].to(v.dtype), v), k


def test_class_count_and_baseline_arch_are_read_from_keys(tmp_path):
    m = JFD3(num_classes=4, arch="deim-n")
    torch.save({"model": m.state_dict()}, tmp_path / "c.pth")
    meta = convert(str(tmp_path / "c.pth"), str(tmp_path / "c.safetensors"),
                   class_names=["drone", "bird", "airplane", "helicopter"])
    assert meta["arch"] == "deim-n" and meta["num_classes"] == "4"


def test_bad_checkpoints_are_refused_with_a_reason(official, tmp_path):
    sd = official.state_dict()
    pth = tmp_path / "full.pth"
    torch.save({"model": sd}, pth)
    raw = pth.read_bytes()
    (tmp_path / "cut.pth").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(ModelFileError, match="truncated or corrupt"):
        convert(str(tmp_path / "cut.pth"), str(tmp_path / "o.safetensors"))
    missing = dict(sd)
    missing.pop("backbone.guide.rpb1")
    torch.save({"model": missing}, tmp_path / "missing.pth")
    with pytest.raises(ModelFileError, match="missing tensor 'backbone.guide.rpb1'"):
        convert(str(tmp_path / "missing.pth"), str(tmp_path / "o.safetensors"))
    wrong = dict(sd)
    wrong["encoder.input_proj.1.conv.weight"] = torch.zeros(128, 768, 1, 1)
    torch.save({"model": wrong}, tmp_path / "wrong.pth")
    with pytest.raises(ModelFileError, match="N-size"):
        convert(str(tmp_path / "wrong.pth"), str(tmp_path / "o.safetensors"))
    with pytest.raises(ModelFileError, match="no such file"):
        convert(str(tmp_path / "absent.pth"), str(tmp_path / "o.safetensors"))
    assert not (tmp_path / "o.safetensors").exists()
