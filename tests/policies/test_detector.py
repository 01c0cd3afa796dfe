"""Detector pieces: target assignment, geometry decoding (current/next by height), AP, export parity."""

import numpy as np
import pytest
import torch
from skydodge.policies.detector import GATE, NET_CLASSES, PROJECTILE, Detector, decode, geometry
from skydodge.policies.detector_data import build_targets, relabel_visible, to_tensor
from skydodge.policies.detector_metrics import (
    average_precision,
    boxes_px,
    detections,
    found_at_edge,
    found_by_any_gate,
    found_by_side,
    next_without_current,
)
from skydodge.policies.detector_train import clip_cells, detector_loss
from skydodge.policies.export import export_module
from skydodge.simbridge.camera import CLASS_NAMES


def _cells(entries, n_cells=10):
    """Per-cell boxes (1, n_cells, 2, 5) from {(cell, cls): (conf, cx, cy, w, h)}."""
    t = torch.zeros(1, n_cells, 2, 5)
    for (cell, cls), v in entries.items():
        t[0, cell, cls] = torch.tensor(v)
    return t


def test_geometry_orders_gates_by_height_and_drops_duplicates():
    big = (0.9, 0.5, 0.5, 0.6, 0.7)
    small_inside = (0.8, 0.52, 0.48, 0.15, 0.18)  # the next gate seen through the current one
    dup_of_big = (0.85, 0.51, 0.5, 0.58, 0.69)
    proj_a, proj_a_dup, proj_b = (0.7, 0.2, 0.3, 0.03, 0.04), (0.6, 0.205, 0.3, 0.03, 0.04), (0.5, 0.8, 0.2, 0.02, 0.03)
    g = geometry(_cells({(0, GATE): small_inside, (1, GATE): dup_of_big, (2, GATE): big, (3, PROJECTILE): proj_a,
                         (4, PROJECTILE): proj_a_dup, (5, PROJECTILE): proj_b}))[0].numpy()
    np.testing.assert_allclose(g[0:5], big, atol=1e-6)  # current = tallest, not the most confident
    np.testing.assert_allclose(g[5:10], small_inside, atol=1e-6)
    np.testing.assert_allclose(g[10:15], proj_a, atol=1e-6)
    np.testing.assert_allclose(g[15:20], proj_b, atol=1e-6)  # the duplicate of proj_a is suppressed


def test_geometry_zeros_absent_objects():
    g = geometry(_cells({(0, GATE): (0.9, 0.5, 0.5, 0.3, 0.3)}))[0].numpy()
    assert g[0] == pytest.approx(0.9) and np.all(g[5:] == 0.0)


def test_targets_mark_centre_cell_and_neighbours():
    boxes = np.array([[[40.0, 40.0, 100.0, 100.0], [10.0, 10.0, 14.0, 14.0]]], np.float32)
    classes = np.array([[CLASS_NAMES.index("gate_next"), CLASS_NAMES.index("projectile")]], np.int8)
    t8, t16, t32 = build_targets(boxes, classes, (120, 160))
    assert t32[0, :, 0].sum() == 0  # a 60 px box goes to the stride-16 head
    assert t16[0, GATE, 0].sum() == 3 and t16[0, GATE, 0, 4, 4] == 1  # centre (70, 70) / 16 -> cell (4, 4)
    assert t8[0, PROJECTILE, 0].sum() >= 2 and t8[0, PROJECTILE, 0, 1, 1] == 1  # centre (12, 12) / 8
    assert t8[0, GATE, 0].sum() == 0 and t16[0, PROJECTILE, 0].sum() == 0
    np.testing.assert_allclose(np.exp(t16[0, GATE, 3, 4, 4]) * 16, 60.0, rtol=1e-6)


def test_boxes_px_clip_to_the_image_and_keep_the_height_for_ranking():
    cells = np.array([[0.9, 0.95, 0.5, 0.3, 0.5],  # overhangs the right edge: x 128..176 px
                      [0.8, 0.5, 0.05, 0.2, 0.4]], np.float32)  # overhangs the top: y -18..30 px
    box, height = boxes_px(cells, (120, 160))
    np.testing.assert_allclose(box, [[128.0, 30.0, 160.0, 90.0], [64.0, 0.0, 96.0, 30.0]], atol=1e-4)
    np.testing.assert_allclose(height, [60.0, 48.0], atol=1e-4)


