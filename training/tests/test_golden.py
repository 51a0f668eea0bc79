"""The golden generator is deterministic and its tensors are what the C++ tests expect."""
import torch

from jfd3.golden import golden_tensors, reference_model


def test_reference_model_is_deterministic_and_not_trivial():
    a, b = reference_model(), reference_model()
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), k
    sd = a.state_dict()
    # Things the training init sets to zero/one are random here, so no layer is an identity.
    assert sd["decoder.dec_bbox_head.2.layers.2.weight"].abs().sum() > 0
    assert sd["decoder.decoder.layers.0.cross_attn.sampling_offsets.weight"].abs().sum() > 0
    assert sd["backbone.guide.rpb1"].abs().sum() > 0
    assert float(sd["backbone.stem.stem1.lab.scale"]) != 1.0


def test_golden_small_size_has_every_boundary_and_sane_scales():
    t = golden_tensors(reference_model(), (128, 160))
    for name in ("input", "fdd.F3", "fdd.F5", "backbone.stem", "backbone.fsgm", "backbone.C4",
                 "backbone.C5", "enc.aifi", "enc.P4", "enc.P5", "dec.enc_output", "dec.topk_idx",
                 "dec.layer0.t", "dec.layer2.corners", "dec.r_init", "dec.logits", "dec.boxes",
                 "post.scores", "post.labels", "post.boxes", "fsgm.hf", "fsgm.lepe"):
        assert name in t, name
    for name, x in t.items():
        if x.is_floating_point():
            assert torch.isfinite(x).all(), name
            scale = x.abs().max().item()
            assert 1e-4 < scale < 1e4, (name, scale)
    # Distinct scores: sets of detections can be compared without tie ambiguity.
    s = t["post.scores"].flatten()
    assert len(set(s.tolist())) == s.numel()
