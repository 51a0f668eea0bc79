"""A few optimisation steps of the real training script on a tiny synthetic pair dataset: losses are
finite, gradients reach deblur, FSGM and the decoder, a resumed run equals an uninterrupted one, and
the exported EMA model loads with jfd3.export.load_model."""
import json
import os

import pytest
import torch

from jfd3 import train
from jfd3.data.synthetic import make_synthetic_dataset
from jfd3.export import load_model
from jfd3.losses import SetCriterion
from jfd3.matcher import HungarianMatcher
from jfd3.models.jfd3 import JFD3

SIZE = [64, 64]  # 20 encoder tokens at strides 16/32: room for 16 queries


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_synthetic_dataset(str(tmp_path_factory.mktemp("smoke")), num_frames=6, size=tuple(SIZE))


def _cfg(root, arch="jfd3-n", **schedule):
    cfg = train.deep_merge(train.DEFAULTS, {
        "model": {"arch": arch, "num_classes": 4, "num_queries": 16},
        "data": {"train": root, "input_size": SIZE, "augment": {"policy": [0.0, 0.5, 1.0]}},
        "optim": {"warmup_steps": 2}, "ema": {"warmups": 5}, "loss": {"lambda_switch_epoch": 0.5},
        "schedule": dict({"epochs": 2, "batch_size": 2, "checkpoint_every": 100, "log_every": 1}, **schedule),
        "runtime": {"threads": 2, "channels_last": True}, "trained_on": "synthetic"})
    return cfg


def test_gradients_reach_deblur_fsgm_and_decoder():
    torch.manual_seed(0)
    model = JFD3(num_classes=4, num_queries=16).train()
    targets = [{"labels": torch.tensor([0]), "boxes": torch.tensor([[0.4, 0.5, 0.2, 0.2]])},
               {"labels": torch.tensor([1, 3]), "boxes": torch.tensor([[0.3, 0.3, 0.1, 0.1], [0.7, 0.6, 0.2, 0.1]])}]
    blur, clear = torch.rand(2, 3, *SIZE), torch.rand(2, 3, *SIZE)
    crit = SetCriterion(HungarianMatcher(), num_classes=4)
    losses = crit(model((blur, clear), targets), targets)
    assert all(torch.isfinite(v) for v in losses.values())
    crit.total(losses).backward()
    for prefix in ("deblur.", "backbone.guide.", "backbone.stages.", "encoder.", "decoder.dec_bbox_head.",
                   "decoder.dec_score_head.2."):
        g = sum(float(p.grad.abs().sum()) for n, p in model.named_parameters() if n.startswith(prefix)
                and p.grad is not None)
        assert g > 0, prefix


def test_resume_equals_uninterrupted_and_export_loads(data_root, tmp_path):
    # 3 steps per epoch: the interrupted run stops mid-epoch (after step 1) and resumes there.
    straight = train.run(_cfg(data_root, max_steps=2), str(tmp_path / "straight"))
    assert straight["steps"] == 2
    train.run(_cfg(data_root, max_steps=1), str(tmp_path / "resumed"))
    resumed = train.run(_cfg(data_root, max_steps=2), str(tmp_path / "resumed"), resume=True)
    assert resumed["steps"] == 2
    a = torch.load(str(tmp_path / "straight" / "checkpoint.pt"))
    b = torch.load(str(tmp_path / "resumed" / "checkpoint.pt"))
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    for k, v in a["ema"]["module"].items():
        assert torch.equal(v, b["ema"]["module"][k]), k

    run_dir = tmp_path / "straight"
    rows = open(run_dir / "loss.csv").read().strip().splitlines()
    assert len(rows) == 1 + 2 and all("nan" not in r for r in rows)
    cfg = json.load(open(run_dir / "config.json"))
    assert cfg["derived"]["total_steps"] == 6 and cfg["derived"]["stop_step"] == 2 and cfg["model"]["arch"] == "jfd3-n"
    model, meta = load_model(str(run_dir / "model.safetensors"), num_queries=16)
    assert json.loads(meta["class_names"]) == ["drone", "bird", "airplane", "helicopter"]
    assert json.loads(meta["input_size"]) == SIZE and json.loads(meta["schedule"])["steps"] == 2
    assert len(meta["commit"]) >= 7
    with torch.no_grad():
        out = model(torch.rand(1, 3, *SIZE))
    assert out["pred_logits"].shape == (1, 16, 4)


def test_deim_baseline_trains_single_branch(data_root, tmp_path):
    summary = train.run(_cfg(data_root, arch="deim-n", max_steps=1), str(tmp_path / "deim"))
    header = open(os.path.join(summary["out_dir"], "loss.csv")).readline().strip().split(",")
    last = open(os.path.join(summary["out_dir"], "loss.csv")).read().strip().splitlines()[-1].split(",")
    row = dict(zip(header, last))
    assert row["loss_deblur"] == "" and row["loss_BR"] == "" and float(row["loss"]) > 0
    _, meta = load_model(summary["model"], num_queries=16)
    assert meta["arch"] == "deim-n"