@pytest.mark.parametrize("iou_objectness", [False, True])
def test_objectness_target_of_a_misplaced_box(iou_objectness):
    # A 60 px gate goes to the stride-16 head. Every cell predicts a 1-cell box (raw box outputs 0,
    # IoU with the gate ~0.07) with objectness 0.9: the plain target (1) pushes a positive cell's
    # objectness up, the IoU target pushes it down, towards the box's quality.
    boxes = np.array([[[40.0, 40.0, 100.0, 100.0]]], np.float32)
    targets = [torch.from_numpy(t) for t in build_targets(boxes, np.zeros((1, 1), np.int8), (120, 160))]
    outs = [torch.zeros(t.shape, requires_grad=True) for t in targets]
    with torch.no_grad():
        for o in outs:
            o[:, :, 0] = float(np.log(0.9 / 0.1))
    loss, _ = detector_loss(outs, targets, iou_objectness=iou_objectness)
    loss.backward()
    grad = outs[1].grad[0, GATE, 0, 4, 4]  # the gate's centre cell (70, 70) / 16
    assert (grad > 0) if iou_objectness else (grad < 0)


def test_small_box_weight_scales_a_small_boxs_objectness_only():
    # A 6 px gate (stride-8 head) and a 40 px one (stride 16). With weight 2 the small one's positive cells
    # pull 1 + 2 (1 - 6 / 24) = 2.5 times as hard on their objectness; the large one's and every negative
    # cell's pull is unchanged.
    boxes = np.array([[[50.0, 50.0, 56.0, 56.0], [80.0, 40.0, 120.0, 80.0]]], np.float32)
    targets = [torch.from_numpy(t) for t in build_targets(boxes, np.zeros((1, 2), np.int8), (120, 160))]
    grads = []
    for weight in (0.0, 2.0):
        outs = [torch.zeros(t.shape, requires_grad=True) for t in targets]
        loss, _ = detector_loss(outs, targets, small_box_weight=weight)
        loss.backward()
        grads.append([o.grad[:, :, 0] for o in outs])
    for scale, (plain, weighted, t) in enumerate(zip(*grads, targets)):
        pos = t[:, :, 0] > 0.5
        assert bool(pos.any()) == (scale < 2)  # nothing at stride 32
        ratio = 2.5 if scale == 0 else 1.0
        torch.testing.assert_close(weighted[pos], plain[pos] * ratio)
        torch.testing.assert_close(weighted[~pos], plain[~pos])
    with pytest.raises(ValueError, match="strides"):
        detector_loss([torch.zeros(t.shape) for t in targets], targets, strides=(8, 16))


def test_clip_cells_cuts_boxes_at_the_frame():
    # Cell (19, 2) of a 20 x 15 cell frame: a box centred 1 cell right of the cell's corner, 2 cells wide,
    # spans columns 19..21 and is cut at 20; one inside the frame is unchanged.
    boxes = torch.tensor([[1.0, 0.5, 2.0, 1.0], [0.5, 0.5, 1.0, 1.0]])
    clipped = clip_cells(boxes, torch.tensor([[19.0, 2.0], [3.0, 4.0]]), (20.0, 15.0))
    torch.testing.assert_close(clipped, torch.tensor([[19.5, 2.5, 1.0, 1.0], [3.5, 4.5, 1.0, 1.0]]))


def test_clipped_box_loss_ignores_what_lies_beyond_the_frame():
    # A gate cut by the right edge (x 150..160 px). Every positive cell predicts it exactly, except the
    # column-19 ones, whose boxes reach on to x = 170 px: past the edge. Clipped as the evaluation clips,
    # they are exact too; unclipped, their GIoU is 0.5.
    boxes = np.array([[[150.0, 50.0, 160.0, 60.0]]], np.float32)
    t, *coarser = build_targets(boxes, np.zeros((1, 1), np.int8), (120, 160))
    raw = np.zeros_like(t)
    raw[:, :, 1:3] = np.log(t[:, :, 1:3] / (1 - t[:, :, 1:3]) + 1e-12)
    raw[:, :, 3:5] = t[:, :, 3:5]
    pos = np.argwhere(t[0, GATE, 0] > 0.5)
    assert {int(j) for _, j in pos} == {18, 19}
    for k, j in pos[pos[:, 1] == 19]:
        cx = t[0, GATE, 1, k, j] * 2 - 0.5 + 5 / 8  # 5 px right, 10 px wider: x0 stays at 150
        raw[0, GATE, 1, k, j] = np.log((cx + 0.5) / 2 / (1 - (cx + 0.5) / 2))
        raw[0, GATE, 3, k, j] = np.log(20 / 8)
    targets = [torch.from_numpy(x) for x in (t, *coarser)]
    outs = [torch.from_numpy(raw)] + [torch.zeros(x.shape) for x in coarser]
    _, clipped = detector_loss(outs, targets, clip_hw=(120, 160))
    _, plain = detector_loss(outs, targets)
    n19 = int((pos[:, 1] == 19).sum())
    assert clipped["box"] == pytest.approx(0.0, abs=1e-4)
    assert plain["box"] == pytest.approx(0.5 * n19 / len(pos), abs=1e-3)


