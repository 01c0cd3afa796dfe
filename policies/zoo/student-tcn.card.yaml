title: "student-tcn — vision student (tcn on 12 steps of [s_t ⊕ embedding], mean-pooled, MLP head → 4 rotor commands)"
summary: |
  Imitates the teacher's action directly from the last k = 12 control steps of the drone state and
  the frozen detector's 128-d frame embedding (camera and IMU only). Trained by MSE to the
  teacher's action on all pipeline data (teacher unrolls and the DAgger rounds' DDMP-visited states,
  every step labelled by the teacher).
commands:
  - "skydodge train vision --out runs/vision --teacher runs/teacher/teacher.pt"
  - "cp runs/vision/student-tcn.pt runs/vision/detector.pt policies/zoo/ && skydodge export --policy student-tcn --out policies/zoo"
data: "all 290,000 steps of the pipeline (teacher round 0 and 7 DAgger rounds, every step labelled by the teacher; see ddm.md); 5 % of episodes held out"
wall_time: "498 s (4 epochs) on 2 CPU cores, after the shared data and detector (ddm.md)"
facts:
  - "AdamW lr 1e-4, weight decay 1e-2, lr ×0.5 every epoch (a third of 4 epochs, rounded), batch 512"
  - "final validation action MSE 0.251 (student-tcn.report.json)"
eval_command: |
  Measured with `skydodge eval --policy student-tcn --layouts 20 --seconds 30 --seed-base 0 [--no-projectiles] --json`
  (PyBullet engine with the camera, onnxruntime; paper: TCN 0.2 gates, Transformer 1.1 / 1.3).
evals:
  "with projectiles": student-tcn.eval.projectiles.json
  "without projectiles": student-tcn.eval.no_projectiles.json
reports:
  "Training report (student-tcn.report.json)": student-tcn.report.json
notes: |
  Crashes on take-off in every episode (tilt): the mean-pooled TCN cannot reproduce the teacher's bang-bang rotor commands (validation action MSE 0.25). The paper's TCN passed 0.2 gates.
