title: "student-tcn — vision student (tcn on 12 steps of [s_t ⊕ embedding], mean-pooled, MLP head → 4 rotor commands)"
summary: |
  Imitates the teacher's action directly from the last k = 12 control steps of the drone state and
  the frozen detector's 128-d frame embedding (camera and IMU only). Trained by MSE to the
  teacher's action on all pipeline data (teacher unrolls and the DAgger rounds' DDMP-visited states,
  every step labelled by the teacher).
commands:
  - "skydodge train vision --out runs/vision --teacher policies/zoo/teacher.pt"
  - "cp runs/vision/student-tcn.pt runs/vision/detector.pt policies/zoo/ && skydodge export --policy student-tcn --out policies/zoo"
data: "all pipeline rounds (runs/vision/policy_round*.npz), see vision_report.json"
wall_time: "see vision_report.json"
facts:
  - "AdamW lr 1e-4, weight decay 1e-2, lr ×0.5 every third of the epochs, batch 512"
eval_command: |
  Measured with `skydodge eval --policy student-tcn --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; paper: TCN 0.2 gates, Transformer 1.1 / 1.3).
evals:
  "with projectiles": student-tcn.eval.projectiles.json
  "without projectiles": student-tcn.eval.no_projectiles.json
