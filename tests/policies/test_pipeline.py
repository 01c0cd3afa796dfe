"""A vision policy's pipeline (one graph per tick) is its three networks and the history rule, exactly."""

import numpy as np
import onnxruntime as ort
import pytest
import torch
from skydodge.policies.detector import Detector, fingerprint
from skydodge.policies.export import export_pipeline, random_inputs
from skydodge.policies.networks import STATE_DIM, Z_DIM, HistoryModel, PolicyHead, VisionPipeline, build_pipeline
from skydodge.skywire.history import HistoryBuffer


def _parts(seed: int = 0, k: int = 5):
    torch.manual_seed(seed)
    det = Detector(widths=(4, 4, 8, 8, 8)).eval()
    with torch.no_grad():  # an untrained detector's confidences all sit near 0.5, where torch and
        for conv in det.pred:  # onnxruntime may pick different argmax cells; make it see nothing
            conv.bias[0::5] = -8.0  # (objectness of each class): the geometry slots read absent
    ddm = HistoryModel("transformer", Z_DIM, history=k, layers=1).eval()
    return det, ddm, PolicyHead().eval()


@pytest.mark.parametrize("with_head", [True, False], ids=["ddmp", "student"])
def test_pipeline_acts_as_detector_then_history_buffer_then_policy(with_head):
    det, model, head = _parts()
    if not with_head:
        model, head = HistoryModel("tcn", 4, history=5).eval(), None
    pipe = VisionPipeline(det, model, head).eval()
    rng = np.random.default_rng(0)
    buf = HistoryBuffer(5, STATE_DIM + 128)
    past = torch.zeros(1, 4, STATE_DIM + 128)
    with torch.no_grad():
        for step in range(9):
            fresh = step in (0, 6)  # an episode starts at step 0 and again at step 6
            if fresh:
                buf.reset()
            image = torch.from_numpy(rng.uniform(0, 1, (1, 3, 120, 160)).astype(np.float32))
            state = torch.from_numpy(rng.normal(0, 1, (1, STATE_DIM)).astype(np.float32))
            _, emb = det(image)
            hist = torch.from_numpy(buf.push(torch.cat([state, emb], 1)[0].numpy()))[None]
            z = model(hist)
            want = z if head is None else head(state, z)
            got, past = pipe(image, state, past, torch.tensor([[1.0 if fresh else 0.0]]))
            torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
            torch.testing.assert_close(past, hist[:, 1:], rtol=0, atol=0)


def test_pipeline_refuses_a_detector_its_policy_was_not_trained_on():
    det, ddm, head = _parts()
    det_blob = {"state_dict": det.state_dict(), "model": {"widths": det.widths}}
    ddm_blob = {"state_dict": ddm.state_dict(), "model": ddm.spec(), "head_state_dict": head.state_dict()}
    build_pipeline("ddmp", det_blob, ddm_blob | {"detector": fingerprint(det)})
    build_pipeline("ddmp", det_blob, ddm_blob)  # a checkpoint that records no detector: nothing to compare
    with pytest.raises(ValueError, match="trained on the embedding of detector 0123456789abcdef"):
        build_pipeline("ddmp", det_blob, ddm_blob | {"detector": "0123456789abcdef"})
    with pytest.raises(ValueError, match="not a vision policy"):
        build_pipeline("teacher", det_blob, ddm_blob)


def test_pipeline_exports_with_parity_and_its_card_names_parts_and_detector(tmp_path):
    det, ddm, head = _parts()
    torch.save({"state_dict": det.state_dict(), "model": {"widths": det.widths}}, tmp_path / "detector.pt")
    torch.save({"state_dict": ddm.state_dict(), "model": ddm.spec(), "head_state_dict": head.state_dict(),
                "detector": fingerprint(det)}, tmp_path / "ddm.pt")
    card = export_pipeline("ddmp", tmp_path, tmp_path)
    assert card["parity"]["passed"] and card["parity"]["max_abs_diff"] <= 1e-5
    assert card["parts"] == ["detector", "ddm", "ddm-head"] and card["detector_fingerprint"] == fingerprint(det)
    assert [i["name"] for i in card["inputs"]] == ["image", "state", "past", "fresh"]
    assert card["inputs"][2]["shape"] == ["batch", 4, STATE_DIM + 128] and card["history"] == 5
    sess = ort.InferenceSession(str(tmp_path / "ddmp-pipeline.onnx"), providers=["CPUExecutionProvider"])
    feed = random_inputs({"image": (3, 120, 160), "state": (STATE_DIM,), "past": (4, STATE_DIM + 128),
                          "fresh": (1,)}, 3, np.random.default_rng(1))
    action, next_past = sess.run(None, feed)
    assert action.shape == (3, 4) and next_past.shape == (3, 4, STATE_DIM + 128)
    # next_past is the old past shifted by one (or this step repeated, on a fresh step)
    for b in range(3):
        if feed["fresh"][b, 0] == 0:
            np.testing.assert_array_equal(next_past[b, :-1], feed["past"][b, 1:])
        else:
            np.testing.assert_array_equal(next_past[b, :-1], next_past[b, 1:])
