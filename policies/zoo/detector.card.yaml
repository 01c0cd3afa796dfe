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
  - "skydodge train vision --out runs/vision --teacher policies/zoo/teacher.pt   # step 1-2: frames, detector"
  - "cp runs/vision/detector.pt policies/zoo/ && skydodge export --policy ddmp --out policies/zoo"
data: "16,000 frames rendered in the PyBullet world while flying the teacher (80 %) and the scripted controller (20 %) with per-episode rotor noise, 40 % of episodes started mid-course; 10 % held out (runs/vision/detector_frames)"
wall_time: "see the training report below"
reports:
  "Training report (mAP@0.5 per class on the held-out frames)": detector.report.json