def test_loss_is_finite_and_decreases_on_one_batch():
    torch.manual_seed(0)
    det = Detector()
    img = torch.rand(4, 3, 120, 160)
    boxes = np.tile(np.array([[[40.0, 30.0, 100.0, 90.0]]], np.float32), (4, 1, 1))
    classes = np.zeros((4, 1), np.int8)
    targets = [torch.from_numpy(t) for t in build_targets(boxes, classes, (120, 160))]
    opt = torch.optim.Adam(det.parameters(), 1e-2)
    first = None
    for _ in range(15):
        loss, _ = detector_loss(det.heads(img)[0], targets)
        first = first if first is not None else float(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert np.isfinite(float(loss)) and float(loss) < first


def test_average_precision_perfect_and_empty():
    gt = np.array([[[0, 0, 10, 10], [20, 20, 30, 30]]], np.float32)
    cls = np.array([[0, 2]], np.int8)
    perfect = [[(0, 0.9, gt[0, 0]), (2, 0.8, gt[0, 1])]]
    assert average_precision(perfect, gt, cls, 0) == pytest.approx(1.0)
    assert average_precision(perfect, gt, cls, 2) == pytest.approx(1.0)
    assert average_precision([[]], gt, cls, 0) == 0.0
    assert average_precision(perfect, gt, cls, 1) is None  # no ground truth of that class


def test_found_by_any_gate_ignores_the_rank_but_not_the_confidence():
    cur, nxt, oth = (CLASS_NAMES.index(n) for n in ("gate_current", "gate_next", "gate_other"))
    gt = np.array([[[0, 0, 40, 40], [10, 10, 20, 20], [50, 50, 54, 54]]], np.float32)
    cls = np.array([[cur, nxt, oth]], np.int8)
    # The next gate's box is there but named "other"; the current gate's only box is not confident.
    dets = [[(cur, 0.1, gt[0, 0]), (oth, 0.9, gt[0, 1] + 0.5)]]
    found = found_by_any_gate(dets, gt, cls)
    assert found == {"gate_current": 0.0, "gate_next": 1.0, "gate_other": 0.0}


def test_next_without_current_counts_frames_where_the_current_gate_is_out_of_view():
    cur, nxt, proj = (CLASS_NAMES.index(n) for n in ("gate_current", "gate_next", "projectile"))
    classes = np.array([[cur, nxt, -1], [nxt, proj, -1], [proj, -1, -1], [nxt, -1, -1]], np.int8)
    assert next_without_current(classes) == 2


def test_decode_of_all_scales_in_one_pass_matches_the_per_scale_formula():
    # decode() concatenates the scales' cells and decodes them at once; here each scale by itself.
    from skydodge.policies.detector import STRIDES, decode

    torch.manual_seed(3)
    outs = [torch.randn(2, 2, 5, h, w) * 2 for h, w in ((15, 20), (8, 10), (4, 5))]
    boxes = decode(outs, (120, 160))
    ref = []
    for p, s in zip(outs, STRIDES):
        h, w = p.shape[3:]
        ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                                indexing="ij")
        conf = torch.sigmoid(p[:, :, 0])
        cx = (xs + torch.sigmoid(p[:, :, 1]) * 2 - 0.5) * s / 160
        cy = (ys + torch.sigmoid(p[:, :, 2]) * 2 - 0.5) * s / 120
        bw, bh = torch.exp(p[:, :, 3].clamp(-6, 2.5)) * s / 160, torch.exp(p[:, :, 4].clamp(-6, 2.5)) * s / 120
        ref.append(torch.stack([conf, cx, cy, bw, bh], -1).permute(0, 2, 3, 1, 4).reshape(2, h * w, 2, 5))
    torch.testing.assert_close(boxes, torch.cat(ref, 1), rtol=0, atol=1e-6)


