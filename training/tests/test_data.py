"""Paired data: both images of a pair get identical augmentation in every policy stage; boxes stay
valid; flips, target crops, the resumable sampler and MixUp by hand."""
import json
import os

import numpy as np
import pytest
import torch

from jfd3.data import EpochSampler, PairCollate, PairedDetection
from jfd3.data import transforms as T
from jfd3.data.synthetic import make_synthetic_dataset


@pytest.fixture(scope="module")
def twin_root(tmp_path_factory):
    """A dataset whose blurred files are copies of the sharp ones: any pair difference is an augmentation bug."""
    root = make_synthetic_dataset(str(tmp_path_factory.mktemp("twin")), num_frames=6, size=(64, 96))
    with open(os.path.join(root, "annotations.json")) as f:
        coco = json.load(f)
    for im in coco["images"]:
        with open(os.path.join(root, im["sharp_file"]), "rb") as src, open(os.path.join(root, im["file_name"]), "wb") as dst:
            dst.write(src.read())
    return root


@pytest.mark.parametrize("epoch", [0, 2, 7, 9])  # plain, mosaic stage, no-mosaic stage, plain again
def test_pairs_stay_identical_and_boxes_valid(twin_root, epoch):
    ds = PairedDetection(twin_root, (64, 96), augment={"mosaic_p": 0.5, "policy": [0.1, 0.5, 0.9]},
                         crop={"size": [64, 64], "p_target": 0.7}, num_epochs=10)
    ds.set_epoch(epoch)
    sampler = EpochSampler(len(ds), 12, seed=3)
    for item in sampler:
        blur, clear, t = ds[item]
        assert blur.shape == clear.shape == (3, 64, 64)
        assert torch.equal(blur, clear)
        b = t["boxes"]
        assert ((b[:, :2] >= 0) & (b[:, :2] <= 1)).all() and (b[:, 2:] > 0).all()
        assert len(t["labels"]) == len(b) and (t["labels"] < 4).all()


def test_labels_follow_category_order(twin_root):
    ds = PairedDetection(twin_root, (64, 96), train=False)
    assert ds.class_names == ["drone", "bird", "airplane", "helicopter"]
    assert ds.cat_to_label == {1: 0, 2: 1, 3: 2, 4: 3}


def test_hflip_by_hand():
    s = {"blur": np.arange(12, dtype=np.float32).reshape(3, 4), "clear": None,
         "boxes": np.array([[0, 0, 1, 2]], np.float32), "labels": np.array([0])}

    class Always:
        def random(self):
            return 0.0
    s = T.hflip(s, Always())
    assert s["blur"][0].tolist() == [3, 2, 1, 0] and s["boxes"].tolist() == [[3, 0, 4, 2]]


def test_target_crop_keeps_the_target_whole():
    rng = np.random.default_rng(0)
    for _ in range(20):
        s = {"blur": np.zeros((256, 320), np.float32), "clear": np.zeros((256, 320), np.float32),
             "boxes": np.array([[200, 30, 218, 42]], np.float32), "labels": np.array([0])}
        s = T.target_crop(s, rng, (96, 128), p_target=1.0)
        assert s["blur"].shape == (96, 128) and len(s["boxes"]) == 1
        w, h = s["boxes"][0, 2] - s["boxes"][0, 0], s["boxes"][0, 3] - s["boxes"][0, 1]
        assert (w, h) == (18, 12)


def test_sampler_is_deterministic_and_resumes():
    s = EpochSampler(10, 25, seed=1)
    s.set_epoch(3)
    full = list(s)
    assert len(full) == 25 and sorted(i for i, _ in full[:10]) == list(range(10))
    s.set_epoch(3, start=7)
    assert list(s) == full[7:]
    s.set_epoch(4)
    assert list(s) != full
    r0, r1 = EpochSampler(10, 20, 1, 0, 2), EpochSampler(10, 20, 1, 1, 2)
    assert sorted(r0.order() + r1.order()) == sorted(EpochSampler(10, 20, 1).order())


def test_mixup_by_hand():
    blur = torch.stack([torch.zeros(3, 2, 2), torch.ones(3, 2, 2)])
    t = [{"labels": torch.tensor([0]), "boxes": torch.tensor([[0.5, 0.5, 0.1, 0.1]])},
         {"labels": torch.tensor([2]), "boxes": torch.tensor([[0.2, 0.2, 0.1, 0.1]])}]
    b2, c2, t2 = T.mixup(blur, blur.clone(), t, np.random.default_rng(0), p=1.0)
    beta = float(b2[1, 0, 0, 0])
    assert 0.45 <= beta <= 0.55 and float(b2[0, 0, 0, 0]) == pytest.approx(1 - beta)
    assert torch.equal(b2, c2) and t2[0]["labels"].tolist() == [0, 2] and t2[1]["labels"].tolist() == [2, 0]


def test_collate_stacks(twin_root):
    ds = PairedDetection(twin_root, (64, 96), load_clear=False)
    blur, clear, targets = PairCollate(ds)([ds[(i, i)] for i in range(3)])
    assert blur.shape == (3, 3, 64, 96) and clear is None and len(targets) == 3
