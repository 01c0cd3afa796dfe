"""A narrower detector distilled to make another one's embedding (policies.detector_distill)."""

import numpy as np
import pytest
import torch
from skydodge.policies.detector import WIDTHS, Detector, EmbeddingHeads, decode, fingerprint, geometry, weights_hash
from skydodge.policies.detector_distill import DetectorDistillConfig, branch_student, distill_loss, embedding_agreement
from skydodge.policies.detector_train import fit_on_frames
from skydodge.policies.networks import build_exportable

NARROW = (4, 8, 8, 16, 16)


def _images(n=6, seed=0):
    """Frames with a gate-like bright square frame on a sky-like gradient (uint8, N x H x W x 3)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((n, 120, 160, 3), np.uint8)
    img[..., 2] = np.linspace(120, 220, 120, dtype=np.uint8)[None, :, None]
    for k in range(n):
        x, y, s = rng.integers(10, 90), rng.integers(10, 60), rng.integers(20, 50)
        img[k, y:y + s, x:x + s] = (230, 90, 20)
        img[k, y + 4:y + s - 4, x + 4:x + s - 4] = img[k, y + 4:y + s - 4, x + 4:x + s - 4] // 2
    return img


def test_widths_set_the_channels_and_are_checked():
    det = Detector(widths=NARROW)
    assert det.c1[0].out_channels == 4 and det.c5[1][0].out_channels == 16
    assert det.hidden[1][0].in_channels == 16  # stride 16: the fourth block
    assert Detector().widths == WIDTHS
    with pytest.raises(ValueError, match="widths"):
        Detector(widths=(8, 16))
    boxes, emb = det.eval()(torch.rand(2, 3, 120, 160))
    assert emb.shape == (2, 128)  # the embedding's size does not depend on the widths


def test_agreement_of_a_detector_with_itself_is_perfect_and_with_another_is_not():
    torch.manual_seed(0)
    a, b = Detector().eval(), Detector(widths=NARROW).eval()
    same = embedding_agreement(a, a, _images())
    assert same["pooled_cosine"]["min"] == pytest.approx(1.0, abs=1e-5) and same["geometry_abs"] == 0.0
    assert all(v == 1.0 for v in same["slot_agreement"].values())
    other = embedding_agreement(a, b, _images())
    assert other["pooled_cosine"]["mean"] < 0.999


def test_distill_loss_falls_and_the_student_moves_towards_the_source():
    torch.manual_seed(0)
    source = Detector().eval()
    student = Detector(widths=NARROW)
    student.pred.load_state_dict(source.pred.state_dict())
    images = _images(8)
    img = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
    before = embedding_agreement(source, student.eval(), images)["pooled_cosine"]["mean"]
    opt = torch.optim.Adam([p for n, p in student.named_parameters() if not n.startswith("pred")], 3e-3)
    first = None
    student.train()
    for _ in range(30):
        loss, parts = distill_loss(student, source, img)
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert set(parts) == {"hidden", "logits", "conf", "boxes", "cells"} and np.isfinite(float(loss))
    assert float(loss) < 0.5 * first
    after = embedding_agreement(source, student.eval(), images)["pooled_cosine"]["mean"]
    assert after > before


def test_a_distilled_detector_carries_its_sources_fingerprint():
    torch.manual_seed(0)
    source, student = Detector(), Detector(widths=NARROW)
    blob = {"kind": "detector", "state_dict": student.state_dict(), "model": {"widths": list(NARROW)},
            "embeds_as": fingerprint(source)}
    loaded = build_exportable("detector", blob)
    assert loaded.widths == NARROW
    assert fingerprint(loaded) == fingerprint(source)  # the embedding it makes, for runtimes and datasets
    assert weights_hash(loaded) != weights_hash(source)
    plain = build_exportable("detector", {"state_dict": source.state_dict()})
    assert fingerprint(plain) == weights_hash(source)


def _blob(det: Detector, **model) -> dict:
    return {"kind": "detector", "state_dict": det.state_dict(), "model": {"widths": list(det.widths)} | model}


def test_an_embedding_branch_learns_the_sources_embedding_and_leaves_the_boxes_alone():
    torch.manual_seed(0)
    source = Detector(widths=NARROW).eval()
    design = {"classes": "ranked", "context": True, "fpn": True}
    onto = Detector(**design, widths=NARROW)
    images = _images(8)
    img = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
    onto.train()
    onto(img)  # batch statistics of its own, which the branch's training must not move
    onto.eval()
    student, branch_design = branch_student(source, _blob(onto, **design))
    assert student.embed_classes == "visual" and EmbeddingHeads(student).strides == (8, 16, 32)
    trained = {n for n, p in student.named_parameters() if p.requires_grad}
    assert trained and all(n.startswith("embed_hidden.") for n in trained)
    before = embedding_agreement(source, student.eval(), images)["pooled_cosine"]["mean"]
    cfg = DetectorDistillConfig(epochs=15, batch_size=4, lr=1e-2, augment=False)
    history, _ = fit_on_frames(student, images, np.arange(8), lambda x, _: distill_loss(student, source, x), cfg,
                               np.random.default_rng(0), "branch", progress=False)
    assert history[-1]["loss"] < 0.5 * history[0]["loss"]
    student.eval()
    after = embedding_agreement(source, student, images)["pooled_cosine"]["mean"]
    assert after > before
    with torch.no_grad():
        boxes, emb = student(img)
        torch.testing.assert_close(boxes, onto(img)[0], rtol=0, atol=0)  # the boxes are the ranked detector's
        raw, hid16 = student.embedding_heads(img)
        torch.testing.assert_close(emb[:, -20:], geometry(decode(raw, (120, 160)), "visual"))
        pooled = torch.flatten(student.pool(hid16), 1)
        torch.testing.assert_close(emb[:, :-20], pooled / (pooled.norm(dim=1, keepdim=True) + 1e-6))
    for k, v in onto.state_dict().items():
        assert torch.equal(v, student.state_dict()[k]), k
    assert branch_design == {"widths": list(NARROW), **design, "embed_classes": "visual", "embed_kernel": 3}
    loaded = build_exportable("detector", _blob(student, **branch_design))
    with torch.no_grad():
        torch.testing.assert_close(loaded.eval()(img)[1], emb)


def test_a_branch_is_refused_where_it_can_not_fit():
    torch.manual_seed(0)
    onto = Detector("ranked", widths=NARROW)
    with pytest.raises(ValueError, match="strides"):
        branch_student(Detector(widths=NARROW, p2=True), _blob(onto, classes="ranked"))
    twice = Detector("ranked", widths=NARROW, embed_classes="visual")
    with pytest.raises(ValueError, match="branch already"):
        branch_student(Detector(widths=NARROW), _blob(twice, classes="ranked", embed_classes="visual"))
    with pytest.raises(ValueError, match="embed_classes"):
        Detector(embed_classes="both")
    with pytest.raises(ValueError, match="embed_kernel"):
        Detector(embed_classes="visual", embed_kernel=2)