def test_relabel_visible_names_gates_in_view_order():
    cur, nxt, proj, oth = (CLASS_NAMES.index(n) for n in ("gate_current", "gate_next", "projectile", "gate_other"))
    classes = np.array([[cur, nxt, oth, proj], [nxt, oth, oth, proj], [nxt, proj, -1, -1]], np.int8)
    out = relabel_visible(classes)
    np.testing.assert_array_equal(out, [[cur, nxt, oth, proj], [cur, nxt, oth, proj], [cur, proj, -1, -1]])
    assert classes[1, 0] == nxt  # the input is left as it was


def test_ranked_geometry_takes_each_gate_class_own_best_box():
    ranked = NET_CLASSES["ranked"]
    cur, nxt, proj = ranked.index("gate_current"), ranked.index("gate_next"), ranked.index("projectile")
    t = torch.zeros(1, 10, len(ranked), 5)
    small_current = (0.9, 0.3, 0.5, 0.1, 0.1)  # not the tallest box, but the network calls it current
    t[0, 0, cur] = torch.tensor(small_current)
    t[0, 1, nxt] = torch.tensor((0.7, 0.6, 0.5, 0.4, 0.4))
    t[0, 2, nxt] = torch.tensor((0.5, 0.2, 0.2, 0.05, 0.05))
    t[0, 3, proj] = torch.tensor((0.8, 0.8, 0.2, 0.02, 0.02))
    g = geometry(t, "ranked")[0].numpy()
    np.testing.assert_allclose(g[0:5], small_current, atol=1e-6)
    np.testing.assert_allclose(g[5:10], (0.7, 0.6, 0.5, 0.4, 0.4), atol=1e-6)
    np.testing.assert_allclose(g[10:15], (0.8, 0.8, 0.2, 0.02, 0.02), atol=1e-6)
    assert np.all(g[15:] == 0.0)


def test_ranked_targets_keep_the_gate_names():
    boxes = np.array([[[40.0, 40.0, 100.0, 100.0], [60.0, 60.0, 76.0, 76.0]]], np.float32)
    classes = np.array([[CLASS_NAMES.index("gate_current"), CLASS_NAMES.index("gate_next")]], np.int8)
    t8, t16, _ = build_targets(boxes, classes, (120, 160), design="ranked")
    ranked = NET_CLASSES["ranked"]
    assert t16.shape[1] == 4 and t16[0, ranked.index("gate_current"), 0].sum() == 3
    assert t8[0, ranked.index("gate_next"), 0].sum() >= 2 and t8[0, ranked.index("gate_current"), 0].sum() == 0


@pytest.mark.parametrize("fpn", [False, True])
def test_ranked_detector_names_its_gates_and_sees_the_frame(fpn):
    torch.manual_seed(0)
    det = Detector("ranked", context=True, fpn=fpn).eval()
    img = torch.rand(2, 3, 120, 160)
    boxes, emb = det(img)
    assert boxes.shape == (2, 400, 4, 5) and emb.shape == (2, 128)
    with torch.no_grad():  # the context: a change in one corner moves every cell's prediction
        img2 = img.clone()
        img2[:, :, :20, :20] = 0.0
        far = det.heads(img)[0][0][:, :, :, -1, -1] - det.heads(img2)[0][0][:, :, :, -1, -1]
    assert far.abs().max() > 0
    labels = {c for d in detections(det, (img.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8), conf=0.0)
              for c, _, _ in d}
    assert labels <= set(range(len(CLASS_NAMES)))
    with pytest.raises(ValueError, match="classes must be one of"):
        Detector("colour")


