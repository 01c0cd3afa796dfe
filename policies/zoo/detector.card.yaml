title: "detector — compact one-stage (YOLO-style, anchor-free) gate and projectile detector, 128-d embedding"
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
  - "cp runs/vision/detector.pt policies/zoo/ && skydodge export --policy ddmp --out policies/zoo"
  - "skydodge dataset detector --frames 2000 --seed 7 --teacher runs/teacher/teacher.pt --out runs/detector_test   # frames it never saw, for the second benchmark"
  - "skydodge bench detector --data runs/vision/detector_frames --json > policies/zoo/detector.bench.json   # mAP on the held-out split, latency"
  - "skydodge bench detector --data runs/detector_test --all-frames --json > policies/zoo/detector.bench_seed7.json"
data: "16,000 frames rendered in the PyBullet world while flying the teacher (80 %) and the scripted controller (20 %) with per-episode rotor noise, 40 % of episodes started mid-course; 10 % held out (runs/vision/detector_frames)"
wall_time: "frames 199 s, training 780 s (30 epochs) on 2 CPU cores"
reports:
  "Benchmark on the 1,600 held-out frames (`skydodge bench detector --data runs/vision/detector_frames --json`)": detector.bench.json
  "Benchmark on 2,000 frames rendered with seed 7 (`skydodge bench detector --data runs/detector_test --all-frames --json`)": detector.bench_seed7.json
  "Training report (its mAP@0.5 predates the boxes' clipping to the image)": detector.report.json
facts:
  - "mAP@0.5 on the 1,600 held-out frames (`skydodge bench detector`, predicted boxes clipped to the image as the labels are): current gate 0.877, projectile 0.947, next gate 0.068, other gates 0.172, any gate (the network's class) 0.628; ranked as the embedding's geometry ranks them (the 3 most confident gates by height): current 0.819, next 0.184. On 2,000 frames of other episodes (seed 7): 0.864 / 0.965 / 0.066, as embedded 0.812 / 0.140. Targets: gates ≥ 0.9 (missed), projectiles ≥ 0.8 (met)"
  - "the training report's 0.85 / 0.93 / 0.05 were scored before the predicted boxes were clipped to the image: boxes of gates cut by the frame edge hung over it and missed IoU 0.5 against the clipped labels"
  - "CPU latency at 160×120, batch 1, 1 thread (`latency_ms` in the benchmark): onnxruntime ≈ 0.5 ms p50, torch ≈ 2.3 ms (decode and geometry included)"
  - "box sides clamped to e^2.5 strides and argmax ties broken towards the first cell, so torch and onnxruntime agree (parity 3.8e-6)"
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
  The GIoU-objectness detector is the candidate for the next retraining of the vision chain.
