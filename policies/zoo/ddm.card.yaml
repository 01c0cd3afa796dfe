title: "ddm — Drone Dynamics Module (Transformer on 12 steps of [s_t ⊕ embedding] → ẑ ∈ R^8); DDMP = teacher head on (s_t, ẑ)"
summary: |
  The Drone Dynamics Module reads the last k = 12 control steps (0.5 s at 24 Hz) of the drone state
  s_t (13) and the frozen detector's 128-d frame embedding, and predicts the teacher's privileged
  latent z_t. The DDMP flies the teacher's frozen policy head on (s_t, ẑ_t): camera and IMU only.
  Trained by MSE to z_t on teacher unrolls, then DAgger rounds in which the DDMP flies and the
  teacher labels the states it visits.
commands:
  - "skydodge train vision --out runs/vision --teacher policies/zoo/teacher.pt   # frames, detector, data, DDM, DAgger, students"
  - "cp runs/vision/ddm.pt runs/vision/detector.pt policies/zoo/ && skydodge export --policy ddmp --out policies/zoo"
data: "policy_round0 (teacher flies) + DAgger rounds (DDMP flies, teacher labels); steps and episodes in vision_report.json"
wall_time: "see vision_report.json (per-stage wall seconds)"
facts:
  - "AdamW lr 1e-4, weight decay 1e-2, lr ×0.5 every third of the epochs, batch 512"
eval_command: |
  Measured with `skydodge eval --policy ddmp --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; targets ≥ 3.5 gates with projectiles, ≥ 4.0 without,
  time to gate ≤ 1.6 s; paper: 1.3 and 1.3 gates).
evals:
  "with projectiles": ddmp.eval.projectiles.json
  "without projectiles": ddmp.eval.no_projectiles.json
reports:
  "Vision pipeline report": vision_report.json