def test_the_stride_4_head_takes_the_smallest_boxes_and_leaves_the_embedding_its_scale():
    torch.manual_seed(0)
    det = Detector("ranked", context=True, fpn=True, p2=True).eval()
    img = torch.rand(2, 3, 120, 160)
    outs, hid16 = det.heads(img)
    assert [o.shape[3:] for o in outs] == [(30, 40), (15, 20), (8, 10), (4, 5)] and hid16.shape[2:] == (8, 10)
    boxes, emb = det(img)
    assert boxes.shape == (2, 1200 + 300 + 80 + 20, 4, 5) and emb.shape == (2, 128)
    with pytest.raises(ValueError, match="4 scales of predictions for 3 strides"):
        decode(outs, (120, 160))  # the default strides are the three-head detector's
    with torch.no_grad():  # the top-down path reaches the stride-4 map: a change in a corner moves the far corner
        img2 = img.clone()
        img2[:, :, :20, :20] = 0.0
        far = det.heads(img)[0][0][:, :, :, -1, -1] - det.heads(img2)[0][0][:, :, :, -1, -1]
    assert far.abs().max() > 0
    # A 10-px box goes to the stride-4 head, a 20-px one to stride 8, as without it to stride 8 both.
    b = np.array([[[40.0, 40.0, 50.0, 50.0], [100.0, 60.0, 120.0, 80.0]]], np.float32)
    c = np.array([[CLASS_NAMES.index("gate_next"), CLASS_NAMES.index("gate_other")]], np.int8)
    t4, t8, t16, t32 = build_targets(b, c, (120, 160), "ranked", det.strides)
    ranked = NET_CLASSES["ranked"]
    assert t4[0, ranked.index("gate_next"), 0].sum() >= 1 and t4[0, ranked.index("gate_other"), 0].sum() == 0
    assert t8[0, ranked.index("gate_other"), 0].sum() >= 1 and t8[0, ranked.index("gate_next"), 0].sum() == 0
    plain = build_targets(b, c, (120, 160), "ranked")
    assert len(plain) == 3 and plain[0][0, :, 0].sum() == t4[0, :, 0].sum() + t8[0, :, 0].sum()
    with pytest.raises(ValueError, match="strides"):
        build_targets(b, c, (120, 160), "ranked", (8, 16))


@pytest.mark.parametrize("classes,context,fpn,p2,embed_classes", [
    ("visual", False, False, False, None), ("ranked", True, True, False, None), ("ranked", True, True, True, None),
    ("ranked", True, True, False, "visual")])
def test_detector_exports_with_parity(tmp_path, classes, context, fpn, p2, embed_classes):
    torch.manual_seed(0)
    card = export_module(Detector(classes, context, fpn, p2=p2, embed_classes=embed_classes).eval(), "detector",
                         tmp_path, {"image": (3, 120, 160)}, parity_batch=4)
    assert card["parity"]["max_abs_diff"] <= 1e-5
    assert [o["name"] for o in card["outputs"]] == ["detections", "embedding"]


def test_fingerprint_names_the_weights_and_same_detector_refuses_a_mix():
    from skydodge.policies.detector import fingerprint
    from skydodge.policies.students import same_detector

    torch.manual_seed(0)
    a, b = Detector(), Detector()
    assert fingerprint(a) == fingerprint(a) and fingerprint(a) != fingerprint(b)
    assert same_detector({"x.npz": fingerprint(a), "old.npz": None, "m.pt": fingerprint(a)}) == fingerprint(a)
    assert same_detector({"old.npz": None}) is None
    with pytest.raises(ValueError, match="embeddings of different detectors: x.npz"):
        same_detector({"x.npz": fingerprint(a), "y.npz": fingerprint(b)})


def test_found_by_side_buckets_boxes_by_their_longest_side_and_tells_named_from_found():
    cur, nxt = (CLASS_NAMES.index(n) for n in ("gate_current", "gate_next"))
    # A 40-px current gate found and named; a 10-px next gate found but named current; a 30 x 8 px next gate
    # (longest side 30) found as next; a 12-px next gate (on the edge of the first bucket) missed.
    gt = np.array([[[0, 0, 40, 40], [60, 60, 70, 70], [80, 10, 110, 18], [120, 100, 132, 112]]], np.float32)
    cls = np.array([[cur, nxt, nxt, nxt]], np.int8)
    dets = [[(cur, 0.9, gt[0, 0]), (cur, 0.8, gt[0, 1]), (nxt, 0.7, gt[0, 2]), (nxt, 0.1, gt[0, 3])]]
    res = found_by_side(dets, gt, cls)
    assert set(res) == {"gate_current", "gate_next", "gate_other"}
    assert res["gate_current"]["24-64"] == {"n": 1, "named": 1.0, "any_gate": 1.0}
    assert res["gate_next"]["0-12"] == {"n": 1, "named": 0.0, "any_gate": 1.0}
    assert res["gate_next"]["12-24"] == {"n": 1, "named": 0.0, "any_gate": 0.0}  # only an unconfident box
    assert res["gate_next"]["24-64"] == {"n": 1, "named": 1.0, "any_gate": 1.0}
    assert res["gate_other"]["64-inf"] == {"n": 0, "named": None, "any_gate": None}


