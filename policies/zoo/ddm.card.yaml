title: "ddm — Drone Dynamics Module (Transformer on 12 steps of [s_t ⊕ embedding] → ẑ ∈ R^8); DDMP = teacher head on (s_t, ẑ)"
summary: |
  The Drone Dynamics Module reads the last k = 12 control steps (0.5 s at 24 Hz) of the drone state
  s_t (13) and the frozen detector's 128-d frame embedding, and predicts the teacher's privileged
  latent z_t. The DDMP flies the teacher's frozen policy head on (s_t, ẑ_t): camera and IMU only.
  The teacher is the curriculum teacher (runs/teacher/teacher.pt, before the shipped teacher's
  speed fine-tune); its head ships inside ddm.pt and is exported as ddm-head.onnx.
  Trained by MSE to z_t on teacher unrolls, then DAgger rounds in which the DDMP flies and the
  teacher labels the states it visits.
commands:
  - "skydodge train vision --out runs/vision --teacher runs/teacher/teacher.pt   # frames, detector, data, DDM, DAgger, students"
  - "skydodge train ddm --init runs/vision/ddm_round7.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --epochs 3 --set lr=5e-4 --teacher runs/teacher/teacher.pt --out runs/vision/ddm_ft.pt   # fine-tune on all rounds"
  - "skydodge train ddm --init runs/vision/ddm_ft.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --epochs 9 --set lr=5e-4 --teacher runs/teacher/teacher.pt --out runs/vision/ddm_ft2.pt   # longer fine-tune (lr halves every 3 epochs)"
  - "cp runs/vision/ddm_ft2.pt policies/zoo/ddm.pt && cp runs/vision/detector.pt policies/zoo/ && skydodge export --policy ddmp --out policies/zoo"
data: "290,000 control steps: 80,000 with the teacher flying (439 episodes, 4.96 gates each), then 7 DAgger rounds × 30,000 steps with the DDMP flying and the teacher labelling (teacher-action probability 0.5, 0.25, 0.1, 0, 0, 0, 0; the DDMP's own episodes passed 0.21, 0.31, 0.27, 1.59, 0.84, 1.07, 0.69 gates); 5 % of episodes held out"
wall_time: "DDM 63 min in all (round 0: 10 epochs, 494 s; rounds 1-7: 2 fine-tune epochs each, 114-259 s; fine-tunes: 3 epochs, 498 s, then 9 epochs, 1,505 s); data rendering ≈ 21 min with 2 worker processes; whole pipeline ≈ 2 h on 2 CPU cores, partly shared with other jobs"
facts:
  - "AdamW lr 1e-4, weight decay 1e-2, lr ×0.5 every third of the epochs, batch 512; loss = MSE(ẑ, z) + 1.0 · MSE(clip(head(s, ẑ)), clip(head(s, z)))"
  - "fine-tunes on all 290,000 steps after the last DAgger round: 3 epochs from lr 5e-4 halving every epoch (validation z MSE 0.084 → 0.077; DDMP 1.35 / 1.20 → 1.86 / 1.58 gates), then 9 epochs from lr 5e-4 halving every 3 (validation z MSE 0.074, action-space MSE 0.051, training loss 0.064; DDMP → 2.73 / 2.94 gates; ddm.report.json)"
  - "run to run spread: the same weights on the torch runtime score 2.67 / 2.49 gates (success 28 % / 22 %): the closed loop amplifies float differences of 1e-7, so differences below ≈ 0.4 gates on these 20 layouts are noise"
eval_command: |
  Measured with `skydodge eval --policy ddmp --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; targets ≥ 3.5 gates with projectiles, ≥ 4.0 without,
  time to gate ≤ 1.6 s; paper: 1.3 and 1.3 gates).
evals:
  "with projectiles": ddmp.eval.projectiles.json
  "without projectiles": ddmp.eval.no_projectiles.json
reports:
  "Training report of the final fine-tune (ddm.report.json)": ddm.report.json
notes: |
  Misses its gate targets (≥ 3.5 / ≥ 4.0) though it doubles the paper's DDMP (1.3 / 1.3); time to gate
  (1.60 / 1.54 s) meets its target (≤ 1.6 s) just. The teacher it imitates flies bang-bang (rotor
  commands jump between the limits from step to step), and the DDMP's errors compound: after round 0
  (z MSE 0.02 on the teacher's own states) its flights with the teacher's action on half the steps
  lasted 41 steps (1.7 s) on average (runs/vision/policy_round1.json); DAgger brought its own flights
  to about 1 gate. What lifted it most was training longer at a higher learning rate on the
  aggregated data: the per-round fine-tunes (2 epochs at lr 1e-4) under-fitted (training loss ≈
  validation loss), the two fine-tunes above went 1.35 → 1.86 → 2.73 gates with projectiles.
  Tried and not kept (same 290,000 steps): more DAgger rounds flown by this DDM (`skydodge train
  dagger --ddm runs/vision/ddm_ft2.pt …`): at lr 2.5e-4 (3 epochs per round) the next DDMP's own
  flights fell from 2.75 to 1.67 gates per episode; at lr 6.25e-5 (2 epochs) they stayed at 2.73,
  then 2.44 (runs/dagger/policy_*.json); a low-pass filter on ẑ (α = 0.6): 1.00 / 0.50 gates, the
  head needs ẑ without lag; 3 more epochs from this DDM (`skydodge train ddm --init runs/vision/ddm_ft2.pt
  <rounds 0-7> --data runs/dagger/policy_{1,2,3}.npz --epochs 3 --set lr=1.25e-4 --set action_weight=3`) on these
  steps plus those 3 DAgger rounds (360,000 steps): 3.02 / 2.64 gates, no gain beyond the noise. Crashes (with projectiles, 131 episodes): tilt 41, gate frames 36,
  missed gates 16, projectile 1; success 37.
