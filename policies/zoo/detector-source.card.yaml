title: "detector-source — the trained detector (compact one-stage, YOLO-style, anchor-free; 128-d embedding) whose embedding v1's vision policies learned; v1's onboard detector is distilled from it (v1/detector.md); the shipped vision policies read the ranked detector's (detector.md)"
summary: |
  Five stride-2 conv blocks (16, 32, 48, 64, 96 channels, BatchNorm, ReLU) on the 160×120 RGB
  frame; heads at strides 8, 16 and 32 (boxes up to 24 px, up to 64 px, larger) predict per cell and
  class (gate, projectile) an objectness and a box.
  Current and next gate are the tallest and second-tallest distinct gate detections (gates are
  square and upright: box height shrinks with distance). The embedding the vision policies see is
  108 L2-normalised pooled head features (the paper's) plus 20 decoded box values
  (confidence, cx, cy, w, h of current gate, next gate, two projectiles). Trained from scratch on
  frames labelled from sim ground truth.
commands:
  - "skydodge train vision --out runs/vision --teacher runs/teacher/teacher.pt   # step 1-2: frames, detector"
  - "skydodge train detector --data runs/vision/detector_frames --out runs/vision/detector.pt --epochs 30   # the same step alone"
  - "cp runs/vision/detector.pt policies/zoo/detector-source.pt   # shipped as detector.pt until the distilled one (v1/detector.md)"
  - "skydodge dataset detector --frames 2000 --seed 7 --teacher runs/teacher/teacher.pt --out runs/detector_test   # frames it never saw, for the second benchmark"
  - "skydodge bench detector --data runs/vision/detector_frames --json > policies/zoo/detector-source.bench.json   # mAP on the held-out split, latency"
  - "skydodge bench detector --data runs/detector_test --all-frames --json > policies/zoo/detector-source.bench_seed7.json"
data: "16,000 frames rendered in the PyBullet world while flying the teacher (80 %) and the scripted controller (20 %) with per-episode rotor noise, 40 % of episodes started mid-course; 10 % held out (runs/vision/detector_frames)"
wall_time: "frames 199 s, training 780 s (30 epochs) on 2 CPU cores"
reports:
  "Benchmark on the 1,600 held-out frames (`skydodge bench detector --data runs/vision/detector_frames --json`)": detector-source.bench.json
  "Benchmark on 2,000 frames rendered with seed 7 (`skydodge bench detector --data runs/detector_test --all-frames --json`)": detector-source.bench_seed7.json
  "Training report (its mAP@0.5 predates the boxes' clipping to the image)": detector-source.report.json
facts:
  - "mAP@0.5 on the 1,600 held-out frames (`skydodge bench detector`, predicted boxes clipped to the image as the labels are): current gate 0.877, projectile 0.947, next gate 0.068, other gates 0.172, any gate (the network's class) 0.628; ranked as the embedding's geometry ranks them (the 3 most confident gates by height): current 0.819, next 0.184. On 2,000 frames of other episodes (seed 7): 0.864 / 0.965 / 0.066, as embedded 0.812 / 0.140. Targets: gates ≥ 0.9 (missed), projectiles ≥ 0.8 (met)"
  - "the training report's 0.85 / 0.93 / 0.05 were scored before the predicted boxes were clipped to the image: boxes of gates cut by the frame edge hung over it and missed IoU 0.5 against the clipped labels"
  - "CPU latency at 160×120, batch 1, 1 thread (`latency_ms` in the benchmark): onnxruntime ≈ 0.5 ms p50, torch ≈ 2.3 ms (decode and geometry included)"
  - "box sides clamped to e^2.5 strides and argmax ties broken towards the first cell, so torch and onnxruntime agree (parity 3.8e-6)"
  - "diagnostics (`diagnostics` in the benchmark): a confident gate box (any rank) covers the current gate in 96.9 % and the next gate in 90.6 % of their held-out boxes (seed 7: 96.3 % / 88.3 %): the next gate is found, then misnamed by the height rule; 99 of the 1,600 held-out frames (163 of 2,000 on seed 7) label a next gate with no current gate in view, a view that a moment later is labelled current"
notes: |
  The gate target is missed: the current gate reaches 0.88 (0.82 as the embedding ranks the gates),
  the next gate 0.07 (0.18). Where the current gate is lost (held-out frames, looked at by hand): in
  80 of 1,165 frames its box is found but a taller, offset box outranks it (75 of the 92 wrong
  tallest boxes come from the stride-16 head; confidence 0.3-0.96, median 0.57), in 36 no box
  reaches IoU 0.5 (all at the frame edge: slivers of gates mostly out of view). The training split scores the same as the held-out one (0.87), so it is
  not overfitting. The earlier two-scale detector (same command, before the stride-32 head) reached
  current-gate AP 0.51.

  Tried on the same frames, scored with `skydodge bench detector --zoo DIR` (current-gate AP on the
  held-out split), not shipped: fine-tuning only the heads from the shipped weights (a throwaway
  script; the embedding's pooled features kept exactly): 0.877; 10 more epochs of the whole detector
  (likewise): 0.885, but its embedding moved (L2 0.06 of 1 on the pooled features) and the shipped
  DDMP flew it 0.48 / 0.11 gates on seeds 1000-1019 (`skydodge eval --policy ddmp --runtime onnx
  --seed-base 1000` on a zoo copy with that detector exported; the shipped detector: 4.19 / 3.83): the vision policies only fly the embedding they were trained on, so a new detector
  means retraining the whole vision chain (≈ 5 h). Mirroring half of each batch left-right (40
  epochs, an option since removed): 0.880. The box's GIoU as objectness target at positive cells
  (`skydodge train detector --data runs/vision/detector_frames --out DIR/detector.pt --epochs 30 --set
  iou_objectness=true`, 875 s): 0.882, and as embedded 0.886 current / 0.329 next (seed-7 frames:
  0.862, as embedded 0.877 / 0.284), any gate 0.721 (0.728): a confident box is now a well-placed
  one, so the 3 most confident gates hold the right ones. With the mirroring as well and 40 epochs:
  0.891, as embedded 0.901 / 0.365 on the held-out split, but 0.853, as embedded 0.865 / 0.301 on
  the seed-7 frames: the held-out split (frames of the training episodes) flatters it; not better.
  The GIoU-objectness detector was the candidate for the next retraining of the vision chain.

  Why the next gate is lost (`skydodge bench detector`'s diagnostics, and by hand on the held-out
  split): the gate is found (a confident box covers 91 % of the next gates at IoU 0.5), but boxes
  of the current gate that cover part of it (IoU 0.15-0.6 with it, 0.4-0.9 of its height) are
  taller than the next gate and take its rank: of the 829 next gates, the rank-2 box is the next
  gate in 153; suppressing gate boxes harder (IoU 0.2 instead of 0.5) raises that to 293 but leaves
  261 next gates without a box (78 at 0.5), and the next-gate AP rises only to 0.13 (IoU 0.3) and
  0.20 (IoU 0.2). And 99 held-out frames show a
  next gate with the current one out of view (the drone is passing through it): one control step
  later, the same view labels that gate current, so under these labels no per-frame detector can
  name both right (≈ 12 % of the next-gate boxes).

  Two answers, options of `skydodge train detector` (not shipped: the vision policies fly only the
  embedding they were trained on): `labels=visible` names the gates in view order (the first gate
  of the course still ahead that shows is current, the second next), which a view can tell; scored
  on those labels the shipped detector reaches 0.890 on the current gate, 0.065 next (by hand).
  `classes=ranked` lets the network name the gates itself (four classes), `context=true` adds the
  frame's mean feature to every head, `fpn=true` a top-down path. Trained on the same frames
  (`skydodge train detector --data runs/vision/detector_frames --out runs/det_ranked/detector.pt
  --epochs 60 --set iou_objectness=true --set classes=ranked --set context=true --set fpn=true --set
  labels=visible`, 1,800 s) and scored with `skydodge bench detector --zoo runs/det_ranked` (labels in
  view order): current gate 0.974, next 0.800, projectile 0.961 on the held-out split; 0.969 / 0.760
  / 0.959 on the seed-7 frames; onnxruntime 0.48-0.66 ms at the median on a busy machine (this
  detector 0.41-0.49). The current-gate target is met, the next-gate one not yet. Steps to it, by hand
  with throwaway scripts at 30 epochs (held-out / seed 7, current and next): ranked + context
  0.968 / 0.734, 0.948 / 0.660; + fpn 0.978 / 0.790, 0.968 / 0.746. A confident box covers 93 % of
  the next gates (diagnostics), and the wrong next-gate boxes mostly sit on the right gate but
  misplaced (the 30-epoch ranked + context detector on seed 7: 1,033 of its 1,459 wrong ones
  overlap the next gate at IoU 0.1-0.5): the localisation of 8-24 px boxes, not the naming, is
  what is left. It is the detector for the next retraining of the vision chain, whose policy data
  keep every step's frame (`store_frames`) so a later detector can re-embed them (`skydodge dataset
  reembed`) instead of flying them again.

  A head at stride 4 for the boxes of up to 12 px (`--set p2=true`, 2026-12-16) does not get there.
  On the 16,000 frames of `skydodge dataset detector --frames 16000 --seed 0`, 30 epochs each
  (`skydodge train detector --data DIR --epochs 30 --set classes=ranked --set context=true --set
  fpn=true --set labels=visible --set iou_objectness=true [--set p2=true]`, 864 against 1,026 s),
  scored with `skydodge bench detector --zoo DIR --data DIR --json` on the held-out split, without
  it / with it: current gate 0.963 / 0.970, next 0.788 / 0.729, projectile 0.937 / 0.952, other
  gates 0.238 / 0.263. A confident box of some gate class covers 92.4 / 93.0 % of the next gates
  (`found_by_any_gate_box`) and 50.5 / 62.6 % of the other gates: the finer head finds
  the small, far gates better, but names the next gate worse (likely: its shallow map cannot tell the next
  gate from the ones after it). On these frames the naming costs more than the finding: 92 % found
  against 0.79 AP. torch 2.3 against 2.8 ms per frame.

  A layout context for the naming (every head sees the whole stride-32 map and its cell's place in
  the frame; git 9214a82, reverted) is no answer either: 30 epochs as above, held out, seed 0 / seed 1
  (each seed its own split), without / with it: current gate 0.963 / 0.964 and 0.963 / 0.838, next
  0.788 / 0.809 and 0.766 / 0.755, projectile 0.937 / 0.943 and 0.961 / 0.947 (840-880 s each).

  What the next gate still loses (2026-12-16, third session). `skydodge bench detector` now also
  reports `found_by_side_px` (per gate class and box size, the share a confident box of its own class
  covers, and one of any gate class), `map30` (AP at IoU 0.3) and `map50_refined` (the boxes of
  `detections(refine=True)`: an NMS that also drops a box whose centre lies inside a kept one it
  overlaps at IoU >= 0.1, then each kept box fused with its class's boxes that overlap it at IoU >
  0.3, weighted by score^4; those settings were the best of five tried on the held-out split, then
  checked on 2,000 frames of seed 7 that no detector saw, `skydodge dataset detector --frames 2000
  --seed 7` and `bench detector --all-frames`). All four detectors below: 30 epochs on the 16,000
  frames with ranked + context + fpn, `labels=visible`, `iou_objectness`, and what the row adds;
  held out / seed 7, current gate, next gate, projectile:

  - as above (845 s): 0.963 / 0.788 / 0.937, 0.967 / 0.780 / 0.938; refined 0.965 / 0.837 / 0.942,
    0.972 / 0.856 / 0.947. Next gate: AP 0.861 at IoU 0.3; a confident next box covers 69 % of the
    139 held-out next gates under 12 px, 95.5 % of the 560 of 12-24 px and 93 % of the 59 larger.
    Its confident next boxes (by hand): 686 right, 721 more on a next gate but a few pixels off
    (IoU 0.1-0.5) or doubled, and of the 744 confident ones that overlap a next gate without matching
    it, 726 come from the stride-8 head: neighbouring cells' boxes of one small gate that the plain
    NMS at 0.5 lets through and that outrank the right one.
  - `--set widths=[16,32,64,96,128]` (997 s; torch 2.6 against 2.3 ms per frame): 0.973 / 0.771 /
    0.939, 0.973 / 0.791 / 0.941; refined 0.973 / 0.812 / 0.949, 0.973 / 0.851 / 0.956. More channels
    do not find or place the small gates better.
  - `--set p2=true` (1,114 s, the first epochs beside benchmark runs): 0.970 / 0.729 / 0.952, 0.968 /
    0.748 / 0.964; refined 0.969 / 0.805 / 0.951, 0.972 / 0.810 / 0.963.
  - `--set mirror=true` (half of each batch mirrored left to right, 964 s): 0.965 / 0.806 / 0.918,
    0.968 / 0.807 / 0.922; refined 0.965 / 0.854 / 0.926, 0.970 / 0.850 / 0.942. Better next-gate
    boxes before the refinement, the same after it, and projectiles 0.02 worse.

  So the refinement is worth 0.05-0.08 on the next gate, and what remains to 0.9 is the far gates
  under 12 px and the boxes' placement. The refinement is an option of the evaluation only: the
  embedding's geometry (policies.detector.geometry) still takes each class's most confident box, and
  would take the refined one when the vision chain is retrained on a ranked detector.

  Twice the epochs help where the width, the stride-4 head and the mirroring alone did not: the same
  with `--set mirror=true` and `--epochs 60` (1,848 s) reads, held out / seed 7, current, next,
  projectile: 0.974 / 0.830 / 0.926, 0.974 / 0.867 / 0.935; refined 0.976 / 0.865 / 0.940, 0.976 /
  0.902 / 0.937. It ships as `detector-ranked.pt` with its own card (detector-ranked.md), not flown.