def test_found_at_edge_tells_gates_cut_by_the_frame_from_those_inside():
    cur, nxt = (CLASS_NAMES.index(n) for n in ("gate_current", "gate_next"))
    # A current gate cut by the left edge, found; next gates: one cut by the bottom edge (3 px of it show),
    # missed, one inside found and named, one touching the right edge found but named current.
    gt = np.array([[[0, 20, 40, 60], [70, 117, 82, 120], [60, 40, 70, 50], [150, 10, 160, 20]]], np.float32)
    cls = np.array([[cur, nxt, nxt, nxt]], np.int8)
    dets = [[(cur, 0.9, gt[0, 0]), (nxt, 0.8, gt[0, 2]), (cur, 0.7, gt[0, 3])]]
    res = found_at_edge(dets, gt, cls, (120, 160))
    assert res["gate_current"] == {"inside": {"n": 0, "named": None, "any_gate": None},
                                   "at_edge": {"n": 1, "named": 1.0, "any_gate": 1.0}}
    assert res["gate_next"]["inside"] == {"n": 1, "named": 1.0, "any_gate": 1.0}
    assert res["gate_next"]["at_edge"] == {"n": 2, "named": 0.0, "any_gate": 0.5}


def test_fuse_moves_a_kept_box_to_the_weighted_mean_of_its_overlapping_neighbours():
    from skydodge.policies.detector_metrics import fuse, nms

    boxes = np.array([[10, 10, 20, 20], [12, 10, 22, 20], [60, 60, 70, 70]], np.float32)
    scores = np.array([0.9, 0.3, 0.5], np.float32)
    keep = nms(boxes, scores)  # the two overlapping boxes have IoU 0.67: only the first is kept
    assert list(keep) == [0, 2]
    out = fuse(boxes, scores, keep, iou=0.3, power=1.0)
    # the first box moves a quarter of the way (0.3 / 1.2) towards its neighbour; the lone box stays
    np.testing.assert_allclose(out[0], [10.5, 10, 20.5, 20], atol=1e-5)
    np.testing.assert_allclose(out[1], boxes[2])
    # power 4: the confident box dominates (weights 0.6561 : 0.0081)
    np.testing.assert_allclose(fuse(boxes, scores, keep[:1], power=4.0)[0, 0], 10 + 2 * 0.0081 / 0.6642, atol=1e-4)


def test_nms_by_centres_suppresses_a_shifted_duplicate_that_plain_nms_keeps():
    from skydodge.policies.detector_metrics import _iou, nms

    # Two boxes of one 12-px gate, 5 px apart (IoU 0.41), and a box of another gate beside it whose
    # centre lies outside the first (it stays either way).
    boxes = np.array([[10, 10, 22, 22], [15, 10, 27, 22], [24, 10, 36, 22]], np.float32)
    scores = np.array([0.9, 0.6, 0.5], np.float32)
    assert 0.1 < _iou(boxes[0], boxes[1:2])[0] < 0.5
    assert list(nms(boxes, scores)) == [0, 1, 2]
    assert list(nms(boxes, scores, centre_iou=0.1)) == [0, 2]
    assert list(nms(boxes, scores, centre_iou=0.6)) == [0, 1, 2]  # too little overlap for that bound


def test_mirrored_targets_are_the_targets_of_the_mirrored_boxes():
    from skydodge.policies.detector_data import mirror_targets

    hw, w = (120, 160), 160
    # boxes of all three scales' sizes, centres off the cells' halves (where the neighbour cell is a tie)
    boxes = np.array([[[13.3, 20.1, 29.0, 33.7], [70.2, 40.6, 107.9, 90.3], [3.1, 5.2, 9.9, 14.4],
                       [100.7, 2.0, 159.0, 119.0]]], np.float32)
    classes = np.array([[0, 1, 2, 3]], np.int8)
    mirrored = boxes.copy()
    mirrored[..., 0], mirrored[..., 2] = w - boxes[..., 2], w - boxes[..., 0]
    for design in ("visual", "ranked"):
        direct = build_targets(mirrored, classes, hw, design)
        flipped = [mirror_targets(torch.from_numpy(t)) for t in build_targets(boxes, classes, hw, design)]
        for a, b in zip(direct, flipped):
            assert (a[:, :, 0] > 0).any()  # every scale has a box here
            np.testing.assert_allclose(b.numpy(), a, atol=1e-5)  # float32 mirrored coordinates


