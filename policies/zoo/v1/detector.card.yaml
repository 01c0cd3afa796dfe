title: "v1/detector — the onboard detector until 2026-12-17 (v1's policies read its embedding: the source side of the distillation onto the ranked detector, ../ddm.md): the onboard gate and projectile detector: a narrower copy distilled to make detector-source's 128-d embedding"
summary: |
  The same one-stage design as detector-source (detector-source.md): five stride-2 conv blocks on the
  160×120 RGB frame, heads at strides 8, 16 and 32, current and next gate by height, the 128-d
  embedding (108 pooled head features + 20 box values), but with 8, 16, 32, 48 and 64 channels
  instead of 16, 32, 48, 64 and 96 (2.7× fewer multiply-adds). It was not trained on labels: it was
  distilled to reproduce detector-source's hidden head maps and boxes (`policies/detector_distill.py`:
  the source's prediction convs copied and frozen; squared error of the three hidden maps weighted
  by the source's confidence per cell, of its objectness logits and confidences, and the boxes'
  error in image fractions and in each cell's own units), so the vision policies trained on
  detector-source's embedding fly it unchanged. Its checkpoint records `embeds_as`, the source's
  fingerprint, which the runtimes and the training tools take for that embedding.
commands:
  - "skydodge dataset detector --frames 16000 --seed 0 --out runs/vision/detector_frames16k   # 16,000 frames (teacher 80 %, scripted 20 %)"
  - "skydodge train detector --data runs/vision/detector_frames16k --distill-from policies/zoo/detector-source.pt --out runs/vision/detector_small.pt   # 24 epochs, widths 8-16-32-48-64"
  - "cp runs/vision/detector_small.pt policies/zoo/detector.pt && cp runs/vision/detector_small.json policies/zoo/detector.report.json"
  - "for p in ddmp student-tcn student-transformer; do skydodge export --policy $p --out policies/zoo; done"
  - "skydodge bench detector --data runs/vision/detector_frames16k --json > policies/zoo/detector.bench.json   # the 1,600 held-out frames, latency"
  - "mkdir -p policies/zoo/v1 && cp policies/zoo/detector.pt policies/zoo/v1/detector.pt   # 2026-12-17: kept as the source of the vision chain on the ranked detector (../ddm.md)"
data: "16,000 frames rendered in the PyBullet world while flying the teacher (80 %) and the scripted controller (20 %) with rotor noise (`skydodge dataset detector --seed 0`), photometric jitter; 10 % held out (the same split rule as detector-source's: 1,600 frames it never trained on)"
wall_time: "frames 127 s, distillation 711 s (24 epochs) on 2 CPU cores"
reports:
  "Benchmark on the 1,600 held-out frames (`skydodge bench detector --data runs/vision/detector_frames16k --json`)": detector.bench.json
  "Distillation report: agreement with the source's embedding and mAP@0.5 of both on the held-out frames": detector.report.json
facts:
  - "embedding agreement with detector-source on the 1,600 held-out frames (`agreement` in the report): pooled features cosine 0.9997 (min 0.994), geometry values 0.030 apart on average, present/absent slots agree for the current gate 98.9 %, next gate 92.6 %, first projectile 99.2 %, second 92.1 % (all four in 83.8 % of frames); box values 0.025 apart where both see the object"
  - "mAP@0.5 on the 1,600 held-out frames (`skydodge bench detector`): current gate 0.815, projectile 0.844, next gate 0.027 (as the embedding ranks the gates 0.751 / 0.129), against detector-source's 0.826 / 0.945 / 0.064 (0.763 / 0.170) on the same frames (`bench detector --zoo` of a folder holding it as detector.pt). The projectile target (≥ 0.8) holds; the gate target (≥ 0.9) is missed by both"
  - "onnxruntime 0.37 ms p50 at 160×120, batch 1, 1 thread (`latency_ms` in the benchmark; detector-source 0.60 ms alone, `graph_ms_onnx` of `skydodge bench sitl`); torch 1.7 ms; parity with torch 4.1e-6"
  - "the vision policies on it, protocol seeds 0-19 with / without projectiles (`skydodge eval --policy P --runtime onnx [--no-projectiles] --json`): DDMP 4.26 / 4.36 gates (on detector-source 4.06 / 4.16), student Transformer 4.30 / 4.67 (4.20 / 4.47), student TCN 3.34 / 3.04 (2.77 / 2.68); the DDMP on held-out seeds 1000 | 2000: 4.21 / 4.11 | 3.97 / 4.21 against 4.09 / 3.81 | 3.88 / 3.45 for detector-source on the same day"
notes: |
  Why: the companion tick (detector + DDM + head) missed its p99 target of 2 ms, and the detector
  had become its larger stage. This one runs in 0.37 ms alone against 0.60, and in flight its stage
  took 0.63-0.86 ms at the median against 0.88-1.05 ms (three `skydodge bench sitl --json` runs each,
  alternated with a copy of the zoo holding detector-source), but the tick did not move beyond the
  VM's drift: p50 / p99 1.95 / 2.57, 1.44 / 2.04, 1.75 / 2.77 ms against 1.70 / 2.43, 1.96 / 2.59,
  1.64 / 2.28 ms (the DDM stage read slower in the same runs: 0.54-0.68 against 0.49-0.58 ms).

  Tried first (same frames, same command before the cell-unit box term; `runs` scripts by hand for
  the first): 12 epochs with the hidden maps' error unweighted flew held-out seeds 1000 | 2000 at
  3.85 / 3.62 | 3.55 / 3.47 gates (with / without projectiles); 24 epochs with the per-cell weight
  and the logit term 4.10 / 3.67 | 3.70 / 3.52, with three times the gate-frame crashes (20-34 of
  about 105 episodes against 7-9) and projectile AP 0.67: its small boxes were a few pixels off,
  which errors in image fractions hide. The box error in each cell's own units (offsets after the
  sigmoid, log sizes) fixed both: 4.21 / 4.11 | 3.97 / 4.21 against detector-source's 4.09 / 3.81 |
  3.88 / 3.45 on the same day, gate-frame crashes 6-13. Held-out seeds chose; the protocol's seeds
  0-19 only report.
