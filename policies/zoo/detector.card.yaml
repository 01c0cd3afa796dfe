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
data: "16,000 frames rendered in the PyBullet world while flying the teacher (80 %) and the scripted controller (20 %) with per-episode rotor noise, 40 % of episodes started mid-course; 10 % held out (runs/vision/detector_frames)"
wall_time: "frames 199 s, training 780 s (30 epochs) on 2 CPU cores"
reports:
  "Training report (mAP@0.5 per class on the held-out frames)": detector.report.json
facts:
  - "mAP@0.5 on 1,600 held-out frames: current gate 0.85, projectile 0.93, next gate 0.05, other gates 0.16 (targets: gates ≥ 0.9, projectiles ≥ 0.8)"
  - "box sides clamped to e^2.5 strides and argmax ties broken towards the first cell, so torch and onnxruntime agree (parity 3.8e-6)"
notes: |
  The gate target is missed: the current gate reaches 0.85, the next gate 0.05. From looking at the
  detections (not a shipped measurement): the detector emits about twice as many gate boxes as the
  ground truth has, duplicates on the bars of close gates, which then take the "next gate" rank;
  ranking the ground-truth boxes by height picks current and next correctly most of the time, so
  box quality, not the ranking, is what is missing. The earlier two-scale detector (same command,
  before the stride-32 head) reached current-gate AP 0.51.
