title: "ddm — Drone Dynamics Module (Transformer on 12 steps of [s_t ⊕ embedding] → ẑ ∈ R^8); DDMP = teacher head on (s_t, ẑ)"
summary: |
  The Drone Dynamics Module reads the last k = 12 control steps (0.5 s at 24 Hz) of the drone state
  s_t (13) and the frozen detector's 128-d frame embedding, and predicts the teacher's privileged
  latent z_t. The DDMP flies the teacher's frozen policy head on (s_t, ẑ_t): camera and IMU only.
  Trained by MSE to z_t on teacher unrolls, then DAgger rounds in which the DDMP flies and the
  teacher labels the states it visits.
commands:
  - "skydodge train vision --out runs/vision --teacher policies/zoo/teacher.pt   # frames, detector, data, DDM, DAgger, students"
  - "skydodge train ddm --init runs/vision/ddm_round7.pt $(for r in 0 1 2 3 4 5 6 7; do echo --data runs/vision/policy_round$r.npz; done) --epochs 3 --set lr=5e-4 --out runs/vision/ddm_ft.pt   # fine-tune on all rounds"
  - "cp runs/vision/ddm_ft.pt policies/zoo/ddm.pt && cp runs/vision/detector.pt policies/zoo/ && skydodge export --policy ddmp --out policies/zoo"
data: "290,000 control steps: 80,000 with the teacher flying (439 episodes, 4.96 gates each), then 7 DAgger rounds × 30,000 steps with the DDMP flying and the teacher labelling (teacher-action probability 0.5, 0.25, 0.1, 0, 0, 0, 0; the DDMP's own episodes passed 0.21, 0.31, 0.27, 1.59, 0.84, 1.07, 0.69 gates); 5 % of episodes held out"
wall_time: "DDM 38 min in all (round 0: 10 epochs, 494 s; rounds 1-7: 2 fine-tune epochs each, 114-259 s; final fine-tune 3 epochs, 498 s); data rendering ≈ 21 min with 2 worker processes; whole pipeline ≈ 95 min on 2 CPU cores, partly shared with other jobs"
facts:
  - "AdamW lr 1e-4, weight decay 1e-2, lr ×0.5 every third of the epochs, batch 512; loss = MSE(ẑ, z) + 1.0 · MSE(clip(head(s, ẑ)), clip(head(s, z)))"
  - "final fine-tune: AdamW lr 5e-4 halving every epoch, 3 epochs on all 290,000 steps: validation z MSE 0.084 → 0.077, action-space MSE 0.062 → 0.062; DDMP 1.35 / 1.20 → 1.86 / 1.58 gates (ddm.report.json)"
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
  Misses its targets by far (≥ 3.5 / ≥ 4.0 gates), though it beats the paper's DDMP (1.3 / 1.3).
  The teacher it imitates flies bang-bang (rotor commands jump between the limits from step to
  step), and the DDMP's errors compound: after round 0 (z MSE 0.02 on the teacher's own states)
  its flights with the teacher's action on half the steps lasted 41 steps (1.7 s) on average (runs/vision/policy_round1.json); DAgger brought its own flights to about 1 gate and then plateaued. The
  training loss on the aggregated data stays at the validation loss (under-fitting with 2 fine-tune
  epochs at the paper's lr per round); the final higher-lr fine-tune helped, so more epochs per
  round and a smoother teacher are the next things to try. Crashes: tilt 67, gate frames 59,
  missed gates 13 of 167 episodes (with projectiles).
