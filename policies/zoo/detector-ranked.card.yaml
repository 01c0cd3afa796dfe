title: "detector-ranked — the ranked detector (names current, next and other gates itself), the candidate for the next vision chain; no shipped policy flies it"
summary: |
  The detector-source network (five stride-2 conv blocks of 16, 32, 48, 64, 96 channels on the 160×120
  RGB frame, heads at strides 8, 16, 32) in the "ranked" design: four network classes (current gate,
  next gate, other gate, projectile), every head sees the frame's mean stride-32 feature (context) and
  a top-down path (fpn), labels in view order (the first gate of the course still ahead that shows is
  current, the second next), the GIoU as objectness target, half of each batch mirrored left to
  right. Trained from scratch on frames labelled from sim ground truth. Its embedding is not the one
  the shipped vision policies learned (detector-source's), so it ships for the record and for the
  next retraining of the vision chain, not to fly.
commands:
  - "skydodge dataset detector --frames 16000 --seed 0 --out runs/vision/detector_frames16k"
  - "skydodge train detector --data runs/vision/detector_frames16k --epochs 60 --set classes=ranked --set context=true --set fpn=true --set labels=visible --set iou_objectness=true --set mirror=true --out runs/mirror60/detector.pt"
  - "cp runs/mirror60/detector.pt policies/zoo/detector-ranked.pt && cp runs/mirror60/detector.json policies/zoo/detector-ranked.report.json"
  - "skydodge dataset detector --frames 2000 --seed 7 --out runs/vision/detector_frames_seed7   # frames of other episodes, for the second benchmark"
  - "mkdir -p runs/ranked && cp policies/zoo/detector-ranked.pt runs/ranked/detector.pt"
  - "skydodge bench detector --zoo runs/ranked --data runs/vision/detector_frames16k --json > policies/zoo/detector-ranked.bench.json"
  - "skydodge bench detector --zoo runs/ranked --data runs/vision/detector_frames_seed7 --all-frames --json > policies/zoo/detector-ranked.bench_seed7.json"
data: "16,000 frames rendered in the PyBullet world while flying the shipped teacher (80 %) and the scripted controller (20 %) with per-episode rotor noise (`skydodge dataset detector --seed 0`); 10 % held out (the checkpoint's split, seed 0)"
wall_time: "training 1,848 s (60 epochs) on 2 CPU cores"
reports:
  "Benchmark on the 1,600 held-out frames (`skydodge bench detector --zoo runs/ranked --data runs/vision/detector_frames16k --json`)": detector-ranked.bench.json
  "Benchmark on 2,000 frames rendered with seed 7 (`… --data runs/vision/detector_frames_seed7 --all-frames --json`)": detector-ranked.bench_seed7.json
  "Training report (per-epoch losses; its mAP is the held-out split's, plain boxes)": detector-ranked.report.json
facts:
  - "mAP@0.5 on the 1,600 held-out frames, labels in view order: current gate 0.974, next gate 0.830, projectile 0.926, other gates 0.313; with the boxes refined (`map50_refined`: NMS by centres too, then weighted box fusion) 0.976 / 0.865 / 0.940"
  - "on 2,000 frames of other episodes (seed 7): 0.974 / 0.867 / 0.935, refined 0.976 / 0.902 / 0.937"
  - "with test-time augmentation (`map50_tta`: the boxes of four views of each frame, itself, mirrored and both shifted by 4 px, suppressed and fused together; `detections(tta=True)`): held out 0.977 / **0.902** / 0.966, seed 7 0.982 / **0.925** / 0.956; torch ≈ 5.0-5.4 ms p50 a frame for the four views, suppression and fusion (bench JSONs, `latency_ms.torch_tta`, 2026-12-16). The views were chosen by hand among five on the held-out split (mirror alone 0.894, one shift alone 0.878, eight views 0.907), then checked on the seed-7 frames"
  - "targets: gates ≥ 0.9 (current met; next met with test-time augmentation, 0.902 held out and 0.925 on seed 7, 0.865 / 0.902 refined from one view), projectiles ≥ 0.8 (met)"
  - "the same design at 30 epochs (964 s): held out 0.965 / 0.806 / 0.918, refined 0.965 / 0.854 / 0.926; seed 7 0.968 / 0.807 / 0.922, refined 0.970 / 0.850 / 0.942 (detector-source card): the 60 epochs add 0.01-0.05 on the next gate"
  - "next gates found and named (`found_by_side_px`, held out / seed 7): under 12 px 68 % / 83 % (139 / 234 gates), 12-24 px 97 % / 97 % (560 / 747), 24-64 px 88 % / 96 % (59 / 71)"
  - "CPU latency at 160×120, batch 1, 1 thread: torch ≈ 2.5 ms p50 (decode and geometry included); the same graph shape as detector-source, whose onnxruntime graph takes ≈ 0.4-0.5 ms"
  - "a first DDM on its embedding, by distillation across detectors (not shipped; README, Vision). Commands: `skydodge train dagger --ddm policies/zoo/ddm.pt --set rounds=1 --set steps=300000 --set epochs=1 --set store_frames=true --set seed=5000 --out runs/chain/ddmp_flown` (only its data are used: 300,000 steps, 4.42 gates an episode); `skydodge dataset reembed --data runs/chain/ddmp_flown/policy_1.npz --detector policies/zoo/detector-ranked.pt --out runs/chain/ranked60_1.npz`; `skydodge train ddm --distill-from policies/zoo/ddm.pt --source-data runs/chain/ddmp_flown/policy_1.npz --data runs/chain/ranked60_1.npz --init-encoder policies/zoo/ddm.pt --set layers=4 --epochs 6 --set lr=3e-4 --set action_weight=3 --out runs/chain/ddm_x60.pt` (778 s); scored on a copy Z of policies/zoo with detector.pt = detector-ranked.pt and ddm.pt = ddm_x60.pt: `skydodge export --policy ddmp --zoo Z --out Z && skydodge eval --policy ddmp --runtime onnx --zoo Z --seed-base 0|1000 [--no-projectiles] --json`: 3.07 / 3.79 gates (seeds 0), 3.79 / 3.96 (seeds 1000). One DAgger round flown by it (`skydodge train dagger --ddm runs/chain/ddm_x60.pt --detector Z/detector.pt --set rounds=1 --set steps=150000 --set epochs=1 --set store_frames=true --set seed=5100 --out runs/chain/dagger_x60`, its data only: 3.71 gates an episode; re-embedded for the source with `skydodge dataset reembed … --detector policies/zoo/detector.pt --out runs/chain/dagger_x60/policy_1.old.npz`), then `skydodge train ddm --distill-from policies/zoo/ddm.pt --data runs/chain/ranked60_1.npz --data runs/chain/dagger_x60/policy_1.npz --source-data runs/chain/ddmp_flown/policy_1.npz --source-data runs/chain/dagger_x60/policy_1.old.npz --init runs/chain/ddm_x60.pt --epochs 4 --set lr=1.5e-4 --set action_weight=3 --out runs/chain/ddm_x60b.pt`: 3.58 / 3.69 (seeds 0), 3.49 / 3.22 (seeds 1000), against the shipped DDMP's 4.26 / 4.36 and 4.16 / 3.86. A DDM trained on the teacher's z instead (the same data and settings without --distill-from and --source-data, with --teacher policies/zoo/teacher.pt) flew 0.91 gates (seeds 1000, with projectiles)"
notes: |
  The test-time augmentation is for the evaluation (its latency is in the bench JSONs); the embedding
  reads one view. Not flown: every shipped vision policy learned detector-source's embedding (the onboard detector is
  distilled to reproduce it). The refinement is in the evaluation only (`detections(refine=True)`);
  the embedding's geometry takes each class's most confident box. Before it flies, the vision chain
  (policy data re-embedded with `skydodge dataset reembed`, the DDM and the students) has to be
  retrained on it, and the onboard detector distilled from it.