@pytest.mark.parametrize("shift, mirror", [((5, -3), False), ((-12, 9), True), ((-7, 4), False), ((3, 0), True)])
def test_shifted_frames_keep_their_boxes_on_their_pixels(shift, mirror):
    from skydodge.policies.detector_data import shift_frames

    img = torch.zeros(1, 3, 120, 160)
    boxes = np.array([[[150, 20, 160, 40], [10, 60, 30, 70], [80, 100, 96, 120]]], np.float32)
    for value, (x0, y0, x1, y1) in zip((1.0, 0.5, 0.25), boxes[0].astype(int)):  # the first and last at a border
        img[0, :, y0:y1, x0:x1] = value
    classes = np.array([[CLASS_NAMES.index(n) for n in ("gate_current", "gate_next", "gate_other")]], np.int8)
    out, moved, named = shift_frames(img, boxes, classes, np.array([shift]), np.array([mirror]), visible=True)
    shown = []
    for j, value in enumerate((1.0, 0.5, 0.25)):
        ys, xs = np.nonzero(np.isclose(out[0, 0].numpy(), value))
        if xs.size < 4:  # shifted out of view (or a sliver under 2 px)
            assert named[0, j] == -1
            continue
        np.testing.assert_array_equal(moved[0, j], [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
        shown.append(j)
    in_view_order = [CLASS_NAMES.index(n) for n in ("gate_current", "gate_next", "gate_other")]
    assert [named[0, j] for j in shown] == in_view_order[:len(shown)]  # named again in view order
    if mirror and shift[0] <= -10:
        assert shown == [1, 2]  # the gate at the right border went out at the left one


@pytest.mark.parametrize("scale, shift, mirror", [(1.25, (4, -3), False), (0.8, (-6, 5), True), (1.0, (7, 2), False),
                                                   (0.7, (0, 0), False)])
def test_scaled_frames_keep_their_boxes_on_their_pixels(scale, shift, mirror):
    from skydodge.policies.detector_data import shift_frames

    # One box per channel (so resampling blur of one cannot touch another); the first and last at a border.
    img = torch.zeros(1, 3, 120, 160)
    boxes = np.array([[[130, 20, 160, 44], [30, 50, 62, 74], [72, 96, 104, 120]]], np.float32)
    for c, (x0, y0, x1, y1) in enumerate(boxes[0].astype(int)):
        img[0, c, y0:y1, x0:x1] = 1.0
    classes = np.array([[CLASS_NAMES.index(n) for n in ("gate_current", "gate_next", "gate_other")]], np.int8)
    out, moved, named = shift_frames(img, boxes, classes, np.array([shift]), np.array([mirror]), visible=True,
                                     scales=np.array([scale]))
    assert out.shape == img.shape
    for c in range(3):
        ys, xs = np.nonzero(out[0, c].numpy() > 0.5)  # the box's pixels, blurred edges at half height
        assert named[0, c] >= 0 and xs.size
        # within a pixel of the moved box (bilinear edges), and the border boxes still reach their border
        np.testing.assert_allclose(moved[0, c], [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], atol=1.0)
    if scale < 1:  # zoomed out: the border beyond the image's own edges is fill, the border boxes reach it
        assert moved[0, 0, 0 if mirror else 2] == (0 if mirror else 160) and moved[0, 2, 3] == 120


def test_scale_one_resamples_to_the_whole_pixel_shift():
    from skydodge.policies.detector_data import shift_frames

    gen = torch.Generator().manual_seed(3)
    img = torch.rand(2, 3, 120, 160, generator=gen)
    boxes = np.array([[[10, 10, 40, 30]], [[0, 50, 20, 80]]], np.float32)
    classes = np.array([[CLASS_NAMES.index("gate_current")]] * 2, np.int8)
    shifts, mirror = np.array([[5, -3], [-8, 6]]), np.array([False, True])
    whole = shift_frames(img, boxes, classes, shifts, mirror, visible=True)
    resampled = shift_frames(img, boxes, classes, shifts, mirror, visible=True, scales=np.ones(2))
    np.testing.assert_allclose(resampled[0].numpy(), whole[0].numpy(), atol=1e-4)  # float32 grid
    np.testing.assert_array_equal(resampled[1], whole[1])
    np.testing.assert_array_equal(resampled[2], whole[2])


def test_averaged_weights_follow_the_decay_of_each_step():
    from skydodge.policies.detector_train import DetectorTrainConfig, fit_on_frames

    model = torch.nn.Linear(2, 1)
    seen = []

    def batch_loss(img, idx):
        seen.append({k: v.detach().clone() for k, v in model.state_dict().items()})
        return (model(img.mean(dim=(2, 3))[:, :2]) ** 2).mean(), {}

    images = np.random.default_rng(0).integers(0, 255, (8, 4, 4, 3), dtype=np.uint8)
    cfg = DetectorTrainConfig(epochs=3, batch_size=4, lr=0.1, augment=False, ema=0.9)
    history, averaged = fit_on_frames(model, images, np.arange(8), batch_loss, cfg, np.random.default_rng(0),
                                      "ema", progress=False)
    expected = {k: v.clone() for k, v in seen[0].items()}
    for step, state in enumerate(seen[1:] + [model.state_dict()], start=1):  # the weights after each step
        decay = 0.9 * (1 - np.exp(-step / 2000))
        expected = {k: decay * expected[k] + (1 - decay) * state[k] for k in expected}
    assert len(history) == 3 and len(seen) == 6
    for k in expected:
        torch.testing.assert_close(averaged[k], expected[k])
        assert not torch.equal(averaged[k], model.state_dict()[k])  # the model keeps its last weights
    assert fit_on_frames(model, images, np.arange(8), batch_loss, cfg.model_copy(update={"ema": 0.0}),
                         np.random.default_rng(0), "no ema", progress=False)[1] is None


class _BrightSpot(torch.nn.Module):
    """A stand-in detector with a known answer: one confident 8-px box of class 0, at stride 8, centred on
    the middle of the frame's brightest pixel (its raw outputs inverted from decode's formula)."""

    classes, n_classes, strides = "ranked", 4, (8, 16, 32)

    def heads(self, image: torch.Tensor) -> tuple[list[torch.Tensor], None]:
        b, _, h, w = image.shape
        outs = [torch.full((b, self.n_classes, 5, -(-h // s), -(-w // s)), -10.0) for s in self.strides]
        for i, flat in enumerate(image.sum(1).flatten(1).argmax(1).tolist()):
            y, x = divmod(flat, w)
            gx, gy = int(x // 8), int(y // 8)
            frac = torch.tensor([((x + 0.5) / 8 - gx + 0.5) / 2, ((y + 0.5) / 8 - gy + 0.5) / 2])
            outs[0][i, 0, 0, gy, gx] = 10.0
            outs[0][i, 0, 1:3, gy, gx] = torch.log(frac / (1 - frac))
            outs[0][i, 0, 3:5, gy, gx] = 0.0  # e^0 strides: 8 px
        return outs, None


@pytest.mark.parametrize("xy", [(13, 37), (150, 5), (80, 110)])
def test_tta_views_map_every_box_back_to_the_frame(xy):
    from skydodge.policies.detector_metrics import TTA_SHIFT_PX, view_cells

    x, y = xy
    frames = np.zeros((1, 120, 160, 3), np.uint8)
    frames[0, y, x] = 255
    plain = view_cells(_BrightSpot(), to_tensor(frames))
    views = view_cells(_BrightSpot(), to_tensor(frames), tta=True)
    assert views.shape[1] == 4 * plain.shape[1]
    confident = views[0, :, 0][views[0, :, 0, 0] > 0.5]
    assert len(confident) == 4  # one box per view (a spot near the right or bottom edge stays in the shifted views)
    np.testing.assert_allclose(confident[:, 1:], [[(x + 0.5) / 160, (y + 0.5) / 120, 8 / 160, 8 / 120]] * 4, atol=1e-5)
    assert TTA_SHIFT_PX < 8  # within one stride-8 cell
    dets = detections(_BrightSpot(), frames, tta=True)[0]
    assert len(dets) == 1  # the four views' boxes fuse into one
    np.testing.assert_allclose(dets[0][2], [x - 3.5, y - 3.5, x + 4.5, y + 4.5], atol=1e-3)
